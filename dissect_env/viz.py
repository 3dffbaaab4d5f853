"""Matplotlib pictures of tissue surfaces for reports and examples (headless, Agg)."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from dissect_env.fileio import atomic_write_bytes
from dissect_env.tissue.mesh import TetMesh


def figure(rows: int, cols: int, size: float = 3.2):
    """A figure of rows x cols 3D axes, created with the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(cols * size, rows * size))
    axes = [fig.add_subplot(rows, cols, k + 1, projection="3d") for k in range(rows * cols)]
    return fig, axes


def png_bytes(fig, dpi: int = 100) -> bytes:
    """The figure rendered as PNG bytes (to write atomically, or to embed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write `fig` as a PNG at `path` atomically (folders created), close it; the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    atomic_write_bytes(path, png_bytes(fig, dpi))
    plt.close(fig)
    return path


def draw_surface(
    ax,
    mesh: TetMesh,
    positions: np.ndarray | None = None,
    highlight: np.ndarray | None = None,
    color=(0.55, 0.7, 0.9),
    highlight_color=(0.85, 0.15, 0.15),
    alpha: float = 1.0,
    wireframe: bool = False,
) -> None:
    """Draw the boundary of `mesh` (at `positions`), faces touching `highlight` nodes in red."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    x = (mesh.nodes if positions is None else np.asarray(positions)) * 1e3  # mm
    tri = x[mesh.faces]
    light = np.array([0.3, -0.4, 0.85])
    shade = 0.55 + 0.45 * np.clip(mesh.face_normals(x) @ (light / np.linalg.norm(light)), 0, 1)
    base = np.tile(np.asarray(color, dtype=float), (len(tri), 1))
    if highlight is not None:
        hot = np.asarray(highlight, dtype=bool)[mesh.faces].any(axis=1)
        base[hot] = highlight_color
    rgba = np.column_stack([base * shade[:, None], np.full(len(tri), alpha)])
    coll = Poly3DCollection(
        tri, facecolors=rgba, edgecolors=(0, 0, 0, 0.25) if wireframe else "none", linewidths=0.2
    )
    ax.add_collection3d(coll)
    lo, hi = x.min(axis=0), x.max(axis=0)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo).max()
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [mm]", fontsize=7)
    ax.set_ylabel("y [mm]", fontsize=7)
    ax.tick_params(labelsize=6)
