"""BA-Net network, loss, metrics and synthetic data: shapes, dropout, hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from banet.losses import DiceBCELoss, dice_bce_loss, loss_terms, soft_dice_per_sample
from banet.metrics import (
    binarize,
    confusion_counts,
    dice_score,
    finite_values,
    median_iqr_text,
    summarize,
    true_positive_rate,
)
from banet.model import (
    UNet,
    UNetConfig,
    fuse_batchnorm,
    load_weights,
    optimize_for_inference,
    random_weights_file,
    save_weights,
    strict_float32,
    weights_nbytes,
)
from banet.synthetic import SyntheticBlobs

SMALL = UNetConfig(widths=(4, 8, 16), convs=(1, 2, 1))


pytestmark = pytest.mark.usefixtures("two_torch_threads")


def _randomize_batchnorm(model: nn.Module, seed: int = 0) -> None:
    """Non-trivial BatchNorm statistics and affine parameters, so that folding is tested."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm3d):
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
            m.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            with torch.no_grad():
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.1)


# ---- network ---------------------------------------------------------------------------------


def test_default_model_output_shape_at_64():
    torch.manual_seed(0)
    model = UNet().eval()
    with torch.inference_mode():
        y = model(torch.randn(2, 4, 64, 64, 64))
    assert y.shape == (2, 1, 64, 64, 64)
    assert y.dtype == torch.float32
    assert torch.isfinite(y).all()


@pytest.mark.parametrize("size", [16, 32])
def test_small_grids_and_depth(size):
    model = UNet(SMALL).eval()
    with torch.inference_mode():
        assert model(torch.randn(1, 4, size, size, size)).shape == (1, 1, size, size, size)
    # The default contracts 64^3 to the paper's 4^3: four max-pools.
    assert UNet().config.min_size == 16
    with pytest.raises(ValueError, match="multiples of 16"):
        UNet()(torch.randn(1, 4, 24, 24, 24))


def test_bad_inputs_and_configs():
    model = UNet(SMALL)
    with pytest.raises(ValueError, match="shape"):
        model(torch.randn(1, 3, 16, 16, 16))
    with pytest.raises(ValueError, match="shape"):
        model(torch.randn(4, 16, 16, 16))
    with pytest.raises(ValueError, match="convs"):
        UNetConfig(widths=(8, 16), convs=(1, 1, 1))
    with pytest.raises(ValueError, match="widths"):
        UNetConfig(widths=(8,), convs=(1,))
    with pytest.raises(ValueError, match="dropout"):
        UNetConfig(dropout=1.0)
    with pytest.raises(ValueError, match="norm"):
        UNetConfig(norm="layer")
    # Lists from JSON become tuples, so configs round-trip and compare equal.
    assert UNetConfig.from_dict({**SMALL.to_dict(), "widths": [4, 8, 16]}) == SMALL


def test_architecture_follows_the_paper():
    model = UNet()
    drops = [m for m in model.modules() if isinstance(m, nn.Dropout)]
    # One dropout after each of the 4 max-pools and each of the 4 interpolations, p = 0.5.
    assert len(drops) == 8 and all(d.p == 0.5 for d in drops)
    assert not any(isinstance(m, nn.ConvTranspose3d) for m in model.modules())
    assert model.head.kernel_size == (1, 1, 1) and model.head.out_channels == 1
    channel = UNet(UNetConfig(dropout_mode="channel"))
    assert sum(isinstance(m, nn.Dropout3d) for m in channel.modules()) == 8
    # The shipped weights must fit in 16 MiB, even as float32.
    assert weights_nbytes(model, torch.float32) <= 16 * 2**20


def test_dropout_on_in_train_off_in_eval():
    torch.manual_seed(0)
    model = UNet(SMALL)
    x = torch.randn(2, 4, 16, 16, 16)
    model.train()
    a, b = model(x), model(x)
    assert not torch.allclose(a, b)
    model.eval()
    with torch.no_grad():
        c, d = model(x), model(x)
    assert torch.equal(c, d)
    # Without dropout the train-mode pass is deterministic too: the difference came from dropout.
    no_drop = UNet(UNetConfig(widths=(4, 8, 16), convs=(1, 2, 1), dropout=0.0)).train()
    assert torch.equal(no_drop(x), no_drop(x))


