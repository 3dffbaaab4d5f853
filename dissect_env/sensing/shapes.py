"""Triangle meshes of the things a camera can see besides the tissue: board, tool shaft, jaws.

A `TriangleMesh` is what the ray caster takes; `tissue_surface` turns a (deformed) `TetMesh`
into one, and the helpers here build simple occluders: boxes and quads (a board), cylinders and
capsules between two points (the PSM shaft and jaws, see `instrument_mesh`). Faces are wound so
that their normals point outward, which the ray caster does not need (it hits both sides) but
the noise model's incidence angle and any renderer do.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dissect_env.tissue import TetMesh
from dissect_env.tissue.mesh import triangle_normals, unit_rows

# dVRK 8 mm EndoWrist-class instrument: 8 mm shaft; the jaws are modelled as thin capsules.
SHAFT_RADIUS = 0.004
JAW_RADIUS = 0.0015


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """An immutable triangle mesh in metres.

    Attributes:
        vertices: (V, 3) float32 positions.
        faces: (F, 3) int32 vertex indices, F >= 1.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise ValueError(f"vertices: expected shape (V>=3, 3), got {v.shape}")
        if not np.issubdtype(v.dtype, np.number) or not np.isfinite(v).all():
            raise ValueError("vertices: expected finite numbers")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
            raise ValueError(f"faces: expected shape (F>=1, 3), got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces: expected integer indices, got dtype {f.dtype}")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise ValueError(
                f"faces: indices must lie in [0, {v.shape[0]}), got [{f.min()}, {f.max()}]"
            )
        v = np.ascontiguousarray(v, dtype=np.float32)
        f = np.ascontiguousarray(f, dtype=np.int32)
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def face_normals(self) -> np.ndarray:
        """(F, 3) float64 unit normals by the right-hand rule (zero for degenerate faces)."""
        return unit_rows(triangle_normals(self.vertices, self.faces))

    def transformed(self, transform) -> TriangleMesh:
        """This mesh moved by a rigid (4, 4) transform (rotation then translation)."""
        t = np.asarray(transform, dtype=np.float64)
        if t.shape != (4, 4) or not np.isfinite(t).all():
            raise ValueError(f"transform: expected a finite (4, 4) matrix, got shape {t.shape}")
        v = self.vertices.astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        return TriangleMesh(v, self.faces)


def tissue_surface(mesh: TetMesh, positions=None) -> TriangleMesh:
    """The boundary of `mesh` at `positions` (N, 3) (rest nodes if None), all N nodes kept.

    Keeping every node (interior ones are simply unreferenced) makes vertex indices equal node
    indices, so a hit face or barycentric coordinate maps straight back to the tet mesh.
    """
    if not isinstance(mesh, TetMesh):
        raise ValueError(f"mesh: expected a dissect_env.tissue.TetMesh, got {type(mesh).__name__}")
    x = mesh.nodes if positions is None else check_positions(positions, mesh.num_nodes)
    return TriangleMesh(x, mesh.faces)


def check_positions(positions, num: int, name: str = "positions") -> np.ndarray:
    """(num, 3) finite float32 copy of `positions`, or a ValueError naming `name`."""
    x = np.asarray(positions)
    if x.shape != (num, 3):
        raise ValueError(f"{name}: expected shape ({num}, 3), got {x.shape}")
    if not np.issubdtype(x.dtype, np.number) or not np.isfinite(x).all():
        raise ValueError(f"{name}: expected finite numbers (no NaN or inf)")
    return np.ascontiguousarray(x, dtype=np.float32)


def merge(meshes: Sequence[TriangleMesh]) -> TriangleMesh:
    """One mesh holding all `meshes` (faces re-indexed in order)."""
    meshes = list(meshes)
    if not meshes or not all(isinstance(m, TriangleMesh) for m in meshes):
        raise ValueError("meshes: expected a non-empty sequence of TriangleMesh")
    offsets = np.cumsum([0] + [m.num_vertices for m in meshes[:-1]])
    return TriangleMesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
    )


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name}: expected 3 finite numbers, got {v!r}")
    return a


def _positive(x, name: str) -> float:
    if not (isinstance(x, int | float) and math.isfinite(x) and x > 0):
        raise ValueError(f"{name}: expected a positive number, got {x!r}")
    return float(x)


def _count(n, name: str, minimum: int) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or n < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {n!r}")
    return n


def quad(origin, edge_u, edge_v, divisions: tuple[int, int] = (1, 1)) -> TriangleMesh:
    """A flat parallelogram origin + s edge_u + t edge_v, s, t in [0, 1], normal edge_u x edge_v.

    `divisions` splits it into a grid of (nu, nv) cells, two triangles each.
    """
    o, eu, ev = _vec3(origin, "origin"), _vec3(edge_u, "edge_u"), _vec3(edge_v, "edge_v")
    if np.linalg.norm(np.cross(eu, ev)) <= 1e-12:
        raise ValueError("edge_u, edge_v: expected two non-parallel, non-zero edges")
    if not (isinstance(divisions, tuple | list) and len(divisions) == 2):
        raise ValueError(f"divisions: expected two integers >= 1, got {divisions!r}")
    nu, nv = (_count(d, "divisions", 1) for d in divisions)
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    v = o + s.reshape(-1, 1) * eu + t.reshape(-1, 1) * ev
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + (nv + 1), a + (nv + 2), a + 1  # (i+1, j), (i+1, j+1), (i, j+1)
    faces = np.concatenate([np.stack((a, b, c), 1), np.stack((a, c, d), 1)])
    return TriangleMesh(v, faces)


