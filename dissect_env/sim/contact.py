"""Rigid obstacles under the tissue (the attachment board, the anatomy beneath): `Obstacle`.

Contact is unilateral and frictionless, enforced by a penalty energy added to the total
potential, so Newton's method and its line search need no change:

    Pi_c(u) = sum_n k_n / 2 * sum_s min(g_s(x_n), 0)^2,   x_n = X_n + u_n,

over the free nodes n and the obstacle's surfaces s: a plane, g = n.(x - p) with a unit normal
n, and a height field, g = z - h(x, y) with h bilinear on a regular grid (vertical gap; outside
the grid it does not constrain). A node must lie above every surface; where both are active
(a height field that comes down to the plane) their stiffnesses add. The force on the tissue is
-k_n g_s grad g_s (along the surface normal only: frictionless), its Hessian is
k_n grad g_s grad g_s^T: exact for the plane; for the height field the curvature term g h''
is dropped (Gauss-Newton: what remains is positive semidefinite, and g is tiny where it acts).

A tissue whose rest shape lies on the obstacle (a phantom draped over the capsule) is free of
contact force at rest: a node that starts within `tolerance` of a surface, below or above it
(the bilinear grid of a height field cuts into the exact shape it samples where that is
concave and lies under it where convex, by microns on the capsule; float32 rounding puts a
flat bottom 1e-11 m under or over the board), has its gap to that surface measured from its
rest position: it rests on it. Nodes that start deeper are pushed out. A gap of exactly zero
counts as in contact for the Hessian, so a resting tissue feels the obstacle from the first
Newton step (without it that step is the unsupported sag, centimetres, which no line search
shortens to the microns gravity really moves the tissue at rest).

Precision. Every gap is formed from the rest state, computed once in float64, plus the
displacement: g = g(X) + u_z - (h(X + u) - h(X)), the height difference from the shift
within the grid cell (`kernels.height_field`), so it keeps the relative precision of u. The
gap of the absolute position X + u lost ~1e-9 m to cancellation (float32 coordinates of
several cm), i.e. ~1e-4 N of penalty force per node at k_n ~ 1e5 N/m -- about a node's
weight: a phantom draped over the capsule could not balance its weight at rest (Newton
stalled at a relative residual of 0.26; kernel and float64 contact forces differed by half
their size), and the 1 mm lift failed likewise.

The node stiffness is k_n = stiffness * (2 mu + lam) * V_n^(1/3), V_n the node's share of the
rest volume: a multiple of what an element of that size resists with, so that the penetration,
about force / k_n, is the same small fraction of a node's elastic deformation on any mesh and
material. A node pressed by force f sinks f / k_n below the surface; `StaticSolver` stiffens
the penalty and re-solves when that exceeds `tolerance` (see `dissect_env.sim.solver`).
Measured on the four phantoms lifted 40 mm (CPU, 1000-1700 nodes): with the default
stiffness 100 the deepest node sat 0.0001-0.0009 mm below the board or capsule; on the flat
circle stiffness 10, 100, 1000 and 10^4 took 16, 16, 17 and 17 Newton iterations (20 without
the board) and left 5e-3, 5e-4, 5e-5 and 5e-6 mm.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A rigid, frictionless obstacle: a half-space and/or a height field (z up).

    Attributes:
        plane_point: (3,) a point of the plane (m), or None for no plane.
        plane_normal: (3,) its normal, pointing to the side the tissue must stay on (made unit).
        heights: (nx, ny) heights z (m) of the surface at grid points x0 + i * spacing,
            y0 + j * spacing, nx, ny >= 2; bilinear in between; no constraint outside the grid.
        grid_origin: (2,) x0, y0 of heights[0, 0] (m).
        grid_spacing: grid step (m).
        stiffness: penalty stiffness relative to the tissue's (see module docstring).
        tolerance: largest penetration (m) a converged solve may leave; the solver stiffens
            the penalty until it holds (or says it could not).
    """

    plane_point: np.ndarray | None = None
    plane_normal: np.ndarray | None = None
    heights: np.ndarray | None = None
    grid_origin: np.ndarray | None = None
    grid_spacing: float = 0.0
    stiffness: float = 100.0
    tolerance: float = 1e-4

    def __post_init__(self) -> None:
        p, n = self.plane_point, self.plane_normal
        if (p is None) != (n is None):
            raise ValueError("plane_point, plane_normal: give both or neither")
        if p is not None:
            p = np.asarray(p, dtype=np.float64)
            n = np.asarray(n, dtype=np.float64)
            if (
                p.shape != (3,)
                or n.shape != (3,)
                or not (np.isfinite(p).all() and np.isfinite(n).all())
            ):
                raise ValueError("plane_point, plane_normal: expected finite (3,) vectors")
            norm = float(np.linalg.norm(n))
            if norm == 0:
                raise ValueError("plane_normal: expected a non-zero vector")
            n = n / norm
        h = self.heights
        origin = self.grid_origin
        if h is not None:
            h = np.asarray(h, dtype=np.float64)
            if h.ndim != 2 or min(h.shape) < 2 or not np.isfinite(h).all():
                raise ValueError(
                    f"heights: expected a finite (nx, ny) grid with nx, ny >= 2, got {h.shape}"
                )
            origin = np.asarray([0.0, 0.0] if origin is None else origin, dtype=np.float64)
            if origin.shape != (2,) or not np.isfinite(origin).all():
                raise ValueError(f"grid_origin: expected a finite (2,) vector, got {origin!r}")
            if not (np.isfinite(self.grid_spacing) and self.grid_spacing > 0):
                raise ValueError(
                    f"grid_spacing: expected a positive length, got {self.grid_spacing}"
                )
        if p is None and h is None:
            raise ValueError("Obstacle: expected a plane, a height field or both")
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"stiffness: expected a positive number, got {self.stiffness}")
        if not (np.isfinite(self.tolerance) and self.tolerance > 0):
            raise ValueError(f"tolerance: expected a positive length, got {self.tolerance}")
        for name, arr in (("plane_point", p), ("plane_normal", n), ("heights", h)):
            if arr is not None:
                arr = arr.astype(np.float32)
                arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if origin is not None:
            origin = origin.astype(np.float32)
            origin.setflags(write=False)
        object.__setattr__(self, "grid_origin", origin)
        object.__setattr__(self, "grid_spacing", float(self.grid_spacing))

    # ------------------------------------------------------------------ builders
    @classmethod
    def board(cls, height: float = 0.0, **kwargs) -> Obstacle:
        """The plane z = `height` (the RAB's top face is z = 0), tissue above."""
        return cls(plane_point=(0.0, 0.0, height), plane_normal=(0.0, 0.0, 1.0), **kwargs)

    @classmethod
    def from_height_function(
        cls,
        height_at: Callable[[np.ndarray], np.ndarray],
        bounds: tuple[float, float, float, float],
        spacing: float = 5e-4,
        plane: bool = True,
        **kwargs,
    ) -> Obstacle:
        """Sample z = height_at((P, 2) xy) on a grid over bounds (x0, x1, y0, y1), e.g. the
        snap-fit capsule `Capsule.height_at`; with `plane`, the board z = 0 as well."""
        x0, x1, y0, y1 = (float(b) for b in bounds)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"bounds: expected x0 < x1 and y0 < y1, got {bounds}")
        if not spacing > 0:
            raise ValueError(f"spacing: expected a positive length, got {spacing}")
        nx = int(np.ceil((x1 - x0) / spacing)) + 1
        ny = int(np.ceil((y1 - y0) / spacing)) + 1
        gx, gy = np.meshgrid(
            x0 + spacing * np.arange(nx), y0 + spacing * np.arange(ny), indexing="ij"
        )
        h = np.asarray(height_at(np.stack([gx.ravel(), gy.ravel()], axis=1)), dtype=np.float64)
        if h.shape != (nx * ny,):
            raise ValueError(f"height_at: expected ({nx * ny},) heights, got {h.shape}")
        plane_kw = (
            {"plane_point": (0.0, 0.0, 0.0), "plane_normal": (0.0, 0.0, 1.0)} if plane else {}
        )
        return cls(
            heights=h.reshape(nx, ny),
            grid_origin=(x0, y0),
            grid_spacing=spacing,
            **plane_kw,
            **kwargs,
        )

    def with_stiffness(self, stiffness: float) -> Obstacle:
        return Obstacle(
            self.plane_point,
            self.plane_normal,
            self.heights,
            self.grid_origin,
            self.grid_spacing,
            stiffness,
            self.tolerance,
        )

    # ------------------------------------------------------------------ queries
    def gap(self, points: np.ndarray) -> np.ndarray:
        """(P,) float64 smallest signed distance-like gap of points (P, 3) over the surfaces:
        negative below the obstacle (the plane's is a distance, the height field's vertical)."""
        x = np.asarray(points, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"points: expected shape (P, 3), got {x.shape}")
        g = np.full(x.shape[0], np.inf)
        if self.plane_point is not None:
            g = np.minimum(g, (x - self.plane_point) @ self.plane_normal.astype(np.float64))
        if self.heights is not None:
            h, inside = self.height_at(x[:, :2])
            g = np.where(inside, np.minimum(g, x[:, 2] - h), g)
        return g

    def height_at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear height-field values at (P, 2) points and whether each lies on the grid
        (the same interpolation as the Warp kernel)."""
        hf = self.heights.astype(np.float64)
        nx, ny = hf.shape
        f = (np.asarray(xy, np.float64) - self.grid_origin) / self.grid_spacing
        inside = (f[:, 0] >= 0) & (f[:, 0] <= nx - 1) & (f[:, 1] >= 0) & (f[:, 1] <= ny - 1)
        i = np.clip(np.floor(f[:, 0]).astype(np.int64), 0, nx - 2)
        j = np.clip(np.floor(f[:, 1]).astype(np.int64), 0, ny - 2)
        tx = np.clip(f[:, 0] - i, 0.0, 1.0)
        ty = np.clip(f[:, 1] - j, 0.0, 1.0)
        h = (
            (1 - tx) * (1 - ty) * hf[i, j]
            + tx * (1 - ty) * hf[i + 1, j]
            + (1 - tx) * ty * hf[i, j + 1]
            + tx * ty * hf[i + 1, j + 1]
        )
        return h, inside


def node_lengths(nodes: np.ndarray, tets: np.ndarray, vol: np.ndarray) -> np.ndarray:
    """(N,) cube root of each node's share (a quarter per tet) of the rest volume."""
    v = np.zeros(nodes.shape[0])
    for a in range(4):
        np.add.at(v, tets[:, a], vol.astype(np.float64) / 4.0)
    return np.cbrt(v)
