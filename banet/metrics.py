"""DSC and TPR of binary grids, per sample, and their summary (median, 25th-75th percentiles).

Conventions (paper Section IV):
    DSC = 2 TP / (2 TP + FP + FN); when label and prediction are both empty, DSC = 1 (they agree
    perfectly); an empty label with a non-empty prediction, or the reverse, gives 0.
    TPR = TP / (TP + FN), the share of attached cells that the prediction holds; an empty label
    gives TPR = 1 (no attachment was missed), whatever the prediction.
No NaN is ever returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Summary",
    "binarize",
    "bootstrap_draws",
    "check_threshold",
    "confusion_counts",
    "dice_from_counts",
    "dice_score",
    "finite_values",
    "median_iqr_text",
    "summarize",
    "tpr_from_counts",
    "true_positive_rate",
]


def binarize(prob: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Probabilities -> bool grid (``prob >= threshold``, the rule of every prediction path)."""
    return np.asarray(prob) >= check_threshold(threshold)


def check_threshold(threshold: float, name: str = "threshold") -> float:
    """`threshold` if it is a probability in (0, 1) at or above which a cell counts as
    predicted attached (0 or 1 would make every or no cell attached), else a ValueError that
    names it as `name`."""
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"{name}: expected a probability in (0, 1), got {threshold}")
    return threshold


def _as_bool_batch(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype != np.bool_:
        if not np.issubdtype(a.dtype, np.number) or not np.isin(a, (0, 1)).all():
            raise ValueError(f"{name} must be a binary grid (bool or 0/1 values)")
        a = a.astype(bool)
    if a.ndim < 2:
        raise ValueError(f"{name} must have shape (B, ...) with a batch axis, got {a.shape}")
    return a.reshape(a.shape[0], -1)


def confusion_counts(pred: np.ndarray, label: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-sample (TP, FP, FN) int64 counts of binary grids of shape (B, ...)."""
    p = _as_bool_batch(pred, "pred")
    t = _as_bool_batch(label, "label")
    if p.shape != t.shape:
        raise ValueError(
            f"pred and label must have the same shape, got {np.shape(pred)} and {np.shape(label)}"
        )
    tp = np.count_nonzero(p & t, axis=1).astype(np.int64)
    fp = np.count_nonzero(p & ~t, axis=1).astype(np.int64)
    fn = np.count_nonzero(~p & t, axis=1).astype(np.int64)
    return tp, fp, fn


def dice_from_counts(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """DSC per sample (float32) from counts; 1 where all three are 0."""
    tp, fp, fn = (np.asarray(a, dtype=np.float64) for a in (tp, fp, fn))
    den = 2.0 * tp + fp + fn
    out = np.ones_like(den)
    np.divide(2.0 * tp, den, out=out, where=den > 0)
    return out.astype(np.float32)


def tpr_from_counts(tp: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """TPR per sample (float32) from counts; 1 where the label is empty (TP + FN = 0)."""
    tp, fn = (np.asarray(a, dtype=np.float64) for a in (tp, fn))
    den = tp + fn
    out = np.ones_like(den)
    np.divide(tp, den, out=out, where=den > 0)
    return out.astype(np.float32)


def dice_score(pred: np.ndarray, label: np.ndarray) -> np.ndarray:
    """DSC of each sample of binary grids (B, ...) -> (B,) float32."""
    tp, fp, fn = confusion_counts(pred, label)
    return dice_from_counts(tp, fp, fn)


def true_positive_rate(pred: np.ndarray, label: np.ndarray) -> np.ndarray:
    """TPR (sensitivity) of each sample of binary grids (B, ...) -> (B,) float32."""
    tp, _, fn = confusion_counts(pred, label)
    return tpr_from_counts(tp, fn)


@dataclass(frozen=True)
class Summary:
    """Median and 25th/75th percentiles (the paper's Table I), plus mean and count."""

    median: float
    q25: float
    q75: float
    mean: float
    n: int

    def __str__(self) -> str:
        return f"{self.median:.3f} [{self.q25:.3f}, {self.q75:.3f}]"


def summarize(values: np.ndarray) -> Summary:
    """Summary of per-sample values; percentiles by linear interpolation (NumPy's default)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("values must hold at least one value")
    if not np.isfinite(v).all():
        raise ValueError("values must be finite (got NaN or inf)")
    q25, med, q75 = np.percentile(v, [25.0, 50.0, 75.0])
    return Summary(float(med), float(q25), float(q75), float(v.mean()), int(v.size))


def finite_values(values, scale: float = 1.0) -> np.ndarray:
    """The values that are numbers (None, NaN and inf left out), times ``scale``, in float64:
    what the tables summarise, so that a failed solve's missing AVE drops out of its column."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64).ravel() * scale
    return v[np.isfinite(v)]


def bootstrap_draws(n: int, resamples: int, seed: int = 0) -> np.ndarray:
    """(resamples, n) indices of samples drawn with replacement: one bootstrap resample a row.
    Statistics of several arrays taken with the same draws are paired."""
    if n < 1:
        raise ValueError(f"n: expected at least one sample to resample, got {n}")
    if resamples < 1:
        raise ValueError(f"resamples: expected a positive count, got {resamples}")
    return np.random.default_rng(seed).integers(0, n, size=(resamples, n))


def median_iqr_text(values, fmt: str, scale: float = 1.0) -> str:
    """A table cell "median (25th-75th percentile)" of the finite values (`finite_values`),
    each in format ``fmt``; "n/a" when there is none (Tables I and II)."""
    v = finite_values(values, scale)
    if v.size == 0:
        return "n/a"
    q = np.percentile(v, [50, 25, 75])
    return f"{q[0]:{fmt}} ({q[1]:{fmt}}-{q[2]:{fmt}})"
