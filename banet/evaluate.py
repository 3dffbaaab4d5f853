"""`banet evaluate`: Table I of the paper on a test set, with its baselines and Fig. 4.

For every test sample the boundary conditions are taken from BA-Net's prediction and from the
paper's three baselines: Zero (nothing fixed), All (every node of the lowest surface fixed) and
Same (the ground-truth attachments). DSC and TPR compare the binary grids (prediction >= 0.5
against the label grid). AVE and MVE re-simulate the sample with the grasped nodes' displacement
prescribed (not the force, as on a robot without force sensing) and those nodes fixed, and
compare every volume node with the ground-truth deformation: mean and maximum node distance, mm.
TestV is the subset whose visible part is below 50 % of the surface.

Degenerate cases are kept visible rather than silently skipped: a sample whose re-simulation
fails is counted per configuration and left out of that configuration's AVE/MVE statistics
(its DSC/TPR still count); the report lists how many.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from banet.breakdown import breakdown_report, read_samples
from banet.compare import TESTV_VISIBLE, in_testv, target_report
from banet.data import material_of, open_dataset
from banet.grid import GridSpec
from banet.metrics import dice_score, median_iqr_text, true_positive_rate
from banet.voxelize import label_grid
from dissect_env.fileio import atomic_write_text
from dissect_env.sim import Material, StaticSolver, displacement_grasp
from dissect_env.tissue.mesh import TetMesh

CONFIGS = ("Zero", "All", "Same", "Test")


@dataclass(frozen=True)
class SampleScores:
    """Metrics of one test sample for every configuration (NaN where a solve failed)."""

    index: int
    visible_fraction: float
    grasp_displacement: float
    dsc: dict[str, float]
    tpr: dict[str, float]
    ave: dict[str, float]
    mve: dict[str, float]


def _grid_scores(pred: np.ndarray, label: np.ndarray) -> tuple[float, float]:
    """DSC and TPR of one binary grid against the label grid."""
    return float(dice_score(pred[None], label[None])[0]), float(
        true_positive_rate(pred[None], label[None])[0]
    )


def resimulate(
    mesh: TetMesh,
    material: Material,
    fixed: np.ndarray,
    grasped: np.ndarray,
    grasp_displacement: np.ndarray,
    device: str = "cpu",
):
    """Displacement-driven solve with `fixed` (N,) bool attachments; the SolveResult."""
    bcs = displacement_grasp(mesh, np.flatnonzero(fixed), grasped, grasp_displacement)
    return StaticSolver(mesh, material, device=device).solve(bcs)


def score_sample(
    raw: dict,
    predicted_nodes: np.ndarray,
    predicted_grid: np.ndarray,
    index: int,
    grid: GridSpec,
    device: str = "cpu",
) -> SampleScores:
    """All Table I metrics of one sample given BA-Net's per-node and grid predictions."""
    mesh = TetMesh.from_arrays(raw["nodes"], raw["tets"])
    material = material_of(raw)
    truth = raw["displacement"].astype(np.float64)
    grasped = raw["grasped"]
    surface = mesh.surface_mask()
    fixed = {
        "Zero": np.zeros(mesh.num_nodes, dtype=bool),
        "All": mesh.bottom_nodes(),
        "Same": raw["attached"].astype(bool),
        "Test": predicted_nodes & surface,
    }
    grids = {
        "Zero": np.zeros_like(raw["label"][0]),
        "All": label_grid(mesh, fixed["All"], grid),
        "Same": raw["label"][0],
        "Test": predicted_grid,
    }
    dsc, tpr, ave, mve = {}, {}, {}, {}
    for name in CONFIGS:
        dsc[name], tpr[name] = _grid_scores(grids[name], raw["label"][0])
        res = resimulate(mesh, material, fixed[name], grasped, truth[grasped], device)
        if res.converged:
            err = np.linalg.norm(res.displacement - truth, axis=1) * 1e3
            ave[name], mve[name] = float(err.mean()), float(err.max())
        else:
            ave[name] = mve[name] = float("nan")
    return SampleScores(
        index,
        float(raw["visible"][surface].mean()),
        float(np.linalg.norm(truth[int(raw["grasp_center"])]) * 1e3),
        dsc,
        tpr,
        ave,
        mve,
    )


def _score_task(args):
    path, item, nodes, pred_grid, grid_dict, device = args
    raw = open_dataset(path).raw(item)
    return score_sample(raw, nodes, pred_grid, item, GridSpec.from_dict(grid_dict), device)


def evaluate(
    test_dir: str | os.PathLike,
    weights: str | os.PathLike | None = None,
    device: str = "cpu",
    workers: int = 1,
    limit: int | None = None,
    threshold: float | None = None,
    precision: str = "auto",
    symmetric: bool = False,
    progress: bool = True,
) -> list[SampleScores]:
    """Scores of every test sample (the first `limit` if given): a node or cell counts as
    predicted attached at a probability of at least `threshold` (default: the model's, as
    `AttachmentPredictor.threshold`); `precision` and `symmetric` as in
    `AttachmentPredictor.from_pretrained`."""
    from tqdm import tqdm

    from banet.predict import AttachmentPredictor

    predictor = AttachmentPredictor.from_pretrained(
        weights, device=device, precision=precision, symmetric=symmetric, threshold=threshold
    )
    ds = open_dataset(test_dir)
    n = len(ds) if limit is None else min(limit, len(ds))
    if n < 1:
        raise ValueError(f"test_dir: {test_dir} holds no samples")
    tasks = []
    for i in tqdm(range(n), desc="predict", disable=not progress):
        raw = ds.raw(i)
        mesh = TetMesh.from_arrays(raw["nodes"], raw["tets"])
        vis = raw["visible"].astype(bool)
        shown = np.where(vis[:, None], raw["displacement"], 0.0).astype(np.float32)
        p = predictor.predict(mesh, vis, shown)
        tasks.append(
            (
                str(test_dir),
                i,
                p.attached_nodes(),
                p.attached_grid().astype(np.uint8),
                predictor.grid.to_dict(),
                "cpu",
            )
        )
    if workers <= 1:
        return [_score_task(t) for t in tqdm(tasks, desc="re-simulate", disable=not progress)]
    with mp.get_context("spawn").Pool(workers) as pool:
        return list(
            tqdm(
                pool.imap(_score_task, tasks),
                total=len(tasks),
                desc="re-simulate",
                disable=not progress,
            )
        )


