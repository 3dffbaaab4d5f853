"""`banet threshold`: a weights file's decision threshold, chosen on data the test set never saw.

A network trained with Dice + BCE need not be cut best at probability 0.5: on held-out data its
median DSC can peak lower or higher. The scan runs the network once per item (8 times with
`symmetric`) and scores every candidate threshold on the same probabilities. Near its peak the
median DSC is flat to within its sampling noise, and the top of a noisy plateau is no better
than 0.5 on new data (on 2026-12-22 the plain argmax, 0.60 for the 8-symmetry average, cost
2.6 TPR points and 0.24 mm AVE on the test set against 0.45, for no DSC gain). So a threshold
replaces 0.5 only where it beats 0.5 in at least `CONFIDENCE` of paired bootstrap resamples of
the samples; among those, the one with the highest median DSC wins (ties: nearest 0.5). The
choice goes into the model card (`python -m banet.ship --threshold`), which makes it the default of
`AttachmentPredictor` and of `banet evaluate`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from banet.metrics import (
    bootstrap_draws,
    check_threshold,
    confusion_counts,
    dice_from_counts,
    tpr_from_counts,
)
from banet.score import batch_probabilities

DEFAULT_THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 20))
"""0.05, 0.10, ..., 0.95."""
REFERENCE = 0.5
"""The untuned cut that every candidate must beat."""
CONFIDENCE = 0.95
"""Share of the bootstrap resamples in which a threshold must beat `REFERENCE`."""
RESAMPLES = 2000


@dataclass(frozen=True)
class ThresholdScan:
    """Per-sample DSC and TPR of one weights file at each candidate threshold."""

    thresholds: np.ndarray
    """(T,) increasing probabilities in (0, 1)."""
    dsc: np.ndarray
    """(T, n) per-sample DSC."""
    tpr: np.ndarray
    """(T, n) per-sample TPR (1 where a sample has no attached cell, as in `banet.metrics`)."""

    @property
    def median_dsc(self) -> np.ndarray:
        return np.median(self.dsc, axis=1)

    @property
    def median_tpr(self) -> np.ndarray:
        return np.median(self.tpr, axis=1)

    def win_rate(self, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
        """(T,) share of paired bootstrap resamples of the samples (one draw for every
        threshold) in which each threshold's median DSC exceeds that at `REFERENCE`."""
        ref = np.flatnonzero(np.isclose(self.thresholds, REFERENCE))
        if ref.size == 0:
            raise ValueError(f"thresholds: the scan must include the reference {REFERENCE}")
        n = self.dsc.shape[1]
        draw = bootstrap_draws(n, resamples, seed)
        base = np.median(self.dsc[ref[0]][draw], axis=1)
        return np.array([(np.median(d[draw], axis=1) > base).mean() for d in self.dsc])

    @property
    def best(self) -> float:
        """The threshold this scan chooses (`choose_threshold`)."""
        return choose_threshold(self.thresholds, self.median_dsc, self.win_rate())

    def merged(self, other: ThresholdScan) -> ThresholdScan:
        """This scan and `other` (the same thresholds, other samples) as one."""
        if not np.array_equal(self.thresholds, other.thresholds):
            raise ValueError("other: scanned at other thresholds")
        return ThresholdScan(
            self.thresholds,
            np.concatenate([self.dsc, other.dsc], axis=1),
            np.concatenate([self.tpr, other.tpr], axis=1),
        )


def choose_threshold(
    thresholds: np.ndarray,
    median_dsc: np.ndarray,
    win_rate: np.ndarray,
    confidence: float = CONFIDENCE,
) -> float:
    """Among the thresholds that beat `REFERENCE` in at least `confidence` of the resamples,
    the one of the highest median DSC (among equal ones, the nearest to 0.5, and of two equally
    near the lower); else 0.5."""
    t = np.asarray(thresholds, dtype=np.float64)
    d = np.asarray(median_dsc, dtype=np.float64)
    w = np.asarray(win_rate, dtype=np.float64)
    if t.ndim != 1 or t.size == 0 or t.shape != d.shape or t.shape != w.shape:
        raise ValueError(
            f"thresholds, median_dsc, win_rate: expected equal (T,) arrays, got {t.shape}, "
            f"{d.shape}, {w.shape}"
        )
    sure = w >= confidence
    if not sure.any():
        return REFERENCE
    top = np.flatnonzero(sure & (d == d[sure].max()))
    return float(t[top[np.argmin(np.abs(t[top] - 0.5))]])


def check_thresholds(thresholds: tuple[float, ...] | list[float]) -> np.ndarray:
    """`thresholds` as an increasing (T,) array of distinct probabilities, or a clear error."""
    t = np.asarray([check_threshold(float(v)) for v in thresholds], dtype=np.float64)
    if t.size == 0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"thresholds: expected distinct increasing values, got {list(thresholds)}")
    return t


def scan_thresholds(
    weights: str | os.PathLike,
    inputs: torch.Tensor,
    labels: torch.Tensor,
    thresholds: tuple[float, ...] | list[float] = DEFAULT_THRESHOLDS,
    device: str = "cpu",
    precision: str = "auto",
    symmetric: bool = False,
    batch_size: int = 8,
) -> ThresholdScan:
    """Scores of `weights` on stacked inputs and labels (`banet.score.load_split`) at every
    threshold, from one set of network passes."""
    t = check_thresholds(thresholds)
    if len(inputs) != len(labels):
        raise ValueError(f"inputs and labels: {len(inputs)} against {len(labels)} items")
    dsc, tpr = [], []
    for i, prob in batch_probabilities(weights, inputs, device, precision, symmetric, batch_size):
        prob = prob.float().cpu().numpy()
        label = labels[i : i + len(prob)].numpy()
        per_t = [confusion_counts(prob >= v, label) for v in t]
        dsc.append([dice_from_counts(*c) for c in per_t])
        tpr.append([tpr_from_counts(c[0], c[2]) for c in per_t])
    return ThresholdScan(t, np.concatenate(dsc, axis=1), np.concatenate(tpr, axis=1))


def format_scan(scan: ThresholdScan) -> str:
    """The scan as a table, the chosen threshold marked, then the choice and its rule (the
    bootstrap run once for both)."""
    wins = scan.win_rate()
    best = choose_threshold(scan.thresholds, scan.median_dsc, wins)
    lines = [
        f"| threshold | median DSC | mean DSC | median TPR | beats {REFERENCE} in |",
        "|---|---|---|---|---|",
    ]
    for k, v in enumerate(scan.thresholds):
        mark = " (chosen)" if v == best else ""
        lines.append(
            f"| {v:.2f}{mark} | {scan.median_dsc[k]:.4f} | {scan.dsc[k].mean():.4f} | "
            f"{scan.median_tpr[k]:.4f} | {wins[k]:.1%} |"
        )
    lines += [
        "",
        f"chosen: {best:.2f} (the highest median DSC among the thresholds that beat "
        f"{REFERENCE} in at least {CONFIDENCE * 100:g} % of {RESAMPLES} paired bootstrap "
        f"resamples; {REFERENCE} if none)",
    ]
    return "\n".join(lines) + "\n"
