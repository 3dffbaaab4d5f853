"""`banet score`: grid DSC and TPR of weight files on one split of a dataset.

The quick comparison that chooses among checkpoints before the test set is touched: it scores
the stored input grids (no voxelization, no re-simulation) through the shipped inference path,
float32 on the CPU by default, since bf16 on a GPU moves a checkpoint's median DSC by up to
0.02 and so can reorder close candidates. The inputs are read once and scored by every file.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from banet.data import open_dataset, stack_dataset
from banet.metrics import (
    Summary,
    check_threshold,
    confusion_counts,
    dice_from_counts,
    summarize,
    tpr_from_counts,
)
from banet.model import load_weights, optimize_for_inference, strict_float32
from banet.symmetry import symmetric_probabilities


@dataclass(frozen=True)
class WeightScores:
    """Per-sample grid scores of one weight file on one split."""

    weights: str
    dsc: np.ndarray
    tpr: np.ndarray
    seconds: float

    @property
    def dsc_summary(self) -> Summary:
        return summarize(self.dsc)

    @property
    def tpr_summary(self) -> Summary:
        return summarize(self.tpr)


def load_split(
    data: str | os.PathLike, split: str = "val", limit: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """(inputs as float16, labels as bool) of the first `limit` items of `split`, stacked:
    about 2.4 MB an item, held once for all the weight files."""
    if limit is not None and limit < 1:
        raise ValueError(f"limit: expected at least 1, got {limit}")
    ds = open_dataset(data, split)
    if len(ds) < 1:
        raise ValueError(f"data: the {split} split of {data} holds no samples")
    x, y = stack_dataset(ds, limit)
    return x, y.bool()


def batch_probabilities(
    weights: str | os.PathLike,
    inputs: torch.Tensor,
    device: str = "cpu",
    precision: str = "auto",
    symmetric: bool = False,
    batch_size: int = 8,
) -> Iterator[tuple[int, torch.Tensor]]:
    """(first item's index, probabilities on `device`) of one weights file (or training
    checkpoint) on stacked inputs, `batch_size` items at a time, in float32 arithmetic."""
    if batch_size < 1:
        raise ValueError(f"batch_size: expected at least 1, got {batch_size}")
    model, _ = load_weights(weights)
    if model.config.in_channels != inputs.shape[1]:
        raise ValueError(
            f"weights: {weights} expects {model.config.in_channels}-channel inputs, the data "
            f"holds {inputs.shape[1]}"
        )
    net = optimize_for_inference(model, device, precision)
    for i in range(0, len(inputs), batch_size):
        # the modes are entered per batch, so that the caller's code between yields runs
        # outside them
        with strict_float32(), torch.inference_mode():
            x = inputs[i : i + batch_size].to(device, torch.float32)
            prob = symmetric_probabilities(net, x) if symmetric else torch.sigmoid(net(x))
        yield i, prob


def score_weights(
    weights: str | os.PathLike,
    inputs: torch.Tensor,
    labels: torch.Tensor,
    device: str = "cpu",
    precision: str = "auto",
    symmetric: bool = False,
    batch_size: int = 8,
    threshold: float = 0.5,
) -> WeightScores:
    """Scores of one weights file (or training checkpoint) on stacked inputs and labels."""
    check_threshold(threshold)
    if len(inputs) != len(labels):
        raise ValueError(f"inputs and labels: {len(inputs)} against {len(labels)} items")
    start = time.perf_counter()
    counts = []
    for i, prob in batch_probabilities(weights, inputs, device, precision, symmetric, batch_size):
        pred = (prob >= threshold).cpu().numpy()
        counts.append(confusion_counts(pred, labels[i : i + len(prob)].numpy()))
    tp, fp, fn = (np.concatenate(c) for c in zip(*counts, strict=True))
    return WeightScores(
        str(weights),
        dice_from_counts(tp, fp, fn),
        tpr_from_counts(tp, fn),
        time.perf_counter() - start,
    )


def format_scores(s: WeightScores) -> str:
    """One line of `banet score`'s output."""
    d, t = s.dsc_summary, s.tpr_summary
    return (
        f"{s.weights}: DSC {d.median:.4f} ({d.q25:.3f}-{d.q75:.3f}, mean {d.mean:.4f}), "
        f"TPR {t.median:.4f} ({t.q25:.3f}-{t.q75:.3f}), {d.n} samples, {s.seconds:.1f} s"
    )


def format_paired(s: WeightScores, base: WeightScores) -> str:
    """How `s` compares with `base` sample by sample (the same items): the median of the
    per-sample DSC differences and on how many items it is higher, a steadier guide between
    close candidates than the difference of two medians."""
    diff = s.dsc.astype(np.float64) - base.dsc.astype(np.float64)
    return (
        f"  against {base.weights}: per-sample DSC difference median {np.median(diff):+.4f} "
        f"(mean {diff.mean():+.4f}), higher on {int((diff > 0).sum())} and lower on "
        f"{int((diff < 0).sum())} of {diff.size}"
    )
