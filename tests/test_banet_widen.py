"""Widening a trained UNet (`banet.widen`, `banet widen`): same function, trainable new channels."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from banet.cli import main
from banet.losses import dice_bce_loss
from banet.model import UNet, UNetConfig, load_weights, save_weights
from banet.synthetic import SyntheticBlobs
from banet.train import TrainConfig, Trainer
from banet.widen import widen

pytestmark = pytest.mark.usefixtures("two_torch_threads")

NARROW = UNetConfig(widths=(4, 8, 16), convs=(2, 1, 2), dropout=0.1)
WIDE = (6, 8, 24)  # one level left as it was, the others wider


def _trained_like(config: UNetConfig, seed: int = 0) -> UNet:
    """A network with non-default BatchNorm parameters and statistics, as training leaves them."""
    torch.manual_seed(seed)
    net = UNet(config)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
                m.running_mean.uniform_(-0.3, 0.3)
                m.running_var.uniform_(0.5, 2.0)
    return net.eval()


def _with_biases(net: UNet) -> UNet:
    """Non-zero convolution biases (``norm="none"`` networks have them), as training leaves them."""
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.Conv3d) and m.bias is not None:
                m.bias.uniform_(-0.1, 0.1)
    return net


@pytest.mark.parametrize(
    ("config", "widths"),
    [
        (NARROW, WIDE),
        (UNetConfig(widths=(4, 8, 16), convs=(3, 1, 3)), (6, 8, 24)),
        (UNetConfig(widths=(4, 8, 16), convs=(2, 2, 1), norm="none"), (6, 8, 24)),
        (UNetConfig(in_channels=2, widths=(4, 8, 16), convs=(1, 1, 1)), (5, 10, 16)),
        (UNetConfig(in_channels=7, widths=(4, 8), convs=(1, 2), dropout_mode="channel"), (9, 12)),
        (UNetConfig(widths=(2, 4, 8, 16), convs=(1, 2, 3, 1), norm="none"), (3, 4, 11, 16)),
        (NARROW, NARROW.widths),
    ],
)
def test_widened_network_computes_the_same_logits(config, widths):
    net = _with_biases(_trained_like(config))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    rng = torch.get_rng_state()
    wide = widen(net, widths, seed=3)
    assert torch.equal(torch.get_rng_state(), rng)  # the caller's random state is left alone
    assert wide.config == dataclasses.replace(config, widths=widths)
    assert not wide.training
    x = torch.randn(3, config.in_channels, 16, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(wide(x), net(x), rtol=1e-5, atol=1e-5)
    for k, v in net.state_dict().items():  # the original is untouched
        assert torch.equal(v, before[k]), k


def test_widened_network_trains_from_the_same_statistics():
    """Without dropout, a training-mode pass gives the same output and moves the trained
    channels' BatchNorm statistics exactly as in the original network."""
    net = _trained_like(dataclasses.replace(NARROW, dropout=0.0))
    net.enc[0][1].num_batches_tracked.fill_(7)
    wide = widen(net, WIDE)
    assert int(wide.enc[0][1].num_batches_tracked) == 7
    x = torch.randn(2, 4, 16, 16, 16)
    with torch.no_grad():
        torch.testing.assert_close(wide.train()(x), net.train()(x), rtol=1e-5, atol=1e-5)
    for new, old in zip(wide.modules(), net.modules(), strict=True):
        if isinstance(old, torch.nn.BatchNorm3d):
            n = old.num_features
            torch.testing.assert_close(new.running_mean[:n], old.running_mean)
            torch.testing.assert_close(new.running_var[:n], old.running_var)
    # The added channels are live features (random incoming weights), not dead copies.
    first = wide.enc[0][0].weight
    assert first[4:].abs().sum() > 0 and torch.equal(first[:4], net.enc[0][0].weight)


def test_seed_draws_the_added_channels_only():
    net = _trained_like(NARROW)
    a, b, c = widen(net, WIDE, seed=1), widen(net, WIDE, seed=1), widen(net, WIDE, seed=2)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    wa, wc = a.enc[2][0].weight, c.enc[2][0].weight  # 16 trained output channels, 8 added
    assert torch.equal(wa[:16], wc[:16]) and not torch.equal(wa[16:], wc[16:])


def test_added_channels_learn_from_the_first_step():
    net = _trained_like(NARROW)
    wide = widen(net, WIDE).train()
    item = SyntheticBlobs(4, 16, seed=0)
    x = torch.stack([item[i]["input"] for i in range(4)]).float()
    y = torch.stack([item[i]["label"] for i in range(4)]).float()
    dice_bce_loss(wide(x), y).backward()
    # The weights that read an added channel start at zero but get a gradient at once.
    head = wide.head.weight
    assert torch.equal(head.detach()[:, 4:], torch.zeros_like(head[:, 4:]))
    assert head.grad[:, 4:].abs().sum() > 0
    dec0 = wide.dec[0][0].weight  # reads [upsampled level 1 (8, none added), skip (6: 2 added)]
    assert dec0.grad[:4, 8 + 4 :].abs().sum() > 0


def test_bad_widths_are_refused_by_name():
    net = _trained_like(NARROW)
    with pytest.raises(ValueError, match=r"widths must have 3 entries, one per level"):
        widen(net, (8, 16))
    with pytest.raises(ValueError, match=r"widths must be at least .*narrower at level 1"):
        widen(net, (4, 6, 16))


def test_cli_widens_a_file_that_training_warm_starts_from(tmp_path, capsys):
    src, out = tmp_path / "w.pt", tmp_path / "wide.pt"
    save_weights(_trained_like(NARROW), src, extra={"note": "kept"})
    args = ["widen", "--weights", str(src), "--widths", *map(str, WIDE), "--out", str(out)]
    assert main(args) == 0
    assert "parameters" in capsys.readouterr().out
    wide, extra = load_weights(out)
    assert wide.config.widths == WIDE
    # The source's metadata describes the narrow network: kept, but not as the wide file's own.
    assert extra["widened"]["from_extra"] == {"note": "kept"} and "note" not in extra
    assert extra["widened"]["from_widths"] == list(NARROW.widths)
    assert extra["widened"]["max_relative_logit_change"] < 1e-5
    narrower = ["widen", "--weights", str(src), "--widths", "2", "8", "16", "--out", str(out)]
    assert main(narrower) == 2
    assert "narrower at level 0" in capsys.readouterr().err
    assert main(["widen", "--weights", str(tmp_path / "no.pt"), "--widths", "4", "--out", "x"]) == 2
    assert "--weights" in capsys.readouterr().err
    cfg = TrainConfig(
        model=UNetConfig(widths=WIDE, convs=NARROW.convs, dropout=0.1),
        epochs=1,
        batch_size=4,
        init_weights=str(out),
    )
    train, val = SyntheticBlobs(8, 16, seed=0), SyntheticBlobs(4, 16, seed=1)
    trainer = Trainer(cfg, train, val, tmp_path / "run", progress=False)
    for k, v in wide.state_dict().items():
        assert torch.equal(trainer.model.state_dict()[k], v), k
    trainer.fit()
    assert trainer.epoch == 1
