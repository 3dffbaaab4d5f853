"""Table II, the per-case CSVs and Figs. 5-6 of `banet phantoms`, from an `ExperimentResult`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from banet.metrics import finite_values, median_iqr_text
from banet.phantom_experiment import (
    CSV_FIELDS,
    ExperimentConfig,
    ExperimentResult,
    enumerate_cases,
)
from dissect_env.fileio import atomic_write_bytes, atomic_write_text
from dissect_env.tissue.mesh import TetMesh
from dissect_env.tissue.phantoms import PHANTOMS

PAPER_TABLE_II = {
    "Circle": ("0.28 (0.16-0.40)", "68.7 (33.3-93.3)", "3.2 (2.1-5.0)", "3.5 (2.4-4.8)", "101"),
    "Clover": ("0.40 (0.26-0.46)", "62.8 (48.8-79.0)", "3.1 (1.8-5.8)", "3.0 (2.0-4.7)", "79"),
    "Rectangle": ("0.43 (0.37-0.51)", "86.7 (66.5-100.0)", "3.7 (2.1-7.3)", "4.2 (2.5-6.2)", "85"),
    "Drop": ("0.54 (0.42-0.66)", "75.6 (52.6-89.7)", "3.4 (2.0-5.0)", "3.6 (2.4-5.0)", "80"),
    "Lift 2cm": ("0.41 (0.31-0.48)", "72.6 (49.4-93.8)", "3.9 (2.2-6.1)", "3.8 (2.6-5.4)", "85"),
    "Lift 4cm": ("0.44 (0.29-0.53)", "70.6 (54.7-86.7)", "5.0 (2.1-7.4)", "4.8 (3.1-5.7)", "44"),
    "Lift 6cm": ("0.44 (0.37-0.56)", "76.3 (55.4-89.9)", "3.9 (1.7-7.9)", "4.5 (1.9-7.2)", "15"),
    "Flat": ("0.41 (0.30-0.50)", "82.1 (60.1-97.8)", "2.8 (1.8-4.8)", "3.1 (2.3-4.8)", "198"),
    "Pre-deformed": (
        "0.40 (0.27-0.49)",
        "65.1 (34.7-84.3)",
        "4.1 (2.4-7.2)",
        "3.8 (2.6-5.7)",
        "147",
    ),
    "Grasp": ("0.50 (0.23-0.56)", "51.5 (35.4-60.0)", "7.4 (4.5-9.8)", "-", "24"),
}
PAPER_LOWEST_TPR = 62.8
"""The paper's lowest per-phantom median TPR (clover), the done-when bar of the experiment."""

ROWS = (
    "Circle",
    "Clover",
    "Rectangle",
    "Drop",
    "Lift 2cm",
    "Lift 4cm",
    "Lift 6cm",
    "Flat",
    "Pre-deformed",
)


def _row_filter(row: str):
    if row.lower() in PHANTOMS:
        return lambda r: r["phantom"] == row.lower()
    if row.startswith("Lift "):
        mm = float(row[5:-2]) * 10.0
        return lambda r: abs(r["lift_mm"] - mm) < 1e-6
    if row == "Flat":
        return lambda r: r["start"] == "flat"
    return lambda r: r["start"] == "predeformed"


def _median(values, scale: float = 1.0) -> float:
    v = finite_values(values, scale)
    return float(np.median(v)) if v.size else float("nan")


