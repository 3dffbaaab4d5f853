"""Geometric queries the environments need on a tissue: surface graph, dissection line, strain.

All functions take a `TetMesh` and NumPy arrays and return NumPy arrays; none of them simulate.
"""

from __future__ import annotations

import numpy as np

from dissect_env.tissue.mesh import TetMesh


def surface_edges(mesh: TetMesh) -> np.ndarray:
    """(E, 2) int32 distinct edges of the boundary triangles, smaller index first."""
    f = mesh.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0).astype(np.int32)


def _mask(values, num: int, name: str) -> np.ndarray:
    m = np.asarray(values)
    if m.shape != (num,) or m.dtype != bool:
        raise ValueError(f"{name}: expected a ({num},) bool mask, got {m.shape} {m.dtype}")
    return m


def touching(edges: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) bool: nodes of `a` that share an edge with a node of `b` (both (N,) bool)."""
    out = np.zeros(a.shape[0], dtype=bool)
    i, j = edges[:, 0], edges[:, 1]
    out[i[a[i] & b[j]]] = True
    out[j[a[j] & b[i]]] = True
    return out


def rim_nodes(mesh: TetMesh, underside: np.ndarray, edges: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: underside nodes with a surface neighbour off the underside (its outline)."""
    under = _mask(underside, mesh.num_nodes, "underside")
    e = surface_edges(mesh) if edges is None else edges
    return touching(e, under, mesh.surface_mask() & ~under)


def dissection_line(
    mesh: TetMesh, attached: np.ndarray, underside: np.ndarray, edges: np.ndarray | None = None
) -> np.ndarray:
    """(N,) bool: attached nodes with a free underside neighbour, where the flap leaves the
    anatomy (the border of the attached region inside the contact surface; attached nodes whose
    only free neighbours are on the flap's side wall are not on it)."""
    att = _mask(attached, mesh.num_nodes, "attached")
    under = _mask(underside, mesh.num_nodes, "underside")
    e = surface_edges(mesh) if edges is None else edges
    return touching(e, att, under & ~att)


def connected_component(edges: np.ndarray, mask: np.ndarray, seed: int) -> np.ndarray:
    """(N,) bool: the nodes of `mask` connected to node `seed` through edges inside `mask`."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    n = mask.shape[0]
    keep = edges[mask[edges[:, 0]] & mask[edges[:, 1]]]
    graph = sp.coo_matrix((np.ones(len(keep)), (keep[:, 0], keep[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return mask & (label == label[seed])


def farthest_point_sampling(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """(count,) int64 indices into `points` (P, 3), each the farthest from those chosen before.

    Deterministic given `start`; with count > P the indices repeat cyclically so that the
    result always has `count` entries (a fixed-size observation).
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] == 0:
        raise ValueError(f"points: expected a non-empty (P, 3) array, got {p.shape}")
    if count < 1:
        raise ValueError(f"count: expected at least 1, got {count}")
    n = p.shape[0]
    chosen = np.empty(min(count, n), dtype=np.int64)
    dist = np.full(n, np.inf)
    idx = int(start)
    for k in range(chosen.size):
        chosen[k] = idx
        dist = np.minimum(dist, np.linalg.norm(p - p[idx], axis=1))
        idx = int(np.argmax(dist))
    if count > n:
        chosen = np.resize(chosen, count)
    return chosen


def closest_points_on_triangles(a: np.ndarray, b: np.ndarray, c: np.ndarray, p: np.ndarray):
    """(T, 3) closest point to p[t] on triangle (a[t], b[t], c[t]); float64 (T, 3) arrays.

    Ericson, Real-Time Collision Detection, 5.1.5: by the Voronoi region of p.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        closest = a + v[:, None] * ab + w[:, None] * ac
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    edge_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    closest = np.where(edge_bc[:, None], b + t_bc[:, None] * (c - b), closest)
    edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    closest = np.where(edge_ac[:, None], a + t_ac[:, None] * ac, closest)
    edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    closest = np.where(edge_ab[:, None], a + t_ab[:, None] * ab, closest)
    closest = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, closest)
    closest = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, closest)
    return np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, closest)


def point_surface_distance(mesh: TetMesh, positions: np.ndarray, point: np.ndarray) -> float:
    """Distance (m) from `point` (3,) to the boundary triangles of `mesh` at `positions`."""
    tri = np.asarray(positions, dtype=np.float64)[mesh.faces]
    p = np.broadcast_to(np.asarray(point, dtype=np.float64), tri[:, 0].shape)
    closest = closest_points_on_triangles(tri[:, 0], tri[:, 1], tri[:, 2], p)
    return float(np.linalg.norm(closest - p, axis=1).min())


class GreenStrain:
    """Largest principal Green-Lagrange strain of a fixed set of tets, for any deformed state.

    E = (F^T F - I) / 2 with F = Ds Dm^-1 of each linear tet; its largest eigenvalue is the
    strain along the most stretched direction (0 at rest, 0.5 for a 41 % stretch, 1.5 for 100 %).
    """

    def __init__(self, mesh: TetMesh, tets: np.ndarray):
        self.tets = np.asarray(tets, dtype=np.int64)
        x = mesh.nodes.astype(np.float64)[self.tets]
        dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
        self._dm_inv = np.linalg.inv(dm) if len(self.tets) else np.zeros((0, 3, 3))

    def __len__(self) -> int:
        return int(self.tets.shape[0])

    def max_principal(self, positions: np.ndarray) -> np.ndarray:
        """(T,) float64 largest principal Green strain of each tet at node `positions`."""
        if not len(self.tets):
            return np.zeros(0)
        x = np.asarray(positions, dtype=np.float64)[self.tets]
        ds = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
        f = ds @ self._dm_inv
        c = np.einsum("tji,tjk->tik", f, f)
        return 0.5 * (np.linalg.eigvalsh(c)[:, -1] - 1.0)

    def max(self, positions: np.ndarray) -> float:
        """Largest principal Green strain over the tets (0 for an empty set)."""
        s = self.max_principal(positions)
        return float(s.max()) if s.size else 0.0


class NodeGroups:
    """Fixed groups of nodes, each reduced with "any" over a per-node bool array.

    Used for the exposure: group i holds dissection-line node i and the free underside nodes
    within a radius of it (rest positions).
    """

    def __init__(self, groups: list[np.ndarray]):
        sizes = np.array([len(g) for g in groups], dtype=np.int64)
        if (sizes == 0).any():
            raise ValueError("groups: every group needs at least one node")
        self.nodes = np.concatenate(groups).astype(np.int64) if groups else np.zeros(0, np.int64)
        self.starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.count = len(groups)

    def any(self, flags: np.ndarray) -> np.ndarray:
        """(G,) bool: for each group, whether any of its nodes is flagged."""
        if self.count == 0:
            return np.zeros(0, dtype=bool)
        return np.add.reduceat(flags[self.nodes].astype(np.int64), self.starts) > 0


def exposure_groups(
    mesh: TetMesh, line: np.ndarray, free_underside: np.ndarray, radius: float
) -> NodeGroups:
    """One group per dissection-line node: the node and the free underside nodes within
    `radius` of it at rest (the opening a camera looks into when the flap is lifted there)."""
    x = mesh.nodes.astype(np.float64)
    ln = np.flatnonzero(line)
    free = np.flatnonzero(free_underside)
    groups = []
    for i in ln:
        near = free[np.linalg.norm(x[free] - x[i], axis=1) <= radius] if free.size else free
        groups.append(np.concatenate([[i], near]))
    return NodeGroups(groups)