def box(lower, upper) -> TriangleMesh:
    """An axis-aligned closed box from corner `lower` to corner `upper`, outward normals."""
    lo, hi = _vec3(lower, "lower"), _vec3(upper, "upper")
    if not (hi > lo).all():
        raise ValueError(f"lower, upper: expected lower < upper on every axis, got {lo}, {hi}")
    corners = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=np.float64)
    v = lo + corners * (hi - lo)
    # Corner index = x + 2 y + 4 z; two outward triangles per side.
    faces = [
        [0, 2, 3], [0, 3, 1],  # z = lo
        [4, 5, 7], [4, 7, 6],  # z = hi
        [0, 1, 5], [0, 5, 4],  # y = lo
        [2, 6, 7], [2, 7, 3],  # y = hi
        [0, 4, 6], [0, 6, 2],  # x = lo
        [1, 3, 7], [1, 7, 5],  # x = hi
    ]  # fmt: skip
    return TriangleMesh(v, np.asarray(faces))


def board(size=(0.3, 0.3), thickness: float = 0.01, top: float = 0.0, center=(0.0, 0.0)):
    """The flat board the tissue lies on: a box of `size` (x, y) whose top face is at z = top."""
    if not (isinstance(size, tuple | list) and len(size) == 2):
        raise ValueError(f"size: expected two positive lengths, got {size!r}")
    sx, sy = (_positive(s, "size") for s in size)
    thickness = _positive(thickness, "thickness")
    if not (isinstance(top, int | float) and math.isfinite(top)):
        raise ValueError(f"top: expected a finite number, got {top!r}")
    if not (isinstance(center, tuple | list) and len(center) == 2):
        raise ValueError(f"center: expected two numbers, got {center!r}")
    cx, cy = (float(c) for c in center)
    return box((cx - sx / 2, cy - sy / 2, top - thickness), (cx + sx / 2, cy + sy / 2, top))


def _frame(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    if length <= 1e-9:
        raise ValueError("p0, p1: expected two distinct points")
    w = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(w, helper)
    e1 /= np.linalg.norm(e1)
    return w, e1, np.cross(w, e1), length


def _rings_to_mesh(
    rings: list[np.ndarray], start: np.ndarray | None, end: np.ndarray | None
) -> TriangleMesh:
    """Stitch equal-size vertex rings (ordered along the axis, counter-clockwise about it) into
    a tube, closed by a fan to the `start` and `end` points where given."""
    k = rings[0].shape[0]
    verts = list(rings)
    faces = []
    j = np.arange(k)
    jn = (j + 1) % k
    for r in range(len(rings) - 1):
        a, b = r * k + j, (r + 1) * k + j
        an, bn = r * k + jn, (r + 1) * k + jn
        faces += [np.stack((a, an, bn), 1), np.stack((a, bn, b), 1)]
    n = len(rings) * k
    if start is not None:
        verts.append(start[None])
        faces.append(np.stack((np.full(k, n), jn, j), 1))
        n += 1
    if end is not None:
        last = (len(rings) - 1) * k
        verts.append(end[None])
        faces.append(np.stack((np.full(k, n), last + j, last + jn), 1))
    return TriangleMesh(np.concatenate(verts), np.concatenate(faces))


def cylinder(p0, p1, radius: float, segments: int = 16, caps: bool = True) -> TriangleMesh:
    """A closed (or, without caps, open) circular cylinder of `radius` from `p0` to `p1`.

    The polygon of `segments` sides is inscribed in the circle.
    """
    a, b = _vec3(p0, "p0"), _vec3(p1, "p1")
    radius = _positive(radius, "radius")
    segments = _count(segments, "segments", 3)
    _, e1, e2, _ = _frame(a, b)
    ang = 2 * np.pi * np.arange(segments) / segments
    circle = radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    return _rings_to_mesh([a + circle, b + circle], a if caps else None, b if caps else None)


def capsule(p0, p1, radius: float, segments: int = 16, rings: int = 4) -> TriangleMesh:
    """A closed capsule: a cylinder of `radius` from `p0` to `p1` with hemispherical ends.

    Each hemisphere has `rings` latitude rings besides its pole; the polygon is inscribed.
    """
    a, b = _vec3(p0, "p0"), _vec3(p1, "p1")
    radius = _positive(radius, "radius")
    segments = _count(segments, "segments", 3)
    rings = _count(rings, "rings", 1)
    w, e1, e2, _ = _frame(a, b)
    ang = 2 * np.pi * np.arange(segments) / segments
    circle = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    lat = (np.pi / 2) * np.arange(1, rings + 1) / rings  # from near the pole to the equator
    ring_list = [a + radius * (np.sin(t) * circle - np.cos(t) * w) for t in lat]
    ring_list += [b + radius * (np.sin(t) * circle + np.cos(t) * w) for t in lat[::-1]]
    return _rings_to_mesh(ring_list, a - radius * w, b + radius * w)


def instrument_mesh(
    shaft_start,
    wrist,
    jaw_tips: Sequence = (),
    shaft_radius: float = SHAFT_RADIUS,
    jaw_radius: float = JAW_RADIUS,
    segments: int = 12,
) -> TriangleMesh:
    """The visible part of a PSM instrument: a shaft cylinder from `shaft_start` (e.g. where it
    enters the camera's view, or the RCM) to `wrist`, and one capsule from the wrist to each
    point of `jaw_tips` (the two jaw tips; none for a shaft alone). Vertex count depends only
    on the number of jaw tips, so moving the tool only refits the ray-cast mesh."""
    parts = [cylinder(shaft_start, wrist, shaft_radius, segments)]
    tips = [_vec3(t, "jaw_tips") for t in jaw_tips]
    parts += [capsule(wrist, t, jaw_radius, segments, rings=2) for t in tips]
    return merge(parts)