def table_rows(result: ExperimentResult, mode: str) -> dict[str, dict[str, str]]:
    """Table II rows of one correspondence mode: metric strings and counts."""
    recs = [r for r in result.records if r["mode"] == mode]
    rows: dict[str, dict[str, str]] = {}
    for row in ROWS:
        sel = [r for r in recs if _row_filter(row)(r)]
        scored = [r for r in sel if "dsc" in r]
        rows[row] = {
            "DSC": median_iqr_text([r["dsc"] for r in scored], ".2f"),
            "TPR [%]": median_iqr_text([r["tpr"] for r in scored], ".1f", 100.0),
            "AVE [mm]": median_iqr_text([r.get("ave_mm") for r in scored], ".1f"),
            "AVE Same [mm]": median_iqr_text([r.get("ave_same_mm") for r in scored], ".1f"),
            "#samples": str(len(scored)),
            "lifts failed": str(sum(r["status"] == "reality_not_converged" for r in sel)),
            "not reached": str(sum(r["status"] == "not_reached" for r in sel)),
            "twin failed": str(sum(r["status"] == "twin_not_converged" for r in sel)),
            "contact as attached [%]": median_iqr_text(
                [r.get("contact_as_attached") for r in scored], ".0f", 100.0
            ),
            "corr. error [mm]": median_iqr_text([r.get("corr_error_mm") for r in scored], ".1f"),
            "visible [%]": median_iqr_text(
                [r.get("visible_fraction") for r in scored], ".0f", 100.0
            ),
        }
    inter = [r for r in result.intersections if r["mode"] == mode and "dsc" in r]
    rows["Grasp"] = {
        "DSC": median_iqr_text([r["dsc"] for r in inter], ".2f"),
        "TPR [%]": median_iqr_text([r["tpr"] for r in inter], ".1f", 100.0),
        "AVE [mm]": median_iqr_text([r.get("ave_mm") for r in inter], ".1f"),
        "AVE Same [mm]": "-",
        "#samples": str(len(inter)),
        "lifts failed": "-",
        "not reached": "-",
        "twin failed": str(sum(r.get("twin_failed", 0) for r in inter)),
        "contact as attached [%]": "-",
        "corr. error [mm]": "-",
        "visible [%]": "-",
    }
    return rows


def done_when(result: ExperimentResult, mode: str) -> list[str]:
    """The issue's bar: each phantom's median TPR >= the paper's lowest (62.8 %)."""
    lines = []
    for name in result.config.phantoms:
        tpr = _median(
            [
                r["tpr"]
                for r in result.records
                if r["mode"] == mode and r["phantom"] == name and "tpr" in r
            ],
            100.0,
        )
        if not np.isfinite(tpr):
            lines.append(f"- {name}: no scored acquisition")
        elif tpr >= PAPER_LOWEST_TPR:
            lines.append(f"- {name}: median TPR {tpr:.1f} % >= {PAPER_LOWEST_TPR} % (met)")
        else:
            cause = (
                "untrained random weights"
                if result.random_weights
                else "see contact-as-attached and correspondence error columns"
            )
            lines.append(
                f"- {name}: median TPR {tpr:.1f} % < {PAPER_LOWEST_TPR} % "
                f"(gap {PAPER_LOWEST_TPR - tpr:.1f} points; cause: {cause})"
            )
    return lines


_COLUMNS = (
    "DSC",
    "TPR [%]",
    "AVE [mm]",
    "AVE Same [mm]",
    "#samples",
    "lifts failed",
    "not reached",
    "twin failed",
    "contact as attached [%]",
    "corr. error [mm]",
    "visible [%]",
)


def markdown_report(result: ExperimentResult) -> str:
    """Table II per correspondence mode, the paper's values beside ours, and the done-when."""
    cfg = result.config
    n_cases = len(enumerate_cases(cfg))
    lines = []
    if result.random_weights:
        lines += [
            "> **WARNING: RANDOM (UNTRAINED) WEIGHTS. Every DSC, TPR and AVE below is "
            "meaningless; this run only shows that the pipeline works.**",
            "",
        ]
    lines += [
        "### BA-Net on the simulated phantom experiment (paper Table II)",
        "",
        f"{'Quick subset' if result.quick else 'Grid'}: {len(cfg.phantoms)} phantoms x "
        f"{len(cfg.configs)} configurations x "
        f"{'all' if cfg.max_grasps is None else f'<= {cfg.max_grasps}'} grasp points x "
        f"{len(cfg.lifts)} lifts ({cfg.lift_step * 1e3:.0f}-{cfg.max_lift * 1e3:.0f} mm) x "
        f"{len(cfg.starts)} starts = {n_cases} acquisitions per mode; "
        f"{result.seconds:.1f} s with {result.workers} worker(s)"
        f"{_reuse_note(result)}. Weights: {result.weights}"
        f"{'' if cfg.threshold is None else f', attached at probability >= {cfg.threshold:g}'}.",
        rest_summary(result),
        f"Reality: {cfg.reality_model}, board/capsule contact, gravity; twin: {cfg.twin_model}, "
        f"no board{', gravity' if cfg.twin_gravity else ''}. "
        f"Depth noise: {'D435 model' if cfg.noise else 'none'}. Median (25th-75th percentile).",
        "AVE = mean cloud-to-twin error minus the same at rest (module docstring).",
        "",
    ]
    for mode in result.modes:
        rows = table_rows(result, mode)
        lines += [
            f"#### Correspondence: {mode}",
            "",
            "| | " + " | ".join(_COLUMNS) + " | paper DSC | paper TPR [%] | paper AVE [mm] | "
            "paper AVE Same [mm] | paper #samples |",
            "|---" * (len(_COLUMNS) + 6) + "|",
        ]
        for name, r in rows.items():
            p = PAPER_TABLE_II[name]
            lines.append(
                f"| {name} | " + " | ".join(r[c] for c in _COLUMNS) + " | " + " | ".join(p) + " |"
            )
        lines += ["", "Done-when (median TPR per phantom >= the paper's lowest, 62.8 %):"]
        lines += done_when(result, mode)
        lines.append("")
    return "\n".join(lines) + "\n"


