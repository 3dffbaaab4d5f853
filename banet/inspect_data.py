"""`banet inspect`: statistics of a dataset and a picture of a few samples (paper Fig. 2, 4).

For each drawn sample: the rest surface (blue) with the deformed surface (pink) and the visible
part as a red wireframe; the rest surface with the attachments in red; and three grid slices
through the grasp point (SDF channel with the label overlaid, and the displacement magnitude).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from banet.data import open_dataset
from banet.generate import dataset_statistics
from banet.grid import GridSpec
from banet.metrics import median_iqr_text
from banet.shards import Manifest
from dissect_env.tissue.mesh import TetMesh


def dataset_report(path: str | os.PathLike) -> str:
    """Text statistics of the dataset under `path`."""
    manifest = Manifest.load(path)
    disp, vis = dataset_statistics(path, manifest)
    ds = open_dataset(path)
    young, att, nodes, tets, newton = [], [], [], [], []
    for i in range(len(ds)):
        s = ds._read(i, ("young", "attached", "nodes", "tets", "newton_iterations"))
        young.append(float(s["young"]))
        mesh_surface = np.unique(TetMesh.from_arrays(s["nodes"], s["tets"]).faces)
        att.append(float(s["attached"][mesh_surface].mean()))
        nodes.append(s["nodes"].shape[0])
        tets.append(s["tets"].shape[0])
        newton.append(int(s["newton_iterations"]))

    def q(values, scale=1.0, fmt=".1f"):
        return median_iqr_text(values, fmt, scale)

    lines = [
        f"dataset {path}: {manifest.count} samples in {len(manifest.shards)} shards, "
        f"{manifest.dropped} dropped, seed {manifest.seed}, schema "
        f"v{manifest.schema_version}",
        "median (25-75%):",
        f"  grasp-point displacement  {q(disp)} mm",
        f"  visible fraction          {q(vis, 100)} %",
        f"  attached fraction         {q(att, 100)} %",
        f"  Young's modulus           {q(young, 1e-3)} kPa",
        f"  nodes / tets              {q(nodes, fmt='.0f')} / {q(tets, fmt='.0f')}",
        f"  Newton iterations         {q(newton, fmt='.0f')}",
    ]
    return "\n".join(lines)


def draw_samples(
    path: str | os.PathLike, out: str | os.PathLike, count: int = 3, grid: GridSpec | None = None
) -> Path:
    """Write a PNG of the first `count` samples; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dissect_env.viz import draw_surface, save_figure

    grid = GridSpec() if grid is None else grid
    ds = open_dataset(path)
    count = min(count, len(ds))
    if count < 1:
        raise ValueError(f"path: dataset {path} has no samples")
    fig = plt.figure(figsize=(13, 3.4 * count))
    for r in range(count):
        s = ds.raw(r)
        mesh = TetMesh.from_arrays(s["nodes"], s["tets"])
        deformed = mesh.nodes + s["displacement"]
        ax = fig.add_subplot(count, 4, 4 * r + 1, projection="3d")
        draw_surface(ax, mesh, color=(0.45, 0.6, 0.95), alpha=0.5)
        draw_surface(
            ax,
            mesh,
            deformed,
            highlight=s["visible"],
            color=(0.95, 0.7, 0.8),
            highlight_color=(0.95, 0.45, 0.45),
            wireframe=True,
        )
        vis_frac = s["visible"][mesh.surface_nodes].mean()
        ax.set_title(f"sample {r}: rest (blue), deformed, visible {vis_frac:.0%} (red)", fontsize=8)
        ax = fig.add_subplot(count, 4, 4 * r + 2, projection="3d")
        draw_surface(ax, mesh, highlight=s["attached"])
        ax.set_title(
            f"attachments ({s['attached'][mesh.surface_nodes].mean():.0%} of surface)", fontsize=8
        )
        cell = grid.place(mesh.nodes).cell_index(mesh.nodes[int(s["grasp_center"])][None])[0]
        x = s["input"].astype(np.float32)
        label = s["label"][0]
        # Crop the slices to the tissue (cells within 3 voxels of the surface) plus a margin.
        near = np.argwhere(x[0] < 3 * grid.voxel_size)
        lo, hi = np.maximum(near.min(0) - 2, 0), np.minimum(near.max(0) + 3, x.shape[1])
        win = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), cell[2])
        extent = (lo[0] - 0.5, hi[0] - 0.5, lo[1] - 0.5, hi[1] - 0.5)
        ax = fig.add_subplot(count, 4, 4 * r + 3)
        ax.imshow(x[0][win].T * 1e3, origin="lower", cmap="coolwarm", extent=extent)
        if label[win].any():
            ax.contour(
                np.arange(lo[0], hi[0]),
                np.arange(lo[1], hi[1]),
                label[win].T,
                levels=[0.5],
                colors="k",
                linewidths=0.8,
            )
        ax.set_title(f"SDF [mm], z slice {cell[2]} (labels outlined)", fontsize=8)
        ax = fig.add_subplot(count, 4, 4 * r + 4)
        disp = np.linalg.norm(x[1:4][(slice(None), *win)], axis=0)
        ax.imshow(disp.T * 1e3, origin="lower", cmap="magma", extent=extent)
        ax.set_title("|displacement| channels [mm], same slice", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out, dpi=90)
