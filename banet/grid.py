"""The voxel grid BA-Net sees: its size, where it sits on a tissue, and coordinates on it.

Conventions (shared by training data and inference, so both must go through this module):

- The grid is a cube of ``side`` metres split into ``resolution``^3 cubic cells, axis-aligned
  with the world frame (no rotation: gravity and the tissue's underside keep their direction in
  grid coordinates).
- Placement rule: the centre of the axis-aligned bounding box of the tissue's *rest* nodes sits
  on the centre of cell ``(R//2, R//2, R//2)``, i.e. the grid is centred on that box to within
  half a voxel. The rest geometry is known both when data are simulated and pre-operatively at
  inference, it does not depend on the deformation, the meshing density or the view, it makes
  the input invariant to translations of the tissue, and it leaves (nearly) the same free space
  on opposite sides. Anchoring the box centre on a cell centre rather than on a cell face keeps
  the mid-plane of a symmetric tissue (where structured meshes have a row of nodes) off the cell
  faces, so which cell holds those nodes does not hinge on rounding. A tissue whose box does not
  fit with ``margin_voxels`` of free space on every side is rejected (ValueError), never cropped.
- Values live at cell centres: cell ``(i, j, k)`` spans ``origin + [i, i+1) * h`` (and likewise
  in y, z, with ``h`` the voxel size) and its value is the field at ``origin + (i + 0.5) * h``.
  Arrays are indexed ``[i, j, k]`` = ``[x, y, z]``; "grid points" are the cell centres. "The
  cell that holds a point" is therefore the cell whose value sits nearest to it, which keeps
  labels and sampling consistent.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np


@dataclass(frozen=True)
class GridSpec:
    """Size of the grid and parameters of the encoding (paper III-A; Pfeiffer et al. 2019).

    Attributes:
        resolution: cells per axis (paper: 64).
        side: edge length of the cube in metres (paper: 0.300, so a voxel is 4.6875 mm).
        margin_voxels: free space, in voxels, required between the tissue's rest bounding box and
            each face of the grid; at least 0.5 so that every node lies inside the hull of the
            cell centres (trilinear sampling needs no extrapolation).
        kernel_sigma_voxels: standard deviation of the Gaussian that spreads visible surface
            displacements onto grid points, in voxels (1 voxel ~ the mesh edge length).
        kernel_cutoff_voxels: only visible nodes within this distance of a grid point contribute.
        displacement_band_voxels: displacement channels are written only at grid points whose
            signed distance is at most this many voxels (inside the tissue and a thin shell
            around it, the cells shown in the paper's Fig. 2b); zero elsewhere.
    """

    resolution: int = 64
    side: float = 0.300
    margin_voxels: float = 1.0
    kernel_sigma_voxels: float = 1.0
    kernel_cutoff_voxels: float = 2.0
    displacement_band_voxels: float = 1.0

    def __post_init__(self) -> None:
        res = self.resolution
        if isinstance(res, bool) or not isinstance(res, int | np.integer) or res < 2:
            raise ValueError(f"resolution: expected an integer >= 2, got {res!r}")
        object.__setattr__(self, "resolution", int(res))
        for f in fields(self)[1:]:
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ValueError(f"{f.name}: expected a number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in ("side", "kernel_sigma_voxels", "kernel_cutoff_voxels"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
        if not (math.isfinite(self.margin_voxels) and self.margin_voxels >= 0.5):
            raise ValueError(f"margin_voxels: expected a number >= 0.5, got {self.margin_voxels!r}")
        if self.margin_voxels * 2 >= self.resolution - 1:
            raise ValueError(
                f"margin_voxels: {self.margin_voxels} leaves no room in a grid of "
                f"{self.resolution} cells"
            )
        if not math.isfinite(self.displacement_band_voxels) or self.displacement_band_voxels < 0:
            raise ValueError(
                "displacement_band_voxels: expected a number >= 0, got "
                f"{self.displacement_band_voxels!r}"
            )

    @property
    def voxel_size(self) -> float:
        """Edge length of one cell in metres."""
        return self.side / self.resolution

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.resolution,) * 3

    def max_extent(self) -> float:
        """Largest rest bounding-box edge (metres) a tissue may have to fit this grid."""
        below = self.resolution // 2 + 0.5  # voxels from the lower face to the anchor
        half = min(below, self.resolution - below) - self.margin_voxels
        return 2.0 * half * self.voxel_size

    def place(self, nodes: np.ndarray) -> GridPlacement:
        """Put the grid on a tissue by the placement rule (module docstring).

        Args:
            nodes: (N, 3) rest node positions in metres (e.g. ``mesh.nodes``).

        Raises:
            ValueError: if ``nodes`` is malformed or the tissue does not fit with the margin.
        """
        nodes = np.asarray(nodes)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] < 1:
            raise ValueError(f"nodes: expected shape (N>=1, 3), got {nodes.shape}")
        if not np.issubdtype(nodes.dtype, np.floating) or not np.isfinite(nodes).all():
            raise ValueError("nodes: expected finite floating-point coordinates")
        lo = nodes.min(axis=0).astype(np.float64)
        hi = nodes.max(axis=0).astype(np.float64)
        extent = hi - lo
        if (extent > self.max_extent()).any():
            dims = " x ".join(f"{e * 1e3:.1f}" for e in extent)
            raise ValueError(
                f"mesh: rest bounding box {dims} mm does not fit the "
                f"{self.side * 1e3:.1f} mm grid with a margin of "
                f"{self.margin_voxels:g} voxels (largest extent allowed "
                f"{self.max_extent() * 1e3:.1f} mm)"
            )
        anchor = 0.5 * (lo + hi)
        below = (self.resolution // 2 + 0.5) * self.voxel_size
        return GridPlacement(self, anchor - below + 0.5 * self.side)

    def to_dict(self) -> dict:
        """Plain mapping for manifests (JSON-serialisable)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> GridSpec:
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"data: unknown GridSpec fields {sorted(unknown)}")
        return cls(**data)