def _reuse_note(result: ExperimentResult) -> str:
    if not result.reused:
        return ""
    total = len(result.groups) * len(result.modes)
    return f" ({result.reused} of {total} group results reused from the output folder)"


def rest_summary(result: ExperimentResult) -> str:
    """How many rest equilibria (lift 0: gravity, contact, grasp closed) converged."""
    rest = [r for g in result.groups for r in g.rest]
    failed = [r for r in rest if not r["rest_converged"]]
    text = (
        f"Rest equilibria (lift 0 with gravity and board/capsule contact, the AVE reference): "
        f"{len(rest) - len(failed)} of {len(rest)} converged"
    )
    if rest:
        text += f", largest rest displacement {max(r['rest_max_mm'] for r in rest):.3f} mm"
    if failed:
        names = ", ".join(
            f"{r['phantom']}-c{r['config']}-{r['start']} grasp {r['grasp']}" for r in failed
        )
        text += f"; failed (AVE at rest against the undeformed mesh): {names}"
    return text + "."


def csv_text(result: ExperimentResult) -> str:
    """One line per (phantom, configuration, start, grasp, lift, mode); empty = not computed."""
    lines = [",".join(CSV_FIELDS)]
    for r in result.records:
        vals = []
        for f in CSV_FIELDS:
            v = r.get(f, "")
            vals.append(f"{v:.5g}" if isinstance(v, float) else str(v))
        lines.append(",".join(vals))
    return "\n".join(lines) + "\n"