def test_fused_and_optimized_inference_match_eval():
    torch.manual_seed(1)
    model = UNet(SMALL)
    _randomize_batchnorm(model)
    model.eval()
    x = torch.randn(2, 4, 32, 32, 32)
    with torch.inference_mode():
        ref = model(x)
        fused = fuse_batchnorm(model)
        assert not any(isinstance(m, nn.BatchNorm3d) for m in fused.modules())
        torch.testing.assert_close(fused(x), ref, rtol=1e-4, atol=1e-5)
        fast = optimize_for_inference(model, "cpu", "fp32")
        torch.testing.assert_close(fast(x), ref, rtol=1e-4, atol=1e-5)
        bf16 = optimize_for_inference(model, "cpu", "bf16")(x)
    assert bf16.dtype == torch.float32 and bf16.shape == ref.shape
    # bf16 keeps 8 bits of mantissa: logits agree to a few percent of their spread.
    assert (bf16 - ref).abs().max() < 0.05 * ref.abs().max() + 0.05
    assert any(isinstance(m, nn.BatchNorm3d) for m in model.modules())  # original untouched
    with pytest.raises(ValueError, match="fp16"):
        optimize_for_inference(model, "cpu", "fp16")
    with pytest.raises(ValueError, match="device"):
        optimize_for_inference(model, "gpu")


def test_save_and_load_weights(tmp_path):
    torch.manual_seed(2)
    model = UNet(SMALL)
    _randomize_batchnorm(model)
    model.eval()
    save_weights(model, tmp_path / "w32.pt", extra={"data_version": "test"})
    save_weights(model, tmp_path / "w16.pt", dtype=torch.float16)
    loaded, extra = load_weights(tmp_path / "w32.pt")
    assert extra == {"data_version": "test"} and loaded.config == SMALL
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    half, _ = load_weights(tmp_path / "w16.pt")
    x = torch.randn(1, 4, 16, 16, 16)
    with torch.inference_mode():
        torch.testing.assert_close(half(x), model(x), rtol=0.02, atol=0.02)
    assert (tmp_path / "w16.pt").stat().st_size < (tmp_path / "w32.pt").stat().st_size
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(Exception):  # noqa: B017 - torch raises its own unpickling error
        load_weights(tmp_path / "junk.pt")


def test_random_weights_file_is_seeded_and_removed_on_exit(tmp_path, monkeypatch):
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    torch.manual_seed(5)
    outer = torch.get_rng_state()
    with random_weights_file(3, SMALL) as a, random_weights_file(3, SMALL) as b:
        assert torch.equal(torch.get_rng_state(), outer)  # the caller's random state is kept
        wa, wb = load_weights(a)[0].state_dict(), load_weights(b)[0].state_dict()
        assert load_weights(a)[0].config == SMALL and a != b
        assert all(torch.equal(wa[k], wb[k]) for k in wa)  # same seed, same network
        with random_weights_file(4, SMALL) as c:
            wc = load_weights(c)[0].state_dict()
        assert not all(torch.equal(wa[k], wc[k]) for k in wa)
    assert list(tmp_path.iterdir()) == []  # nothing left behind


# ---- loss ------------------------------------------------------------------------------------


def _hand_loss(z: np.ndarray, t: np.ndarray, smooth: float = 1.0) -> float:
    """Eq. 2 written out in float64 for each sample, then averaged."""
    total = 0.0
    for zi, ti in zip(z, t, strict=True):
        p = 1.0 / (1.0 + np.exp(-zi.ravel()))
        ti = ti.ravel()
        dice = (2.0 * (p * ti).sum() + smooth) / (p.sum() + ti.sum() + smooth)
        bce = -(ti * np.log(p) + (1 - ti) * np.log(1 - p)).mean()
        total += 1.0 - dice + bce
    return total / len(z)


