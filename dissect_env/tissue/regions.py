"""Surface regions grown with the paper's metric, Eq. (1): attachments and visible parts.

    D_Q = w_d * d_PQ + w_n * n_PQ + w_p * p_Q

d_PQ is the geodesic distance on the surface from a random centre node P (heat method, via
potpourri3d), divided by its maximum so that it lies in [0, 1]; n_PQ is the angle between the
normals at P and Q divided by pi (also in [0, 1]); p_Q is Perlin noise in about [-1, 1]. The
surface nodes of lowest D are taken until the target fraction is reached. The weights are drawn
per sample within documented bounds; attachments draw w_n higher so that a region tends to stay
on one side of the flap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dissect_env.rng import as_generator
from dissect_env.tissue.mesh import TetMesh
from dissect_env.tissue.noise import PerlinNoise

Range = tuple[float, float]


@dataclass(frozen=True)
class RegionWeights:
    """The three weights of Eq. (1)."""

    w_d: float
    w_n: float
    w_p: float

    def __post_init__(self) -> None:
        for name in ("w_d", "w_n", "w_p"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"weights.{name}: expected a finite value >= 0, got {v}")
        if self.w_d + self.w_n + self.w_p <= 0:
            raise ValueError("weights: at least one weight must be positive")


@dataclass(frozen=True)
class RegionBounds:
    """Ranges the weights are drawn from, and the Perlin wavelength in metres."""

    w_d: Range
    w_n: Range
    w_p: Range
    noise_wavelength: float = 0.03

    def sample(self, rng: np.random.Generator) -> RegionWeights:
        return RegionWeights(*(float(rng.uniform(*r)) for r in (self.w_d, self.w_n, self.w_p)))


ATTACHMENT_BOUNDS = RegionBounds(w_d=(0.5, 1.0), w_n=(1.0, 2.0), w_p=(0.0, 0.4))
"""Attachments: the normal term dominates, so a region stays on one side (paper III-A)."""

VISIBLE_BOUNDS = RegionBounds(w_d=(0.5, 1.0), w_n=(0.0, 0.5), w_p=(0.0, 0.4))
"""Visible parts: mostly geodesic, so a view is a patch that may wrap over an edge."""


@dataclass(frozen=True)
class SurfaceGeodesics:
    """Heat-method geodesic distances on a mesh's boundary, factorized once per shape."""

    surface_nodes: np.ndarray
    solver: object

    @classmethod
    def build(cls, mesh: TetMesh, positions: np.ndarray | None = None) -> SurfaceGeodesics:
        import potpourri3d as pp3d

        x = mesh.nodes if positions is None else np.asarray(positions)
        local = -np.ones(mesh.num_nodes, dtype=np.int64)
        local[mesh.surface_nodes] = np.arange(mesh.surface_nodes.size)
        verts = np.asarray(x, dtype=np.float64)[mesh.surface_nodes]
        return cls(mesh.surface_nodes, pp3d.MeshHeatMethodDistanceSolver(verts, local[mesh.faces]))

    def distance(self, node: int) -> np.ndarray:
        """(S,) geodesic distance in metres from global `node` to every surface node."""
        (local,) = np.nonzero(self.surface_nodes == node)
        if local.size != 1:
            raise ValueError(f"node: {node} is not a surface node")
        return np.maximum(self.solver.compute_distance(int(local[0])), 0.0)


def region_metric(
    mesh: TetMesh,
    center: int,
    weights: RegionWeights,
    noise: PerlinNoise,
    positions: np.ndarray | None = None,
    geodesics: SurfaceGeodesics | None = None,
) -> np.ndarray:
    """(S,) value of D_Q over the surface nodes (in `mesh.surface_nodes` order)."""
    x = mesh.nodes if positions is None else np.asarray(positions)
    geo = geodesics if geodesics is not None else SurfaceGeodesics.build(mesh, x)
    d = geo.distance(center)
    d = d / max(float(d.max()), 1e-12)
    normals = mesh.vertex_normals(x)[mesh.surface_nodes]
    n_p = mesh.vertex_normals(x)[center]
    n = np.arccos(np.clip(normals @ n_p, -1.0, 1.0)) / np.pi
    p = noise(np.asarray(x, dtype=np.float64)[mesh.surface_nodes])
    return weights.w_d * d + weights.w_n * n + weights.w_p * p


def sample_region(
    mesh: TetMesh,
    fraction: float,
    rng: int | np.random.Generator,
    weights: RegionWeights | None = None,
    bounds: RegionBounds = ATTACHMENT_BOUNDS,
    positions: np.ndarray | None = None,
    center: int | None = None,
    candidates: np.ndarray | None = None,
    geodesics: SurfaceGeodesics | None = None,
    within: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) bool mask of ``round(fraction * S)`` surface nodes of lowest D (paper Eq. 1).

    Args:
        mesh: the tissue.
        fraction: share of the surface nodes in the region, in (0, 1].
        rng: seed or Generator; draws the centre (if not given), weights (if not given) and
            the Perlin field.
        weights: fixed weights; drawn from `bounds` when None.
        positions: (N, 3) node positions to measure on (e.g. the deformed surface for a view);
            the rest positions when None.
        center: the centre node P (a surface node); drawn uniformly when None.
        candidates: (N,) bool, surface nodes the centre may be drawn from (default: all).
        geodesics: a prebuilt `SurfaceGeodesics` for the same positions (saves a factorization).
        within: (N,) bool, confine the region to these surface nodes (e.g. the lowest surface):
            S counts only them, and the centre is drawn among them unless `candidates` is given.
    """
    if not (isinstance(fraction, (int, float, np.floating)) and 0 < fraction <= 1):
        raise ValueError(f"fraction: expected a number in (0, 1], got {fraction!r}")
    if positions is not None:
        positions = np.asarray(positions)
        if positions.shape != mesh.nodes.shape or not np.isfinite(positions).all():
            raise ValueError(
                f"positions: expected finite {mesh.nodes.shape}, got {positions.shape}"
            )
    rng = as_generator(rng)
    surface = mesh.surface_mask()
    allowed = surface
    if within is not None:
        within = np.asarray(within)
        if within.shape != (mesh.num_nodes,) or within.dtype != bool:
            raise ValueError(f"within: expected ({mesh.num_nodes},) bool, got {within.shape}")
        allowed = surface & within
        if not allowed.any():
            raise ValueError("within: no surface node in the mask")
    if center is None:
        if candidates is None:
            pool = allowed
        else:
            pool = surface & np.asarray(candidates, dtype=bool)
        if not pool.any():
            raise ValueError("candidates: no surface node to draw the centre from")
        center = int(rng.choice(np.flatnonzero(pool)))
    elif not (0 <= center < mesh.num_nodes and surface[center]):
        raise ValueError(f"center: expected a surface node index, got {center}")
    weights = bounds.sample(rng) if weights is None else weights
    noise = PerlinNoise.random(rng, bounds.noise_wavelength)
    metric = region_metric(mesh, center, weights, noise, positions, geodesics)
    nodes = mesh.surface_nodes
    if within is not None:
        keep = allowed[nodes]
        nodes, metric = nodes[keep], metric[keep]
    count = max(1, round(fraction * nodes.size))
    chosen = nodes[np.argsort(metric, kind="stable")[:count]]
    mask = np.zeros(mesh.num_nodes, dtype=bool)
    mask[chosen] = True
    return mask
