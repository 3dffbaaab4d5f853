"""`banet.region`: the UNet decoded on a box of the grid equals the whole grid's output there."""

import numpy as np
import pytest
import torch

from banet.model import UNet, UNetConfig, optimize_for_inference, save_weights
from banet.predict import AttachmentPredictor
from banet.region import Box, box_logits
from dissect_env.tissue import generate_tissue, sample_region


def _trained_like(cfg, seed=0):
    """An inference network whose BatchNorm statistics are not the identity (so that folding
    and every level's output matter)."""
    torch.manual_seed(seed)
    model = UNet(cfg).train()
    with torch.no_grad():
        for _ in range(2):
            model(torch.randn(2, cfg.in_channels, 32, 32, 32))
    return optimize_for_inference(model.eval(), "cpu", "fp32")


@pytest.mark.parametrize(
    "cfg",
    [
        UNetConfig(widths=(4, 8, 8, 8), convs=(2, 2, 2, 2)),
        UNetConfig(widths=(4, 6, 8, 8), convs=(1, 3, 2, 1)),
    ],
)
def test_box_equals_the_whole_grid(cfg):
    net = _trained_like(cfg)
    x = torch.randn(2, 4, 32, 32, 32)
    whole = Box((0, 0, 0), (32, 32, 32))
    with torch.inference_mode():
        ref = net(x)
        for lo, hi in [
            ((10, 11, 13), (20, 19, 16)),  # inside, away from every face
            ((0, 5, 28), (3, 32, 32)),  # on grid faces
            ((15, 16, 17), (16, 17, 18)),  # one cell
            ((1, 1, 1), (31, 31, 31)),  # one cell from every face
            ((0, 0, 0), (32, 32, 32)),  # all of it
        ]:
            box = Box(lo, hi)
            out = box_logits(net, x, box)
            assert out.shape == (2, 1, *(b - a for a, b in zip(lo, hi, strict=True)))
            expected = box.cut(ref, whole)
            scale = float(expected.abs().max())
            assert float((out - expected).abs().max()) <= 1e-5 * scale, (lo, hi)


def test_box_checks():
    with pytest.raises(ValueError, match="box"):
        Box((0, 0, 5), (4, 4, 5))
    with pytest.raises(ValueError, match="box"):
        Box((0, 0), (4, 4))
    b = Box((2, 3, 4), (6, 7, 8))
    assert b.grow(3, 8) == Box((0, 0, 1), (8, 8, 8))
    # Fine cells 2..5 read coarse cells 0..3; the cut keeps one more above for the crop.
    assert Box((2, 2, 2), (6, 6, 6)).coarse(16) == Box((0, 0, 0), (4, 4, 4))
    with pytest.raises(ValueError, match="does not lie within"):
        b.within(Box((3, 3, 3), (8, 8, 8)))
    net = _trained_like(UNetConfig(widths=(4, 8, 8, 8), convs=(1, 1, 1, 1)))
    with pytest.raises(ValueError, match="exceeds the grid"):
        box_logits(net, torch.zeros(1, 4, 32, 32, 32), Box((0, 0, 0), (33, 4, 4)))


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "w.pt"
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), path)
    return path


def _view(seed):
    mesh = generate_tissue(rng=seed)
    visible = sample_region(mesh, 0.5, rng=seed)
    rng = np.random.default_rng(seed)
    disp = np.where(visible[:, None], rng.normal(0, 0.01, (mesh.num_nodes, 3)), 0.0)
    return mesh, visible, disp.astype(np.float32)


def test_tissue_region_gives_the_same_nodes(weights):
    grid = AttachmentPredictor.from_pretrained(weights, precision="fp32")
    tissue = AttachmentPredictor.from_pretrained(weights, precision="fp32", region="tissue")
    items = [_view(3), _view(4)]
    for a, b in zip(grid.predict_batch(items), tissue.predict_batch(items), strict=True):
        np.testing.assert_allclose(b.probabilities, a.probabilities, atol=1e-6)
        inside = np.isfinite(b.grid)
        assert 0 < inside.mean() < 0.2  # a box around the tissues, not the grid
        np.testing.assert_allclose(b.grid[inside], a.grid[inside], atol=1e-6)
        assert np.array_equal(b.attached_grid(), a.attached_grid() & inside)


def test_shipped_weights_tissue_region():
    mesh, visible, disp = _view(6)
    grid = AttachmentPredictor.from_pretrained().predict(mesh, visible, disp)
    tissue = AttachmentPredictor.from_pretrained(region="tissue").predict(mesh, visible, disp)
    np.testing.assert_allclose(tissue.probabilities, grid.probabilities, atol=1e-5)
    assert np.array_equal(tissue.attached_nodes(), grid.attached_nodes())


def test_region_checks(weights):
    with pytest.raises(ValueError, match="region"):
        AttachmentPredictor.from_pretrained(weights, region="box")
    with pytest.raises(ValueError, match="region"):
        AttachmentPredictor.from_pretrained(weights, region="tissue", symmetric=True)


def test_cli_bench_region(capsys):
    from banet.cli import main

    args = ["bench", "--random-weights", "--repeats", "2", "--region", "tissue"]
    assert main(args) == 0
    assert "decoded on the tissue's cells" in capsys.readouterr().out
