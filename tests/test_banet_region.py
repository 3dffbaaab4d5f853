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


def test_coarse_cut_doubles_to_the_whole_grids_values():
    """Over every box along one axis, doubling the coarse cut and cropping gives exactly what
    doubling the whole level gives."""
    coarse = torch.randn(1, 2, 8, 8, 8)
    whole = torch.nn.functional.interpolate(coarse, size=(16, 16, 16), mode="trilinear")
    fine_all, coarse_all = Box((0, 0, 0), (16, 16, 16)), Box((0, 0, 0), (8, 8, 8))
    for lo in range(16):
        for hi in range(lo + 1, 17):
            box = Box((lo, 0, 3), (hi, 16, 9))
            src = box.coarse(8)
            up = torch.nn.functional.interpolate(
                src.cut(coarse, coarse_all), scale_factor=2, mode="trilinear"
            )
            doubled = Box(tuple(2 * v for v in src.lo), tuple(2 * v for v in src.hi))
            assert torch.equal(box.cut(up, doubled), box.cut(whole, fine_all)), (lo, hi)


def test_five_levels_at_64_cubed_small_and_odd_boxes():
    net = _trained_like(UNetConfig(widths=(2, 2, 3, 3, 4)))
    x = torch.randn(1, 4, 64, 64, 64)
    whole = Box((0, 0, 0), (64, 64, 64))
    with torch.inference_mode():
        ref = net(x)
        for lo, hi in [
            ((30, 29, 33), (35, 36, 34)),
            ((17, 40, 1), (24, 41, 8)),
            ((0, 63, 31), (5, 64, 32)),
        ]:
            box = Box(lo, hi)
            expected = box.cut(ref, whole)
            err = float((box_logits(net, x, box) - expected).abs().max())
            assert err <= 1e-5 * float(expected.abs().max()), (lo, hi)


def test_fine_levels_run_on_the_box_alone():
    """The decoder's finest levels see a box of the grid, not the grid (else the speed-up is
    not there, whatever the results)."""
    net = _trained_like(UNetConfig(widths=(2, 2, 3, 3, 4)))
    seen = {}
    hooks = [
        block[0].register_forward_hook(
            lambda m, i, o, level=level: seen.update({level: i[0].shape})
        )
        for level, block in enumerate(net.net.dec)
    ]
    with torch.inference_mode():
        box_logits(net, torch.randn(1, 4, 64, 64, 64), Box((28, 28, 30), (36, 36, 34)))
    for h in hooks:
        h.remove()
    assert seen[0][2:] == (12, 12, 8)  # the box grown by the level's two convolutions
    assert max(seen[1][2:]) < 32 and max(seen[2][2:]) < 16


def test_nan_inside_the_box_is_not_hidden(weights, monkeypatch):
    import banet.predict

    tissue = AttachmentPredictor.from_pretrained(weights, precision="fp32", region="tissue")

    def broken(net, x, box):
        size = tuple(b - a for a, b in zip(box.lo, box.hi, strict=True))
        return torch.full((x.shape[0], 1, *size), torch.nan)

    monkeypatch.setattr(banet.predict, "box_logits", broken)
    with pytest.raises(ValueError, match=r"finite|NaN"):
        tissue.predict(*_view(3))


def test_box_checks():
    with pytest.raises(ValueError, match="box"):
        Box((0, 0, 5), (4, 4, 5))
    with pytest.raises(ValueError, match="box"):
        Box((0, 0), (4, 4))
    b = Box((2, 3, 4), (6, 7, 8))
    assert b.grow(3, 8) == Box((0, 0, 1), (8, 8, 8))
    # Fine cells 2..5 read coarse cells 0..3 (cell 2j reads j - 1 and j, 2j + 1 reads j, j + 1).
    assert Box((2, 2, 2), (6, 6, 6)).coarse(16) == Box((0, 0, 0), (4, 4, 4))
    with pytest.raises(ValueError, match="box"):
        Box((-1, 0, 0), (4, 4, 4))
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