PAPER_TABLE_I = {
    "Zero": ("0.00 (0.00-0.00)", "0 (0-0)", "27.0 (13.4-52.0)"),
    "All": ("0.42 (0.31-0.55)", "93 (84-100)", "6.7 (2.5-12.4)"),
    "Same": ("1.0 (1.0-1.0)", "100 (100-100)", "0.6 (0.2-1.7)"),
    "Test": ("0.82 (0.70-0.88)", "86 (75-91)", "1.1 (0.5-2.1)"),
    "TestV": ("0.76 (0.63-0.83)", "83 (69-90)", "1.2 (0.6-2.4)"),
}


def table_rows(scores: list[SampleScores]) -> dict[str, dict[str, str]]:
    """Median (25-75 %) of DSC, TPR %, AVE and MVE mm per row of Table I, plus counts."""
    low_vis = [s for s in scores if in_testv(s.visible_fraction)]
    rows = {}
    for row, subset, key in [(c, scores, c) for c in CONFIGS] + [("TestV", low_vis, "Test")]:
        rows[row] = {
            "DSC": median_iqr_text([s.dsc[key] for s in subset], ".2f"),
            "TPR [%]": median_iqr_text([100 * s.tpr[key] for s in subset], ".0f"),
            "AVE [mm]": median_iqr_text([s.ave[key] for s in subset], ".1f"),
            "MVE [mm]": median_iqr_text([s.mve[key] for s in subset], ".1f"),
            "n": str(len(subset)),
            "failed solves": str(sum(not np.isfinite(s.ave[key]) for s in subset)),
        }
    return rows


def markdown_report(
    scores: list[SampleScores],
    title: str = "BA-Net on the test set",
    threshold: float | None = None,
) -> str:
    """Table I laid out as in the paper, with the paper's values beside ours; `threshold`, if
    given, is named as the network's decision threshold."""
    rows = table_rows(scores)
    disp = np.median([s.grasp_displacement for s in scores])
    cut = "" if threshold is None else f" Attached: probability >= {threshold:g}."
    lines = [
        f"### {title}",
        "",
        f"{len(scores)} test samples, median grasp displacement {disp:.1f} mm (paper 38.8); "
        f"TestV = visible part below {TESTV_VISIBLE:.0%}. Median (25th-75th percentile).{cut}",
        "",
        "| | DSC | TPR [%] | AVE [mm] | MVE [mm] | n | failed solves | paper DSC | "
        "paper TPR [%] | paper AVE [mm] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        p = PAPER_TABLE_I[name]
        lines.append(
            f"| *{name}* | {r['DSC']} | {r['TPR [%]']} | {r['AVE [mm]']} | "
            f"{r['MVE [mm]']} | {r['n']} | {r['failed solves']} | {p[0]} | {p[1]} | "
            f"{p[2]} |"
        )
    return "\n".join(lines) + "\n"


def sample_columns(scores: list[SampleScores]) -> dict[str, np.ndarray]:
    """The per-sample scores as columns, named as in ``samples.csv``."""
    cols = {
        "index": np.array([s.index for s in scores]),
        "visible_fraction": np.array([s.visible_fraction for s in scores]),
        "grasp_displacement_mm": np.array([s.grasp_displacement for s in scores]),
    }
    for m in ("dsc", "tpr", "ave", "mve"):
        for c in CONFIGS:
            cols[f"{m}_{c}"] = np.array([getattr(s, m)[c] for s in scores], dtype=float)
    return cols


def write_report(
    scores: list[SampleScores], out: str | os.PathLike, threshold: float | None = None
) -> Path:
    """Write the per-sample CSV, the markdown table (`markdown_report`, then the four target
    figures with their bootstrap intervals, `banet.compare`) and the Test row by sample
    difficulty (`banet.breakdown`, ``breakdown.md``) under `out`; returns the table's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cols = sample_columns(scores)
    fmt = {"index": "d", "visible_fraction": ".4f", "grasp_displacement_mm": ".3f"}
    lines = [",".join(cols)]
    for i in range(len(scores)):
        lines.append(",".join(f"{v[i]:{fmt.get(k, '.5g')}}" for k, v in cols.items()))
    atomic_write_text(out / "samples.csv", "\n".join(lines) + "\n")
    # From the CSV as written, so that `banet breakdown samples.csv` and `banet compare
    # samples.csv` give the same tables (the attached share derived from rounded scores can
    # fall on the other side of a bin edge).
    written = read_samples(out / "samples.csv")
    table = markdown_report(scores, threshold=threshold) + "\n" + target_report(written)
    atomic_write_text(out / "table1.md", table)
    atomic_write_text(out / "breakdown.md", breakdown_report(written))
    return out / "table1.md"