def test_loss_matches_hand_computation():
    z = np.array([[[2.0, -1.0], [0.5, -3.0]], [[-0.2, 1.5], [3.0, 0.0]]], dtype=np.float64).reshape(
        2, 1, 2, 2
    )
    t = np.array([[[1, 0], [1, 0]], [[0, 0], [0, 1]]], dtype=np.float64).reshape(2, 1, 2, 2)
    got = dice_bce_loss(torch.tensor(z, dtype=torch.float32), torch.tensor(t))
    assert got.item() == pytest.approx(_hand_loss(z, t), rel=1e-5)
    # Per-sample Dice then mean differs from one Dice over the pooled batch: Eq. 2 is the former.
    pooled = _hand_loss(z.reshape(1, -1), t.reshape(1, -1))
    assert abs(got.item() - pooled) > 1e-3
    terms = DiceBCELoss().terms(torch.tensor(z, dtype=torch.float32), torch.tensor(t))
    assert terms["loss"].item() == pytest.approx(1 - terms["dice"].item() + terms["bce"].item())


def test_loss_near_zero_for_a_perfect_confident_prediction():
    t = torch.zeros(2, 1, 8, 8, 8)
    t[0, :, 2:5, 2:6, 1:4] = 1
    logits = torch.where(t > 0, 30.0, -30.0)
    assert dice_bce_loss(logits, t).item() < 1e-6
    # An empty label predicted empty is perfect as well (the smoothing term makes Dice 1).
    empty = torch.zeros(1, 1, 4, 4, 4)
    assert dice_bce_loss(torch.full_like(empty, -30.0), empty).item() < 1e-6
    # A confidently wrong prediction is far from 0.
    assert dice_bce_loss(-logits, t).item() > 10


def test_loss_gradient_finite_for_extreme_logits():
    t = (torch.rand(2, 1, 6, 6, 6, generator=torch.Generator().manual_seed(0)) > 0.6).float()
    for scale in (1.0, 100.0, 1e4):
        z = (torch.randn(2, 1, 6, 6, 6) * scale).requires_grad_()
        loss = dice_bce_loss(z, t)
        loss.backward()
        assert torch.isfinite(loss) and torch.isfinite(z.grad).all()
    # float16 logits (autocast) are handled in float32.
    zh = (torch.randn(1, 1, 6, 6, 6) * 50).half().requires_grad_()
    dice_bce_loss(zh, t[:1]).backward()
    assert torch.isfinite(zh.grad).all()


def test_loss_input_checks():
    with pytest.raises(ValueError, match="same shape"):
        loss_terms(torch.zeros(1, 1, 4, 4, 4), torch.zeros(1, 1, 4, 4, 2))
    with pytest.raises(ValueError, match="smooth"):
        soft_dice_per_sample(torch.zeros(1, 4), torch.zeros(1, 4), smooth=0.0)


# ---- metrics ---------------------------------------------------------------------------------