def draw_figures(result: ExperimentResult, count: int = 3) -> tuple[bytes | None, bytes | None]:
    """PNG bytes in the style of Fig. 5 (per-case predictions) and Fig. 6 (intersection of
    the grasp points' predictions), for up to `count` groups; None where nothing to draw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dissect_env.viz import draw_surface, png_bytes

    first = result.modes[0]
    figures = [f for g in result.groups for f in g.figures if f.get("mode") == first]
    payloads = figures[:count]
    by_key = {f["key"]: f for f in figures}
    inters = [
        (r, by_key[f"{r['phantom']}-c{r['config']}-{r['start']}"])
        for r in result.intersections
        if r["mode"] == result.modes[0]
        and "_figure" in r
        and f"{r['phantom']}-c{r['config']}-{r['start']}" in by_key
    ][:count]
    out: list[bytes | None] = []
    for kind, items in (("fig5", payloads), ("fig6", inters)):
        if not items:
            out.append(None)
            continue
        fig = plt.figure(figsize=(4.2 * len(items), 8.4))
        for c, item in enumerate(items):
            if kind == "fig5":
                f = item
                cells = [
                    (f["inside"] & ~f["label"] & ~f["pred"], (0.45, 0.6, 0.95, 0.05), 3),
                    (f["label"], (0.9, 0.1, 0.1, 0.8), 8),
                    (f["pred"], (1.0, 0.85, 0.0, 0.5), 8),
                ]
                title = (
                    f"{f['title']}\nDSC {f['dsc']:.2f} TPR {100 * f['tpr']:.0f} % "
                    f"AVE {f['ave']:.1f} mm"
                )
                cloud, twin, same = f["cloud"], f["twin"], f["same"]
            else:
                r, f = item
                fi = r["_figure"]
                n = max(int(fi["count"].max()), 1)
                cells = [
                    (f["inside"] & ~f["label"], (0.45, 0.6, 0.95, 0.05), 3),
                    (f["label"], (0.9, 0.1, 0.1, 0.8), 8),
                ]
                for k in range(1, n + 1):
                    shade = 0.3 + 0.7 * k / n
                    cells.append(
                        (fi["count"] == k, (1.0, 0.85 * shade, 0.0, 0.25 + 0.5 * k / n), 8)
                    )
                title = (
                    f"{f['key']}: intersection of {r['grasps']} grasps at "
                    f"{r['lift_mm']:.0f} mm\nDSC {r['dsc']:.2f} TPR {100 * r['tpr']:.0f} %"
                )
                cloud, twin, same = fi["cloud"], fi["twin"], None
            ax = fig.add_subplot(2, len(items), c + 1, projection="3d")
            for mask, colour, size in cells:
                ijk = np.argwhere(mask)
                if ijk.size:
                    ax.scatter(*ijk.T, s=size, color=colour, depthshade=False)
            occupied = np.argwhere(f["inside"] | f["label"])
            if occupied.size:  # equal axes: the phantom is a thin plate of cells
                mid, half = occupied.mean(axis=0), 0.5 * np.ptp(occupied, axis=0).max() + 1
                for setter, m in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid, strict=True):
                    setter(m - half, m + half)
                ax.set_box_aspect((1, 1, 1))
            ax.set_title(title, fontsize=8)
            ax = fig.add_subplot(2, len(items), len(items) + c + 1, projection="3d")
            mesh = TetMesh.from_arrays(f["nodes"], f["tets"])
            for u, colour in ((twin, (1.0, 0.6, 0.2)), (same, (0.3, 0.8, 0.3))):
                if u is not None:
                    draw_surface(ax, mesh, mesh.nodes + u, color=colour, alpha=0.4)
            if cloud is not None and len(cloud):
                pts = cloud[:: max(1, len(cloud) // 1500)] * 1e3
                ax.scatter(*pts.T, s=1, color=(0.85, 0.1, 0.1))
            ax.set_title("cloud (red), twin with predicted (orange) / true (green) BCs", fontsize=8)
        fig.tight_layout()
        out.append(png_bytes(fig, dpi=80))
        plt.close(fig)
    return out[0], out[1]


def write_outputs(result: ExperimentResult, out: str | os.PathLike, figure_count: int = 3):
    """table2.md, cases.csv, intersections.csv, fig5.png and fig6.png under `out`, atomically;
    returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "table2.md", out / "cases.csv", out / "intersections.csv"]
    atomic_write_text(paths[0], markdown_report(result))
    atomic_write_text(paths[1], csv_text(result))
    fields = (
        "phantom",
        "config",
        "start",
        "mode",
        "grasps",
        "lift_mm",
        "status",
        "dsc",
        "tpr",
        "ave_mm",
        "twin_failed",
    )
    lines = [",".join(fields)]
    for r in result.intersections:
        v = [r.get(f, "") for f in fields]
        lines.append(",".join(f"{x:.5g}" if isinstance(x, float) else str(x) for x in v))
    atomic_write_text(paths[2], "\n".join(lines) + "\n")
    if figure_count > 0:
        for name, png in zip(
            ("fig5.png", "fig6.png"), draw_figures(result, figure_count), strict=True
        ):
            if png is not None:
                atomic_write_bytes(out / name, png)
                paths.append(out / name)
    return paths


def runtime_summary(result: ExperimentResult) -> str:
    """Measured runtime, and the full grid's extrapolated from the per-acquisition time."""
    n = len(enumerate_cases(result.config))
    full = len(enumerate_cases(ExperimentConfig()))
    label = "quick subset" if result.quick else "grid"
    text = (
        f"banet phantoms: {label} of {n} acquisitions x {len(result.modes)} mode(s) took "
        f"{result.seconds:.1f} s with {result.workers} worker(s)"
    )
    if result.reused:
        # Per acquisition from the groups' own compute times (cached ones included).
        per = sum(g.seconds for g in result.groups) / max(n, 1)
        text += f"{_reuse_note(result)}; computing took {per:.2f} s per acquisition on one worker"
    else:
        per = result.seconds / max(n, 1)
        text += f" ({per:.2f} s per acquisition)"
    if n != full:
        text += f"; the full grid ({full} acquisitions) would take about {per * full / 60:.0f} min"
    return text
