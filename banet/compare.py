"""Table I's figures with their sampling noise: against the paper's targets, and between runs.

A median of a few hundred test samples moves by the luck of the draw: on 380 samples with the
Test row's spread, its 95 % interval is about 0.03 wide in DSC. So a figure a few thousandths
short of a target says little by itself, and two weights files are compared on the same
samples (paired), where the noise shared by both cancels. Both use percentile bootstrap
intervals of the median over the samples of `banet evaluate`'s ``samples.csv``; the paper's own
figures, printed to two digits, carry the same kind of noise, which it does not report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from banet.metrics import bootstrap_draws, finite_values

__all__ = [
    "FIGURES",
    "LEVEL",
    "MIN_SAMPLES",
    "RESAMPLES",
    "TESTV_VISIBLE",
    "Figure",
    "Interval",
    "figure_values",
    "in_testv",
    "median_interval",
    "paired_difference",
    "paired_report",
    "target_report",
]

RESAMPLES = 2000
LEVEL = 0.95
MIN_SAMPLES = 20
"""Fewer samples than this give no interval: their bootstrap says more about the draw."""
TESTV_VISIBLE = 0.5
"""The paper's TestV subset: the samples whose visible part is below this share of the surface
(Table I's TestV row in `banet.evaluate` and the TestV figure here)."""


@dataclass(frozen=True)
class Figure:
    """One figure of Table I and the paper's value for it, printed to `paper_decimals`."""

    name: str
    column: str
    scale: float
    testv: bool
    paper: float
    paper_decimals: int
    higher_is_better: bool
    fmt: str


FIGURES = (
    Figure("Test DSC", "dsc_Test", 1.0, False, 0.82, 2, True, ".4f"),
    Figure("Test TPR [%]", "tpr_Test", 100.0, False, 86.0, 0, True, ".2f"),
    Figure("Test AVE [mm]", "ave_Test", 1.0, False, 1.1, 1, False, ".3f"),
    Figure("TestV DSC", "dsc_Test", 1.0, True, 0.76, 2, True, ".4f"),
)
"""The four figures the shipped model is held to: the medians of the paper's Table I Test and
TestV rows (`banet.evaluate.PAPER_TABLE_I` prints them beside ours)."""


@dataclass(frozen=True)
class Interval:
    """A median (or a difference of medians) and its bootstrap interval over `n` samples."""

    value: float
    low: float
    high: float
    n: int


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected a probability in (0, 1), got {level}")


def _bounds(stats: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.percentile(stats, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def median_interval(
    values, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = 0
) -> Interval:
    """Median of the finite `values` (failed solves' NaN left out, as the tables do) and its
    percentile bootstrap interval."""
    _check_level(level)
    v = finite_values(values)
    if v.size == 0:
        raise ValueError("values: expected at least one finite value")
    stats = np.median(v[bootstrap_draws(v.size, resamples, seed)], axis=1)
    return Interval(float(np.median(v)), *_bounds(stats, level), v.size)


def paired_difference(
    a, b, level: float = LEVEL, resamples: int = RESAMPLES, seed: int = 0
) -> Interval:
    """median(a) - median(b) over the samples finite in both, with the interval of paired
    resamples (the same draw of samples for both)."""
    _check_level(level)
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"a, b: expected the same samples, got {a.size} and {b.size} values")
    keep = np.isfinite(a) & np.isfinite(b)
    if not keep.any():
        raise ValueError("a, b: expected at least one sample finite in both")
    a, b = a[keep], b[keep]
    draw = bootstrap_draws(a.size, resamples, seed)
    diffs = np.median(a[draw], axis=1) - np.median(b[draw], axis=1)
    return Interval(float(np.median(a) - np.median(b)), *_bounds(diffs, level), a.size)


def in_testv(visible_fraction) -> np.ndarray:
    """Which samples belong to TestV (`TESTV_VISIBLE`)."""
    return np.asarray(visible_fraction, dtype=np.float64) < TESTV_VISIBLE


def figure_values(cols: dict[str, np.ndarray], figure: Figure) -> np.ndarray:
    """The per-sample values of `figure` from a ``samples.csv``'s columns (TestV: its subset)."""
    for k in (figure.column, "visible_fraction"):
        if k not in cols:
            raise ValueError(f"samples: expected a samples.csv of `banet evaluate` with column {k}")
    v = np.asarray(cols[figure.column], dtype=np.float64) * figure.scale
    return v[in_testv(cols["visible_fraction"])] if figure.testv else v


def _verdict(figure: Figure, iv: Interval) -> str:
    """Met or missed, by how much, where the paper's value lies in the interval, and how our
    median reads at the paper's precision."""
    gap = iv.value - figure.paper if figure.higher_is_better else figure.paper - iv.value
    where = "inside" if iv.low <= figure.paper <= iv.high else "outside"
    if gap >= 0:
        return f"met (the paper's value {where} the interval)"
    rounded = round(iv.value, figure.paper_decimals)
    reads = "the paper's" if np.isclose(rounded, figure.paper) else "not the paper's"
    return (
        f"misses by {-gap:.2g} (the paper's value {where} the interval; rounded as the paper "
        f"prints, {rounded:.{figure.paper_decimals}f} reads as {reads})"
    )


def _empty_reason(values: np.ndarray) -> str | None:
    """Why a figure gets no interval, if it gets none."""
    n = int(np.isfinite(values).sum())
    if values.size == 0:
        return "no sample"
    if n == 0:
        return "no converged solve"
    if n < MIN_SAMPLES:
        return f"{n} samples: too few for an interval (at least {MIN_SAMPLES})"
    return None


def target_report(
    cols: dict[str, np.ndarray], level: float = LEVEL, resamples: int = RESAMPLES
) -> str:
    """Markdown: each of `FIGURES` as median, bootstrap interval, the paper's value and whether
    it is met."""
    pct = f"{level * 100:g} %"
    lines = [
        f"### Against the paper's Table I ({pct} bootstrap intervals of the median, "
        f"{resamples} resamples)",
        "",
        f"| figure | median | {pct} interval | n | paper | |",
        "|---|---|---|---|---|---|",
    ]
    for f in FIGURES:
        v = figure_values(cols, f)
        reason = _empty_reason(v)
        if reason is not None:
            n = int(np.isfinite(v).sum())
            lines.append(f"| {f.name} | n/a | n/a | {n} | {f.paper:g} | {reason} |")
            continue
        iv = median_interval(v, level, resamples)
        lines.append(
            f"| {f.name} | {iv.value:{f.fmt}} | {iv.low:{f.fmt}}-{iv.high:{f.fmt}} | {iv.n} | "
            f"{f.paper:g} | {_verdict(f, iv)} |"
        )
    return "\n".join(lines) + "\n"


_SAME_SAMPLE_COLUMNS = ("index", "visible_fraction", "grasp_displacement_mm")


def _check_same_samples(cols_a: dict[str, np.ndarray], cols_b: dict[str, np.ndarray]) -> None:
    for k in _SAME_SAMPLE_COLUMNS:
        ca, cb = cols_a.get(k), cols_b.get(k)
        if ca is None or cb is None or ca.shape != cb.shape or not np.array_equal(ca, cb):
            raise ValueError(
                f"samples: the two samples.csv files must score the same test samples (their "
                f"{k} columns differ)"
            )


def paired_report(
    cols_a: dict[str, np.ndarray],
    cols_b: dict[str, np.ndarray],
    names: tuple[str, str] = ("A", "B"),
    level: float = LEVEL,
    resamples: int = RESAMPLES,
) -> str:
    """Markdown: each of `FIGURES` for two evaluations of the same samples: both medians and
    their difference with its paired bootstrap interval, over the samples finite in both (a
    solve that failed in either drops the sample from that figure, and is counted), and on how
    many of them the first is better, tied and worse."""
    _check_same_samples(cols_a, cols_b)
    a_name, b_name = names
    pct = f"{level * 100:g} %"
    lines = [
        f"### {a_name} against {b_name}, on the same samples ({pct} paired bootstrap "
        f"intervals, {resamples} resamples)",
        "",
        f"| figure | n | {a_name} | {b_name} | difference | {pct} interval | "
        f"{a_name} better / tied / worse | failed only in {a_name} / only in {b_name} |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in FIGURES:
        a, b = figure_values(cols_a, f), figure_values(cols_b, f)
        fa, fb = np.isfinite(a), np.isfinite(b)
        failed = f"{int((fb & ~fa).sum())} / {int((fa & ~fb).sum())}"
        both = fa & fb
        reason = _empty_reason(np.where(both, a, np.nan))
        if reason is not None:
            n = int(both.sum())
            lines.append(f"| {f.name} | {n} | n/a | n/a | n/a | {reason} | | {failed} |")
            continue
        a, b = a[both], b[both]
        d = paired_difference(a, b, level, resamples)
        better = int((a > b).sum() if f.higher_is_better else (a < b).sum())
        tied = int((a == b).sum())
        lines.append(
            f"| {f.name} | {d.n} | {np.median(a):{f.fmt}} | {np.median(b):{f.fmt}} | "
            f"{d.value:+{f.fmt}} | {d.low:+{f.fmt}} to {d.high:+{f.fmt}} | "
            f"{better} / {tied} / {d.n - better - tied} | {failed} |"
        )
    return "\n".join(lines) + "\n"
