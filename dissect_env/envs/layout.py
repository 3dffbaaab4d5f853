"""How a retraction episode lays out its tissue: which flap, where it is attached, how it lies.

The flap is attached over part of its underside (the side facing -z, which lies on the anatomy),
grown with the paper's region metric (Eq. 1, `ATTACHMENT_BOUNDS`) from a centre on the rim of the
underside, and the flap is turned so that the attached end lies on the far side from the camera:
the camera then looks at the dissection line from the free side, under the flap that the robot
lifts towards it, which is how a surgeon sets up the view of a dissection. Without this layout
a fixed camera would face the attached end of the flap in about half of the episodes, and the
attached tissue itself would hide the line there whatever the robot did.

What depends on a mesh only (its underside, surface edges, underside rim and the heat-method
geodesic factorization) is computed once per mesh object and kept while the mesh lives
(`mesh_geometry`): meshes are immutable, so drawing new attachments on a kept mesh (the vector
env's ``resample_tissue=False``, `dissect_env.envs.tissue_pool`) gives the same regions as
before, only faster.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from dissect_env.envs.geometry import (
    connected_component,
    dissection_line,
    rim_nodes,
    surface_edges,
)
from dissect_env.tissue import (
    ATTACHMENT_BOUNDS,
    TetMesh,
    TissueConfig,
    generate_tissue,
    phantom,
    sample_region,
)
from dissect_env.tissue.regions import SurfaceGeodesics

Range = tuple[float, float]


@dataclass(frozen=True)
class Layout:
    """A tissue placed in the scene with its ground-truth attachments."""

    mesh: TetMesh
    attached: np.ndarray
    underside: np.ndarray
    line: np.ndarray
    source: str


class MeshGeometry:
    """What the layout needs of a mesh that depends on the mesh alone (arrays read-only)."""

    def __init__(self, mesh: TetMesh):
        self.underside = _frozen(mesh.bottom_nodes())
        self.edges = _frozen(surface_edges(mesh))
        self.rim = _frozen(np.flatnonzero(rim_nodes(mesh, self.underside, self.edges)))
        self._mesh = weakref.ref(mesh)
        self._geodesics: SurfaceGeodesics | None = None

    @property
    def geodesics(self) -> SurfaceGeodesics:
        """Heat-method geodesics on the rest surface (factorized at the first call)."""
        if self._geodesics is None:
            self._geodesics = SurfaceGeodesics.build(self._mesh())
        return self._geodesics


_GEOMETRY: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def mesh_geometry(mesh: TetMesh) -> MeshGeometry:
    """The `MeshGeometry` of `mesh`, cached per mesh object (meshes are immutable)."""
    geo = _GEOMETRY.get(mesh)
    if geo is None:
        geo = _GEOMETRY[mesh] = MeshGeometry(mesh)
    return geo


def _rotate_z(nodes: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    x = nodes.astype(np.float64)
    out = x.copy()
    out[:, 0] = c * x[:, 0] - s * x[:, 1]
    out[:, 1] = s * x[:, 0] + c * x[:, 1]
    return out


def place(mesh: TetMesh, direction: np.ndarray, azimuth: float) -> TetMesh:
    """`mesh` turned about z so that its in-plane `direction` points at `azimuth`, and moved so
    that its bounding box is centred at the origin."""
    angle = azimuth - math.atan2(float(direction[1]), float(direction[0]))
    x = _rotate_z(mesh.nodes, angle)
    x -= 0.5 * (x.min(axis=0) + x.max(axis=0))
    return TetMesh.from_arrays(x.astype(np.float32), mesh.tets)


def long_axis(mesh: TetMesh) -> np.ndarray:
    """(2,) unit vector along the largest in-plane extent of the rest nodes."""
    xy = mesh.nodes[:, :2].astype(np.float64)
    xy = xy - xy.mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    return vecs[:, -1]


def sample_attachments(
    mesh: TetMesh,
    rng: np.random.Generator,
    fraction: Range,
    azimuth: float,
    jitter: float,
) -> np.ndarray:
    """(N,) bool ground-truth attachments: Eq. (1) region from the underside rim node farthest
    along `azimuth` (+- `jitter` rad), kept on the underside and connected."""
    geo = mesh_geometry(mesh)
    underside, edges, rim = geo.underside, geo.edges, geo.rim
    if rim.size == 0:
        raise ValueError("mesh: its underside has no rim (no node of it borders the side wall)")
    a = azimuth + float(rng.uniform(-jitter, jitter))
    far = mesh.nodes[rim, :2].astype(np.float64) @ np.array([math.cos(a), math.sin(a)])
    centre = int(rim[np.argmax(far)])
    frac = float(rng.uniform(*fraction))
    region = sample_region(
        mesh, frac, rng, bounds=ATTACHMENT_BOUNDS, center=centre, geodesics=geo.geodesics
    )
    region &= underside
    if not region[centre]:
        region[centre] = True
    return connected_component(edges, region, centre)


def random_layout(
    tissue: TissueConfig,
    rng: np.random.Generator,
    fraction: Range,
    azimuth: float,
    jitter: float,
) -> Layout:
    """A random flap (paper III-A) whose long axis points along the camera's view, attached at
    its far end."""
    mesh = generate_tissue(tissue, rng)
    axis = long_axis(mesh) * (1.0 if rng.random() < 0.5 else -1.0)
    mesh = place(mesh, axis, azimuth)
    attached = sample_attachments(mesh, rng, fraction, azimuth, jitter)
    return make_layout(mesh, attached, "random")


def phantom_layout(
    rng: np.random.Generator, azimuth: float, jitter: float, names: tuple[str, ...]
) -> Layout:
    """One of the paper's silicone phantoms with one of its RAB stitchings (Fig. 3), turned so
    that the centroid of its stitches lies on the far side from the camera."""
    name = names[int(rng.integers(len(names)))]
    config = int(rng.integers(3))
    mesh, attached = phantom(name, config)
    x = mesh.nodes.astype(np.float64)
    direction = x[attached, :2].mean(axis=0) - 0.5 * (x[:, :2].min(axis=0) + x[:, :2].max(axis=0))
    if np.linalg.norm(direction) < 1e-9:
        direction = np.array([1.0, 0.0])
    mesh = place(mesh, direction, azimuth + float(rng.uniform(-jitter, jitter)))
    return make_layout(mesh, attached, f"phantom:{name}:{config}")


def make_layout(mesh: TetMesh, attached: np.ndarray, source: str) -> Layout:
    """The Layout of `mesh` with ground-truth `attached` nodes (underside and line derived)."""
    geo = mesh_geometry(mesh)
    underside = geo.underside.copy()
    line = dissection_line(mesh, attached, underside, geo.edges)
    return Layout(mesh, attached, underside, line, source)
