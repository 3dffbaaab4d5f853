"""Non-rigid registration of the rest surface to a depth camera's point cloud (paper IV-B).

    from dissect_env.sensing.registration import RegistrationConfig, register_surface
    reg = register_surface(mesh.nodes, mesh.faces, cloud)      # cloud in the mesh's frame
    reg.displacement[reg.matched]                               # estimated node displacements

The paper recovers the displacement of the visible phantom surface by a dense correspondence
between the undeformed surface and the acquired cloud (ZoomOut functional maps). This module is
the "estimated correspondence" counterpart: it deforms the rest surface mesh onto the cloud and
reads the displacement of the nodes that end on it.

Method: as-rigid-as-possible (ARAP) non-rigid ICP with annealed stiffness. The unknowns are the
deformed positions x of the surface nodes; the energy is

    E(x, R) = lambda * sum_(i, j) ||(x_i - x_j) - R_i (X_i - X_j)||^2 + sum_i W_i ||x_i - c_i||^2

over the directed surface edges (i, j) (X the rest positions, R_i a rotation per node, uniform
edge weights) plus a data term whose targets c_i and weights W_i are rebuilt each iteration from
two sets of closest points:

- mesh -> cloud: each candidate node's nearest cloud point q, with the node pulled onto the
  tangent plane of the cloud at q (a PCA normal over `normal_neighbors` points), which removes
  the sampling and most of the noise of the cloud from the target;
- cloud -> mesh: each cloud point pulls its nearest compatible candidate node along that node's
  normal (the mean over the points it collects); this reaches parts of the cloud that are far
  from the current surface (a lifted flap) which the nearest-point search alone would never
  assign, and, acting along the node normal only, adds no tangential bias at the cloud's edge.

A pair counts only when the node's outward normal and the cloud normal (oriented to the
viewpoint) agree within `normal_cos` (so the hidden bottom of a thin flap never matches its top
cloud), and is weighted by a Geman-McClure kernel of its distance whose scale shrinks
geometrically from `initial_scale` to `max_distance` across the stiffness stages, which rejects
far-off points (a tool, the board) without a hard threshold. Each iteration alternates the local
step (best rotation per node: SVD of its one-ring) and the global step, one sparse SPD solve
(2 lambda L + diag W) x = lambda b + W c of size n (nodes) with three right-hand sides (SuperLU).
The stiffness lambda decreases in stages (`stiffness`): first nearly rigid motions, then finer
bending.

Why ARAP rather than the per-vertex affine transforms of Amberg et al. (optimal-step non-rigid
ICP, 2007): silicone and tissue deform near-isometrically (bending, little stretch), which is
also the prior the paper relies on for ZoomOut. An affine stiffness term leaves a uniform stretch
or shear free, whereas ARAP penalises any change of edge length, and isometry is the only prior
that tells where a node slides along the surface, something the cloud alone cannot tell. ARAP
also solves an n x n system (Amberg: 4n x 4n), which keeps a 1-3k node surface well under a
second on one core. Embedded deformation would be faster still but needs a node graph whose
spacing sets the recoverable detail.

What can be recovered: the cloud fixes the deformed surface's shape (its normal component),
not where material points lie along it. Tangential sliding on a flat part is not observable;
there the estimate is what the stiffness term prefers (the smoothest near-isometric field
consistent with the observed shape and outline). `matched` therefore only says that a node ends
within `max_distance` of the cloud with a compatible normal; nodes of hidden parts (the bottom,
parts behind the lifted flap, outside the view) are not matched and get zero displacement.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from dissect_env.tissue.mesh import vertex_normals

__all__ = ["Registration", "RegistrationConfig", "register_surface"]


def _positive(value, name: str, allow_zero: bool = False) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        kind = "a non-negative" if allow_zero else "a positive"
        raise ValueError(f"{name}: expected {kind} finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class RegistrationConfig:
    """Settings of `register_surface` (module docstring). Lengths in metres.

    Attributes:
        stiffness: ARAP weight lambda of each stage, relative to a data weight of 1 per node,
            non-increasing (annealed: stiff first, then finer detail).
        iterations: most local/global iterations per stage.
        tolerance: a stage ends early when no node moved more than this in an iteration.
        max_distance: a candidate node is `matched` when its final position is within this
            distance of the cloud (nearest point), default 3 mm; also the robust scale of the
            last stage.
        initial_scale: robust (Geman-McClure) distance scale of the first stage; the scale
            shrinks geometrically to `max_distance` at the last. Must cover the largest
            displacement expected from the initial guess (default 80 mm).
        normal_cos: a node and a cloud point pair only when cos(node normal, cloud normal)
            exceeds this (default cos 60 deg); `matched` nodes pass it at the end too.
        cloud_weight: weight of the cloud -> mesh term relative to the mesh -> cloud one.
        voxel_size: the cloud is averaged on a voxel grid of this size first (0: not at all).
        normal_neighbors: cloud points in each PCA normal fit.
        anderson: Anderson acceleration depth (past iterates used; 0: plain iteration).
            Closest-point iterations converge slowly along the surface; depth 5 cut the
            iterations to a fixed tolerance about threefold in our tests.
        max_scale: 1 keeps the local transforms rotations (ARAP); above 1 each node's
            transform may also scale uniformly within [1 / max_scale, max_scale]
            ("as-similar-as-possible"), which tolerates stretch (a lifted flap stretches) at
            the price of a weaker tangential prior.
        viewpoint: (3,) where the cloud was seen from (the camera centre in the cloud's frame);
            cloud normals are oriented towards it. None: towards +z (a camera above the board).
    """

    stiffness: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0)
    iterations: int = 10
    tolerance: float = 2e-5
    max_distance: float = 0.003
    initial_scale: float = 0.08
    normal_cos: float = 0.5
    cloud_weight: float = 1.0
    voxel_size: float = 0.0025
    normal_neighbors: int = 12
    anderson: int = 5
    max_scale: float = 1.0
    viewpoint: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        s = self.stiffness
        if not isinstance(s, tuple | list) or len(s) == 0:
            raise ValueError(f"stiffness: expected a non-empty tuple of numbers, got {s!r}")
        values = tuple(_positive(v, "stiffness") for v in s)
        if any(b > a for a, b in itertools.pairwise(values)):
            raise ValueError(f"stiffness: expected non-increasing values, got {s!r}")
        object.__setattr__(self, "stiffness", values)
        if not (isinstance(self.iterations, int | np.integer) and self.iterations >= 1):
            raise ValueError(f"iterations: expected an integer >= 1, got {self.iterations!r}")
        _positive(self.tolerance, "tolerance")
        _positive(self.max_distance, "max_distance")
        _positive(self.initial_scale, "initial_scale")
        if self.initial_scale < self.max_distance:
            raise ValueError(
                f"initial_scale: expected >= max_distance ({self.max_distance}), "
                f"got {self.initial_scale}"
            )
        c = self.normal_cos
        if not (isinstance(c, int | float) and not isinstance(c, bool) and -1.0 <= c < 1.0):
            raise ValueError(f"normal_cos: expected a number in [-1, 1), got {c!r}")
        _positive(self.cloud_weight, "cloud_weight", allow_zero=True)
        if _positive(self.max_scale, "max_scale") < 1.0:
            raise ValueError(f"max_scale: expected a number >= 1, got {self.max_scale!r}")
        _positive(self.voxel_size, "voxel_size", allow_zero=True)
        k = self.normal_neighbors
        if not (isinstance(k, int | np.integer) and k >= 3):
            raise ValueError(f"normal_neighbors: expected an integer >= 3, got {k!r}")
        a = self.anderson
        if not (isinstance(a, int | np.integer) and not isinstance(a, bool) and a >= 0):
            raise ValueError(f"anderson: expected an integer >= 0, got {a!r}")
        if self.viewpoint is not None:
            v = np.asarray(self.viewpoint, dtype=np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"viewpoint: expected None or a finite (3,), got {v!r}")
            object.__setattr__(self, "viewpoint", tuple(float(a) for a in v))


@dataclass(frozen=True)
class Registration:
    """Result of `register_surface`.

    Attributes:
        displacement: (N, 3) float32, estimated deformed minus rest position; zero where not
            matched.
        matched: (N,) bool, candidate nodes whose deformed position ends within
            `config.max_distance` of the cloud with a compatible normal.
        residual: median distance (m) of the matched deformed nodes to the cloud surface (the
            local plane at the nearest point); 0 when nothing matched.
        iterations: local/global iterations done over all stages.
    """

    displacement: np.ndarray
    matched: np.ndarray
    residual: float
    iterations: int


# ------------------------------------------------------------------------------- input checks
def _points(a, name: str, rows: int | None = None) -> np.ndarray:
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected an array of numbers ({err})") from None
    want = f"({rows}, 3)" if rows is not None else "(P, 3)"
    if x.ndim != 2 or x.shape[1] != 3 or (rows is not None and x.shape[0] != rows):
        raise ValueError(f"{name}: expected shape {want}, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return x


def _check_faces(faces, num_nodes: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise ValueError(f"faces: expected shape (F>=1, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected integer node indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= num_nodes:
        raise ValueError(f"faces: indices must lie in [0, {num_nodes}), got [{f.min()}, {f.max()}]")
    if ((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])).any():
        raise ValueError("faces: some triangle repeats a node index")
    return f.astype(np.int64)


# ------------------------------------------------------------------------------ cloud helpers
def _voxel_average(cloud: np.ndarray, size: float) -> np.ndarray:
    if size <= 0:
        return cloud
    key = np.floor((cloud - cloud.min(axis=0)) / size).astype(np.int64)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    out = np.empty((counts.size, 3))
    for a in range(3):
        out[:, a] = np.bincount(inverse, weights=cloud[:, a], minlength=counts.size)
    return out / counts[:, None]


def _cloud_normals(cloud: np.ndarray, tree: cKDTree, k: int, viewpoint) -> np.ndarray:
    """(P, 3) unit PCA normals over the k nearest points, oriented to the viewpoint."""
    k = min(k, cloud.shape[0])
    _, idx = tree.query(cloud, k=k)
    nb = cloud[idx.reshape(cloud.shape[0], k)]
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", nb, nb)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    toward = np.array([0.0, 0.0, 1.0]) if viewpoint is None else np.asarray(viewpoint) - cloud
    sign = np.where(np.einsum("pi,pi->p", n, np.broadcast_to(toward, n.shape)) < 0, -1.0, 1.0)
    return n * sign[:, None]


# ------------------------------------------------------------------------------- mesh helpers
def _rotations(x, rest_edges, i, j, n: int, max_scale: float = 1.0):
    """ARAP local step: per node, the rotation best mapping its rest one-ring onto the current."""
    cur = x[i] - x[j]
    s = np.zeros((n, 3, 3))
    np.add.at(s, i, rest_edges[:, :, None] * cur[:, None, :])  # sum_j e_ij (x_i - x_j)^T
    u, _, vt = np.linalg.svd(s)
    r = np.einsum("nji,nkj->nik", vt, u)  # V U^T
    flip = np.linalg.det(r) < 0
    if flip.any():
        u[flip, :, 2] *= -1.0
        r[flip] = np.einsum("nji,nkj->nik", vt[flip], u[flip])
    if max_scale > 1.0:
        # Similarity: the best uniform scale of the rotated one-ring, kept within bounds.
        num = np.einsum("nij,nij->n", r, np.transpose(s, (0, 2, 1)))
        den = np.bincount(i, weights=(rest_edges**2).sum(axis=1), minlength=n)
        scale = np.clip(num / np.maximum(den, 1e-30), 1.0 / max_scale, max_scale)
        r = r * scale[:, None, None]
    return r


def _stars(faces: np.ndarray, face_ids: np.ndarray, n: int):
    """Nodes used by faces[face_ids] and, per such node, its faces (padded with -1)."""
    if face_ids.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 1), dtype=np.int64)
    node = faces[face_ids].ravel()
    fid = np.repeat(face_ids, 3)
    order = np.argsort(node, kind="stable")
    node, fid = node[order], fid[order]
    nodes, start, counts = np.unique(node, return_index=True, return_counts=True)
    slot = np.arange(node.size) - np.repeat(start, counts)
    table = np.full((nodes.size, int(counts.max())), -1, dtype=np.int64)
    table[np.repeat(np.arange(nodes.size), counts), slot] = fid
    return nodes, table


def _geman_mcclure(d: np.ndarray, scale: float) -> np.ndarray:
    return 1.0 / (1.0 + (d / scale) ** 2) ** 2


# ------------------------------------------------------------------------------- registration
def register_surface(
    rest_nodes,
    faces,
    cloud,
    candidates=None,
    config: RegistrationConfig = RegistrationConfig(),
    init_displacement=None,
) -> Registration:
    """Register the rest surface to `cloud` and estimate per-node displacements.

    Args:
        rest_nodes: (N, 3) rest positions (m); all mesh nodes, interior ones allowed: only the
            nodes used by `faces` take part.
        faces: (F, 3) int boundary triangles, outward orientation (`TetMesh.faces`).
        cloud: (P, 3) point cloud in the same frame (e.g. `depth_to_point_cloud` of the tissue
            pixels, with frame = the board pose).
        candidates: (N,) bool, nodes that may be matched (default: all surface nodes). The
            others still deform with the surface but never pull on the cloud.
        config: a `RegistrationConfig`.
        init_displacement: (N, 3) starting guess (e.g. the previous frame's result).

    Returns:
        A `Registration` (see there). Never contains NaN.
    """
    if not isinstance(config, RegistrationConfig):
        raise ValueError(f"config: expected a RegistrationConfig, got {type(config).__name__}")
    rest = _points(rest_nodes, "rest_nodes")
    num = rest.shape[0]
    if num < 3:
        raise ValueError(f"rest_nodes: expected at least 3 nodes, got {num}")
    f_all = _check_faces(faces, num)
    pts = _points(cloud, "cloud")
    if pts.shape[0] < 3:
        raise ValueError(f"cloud: expected at least 3 points, got {pts.shape[0]}")
    surf = np.unique(f_all)
    if candidates is None:
        cand_all = np.zeros(num, dtype=bool)
        cand_all[surf] = True
    else:
        cand_all = np.asarray(candidates)
        if cand_all.shape != (num,) or cand_all.dtype != bool:
            raise ValueError(
                f"candidates: expected a ({num},) bool array, got {cand_all.shape} {cand_all.dtype}"
            )
    init = (
        None if init_displacement is None else _points(init_displacement, "init_displacement", num)
    )

    # Local indexing over the surface nodes.
    n = surf.size
    local = np.full(num, -1, dtype=np.int64)
    local[surf] = np.arange(n)
    fl = local[f_all]
    und = np.sort(fl[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    und = np.unique(und, axis=0)
    i = np.concatenate([und[:, 0], und[:, 1]])  # directed edges, both ways
    j = np.concatenate([und[:, 1], und[:, 0]])
    x_rest = rest[surf]
    e_rest = x_rest[i] - x_rest[j]
    lap = sp.coo_matrix((np.ones(i.size), (i, j)), shape=(n, n)).tocsr()
    lap = sp.diags(np.asarray(lap.sum(axis=1)).ravel()) - lap  # uniform-weight graph Laplacian
    lap = lap.tocsc()
    cand = cand_all[surf]
    cand_idx = np.flatnonzero(cand)

    # Cloud: voxel average, tree, normals.
    q = _voxel_average(pts, config.voxel_size)
    if q.shape[0] < 3:
        q = pts
    qtree = cKDTree(q)
    qn = _cloud_normals(q, qtree, config.normal_neighbors, config.viewpoint)

    # Faces the cloud may pull on (all three nodes candidates) and each node's star of them.
    cf = np.flatnonzero(cand[fl].all(axis=1))
    star = _stars(fl, cf, n)

    x = x_rest.copy() if init is None else x_rest + init[surf]
    stages = config.stiffness
    scales = (
        np.geomspace(config.initial_scale, config.max_distance, len(stages))
        if len(stages) > 1
        else np.array([config.max_distance])
    )
    total = 0
    for lam, scale in zip(stages, scales, strict=True):
        accel = _Anderson(config.anderson)
        for _ in range(config.iterations):
            total += 1
            g = _iterate(x, lam, scale, fl, cand_idx, star, q, qtree, qn, e_rest, i, j, lap, config)
            if g is None:  # cannot happen for an SPD system; keep the last finite iterate
                break
            step = float(np.abs(g - x).max())
            x = accel.next(x, g)
            if step < config.tolerance:
                break

    # Matching decision at the final positions.
    normals = vertex_normals(x, fl)
    dist, nearest = qtree.query(x, k=1)
    compatible = np.einsum("ij,ij->i", normals, qn[nearest]) > config.normal_cos
    ok = cand & (dist <= config.max_distance) & compatible
    plane = np.abs(np.einsum("ij,ij->i", x - q[nearest], qn[nearest]))
    matched = np.zeros(num, dtype=bool)
    matched[surf[ok]] = True
    disp = np.zeros((num, 3), dtype=np.float32)
    disp[surf[ok]] = (x[ok] - x_rest[ok]).astype(np.float32)
    residual = float(np.median(plane[ok])) if ok.any() else 0.0
    return Registration(displacement=disp, matched=matched, residual=residual, iterations=total)


def _iterate(x, lam, scale, fl, cand_idx, star, q, qtree, qn, e_rest, i, j, lap, config):
    """One local/global step from x: new correspondences, rotations and the linear solve."""
    n = x.shape[0]
    normals = vertex_normals(x, fl)
    w, c = _mesh_to_cloud(x, normals, cand_idx, q, qtree, qn, scale, config.normal_cos)
    btb, btq = _cloud_to_mesh(x, fl, star, q, qn, scale, config.normal_cos, config.cloud_weight, n)
    rot = _rotations(x, e_rest, i, j, n, config.max_scale)
    b = np.zeros((n, 3))
    np.add.at(b, i, np.einsum("eab,eb->ea", rot[i] + rot[j], e_rest))
    # A tiny pull to the current iterate keeps the system definite without any data.
    tiny = 1e-6 * lam
    a = (2.0 * lam) * lap + sp.diags(w + tiny)
    rhs = lam * b + w[:, None] * c + tiny * x
    if btb is not None:
        a = a + btb
        rhs = rhs + btq
    solver = splu(sp.csc_matrix(a))
    x_new = np.column_stack([solver.solve(rhs[:, k]) for k in range(3)])
    return x_new if np.isfinite(x_new).all() else None


class _Anderson:
    """Anderson acceleration (type II, `m` last iterates) of the fixed-point map x -> g(x),
    restarted when the fixed-point residual grows (Walker and Ni 2011; for ICP, Pavlov et al.
    2018). m = 0 is the plain iteration."""

    def __init__(self, m: int) -> None:
        self.m = m
        self.dg: list[np.ndarray] = []
        self.df: list[np.ndarray] = []
        self.prev: tuple[np.ndarray, np.ndarray] | None = None

    def next(self, x: np.ndarray, g: np.ndarray) -> np.ndarray:
        if self.m == 0:
            return g
        gv, fv = g.ravel(), (g - x).ravel()
        if self.prev is not None:
            pg, pf = self.prev
            if np.linalg.norm(fv) > np.linalg.norm(pf):
                self.dg, self.df = [], []  # safeguard: restart
            else:
                self.dg.append(gv - pg)
                self.df.append(fv - pf)
                if len(self.dg) > self.m:
                    self.dg.pop(0)
                    self.df.pop(0)
        self.prev = (gv, fv)
        if not self.df:
            return g
        big_f = np.stack(self.df, axis=1)
        gamma, *_ = np.linalg.lstsq(big_f, fv, rcond=None)
        out = gv - np.stack(self.dg, axis=1) @ gamma
        return out.reshape(g.shape) if np.isfinite(out).all() else g


def _mesh_to_cloud(x, normals, cand_idx, q, qtree, qn, scale, normal_cos):
    """Diagonal data term: weights W (n,) and targets c (n, 3) of the candidate nodes, each
    pulled onto the tangent plane of its nearest cloud point."""
    n = x.shape[0]
    w = np.zeros(n)
    c = x.copy()
    if cand_idx.size == 0:
        return w, c
    xc = x[cand_idx]
    dist, near = qtree.query(xc, k=1)
    qnn = qn[near]
    ok = np.einsum("ij,ij->i", normals[cand_idx], qnn) > normal_cos
    c[cand_idx] = xc - np.einsum("ij,ij->i", xc - q[near], qnn)[:, None] * qnn
    w[cand_idx] = np.where(ok, _geman_mcclure(dist, scale), 0.0)
    return w, c


def _cloud_to_mesh(x, faces, star, q, qn, scale, normal_cos, weight, n):
    """Coupled data term: each cloud point pulls the closest point of the nearest compatible
    face around its nearest node (barycentric weights B). Returns (B^T W B, B^T W q)."""
    if faces.shape[0] == 0 or weight == 0:
        return None, None
    star_nodes, star_faces = star
    tree = cKDTree(x[star_nodes])
    _, v = tree.query(q, k=1)
    fids = star_faces[v]  # (P, D), -1 padded
    valid = fids >= 0
    f = faces[np.where(valid, fids, 0)]  # (P, D, 3)
    a, b, cc = x[f[..., 0]], x[f[..., 1]], x[f[..., 2]]
    e1, e2 = b - a, cc - a
    fn = np.cross(e1, e2)
    area2 = np.linalg.norm(fn, axis=-1)
    fn = fn / np.maximum(area2, 1e-30)[..., None]
    rel = q[:, None, :] - a
    # Barycentrics of the projection on the face plane, clamped onto the triangle.
    d11, d12, d22 = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    r1, r2 = (rel * e1).sum(-1), (rel * e2).sum(-1)
    det = np.maximum(d11 * d22 - d12 * d12, 1e-30)
    beta1 = np.clip((d22 * r1 - d12 * r2) / det, 0.0, 1.0)
    beta2 = np.clip((d11 * r2 - d12 * r1) / det, 0.0, 1.0)
    over = beta1 + beta2 > 1.0
    s = np.where(over, beta1 + beta2, 1.0)
    beta1, beta2 = beta1 / s, beta2 / s
    beta0 = 1.0 - beta1 - beta2
    closest = a + beta1[..., None] * e1 + beta2[..., None] * e2
    dist = np.linalg.norm(closest - q[:, None, :], axis=-1)
    ok = valid & (np.einsum("pdi,pi->pd", fn, qn) > normal_cos) & (area2 > 0)
    dist = np.where(ok, dist, np.inf)
    best = np.argmin(dist, axis=1)
    rows = np.arange(q.shape[0])
    d = dist[rows, best]
    has = np.isfinite(d)
    if not has.any():
        return None, None
    rows, best, d = rows[has], best[has], d[has]
    fb = f[rows, best]  # (M, 3)
    beta = np.stack([beta0[rows, best], beta1[rows, best], beta2[rows, best]], axis=1)
    wp = _geman_mcclure(d, scale)
    # Scale so that a node covered by the cloud gets a weight of about `weight` in total,
    # whatever the cloud density.
    touched = np.unique(fb).size
    wp *= weight * touched / (3.0 * rows.size) * 3.0
    m = rows.size
    bmat = sp.csr_matrix((beta.ravel(), (np.repeat(np.arange(m), 3), fb.ravel())), shape=(m, n))
    bw = bmat.T.multiply(wp[None, :]).tocsr()
    return (bw @ bmat), bw @ q[rows]
