"""The tetrahedral mesh value type every layer of the toolkit shares.

A `TetMesh` holds rest node positions (metres), positively oriented linear tetrahedra and the
outward boundary triangles. It is immutable; build one with `TetMesh.from_arrays`, which
orients, validates and extracts the boundary so that downstream code can trust it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from dissect_env.fileio import atomic_savez, atomic_write_text

# Faces of a positively oriented tet (a, b, c, d), each listed so that its normal points out.
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


class MeshError(ValueError):
    """A mesh that cannot be simulated: degenerate, inverted, open or non-manifold."""


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of each tet, positive when (b-a, c-a, d-a) is right-handed."""
    p = np.asarray(nodes, dtype=np.float64)[tets]
    e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    return np.einsum("ij,ij->i", np.cross(e1, e2), e3) / 6.0


def triangle_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) float64 cross products (b - a) x (c - a): twice each triangle's area times its
    unit normal, by the right-hand rule."""
    p = np.asarray(points, dtype=np.float64)[faces]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def unit_rows(v: np.ndarray) -> np.ndarray:
    """Each row of `v` scaled to unit length; zero rows stay zero."""
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) float64 area-weighted unit normals of the triangle mesh (zero off the faces)."""
    n = triangle_normals(points, faces)
    out = np.zeros((len(points), 3))
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    return unit_rows(out)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles that belong to exactly one tet, oriented outward (tets must be positive)."""
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    if counts.max(initial=0) > 2:
        raise MeshError("tets: a triangle is shared by more than two tets (overlapping tets)")
    return faces[counts[inverse.ravel()] == 1].astype(np.int32)


def unique_edges(tets: np.ndarray) -> np.ndarray:
    """All distinct edges (E, 2) of a tet mesh, each with the smaller index first."""
    e = np.sort(tets[:, _TET_EDGES].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0).astype(np.int32)


def _check_closed_manifold(faces: np.ndarray, num_nodes: int) -> None:
    """Every boundary edge must be used by exactly two faces, in opposite directions."""
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    key = directed[:, 0] * num_nodes + directed[:, 1]
    if np.unique(key).size != key.size:
        raise MeshError("surface is not orientable or not manifold (a directed edge repeats)")
    reverse = directed[:, 1] * num_nodes + directed[:, 0]
    if not np.isin(reverse, key).all():
        raise MeshError("surface is open: some boundary edge has only one face")
    # At a manifold vertex the edges opposite it (its link) form one cycle; two tets touching
    # at a single node give that node two cycles. Link edge of corner a of face (a, b, c): b->c.
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    corner = faces.ravel().astype(np.int64)
    start = faces[:, [1, 2, 0]].ravel().astype(np.int64)
    end = faces[:, [2, 0, 1]].ravel().astype(np.int64)
    keys = corner * num_nodes + start
    order = np.argsort(keys)
    succ = order[np.searchsorted(keys, corner * num_nodes + end, sorter=order)]
    n = corner.size
    graph = coo_matrix((np.ones(n), (np.arange(n), succ)), shape=(n, n))
    cycles, _ = connected_components(graph, directed=False)
    if cycles != np.unique(corner).size:
        raise MeshError("surface is not manifold at some node (tets touch at a single node)")


@dataclass(frozen=True, eq=False)
class TetMesh:
    """Linear tetrahedral mesh in metres.

    Attributes:
        nodes: (N, 3) float32 rest positions.
        tets: (M, 4) int32, positively oriented.
        faces: (K, 3) int32 boundary triangles with outward normals.
        surface_nodes: (S,) int32 sorted indices of the nodes on the boundary.
    """

    nodes: np.ndarray
    tets: np.ndarray
    faces: np.ndarray
    surface_nodes: np.ndarray

    @classmethod
    def from_arrays(cls, nodes: np.ndarray, tets: np.ndarray, rel_tol: float = 1e-6) -> TetMesh:
        """Validate, orient and build the boundary of a tet mesh.

        Negatively oriented tets are flipped; tets whose volume is below
        ``rel_tol * mean_edge**3`` are degenerate and rejected, as are NaN coordinates,
        unreferenced nodes, a boundary that is open or not manifold, and overlapping tets.
        """
        nodes = np.asarray(nodes)
        tets = np.asarray(tets)
        if nodes.ndim != 2 or nodes.shape[1] != 3 or nodes.shape[0] < 4:
            raise MeshError(f"nodes: expected shape (N>=4, 3), got {nodes.shape}")
        if not np.isfinite(nodes).all():
            raise MeshError("nodes: contains NaN or infinite coordinates")
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.shape[0] < 1:
            raise MeshError(f"tets: expected shape (M>=1, 4), got {tets.shape}")
        if not np.issubdtype(tets.dtype, np.integer):
            raise MeshError(f"tets: expected integer indices, got dtype {tets.dtype}")
        if tets.min() < 0 or tets.max() >= nodes.shape[0]:
            raise MeshError(
                f"tets: indices must lie in [0, {nodes.shape[0]}), got [{tets.min()}, {tets.max()}]"
            )
        if np.bincount(tets.ravel(), minlength=nodes.shape[0]).min() == 0:
            raise MeshError("nodes: some nodes belong to no tet")
        nodes = nodes.astype(np.float32)
        tets = tets.astype(np.int32).copy()
        vol = signed_volumes(nodes, tets)
        edges = unique_edges(tets)
        mean_edge = float(np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1).mean())
        bad = np.abs(vol) <= rel_tol * mean_edge**3
        if bad.any():
            raise MeshError(
                f"tets: {int(bad.sum())} degenerate (zero-volume) tets, "
                f"first at index {int(np.argmax(bad))}"
            )
        flip = vol < 0
        tets[flip] = tets[flip][:, [0, 2, 1, 3]]
        faces = boundary_faces(tets)
        _check_closed_manifold(faces, nodes.shape[0])
        mesh = cls(nodes, tets, faces, np.unique(faces).astype(np.int32))
        # Folded or overlapping tets make the tet volumes add up to more than the surface encloses.
        enclosed = mesh.enclosed_volume()
        total = float(np.abs(vol).sum())
        if abs(total - enclosed) > 1e-4 * total:
            raise MeshError(
                f"tets: overlapping or folded tets (tet volume {total:.6g} m^3, "
                f"surface encloses {enclosed:.6g} m^3)"
            )
        for arr in (mesh.nodes, mesh.tets, mesh.faces, mesh.surface_nodes):
            arr.setflags(write=False)
        return mesh

    # ----------------------------------------------------------------- sizes
    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    # ------------------------------------------------------------- geometry
    def volumes(self) -> np.ndarray:
        """(M,) float64 tet volumes in m^3, all positive."""
        return signed_volumes(self.nodes, self.tets)

    def enclosed_volume(self) -> float:
        """Volume enclosed by the boundary surface (divergence theorem), m^3."""
        p = self.nodes.astype(np.float64)[self.faces]
        return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)

    def edges(self) -> np.ndarray:
        """(E, 2) int32 distinct edges."""
        return unique_edges(self.tets)

    def edge_lengths(self) -> np.ndarray:
        """(E,) float64 edge lengths in metres."""
        e = self.edges()
        return np.linalg.norm(self.nodes[e[:, 0]].astype(np.float64) - self.nodes[e[:, 1]], axis=1)

    def face_normals(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(K, 3) unit outward normals of the boundary faces (at rest or at `positions`)."""
        n = triangle_normals(self.nodes if positions is None else positions, self.faces)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def vertex_normals(self, positions: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) area-weighted outward normals; zero for interior nodes."""
        return vertex_normals(self.nodes if positions is None else positions, self.faces)

    def surface_mask(self) -> np.ndarray:
        """(N,) bool, true on boundary nodes."""
        mask = np.zeros(self.num_nodes, dtype=bool)
        mask[self.surface_nodes] = True
        return mask

    def bottom_nodes(self, cos_threshold: float = 0.5) -> np.ndarray:
        """(N,) bool: surface nodes whose outward normal points down (the lowest surface)."""
        return self.vertex_normals()[:, 2] < -cos_threshold

    # ------------------------------------------------------------ conversion
    def to_trimesh(self, positions: np.ndarray | None = None):
        """The boundary as a `trimesh.Trimesh` (all nodes kept, so indices match)."""
        import trimesh

        x = self.nodes if positions is None else np.asarray(positions, dtype=np.float64)
        return trimesh.Trimesh(vertices=x, faces=self.faces, process=False)

    def save(self, path: str | os.PathLike) -> None:
        """Write nodes and tets to a compressed `.npz`, atomically."""
        atomic_savez(path, nodes=self.nodes, tets=self.tets)

    @classmethod
    def load(cls, path: str | os.PathLike) -> TetMesh:
        with np.load(path) as data:
            return cls.from_arrays(data["nodes"], data["tets"])

    def export_vtk(self, path: str | os.PathLike, point_data: dict | None = None) -> None:
        """Write a legacy ASCII VTK unstructured grid that ParaView opens.

        ``point_data`` maps names to (N,) scalars or (N, 3) vectors (e.g. displacement).
        """
        lines = [
            "# vtk DataFile Version 3.0",
            "dissect_env TetMesh",
            "ASCII",
            "DATASET UNSTRUCTURED_GRID",
            f"POINTS {self.num_nodes} float",
        ]
        lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in self.nodes]
        lines.append(f"CELLS {self.num_tets} {5 * self.num_tets}")
        lines += [f"4 {a} {b} {c} {d}" for a, b, c, d in self.tets]
        lines.append(f"CELL_TYPES {self.num_tets}")
        lines += ["10"] * self.num_tets
        if point_data:
            lines.append(f"POINT_DATA {self.num_nodes}")
            for name, values in point_data.items():
                v = np.asarray(values, dtype=np.float64)
                if v.shape == (self.num_nodes,):
                    lines += [f"SCALARS {name} float 1", "LOOKUP_TABLE default"]
                    lines += [f"{a:.9g}" for a in v]
                elif v.shape == (self.num_nodes, 3):
                    lines.append(f"VECTORS {name} float")
                    lines += [f"{a:.9g} {b:.9g} {c:.9g}" for a, b, c in v]
                else:
                    raise ValueError(
                        f"point_data[{name!r}]: expected shape ({self.num_nodes},) "
                        f"or ({self.num_nodes}, 3), got {v.shape}"
                    )
        atomic_write_text(path, "\n".join(lines) + "\n")
