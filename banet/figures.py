"""Pictures in the style of the paper's figures (Fig. 4: predictions on simulated samples)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from banet.data import material_of, open_dataset
from banet.evaluate import resimulate
from banet.predict import AttachmentPredictor
from dissect_env.tissue.mesh import TetMesh


def draw_fig4(
    test_dir: str | os.PathLike,
    predictor: AttachmentPredictor,
    indices: list[int],
    out: str | os.PathLike,
    threshold: float | None = None,
) -> Path:
    """One column per sample. Rows: rest (blue) / deformed (pink) / visible (red wireframe);
    voxelized rest surface (sdf < voxel) with ground-truth (red) and predicted (yellow)
    attachment cells; ground-truth deformed surface (pink), with predicted BCs (orange) and with
    ground-truth BCs (green)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from banet.voxelize import voxelize
    from dissect_env.viz import draw_surface, save_figure

    ds = open_dataset(test_dir)
    fig = plt.figure(figsize=(4.2 * len(indices), 11))
    for c, i in enumerate(indices):
        raw = ds.raw(i)
        mesh = TetMesh.from_arrays(raw["nodes"], raw["tets"])
        vis = raw["visible"].astype(bool)
        truth = raw["displacement"]
        pred = predictor.predict(mesh, vis, np.where(vis[:, None], truth, 0).astype(np.float32))
        ax = fig.add_subplot(3, len(indices), c + 1, projection="3d")
        draw_surface(ax, mesh, color=(0.45, 0.6, 0.95), alpha=0.4)
        draw_surface(
            ax,
            mesh,
            mesh.nodes + truth,
            highlight=vis,
            color=(0.95, 0.7, 0.8),
            highlight_color=(0.95, 0.4, 0.4),
            wireframe=True,
        )
        ax.set_title(f"sample {i}: visible {vis[mesh.surface_nodes].mean():.0%}", fontsize=9)
        ax = fig.add_subplot(3, len(indices), len(indices) + c + 1, projection="3d")
        g = voxelize(mesh, np.zeros_like(truth), np.zeros(mesh.num_nodes, bool), predictor.grid)[0]
        inside = g < predictor.grid.voxel_size
        label = raw["label"][0].astype(bool)
        guess = pred.attached_grid(threshold)
        for mask, color, size in (
            (inside & ~label & ~guess, (0.45, 0.6, 0.95, 0.05), 4),
            (label, (0.9, 0.1, 0.1, 0.8), 10),
            (guess, (1.0, 0.85, 0.0, 0.5), 10),
        ):
            ijk = np.argwhere(mask)
            ax.scatter(*ijk.T, s=size, color=color, depthshade=False)
        ax.set_title("grid: surface (blue), truth (red), predicted (yellow)", fontsize=9)
        material = material_of(raw)
        grasped = raw["grasped"]
        with_pred = resimulate(
            mesh, material, pred.attached_nodes(threshold, mesh), grasped, truth[grasped]
        )
        with_truth = resimulate(
            mesh, material, raw["attached"].astype(bool), grasped, truth[grasped]
        )
        ax = fig.add_subplot(3, len(indices), 2 * len(indices) + c + 1, projection="3d")
        draw_surface(ax, mesh, mesh.nodes + truth, color=(0.95, 0.7, 0.8), alpha=0.5)
        for res, color in ((with_pred, (1.0, 0.6, 0.2)), (with_truth, (0.3, 0.8, 0.3))):
            if res.converged:
                draw_surface(ax, mesh, mesh.nodes + res.displacement, color=color, alpha=0.35)
        ave = (
            np.linalg.norm(with_pred.displacement - truth, axis=1).mean() * 1e3
            if with_pred.converged
            else float("nan")
        )
        ax.set_title(
            f"truth (pink), predicted BCs (orange, AVE {ave:.1f} mm), GT BCs (green)", fontsize=8
        )
    fig.tight_layout()
    return save_figure(fig, out, dpi=90)
