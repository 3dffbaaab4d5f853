"""Re-estimate BA-Net's BatchNorm statistics as plain averages over many training batches.

During training each BatchNorm keeps its running mean and variance as an exponential average
(momentum 0.1) over roughly the last twenty batches, while the weights keep changing. The
eval-mode network therefore depends on which few batches ended the epoch: at a learning rate
of 1e-5, where the weights barely move, the median validation DSC of consecutive epochs still
moved between 0.73 and 0.77. Averaging the batch statistics of many batches, with the network
in training mode as the weights learned it (dropout on; "precise BatchNorm"), removes that
noise; the weights are untouched. Measured on the 500 validation samples of the 2026-12-20
checkpoints: +0.007 median DSC with dropout on, -0.017 and -0.026 with dropout off (the
network's later layers learned the statistics of dropped-out inputs).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable

import torch
from torch import nn

from banet.model import strict_float32


def batchnorm_layers(net: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """The BatchNorm modules of ``net`` (none for ``norm="none"`` models)."""
    return [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def calibration_batches(count: int, samples: int, batch_size: int, seed: int) -> list[list[int]]:
    """Indices of ``min(samples, count)`` items of a ``count``-item dataset drawn from ``seed``
    (in increasing order, to read shards sequentially), in batches of ``batch_size``."""
    n = min(samples, count)
    order = torch.randperm(count, generator=torch.Generator().manual_seed(seed))[:n]
    order = order.sort().values.tolist()
    return [order[i : i + batch_size] for i in range(0, n, batch_size)]


@torch.no_grad()
def recalibrate_batchnorm(
    net: nn.Module,
    inputs: Iterable[torch.Tensor],
    *,
    dropout: bool = True,
    seed: int = 0,
    amp: torch.dtype | None = None,
) -> int:
    """Replace the running statistics of every BatchNorm in ``net`` by their average over the
    batches in ``inputs`` (network inputs ``(B, C, D, D, D)``, moved to ``net``'s device).

    Each batch's mean and variance count equally (PyTorch's ``momentum=None``). ``dropout``:
    the network's dropout on, as in training (default), or off. Dropout draws from a generator
    seeded with ``seed`` (the caller's random state is left as it was). ``amp``: the autocast
    dtype of the forward passes (as in training), None for float32 (TF32 off on CUDA).
    ``net`` keeps its weights, its momentum settings and its train/eval mode. Returns the
    number of items seen; raises ``ValueError`` (statistics unchanged) if ``net`` has no
    BatchNorm or ``inputs`` is empty.
    """
    layers = batchnorm_layers(net)
    if not layers:
        raise ValueError("net has no BatchNorm layers to recalibrate")
    device = next(net.parameters()).device
    was_training = net.training
    momenta = [m.momentum for m in layers]
    saved = [
        (m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
        for m in layers
    ]
    net.train(dropout)
    for m in layers:
        m.reset_running_stats()
        m.momentum = None
        m.train()  # normalise with, and accumulate, each batch's statistics
    seen = 0
    cuda = []
    if device.type == "cuda":
        cuda = [torch.cuda.current_device() if device.index is None else device.index]
    # float32 statistics are estimated in float32 on a GPU too (not TF32), as they will be used
    precision = strict_float32() if amp is None else contextlib.nullcontext()
    try:
        with torch.random.fork_rng(devices=cuda), precision:
            torch.manual_seed(seed)
            for x in inputs:
                x = x.to(device, torch.float32)
                with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                    net(x)
                seen += x.shape[0]
        if seen == 0:
            raise ValueError("inputs held no batches: the statistics were left as they were")
    except BaseException:
        for m, (mean, var, count) in zip(layers, saved, strict=True):
            m.running_mean.copy_(mean)
            m.running_var.copy_(var)
            m.num_batches_tracked.copy_(count)
        raise
    finally:
        for m, momentum in zip(layers, momenta, strict=True):
            m.momentum = momentum
        net.train(was_training)
    return seen