@dataclass(frozen=True, eq=False)
class GridPlacement:
    """A `GridSpec` put at a place in the world: maps between metres and cell indices.

    Attributes:
        spec: the grid.
        center: (3,) float64 world position of the centre of the grid's cube, metres.
    """

    spec: GridSpec
    center: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.spec, GridSpec):
            raise ValueError(f"spec: expected a GridSpec, got {type(self.spec).__name__}")
        center = np.array(self.center, dtype=np.float64).reshape(-1)
        if center.shape != (3,) or not np.isfinite(center).all():
            raise ValueError(f"center: expected 3 finite coordinates, got {self.center!r}")
        center.setflags(write=False)
        object.__setattr__(self, "center", center)

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 world position of the lower corner of cell (0, 0, 0)."""
        return self.center - 0.5 * self.spec.side

    def axis_coordinates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y and z (float64, metres) of the cell centres along each axis."""
        h = self.spec.voxel_size
        c = (np.arange(self.spec.resolution) + 0.5) * h
        return tuple(self.origin[a] + c for a in range(3))

    def points(self) -> np.ndarray:
        """(R, R, R, 3) float32 world positions of all cell centres."""
        x, y, z = self.axis_coordinates()
        return np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1).astype(np.float32)

    def continuous_index(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) float64 grid coordinates of points: the centre of cell i is at i."""
        p = _check_points(points)
        return (p - self.origin) / self.spec.voxel_size - 0.5

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(P,) bool: the point lies in the grid's cube (faces included)."""
        u = self.continuous_index(points)
        return ((u >= -0.5) & (u <= self.spec.resolution - 0.5)).all(axis=1)

    def cell_index(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) int32 index of the cell that holds each point.

        Raises:
            ValueError: if a point lies outside the grid.
        """
        p = _check_points(points)
        u = (p - self.origin) / self.spec.voxel_size
        idx = np.floor(u).astype(np.int64)
        # A point exactly on the upper face belongs to the last cell.
        idx = np.where(u == self.spec.resolution, self.spec.resolution - 1, idx)
        outside = ((idx < 0) | (idx >= self.spec.resolution)).any(axis=1)
        if outside.any():
            raise ValueError(
                f"points: {int(outside.sum())} points lie outside the grid, "
                f"first {p[np.argmax(outside)].tolist()}"
            )
        return idx.astype(np.int32)

    def sample(self, values: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Trilinear interpolation of cell-centred values at points inside the grid.

        Args:
            values: (R, R, R) or (C, R, R, R) grid values, finite.
            points: (P, 3) world positions inside the grid; those in the outer half cell, beyond
                the last cell centre, take the value of the nearest face of the centre hull.

        Returns:
            (P,) or (P, C) float32.
        """
        r = self.spec.resolution
        v = self._check_values(values)
        u, i0 = self._lower_corners(points)
        t = u - i0
        flat = v.reshape(-1, r**3) if v.ndim == 4 else v.reshape(1, -1)
        out = np.zeros((flat.shape[0], u.shape[0]), dtype=np.float64)
        for corner in range(8):
            bits = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
            idx = i0 + bits
            w = np.prod(np.where(bits == 1, t, 1.0 - t), axis=1)
            lin = (idx[:, 0] * r + idx[:, 1]) * r + idx[:, 2]
            out += w * flat[:, lin]
        out = out.astype(np.float32)
        return out[0] if v.ndim == 3 else out.T.copy()

    def sampled_cells(self, points: np.ndarray) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(lo, hi): the box of cells, ``lo <= i < hi`` per axis, that `sample` reads for these
        points (each point's lower cell corner and the next cell)."""
        i0 = self._lower_corners(points)[1]
        return tuple(int(v) for v in i0.min(axis=0)), tuple(int(v) + 2 for v in i0.max(axis=0))

    def _lower_corners(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(continuous index clipped to the centre hull, the lower corner cell of each point's
        interpolation cube); raises if a point lies outside the grid."""
        r = self.spec.resolution
        inside = self.contains(points)
        if not inside.all():
            raise ValueError(f"points: {int((~inside).sum())} points lie outside the grid")
        u = np.clip(self.continuous_index(points), 0.0, r - 1.0)
        return u, np.minimum(np.floor(u).astype(np.int64), r - 2)

    def cell_values(self, values: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Value of the cell that holds each point: (P,) or (P, C) float32."""
        v = self._check_values(values)
        idx = self.cell_index(points)
        picked = v[..., idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float32)
        return picked if v.ndim == 3 else picked.T.copy()

    def _check_values(self, values: np.ndarray) -> np.ndarray:
        r = self.spec.resolution
        v = np.asarray(values)
        if not (v.ndim in (3, 4) and v.shape[-3:] == (r, r, r)):
            raise ValueError(
                f"values: expected shape ({r}, {r}, {r}) or (C, {r}, {r}, {r}), got {v.shape}"
            )
        if v.dtype == np.bool_ or not (
            np.issubdtype(v.dtype, np.integer) or np.issubdtype(v.dtype, np.floating)
        ):
            raise ValueError(f"values: expected real numbers, got dtype {v.dtype}")
        if not np.isfinite(v).all():
            raise ValueError("values: contains NaN or infinite entries")
        return v


def _check_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (P, 3), got {p.shape}")
    if not np.issubdtype(p.dtype, np.number) or not np.isfinite(p).all():
        raise ValueError("points: expected finite real coordinates")
    return p.astype(np.float64)
