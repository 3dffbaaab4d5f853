"""Widen a trained UNet without changing what it computes, to warm-start a larger network.

A wider network trained from scratch needs hundreds of epochs to catch up with the shipped one;
widened this way it starts where the trained one is. Each level's first channels keep the
trained weights; the added channels get fresh random incoming weights (so they compute new,
non-zero features) and zero outgoing weights (so nothing downstream sees them yet). In eval mode
the output equals the original's; in training the zero weights receive gradients at once, since
the added channels' activations are non-zero, and the added features grow in from there.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from banet.model import UNet, UNetConfig

__all__ = ["widen", "widened_config"]


def widened_config(config: UNetConfig, widths: tuple[int, ...]) -> UNetConfig:
    """``config`` with ``widths``, checked to be at least as wide at every level."""
    widths = tuple(int(w) for w in widths)
    if len(widths) != len(config.widths):
        raise ValueError(
            f"widths must have {len(config.widths)} entries, one per level of the trained "
            f"{config.widths}, got {widths}"
        )
    narrower = [
        i for i, (new, old) in enumerate(zip(widths, config.widths, strict=True)) if new < old
    ]
    if narrower:
        raise ValueError(
            f"widths must be at least the trained widths {config.widths} at every level, got "
            f"{widths} (narrower at level {narrower[0]})"
        )
    return dataclasses.replace(config, widths=widths)


@torch.no_grad()
def _copy_conv(new: nn.Conv3d, old: nn.Conv3d, in_index: torch.Tensor) -> None:
    """Old output channel o, input channel i -> new (o, in_index[i]); the rest of the old output
    channels' inputs become zero, the added output channels keep their random weights."""
    n_out = old.out_channels
    new.weight[:n_out].zero_()
    new.weight[:n_out, in_index] = old.weight
    if old.bias is not None:
        new.bias[:n_out] = old.bias


@torch.no_grad()
def _copy_norm(new: nn.BatchNorm3d, old: nn.BatchNorm3d) -> None:
    n = old.num_features
    for name in ("weight", "bias", "running_mean", "running_var"):
        getattr(new, name)[:n] = getattr(old, name)
    new.num_batches_tracked.copy_(old.num_batches_tracked)


def _prefix(n: int) -> torch.Tensor:
    return torch.arange(n)


def _layers(block: nn.Sequential, kind: type) -> list[nn.Module]:
    return [m for m in block if isinstance(m, kind)]


def _copy_block(new: nn.Sequential, old: nn.Sequential, in_index: torch.Tensor) -> None:
    """A `_ConvBlock`: its first convolution reads ``in_index``, the others the trained prefix."""
    convs = zip(_layers(new, nn.Conv3d), _layers(old, nn.Conv3d), strict=True)
    for k, (new_conv, old_conv) in enumerate(convs):
        _copy_conv(new_conv, old_conv, in_index if k == 0 else _prefix(old_conv.in_channels))
    for new_norm, old_norm in zip(
        _layers(new, nn.BatchNorm3d), _layers(old, nn.BatchNorm3d), strict=True
    ):
        _copy_norm(new_norm, old_norm)


def widen(model: UNet, widths: tuple[int, ...], seed: int = 0) -> UNet:
    """A `UNet` of ``widths`` (each at least ``model``'s) computing what ``model`` computes.

    ``seed`` draws the added channels' incoming weights (on the CPU, then moved to ``model``'s
    device and dtype); ``model`` and the caller's random state are left untouched. The result
    is in eval mode; the added channels' BatchNorm statistics are the defaults (mean 0,
    variance 1), which do not matter until training gives them outgoing weights.
    """
    cfg = widened_config(model.config, widths)
    old_w = model.config.widths
    ref = next(model.parameters())
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        wide = UNet(cfg).to(ref.device, ref.dtype)
    for new_block, old_block in zip(wide.enc, model.enc, strict=True):
        _copy_block(new_block, old_block, _prefix(old_block[0].in_channels))
    for level, (new_block, old_block) in enumerate(zip(wide.dec, model.dec, strict=True)):
        # The decoder's first convolution reads [upsampled coarser level, skip of this level].
        skip = cfg.widths[level + 1] + _prefix(old_w[level])
        _copy_block(new_block, old_block, torch.cat([_prefix(old_w[level + 1]), skip]))
    _copy_conv(wide.head, model.head, _prefix(old_w[0]))
    return wide.eval()