def test_dsc_and_tpr_by_hand():
    label = np.zeros((3, 2, 4), dtype=np.uint8)
    pred = np.zeros((3, 2, 4), dtype=bool)
    # Sample 0: label 4 cells, prediction 3 of them plus 2 others -> TP 3, FP 2, FN 1.
    label[0, 0, :] = 1
    pred[0, 0, :3] = True
    pred[0, 1, :2] = True
    # Sample 1: exact match of 2 cells.
    label[1, 1, 1:3] = 1
    pred[1, 1, 1:3] = True
    # Sample 2: label 1 cell, prediction elsewhere.
    label[2, 1, 3] = 1
    pred[2, 0, 0] = True
    tp, fp, fn = confusion_counts(pred, label)
    assert tp.tolist() == [3, 2, 0] and fp.tolist() == [2, 0, 1] and fn.tolist() == [1, 0, 1]
    np.testing.assert_allclose(dice_score(pred, label), [6 / 9, 1.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(true_positive_rate(pred, label), [0.75, 1.0, 0.0], rtol=1e-6)


def test_empty_conventions():
    z = np.zeros((1, 3, 3), dtype=bool)
    some = z.copy()
    some[0, 1, 1] = True
    assert dice_score(z, z)[0] == 1.0  # both empty: perfect agreement
    assert true_positive_rate(z, z)[0] == 1.0  # nothing to miss
    assert dice_score(some, z)[0] == 0.0  # attachments predicted where there are none
    assert true_positive_rate(some, z)[0] == 1.0
    assert dice_score(z, some)[0] == 0.0  # everything missed
    assert true_positive_rate(z, some)[0] == 0.0
    for f in (dice_score, true_positive_rate):
        assert np.isfinite(f(z, z)).all()


def test_metric_input_checks_and_binarize():
    with pytest.raises(ValueError, match="binary"):
        dice_score(np.full((1, 4), 0.7), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="same shape"):
        dice_score(np.zeros((1, 4), bool), np.zeros((1, 5), bool))
    with pytest.raises(ValueError, match="batch"):
        dice_score(np.zeros(4, bool), np.zeros(4, bool))
    assert binarize(np.array([0.2, 0.5, 0.51])).tolist() == [False, True, True]
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="threshold"):
            binarize(np.array([0.5]), bad)


def test_summary():
    s = summarize([4.0, 1.0, 3.0, 2.0])
    assert (s.median, s.q25, s.q75, s.mean, s.n) == (2.5, 1.75, 3.25, 2.5, 4)
    with pytest.raises(ValueError, match="finite"):
        summarize([1.0, np.nan])
    with pytest.raises(ValueError, match="at least one"):
        summarize([])


def test_table_cell_leaves_out_what_is_not_a_number():
    values = [4.0, None, 1.0, np.nan, 3.0, np.inf, 2.0]  # a failed solve has no AVE
    assert finite_values(values, 10.0).tolist() == [40.0, 10.0, 30.0, 20.0]
    assert median_iqr_text(values, ".2f") == "2.50 (1.75-3.25)"
    assert median_iqr_text(values, ".0f", 100.0) == "250 (175-325)"
    assert median_iqr_text([None, np.nan], ".1f") == "n/a"


# ---- synthetic data --------------------------------------------------------------------------


def test_synthetic_blobs():
    ds = SyntheticBlobs(5, size=16, seed=3)
    item = ds[2]
    assert item["input"].shape == (4, 16, 16, 16) and item["input"].dtype == torch.float16
    assert item["label"].shape == (1, 16, 16, 16) and item["label"].dtype == torch.uint8
    assert item["index"] == 2
    again = SyntheticBlobs(5, size=16, seed=3)[2]
    assert torch.equal(item["input"], again["input"]) and torch.equal(item["label"], again["label"])
    assert not torch.equal(item["input"], ds[3]["input"])
    labels = torch.stack([ds[i]["label"] for i in range(len(ds))]).float()
    assert 0.01 < labels.mean() < 0.5  # attached cells exist, but are a minority
    inside = torch.stack([ds[i]["input"][0] < 0 for i in range(len(ds))])
    assert bool((labels[:, 0] <= inside.float()).all())  # attached cells lie inside the tissue
    with pytest.raises(IndexError):
        ds[5]


def test_benchmark_script_runs(capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "bench_banet.py"
    spec = importlib.util.spec_from_file_location("bench_banet", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    args = ["--configs", "4-8-16:1-1-1", "--size", "16", "--repeats", "2", "--warmup", "1"]
    assert bench.main([*args, "--paths", "eager", "fp32", "bf16"]) == 0
    out = capsys.readouterr().out
    assert out.count("| 4-8-16:1-1-1 |") == 3
    assert bench.main([*args, "--mode", "train", "--batch", "2", "--paths", "fp32"]) == 0
    assert "train-fp32" in capsys.readouterr().out


def test_strict_float32_turns_tf32_off_within_and_restores_it_after_an_error():
    before = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = True
    try:
        with pytest.raises(RuntimeError, match="inside"), strict_float32():
            assert not torch.backends.cudnn.allow_tf32
            assert not torch.backends.cuda.matmul.allow_tf32
            raise RuntimeError("inside")
        assert torch.backends.cudnn.allow_tf32 and torch.backends.cuda.matmul.allow_tf32
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = before
