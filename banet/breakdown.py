"""Where BA-Net falls short: the Test row of Table I split by what makes a sample hard.

The paper reports one subset (TestV, visible part below 50 %); a user deciding when to trust a
prediction needs more. This splits the per-sample scores of `banet evaluate` (its
``samples.csv``) by the visible fraction, the attached share of the lowest surface and the
grasp displacement, into fixed bins, each with its count and median DSC, TPR and AVE.
"""

from __future__ import annotations

import csv
import itertools
import os
from dataclasses import dataclass

import numpy as np

from banet.metrics import median_iqr_text

__all__ = ["BINS", "attached_share", "breakdown_report", "read_samples"]


@dataclass(frozen=True)
class Factor:
    """One way to split the samples: its column, its label and its bin edges."""

    column: str
    label: str
    edges: tuple[float, ...]
    fmt: str


BINS = (
    Factor("visible_fraction", "visible part of the surface [%]", (0, 0.25, 0.5, 0.75, 1.0), "%"),
    Factor(
        "attached_share",
        "attached share of the lowest surface [%]",
        (0, 0.1, 0.2, 0.3, 0.4, 1),
        "%",
    ),
    Factor("grasp_displacement_mm", "grasp displacement [mm]", (0, 20, 35, 50, 80, np.inf), "mm"),
)
"""The factors and their bins (the last bin includes its upper edge)."""


def attached_share(dsc_all: np.ndarray, tpr_all: np.ndarray) -> np.ndarray:
    """|attached| / |lowest surface| on the grid, from the All baseline's DSC and TPR.

    All predicts the lowest surface L against the attachments A: DSC = 2|A n L| / (|A| + |L|)
    and TPR = |A n L| / |A|, so |A| / |L| = DSC / (2 TPR - DSC) exactly (TPR is 1 where the
    attachments lie on the lowest surface, as generated). Older ``samples.csv`` files hold both.
    """
    d, t = np.asarray(dsc_all, float), np.asarray(tpr_all, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(2 * t - d > 0, d / (2 * t - d), np.nan)


def read_samples(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The columns of a ``samples.csv`` written by `banet evaluate`, plus ``attached_share``."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    need = ("visible_fraction", "grasp_displacement_mm", "dsc_All", "tpr_All", "dsc_Test")
    if not rows or any(k not in rows[0] for k in need):
        raise ValueError(f"{path}: expected a samples.csv of `banet evaluate` with columns {need}")
    cols = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    return {**cols, "attached_share": attached_share(cols["dsc_All"], cols["tpr_All"])}


def _bin_label(lo: float, hi: float, fmt: str) -> str:
    if fmt == "%":
        return f"{100 * lo:.0f}-{100 * hi:.0f}"
    return f"{lo:.0f}+" if not np.isfinite(hi) else f"{lo:.0f}-{hi:.0f}"


def breakdown_report(cols: dict[str, np.ndarray], config: str = "Test") -> str:
    """Markdown tables of ``config``'s DSC, TPR and AVE per bin of every factor in `BINS`."""
    need = [f"{m}_{config}" for m in ("dsc", "tpr", "ave")] + [f.column for f in BINS]
    missing = [k for k in need if k not in cols]
    if missing:
        raise ValueError(f"config {config!r}: the samples lack the columns {missing}")
    dsc, tpr, ave = (cols[k] for k in need[:3])
    lines = [
        f"### {config} by sample difficulty ({len(dsc)} samples)",
        "",
        "Median (25th-75th percentile) per bin; AVE over the converged re-simulations.",
    ]
    for factor in BINS:
        x = cols[factor.column]
        lines += ["", f"| {factor.label} | n | DSC | TPR [%] | AVE [mm] |", "|---|---|---|---|---|"]
        edges = factor.edges
        for i, (lo, hi) in enumerate(itertools.pairwise(edges)):
            last = i == len(edges) - 2
            m = (x >= lo) & ((x <= hi) if last else (x < hi))
            lines.append(
                f"| {_bin_label(lo, hi, factor.fmt)} | {int(m.sum())} | "
                f"{median_iqr_text(dsc[m], '.2f')} | {median_iqr_text(tpr[m], '.0f', 100)} | "
                f"{median_iqr_text(ave[m], '.1f')} |"
            )
    return "\n".join(lines) + "\n"
