"""BatchNorm recalibration (`banet.calibrate`): averaged batch statistics, weights untouched."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from banet.calibrate import batchnorm_layers, recalibrate_batchnorm
from banet.model import UNet, UNetConfig


def _drop_conv_bn() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Dropout(0.5), nn.Conv3d(2, 3, 3, padding=1), nn.BatchNorm3d(3))


def test_statistics_are_the_mean_over_batches_of_the_inputs_without_dropout():
    net = _drop_conv_bn().train()
    batches = [torch.randn(4, 2, 6, 6, 6) + k for k in range(3)]
    conv = net[1]
    with torch.no_grad():
        outs = [conv(x) for x in batches]
    mean = torch.stack([o.mean((0, 2, 3, 4)) for o in outs]).mean(0)
    var = torch.stack([o.transpose(0, 1).flatten(1).var(1) for o in outs]).mean(0)
    assert recalibrate_batchnorm(net, iter(batches), dropout=False) == 12
    bn = net[2]
    torch.testing.assert_close(bn.running_mean, mean, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(bn.running_var, var, rtol=1e-5, atol=1e-5)
    assert bn.momentum == 0.1 and net.training and net[0].training


def test_unet_calibrated_on_one_batch_predicts_it_as_with_its_batch_statistics():
    torch.manual_seed(1)
    net = UNet(UNetConfig(widths=(4, 8, 16), convs=(1, 1, 1))).eval()
    weights = {k: v.clone() for k, v in net.state_dict().items() if "running" not in k}
    x = torch.randn(4, 4, 32, 32, 32)
    recalibrate_batchnorm(net, [x], dropout=False)
    assert not net.training
    for k, v in weights.items():
        if "num_batches" not in k:
            assert torch.equal(net.state_dict()[k], v), k
    with torch.no_grad():
        calibrated = net(x)
        for m in batchnorm_layers(net):
            m.train()
        net.drop_down.eval(), net.drop_up.eval()
        batch_stats = net(x)
    # running_var is the unbiased variance, training-mode BatchNorm divides by the biased one
    torch.testing.assert_close(calibrated, batch_stats, rtol=1e-3, atol=1e-3)


def test_dropout_on_is_seeded_and_leaves_the_callers_random_state():
    net = _drop_conv_bn()
    x = [torch.randn(4, 2, 6, 6, 6)]
    state = torch.get_rng_state()
    stats = []
    for seed in (3, 3, 4, None):
        if seed is None:
            recalibrate_batchnorm(net, x, dropout=False)
        else:
            recalibrate_batchnorm(net, x, seed=seed)
        stats.append(net[2].running_var.clone())
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(stats[0], stats[1])
    assert not torch.equal(stats[0], stats[2])
    # dropout doubles the kept inputs: a larger variance than without it
    assert torch.all(stats[0] > stats[3]) and torch.all(stats[2] > stats[3])


def test_bad_input_leaves_the_statistics_as_they_were():
    net = _drop_conv_bn()
    bn = net[2]
    bn.running_mean.fill_(0.25)
    with pytest.raises(ValueError, match="inputs held no batches"):
        recalibrate_batchnorm(net, [])
    assert torch.all(bn.running_mean == 0.25) and bn.momentum == 0.1
    with pytest.raises(RuntimeError):
        recalibrate_batchnorm(net, [torch.randn(2, 2, 4, 4, 4), torch.randn(2, 5, 4, 4, 4)])
    assert torch.all(bn.running_mean == 0.25)
    with pytest.raises(ValueError, match="no BatchNorm"):
        recalibrate_batchnorm(UNet(UNetConfig(widths=(4, 8), convs=(1, 1), norm="none")), [])


def test_cli_recalibrates_a_weights_file_and_records_how(tmp_path, capsys):
    from small_samples import SMALL

    from banet.cli import main
    from banet.generate import generate
    from banet.model import load_weights, save_weights

    generate(tmp_path / "d", 3, seed=7, config=SMALL, shard_size=3, progress=False)
    torch.manual_seed(0)
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8), convs=(1,) * 5)), tmp_path / "w.pt")
    argv = ["calibrate", "--weights", str(tmp_path / "w.pt"), "--data", str(tmp_path / "d")]
    argv += ["--split", "all", "--batch-size", "2", "--out", str(tmp_path / "c.pt")]
    assert main(argv) == 0
    assert "statistics of 3 all items" in capsys.readouterr().out
    before, _ = load_weights(tmp_path / "w.pt")
    after, extra = load_weights(tmp_path / "c.pt")
    assert extra["calibration"]["samples"] == 3 and extra["calibration"]["split"] == "all"
    for (k, a), b in zip(before.state_dict().items(), after.state_dict().values(), strict=True):
        if "running" in k:
            assert not torch.equal(a, b), k  # from the defaults (0, 1) to the data's
        elif "num_batches" not in k:
            assert torch.equal(a, b), k
    assert main([*argv[:-2], "--samples", "0", "--out", str(tmp_path / "x.pt")]) == 2
    assert "--samples must be >= 1" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
