"""Epochs of the one-cycle schedule that fit before a deadline, from a timed training step.

The one-cycle schedule is fixed by ``--epochs`` at the start, so a run cut off by
``--max-minutes`` never anneals; this sizes it instead. Times a few AdamW steps of the default
model (or ``--widths``, ``--convs``) at batch 32 with the trainer's mixed precision, adds a third
of a step per validation and BatchNorm-calibration batch, and prints the epoch count (details on
stderr).

    python examples/gpu/plan_epochs.py --train /tmp/banet-data/train --deadline 1765700000
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import torch

from banet.data import open_dataset, split_positions
from banet.losses import dice_bce_loss
from banet.model import UNet, UNetConfig
from banet.symmetry import random_symmetry
from banet.train import TrainConfig


def step_seconds(
    batch: int,
    device: str,
    repeats: int = 12,
    warmup: int = 4,
    symmetries: bool = False,
    cfg: UNetConfig | None = None,
) -> float:
    """Median wall time of one training step of ``cfg`` (default: the default model) as `banet
    train` runs it (bf16 autocast and channels-last on CUDA; with `symmetries`, `banet train
    --symmetries`)."""
    torch.backends.cudnn.benchmark = True
    sync = torch.cuda.synchronize if device == "cuda" else lambda: None
    cfg = cfg or UNetConfig()
    fmt = torch.channels_last_3d if device == "cuda" else torch.contiguous_format
    model = UNet(cfg).to(device).train().to(memory_format=fmt)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = torch.randn(batch, cfg.in_channels, 64, 64, 64, device=device).contiguous(memory_format=fmt)
    y = (torch.rand(batch, 1, 64, 64, 64, device=device) > 0.8).float()
    times = []
    for i in range(warmup + repeats):
        sync()
        t = time.perf_counter()
        xs, ys = random_symmetry(x, y) if symmetries else (x, y)
        xs = xs.contiguous(memory_format=fmt)
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device, dtype=torch.bfloat16, enabled=device == "cuda"):
            loss = dice_bce_loss(model(xs), ys)
        loss.backward()
        opt.step()
        sync()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--train", required=True, help="training dataset directory")
    p.add_argument("--deadline", type=float, required=True, help="unix time to end training by")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--device", default="cuda", choices=("cpu", "cuda"))
    p.add_argument("--repeats", type=int, default=12, help="timed steps")
    p.add_argument("--warmup", type=int, default=4, help="untimed steps first")
    p.add_argument("--startup", type=float, default=90.0, help="seconds for preload and start")
    p.add_argument("--safety", type=float, default=0.85, help="share of the time to plan for")
    p.add_argument("--min-epochs", type=int, default=5)
    p.add_argument("--max-epochs", type=int, default=120)
    p.add_argument("--symmetries", action="store_true", help="time `banet train --symmetries`")
    p.add_argument(
        "--widths", type=int, nargs="+", help="`banet train --widths` (default: the default's)"
    )
    p.add_argument(
        "--convs", type=int, nargs="+", help="`banet train --convs` (default: the default's)"
    )
    p.add_argument(
        "--calibrate-samples",
        type=int,
        default=TrainConfig().calibrate_samples,
        help="`banet train --calibrate-samples` (default: its default)",
    )
    p.add_argument(
        "--ema", action="store_true", help="`banet train --ema-decay`: validated twice an epoch"
    )
    args = p.parse_args()
    n = len(open_dataset(args.train))
    n_train, n_val = (len(split_positions(n, s)) for s in ("train", "val"))
    arch = {k: tuple(v) for k, v in (("widths", args.widths), ("convs", args.convs)) if v}
    if "widths" in arch and "convs" not in arch:  # the default's convolutions at every level
        arch["convs"] = (UNetConfig().convs[0],) * len(arch["widths"])
    cfg = UNetConfig(**arch)
    step = step_seconds(args.batch, args.device, args.repeats, args.warmup, args.symmetries, cfg)
    n_cal = min(args.calibrate_samples, n_train)
    forward = math.ceil(n_val / args.batch) + math.ceil(n_cal / args.batch)
    forward *= 2 if args.ema else 1
    epoch = (math.ceil(n_train / args.batch) + forward / 3) * step + 1.0
    budget = args.deadline - time.time() - args.startup
    epochs = max(args.min_epochs, min(args.max_epochs, int(args.safety * budget / epoch)))
    print(
        f"plan: widths {'-'.join(map(str, cfg.widths))}, {n_train} train + {n_val} val "
        f"samples, step {step * 1e3:.1f} ms, "
        f"epoch ~{epoch:.1f} s, budget {budget:.0f} s -> {epochs} epochs",
        file=sys.stderr,
    )
    print(epochs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
