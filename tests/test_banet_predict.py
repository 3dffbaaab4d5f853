"""BA-Net prediction API: per-node probabilities from a tissue and its visible displacement."""

import numpy as np
import pytest
import torch

from banet.model import UNet, UNetConfig, save_weights
from banet.predict import AttachmentPredictor, _verify_shipped
from banet.voxelize import grid_to_nodes
from dissect_env.tissue import generate_tissue, sample_region


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "w.pt"
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), path)
    return AttachmentPredictor.from_pretrained(path, precision="fp32")


@pytest.fixture(scope="module")
def view():
    mesh = generate_tissue(rng=5)
    visible = sample_region(mesh, 0.5, rng=1)
    disp = np.where(visible[:, None], 0.01, 0.0) * np.ones((1, 3))
    disp = disp.astype(np.float32)
    return mesh, visible, disp


def test_predict_shapes_and_inverse_map(predictor, view):
    mesh, visible, disp = view
    p = predictor.predict(mesh, visible, disp)
    assert p.probabilities.shape == (mesh.num_nodes,) and p.probabilities.dtype == np.float32
    assert p.grid.shape == (64, 64, 64)
    assert ((p.probabilities >= 0) & (p.probabilities <= 1)).all()
    assert np.allclose(p.probabilities, grid_to_nodes(p.grid, mesh, predictor.grid), atol=1e-6)
    assert p.seconds > 0
    mask = p.attached_nodes(0.0, mesh)
    assert np.array_equal(mask, mesh.surface_mask())


def test_batch_equals_single(predictor, view):
    mesh, visible, disp = view
    other = generate_tissue(rng=6)
    vis2 = sample_region(other, 0.3, rng=2)
    d2 = np.zeros((other.num_nodes, 3), np.float32)
    single = [predictor.predict(mesh, visible, disp), predictor.predict(other, vis2, d2)]
    batch = predictor.predict_batch([(mesh, visible, disp), (other, vis2, d2)])
    for a, b in zip(single, batch, strict=True):
        assert np.allclose(a.probabilities, b.probabilities, atol=1e-5)


def test_displacement_outside_visible_part_is_ignored(predictor, view):
    mesh, visible, disp = view
    noisy = disp + np.where(visible[:, None], 0.0, 0.05).astype(np.float32)
    a = predictor.predict(mesh, visible, disp).probabilities
    b = predictor.predict(mesh, visible, noisy).probabilities
    assert np.array_equal(a, b)


def test_bad_inputs(tmp_path, predictor, view):
    with pytest.raises(FileNotFoundError, match="path"):
        AttachmentPredictor.from_pretrained(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="device"):
        AttachmentPredictor.from_pretrained(tmp_path / "missing.pt", device="tpu")
    with pytest.raises(ValueError, match="items"):
        predictor.predict_batch([])
    (tmp_path / "w.pt").write_bytes(b"not the weights")
    (tmp_path / "banet_default.json").write_text('{"sha256": "0"}')
    with pytest.raises(ValueError, match="checksum"):
        _verify_shipped(tmp_path / "w.pt")


def test_auto_precision_is_float32_on_cpu(tmp_path, monkeypatch):
    import banet.model

    # Even on a CPU with native bf16, which this one may not have (bf16 costs accuracy).
    monkeypatch.setattr(banet.model, "cpu_has_fast_bf16", lambda: True)
    path = tmp_path / "w.pt"
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), path)
    assert AttachmentPredictor.from_pretrained(path).net.dtype == torch.float32
    assert AttachmentPredictor.from_pretrained(path, precision="bf16").net.dtype == torch.bfloat16


def test_symmetric_prediction_is_the_mean_over_the_mirrored_views(tmp_path, view):
    from banet.symmetry import SYMMETRIES, invert_field, transform_input

    torch.manual_seed(1)
    path = tmp_path / "w.pt"
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), path)
    plain = AttachmentPredictor.from_pretrained(path, precision="fp32")
    sym = AttachmentPredictor.from_pretrained(path, precision="fp32", symmetric=True)
    mesh, visible, disp = view
    grid = plain.predict(mesh, visible, disp).grid
    from banet.voxelize import voxelize

    x = torch.from_numpy(voxelize(mesh, disp, visible, plain.grid))[None]
    with torch.inference_mode():
        views = [
            torch.sigmoid(invert_field(plain.net(transform_input(x, g)), g)) for g in SYMMETRIES
        ]
    want = torch.stack(views).mean(0)[0, 0].numpy()
    got = sym.predict(mesh, visible, disp).grid
    assert np.allclose(got, want, atol=1e-5)
    assert np.allclose(views[0][0, 0].numpy(), grid, atol=1e-6)
    # An untrained net is not symmetric (its outputs differ by about 2e-4 here): not vacuous.
    assert np.abs(got - grid).max() > 5e-5


def test_cli_bench_prints_each_part_and_the_network_format(capsys):
    from banet.cli import main

    assert main(["bench", "--random-weights", "--repeats", "1", "--symmetric"]) == 0
    out = capsys.readouterr().out
    assert "network in float32, 8 symmetric passes" in out
    for part in ("whole prediction", "voxelization", "network + copies", "grid -> nodes"):
        assert part in out and " ms" in out.split(part)[1].splitlines()[0]
