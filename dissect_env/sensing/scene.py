"""What a camera sees: a set of triangle meshes ray cast with Warp (depth, labels, visibility).

A `Scene` keeps one Warp mesh (with its BVH) per named object: the deformed tissue surface, the
board, the tool. Moving an object with the same topology only refits its BVH (`update`), which is
what an environment step does. `render` casts one ray per pixel centre and returns a
`DepthRender`: depth (camera-frame z, metres, **0 where the ray hits nothing**, as RealSense
images mark missing data), which object and face each pixel sees (the label image), barycentric
coordinates of the hit (oracle correspondences) and the incidence cosine (for the noise model).
`visible_nodes` decides, per surface node of a tissue, whether the camera sees it: inside the
image and depth range, facing the camera, and not hidden by any object, the tissue included.

`render_depth`, `label_image` and `visible_nodes` at the bottom build a throw-away scene for
one call; keep a `Scene` to pay the BVH build once.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from dissect_env.sensing import kernels
from dissect_env.sensing.shapes import TriangleMesh, check_positions, tissue_surface
from dissect_env.tissue import TetMesh
from robots.camera import Camera

# A node faces the camera when cos(normal, view ray) < FACING_COS (see Scene.visible_nodes).
FACING_COS = 0.0
FACING_MODES = ("face", "vertex")
# A ray to a node that hits something this much (m) short of the node is occluded; covers
# float32 error of the hit distance at a few metres, far below a mesh edge.
OCCLUSION_EPS = 1e-4
# Rays farther than this (m) count as misses.
MAX_RAY_LENGTH = 100.0

CODE_NOT_SURFACE = -1
CODE_VISIBLE = 0
CODE_OUTSIDE_VIEW = 1
CODE_BACK_FACING = 2
CODE_OCCLUDED = 3


def check_device(device) -> str:
    """`device` if it names a Warp device that exists here, else a ValueError."""
    if not isinstance(device, str) or not (device == "cpu" or device.startswith("cuda")):
        raise ValueError(f"device: expected 'cpu' or 'cuda[:k]', got {device!r}")
    if device.startswith("cuda") and not wp.is_cuda_available():
        raise ValueError(f"device: {device!r} requested but Warp finds no CUDA device")
    return device


def _intrinsics(k) -> kernels.Intrinsics:
    """The kernels' `Intrinsics` of camera intrinsics `k`."""
    intr = kernels.Intrinsics()
    intr.fx, intr.fy, intr.cx, intr.cy = float(k.fx), float(k.fy), float(k.cx), float(k.cy)
    intr.width, intr.height = float(k.width), float(k.height)
    return intr


def _view_args(k, max_cos: float, facing: str, eps: float) -> list:
    """The `Intrinsics` and `ViewTest` arguments of the visibility kernels, in their order."""
    test = kernels.ViewTest()
    test.min_depth, test.max_depth = float(k.min_depth), float(k.max_depth)
    test.max_cos, test.per_face, test.eps = max_cos, int(facing == "face"), eps
    return [_intrinsics(k), test]


def _check_camera(camera) -> Camera:
    if not isinstance(camera, Camera):
        raise ValueError(f"camera: expected a robots.camera.Camera, got {type(camera).__name__}")
    return camera


def _check_real(x, name: str, low: float, high: float = math.inf) -> float:
    if not (isinstance(x, int | float) and not isinstance(x, bool) and low <= x <= high):
        raise ValueError(f"{name}: expected a number in [{low}, {high}], got {x!r}")
    return float(x)


def _mat33(m: np.ndarray) -> wp.mat33:
    return wp.mat33(*np.asarray(m, dtype=np.float32).ravel())


def _vec3(v: np.ndarray) -> wp.vec3:
    return wp.vec3(*np.asarray(v, dtype=np.float32))


@dataclass(frozen=True, eq=False)
class DepthRender:
    """One ray-cast image. Pixel (u, v) is column u, row v; arrays are (H, W) unless noted.

    Attributes:
        depth: float32 camera-frame z of the first hit (m); 0 where nothing is hit. Hits outside
            the camera's [min_depth, max_depth] are kept here (the ideal image); the noise model
            and `Camera.valid_mask` drop them.
        object_id: int32 index into `names` of the object hit, -1 for none (the label image).
        face_id: int32 face of that object hit, -1 for none.
        barycentric: (H, W, 3) float32 weights of the hit face's three vertices, zero on misses.
        cos_incidence: float32 |cos| of the angle between the ray and the face normal, 0 on
            misses (1 = seen head on, 0 = grazing).
        names: object names, in object-id order.
        shadow: bool, pixels whose hit point the second stereo imager cannot see (occluded or
            out of its view), or None when the render was not asked for it.
    """

    depth: np.ndarray
    object_id: np.ndarray
    face_id: np.ndarray
    barycentric: np.ndarray
    cos_incidence: np.ndarray
    names: tuple[str, ...]
    shadow: np.ndarray | None = None

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool: the ray hit some object."""
        return self.object_id >= 0

    def mask(self, name: str) -> np.ndarray:
        """(H, W) bool: the pixels that see object `name`."""
        if name not in self.names:
            raise ValueError(f"name: expected one of {self.names}, got {name!r}")
        return self.object_id == self.names.index(name)

    def surface_values(self, name: str, faces, values, mask=None):
        """Interpolate per-vertex `values` (V, C) of object `name` at its hit points.

        `faces` (F, 3) are that object's faces (for a tissue, `mesh.faces`). With the rest nodes
        as values this gives each pixel's point on the rest surface: the simulation's own
        (oracle) correspondence. Returns (values (P, C) float32, pixels (P, 2) int32 (u, v)) over
        the pixels of `name` (and of `mask`, (H, W) bool, if given) in row-major order, the
        order of `depth_to_point_cloud` on the same pixels.
        """
        sel = self.mask(name)
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != sel.shape or m.dtype != bool:
                raise ValueError(
                    f"mask: expected a {sel.shape} bool array, got {m.shape} {m.dtype}"
                )
            sel &= m
        f = np.asarray(faces)
        vals = np.asarray(values)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces: expected (F, 3) integer indices, got {f.shape} {f.dtype}")
        if vals.ndim not in (1, 2) or not np.isfinite(vals).all():
            raise ValueError(f"values: expected finite (V,) or (V, C) values, got {vals.shape}")
        v, u = np.nonzero(sel)
        fid = self.face_id[v, u]
        if fid.size and fid.max() >= f.shape[0]:
            raise ValueError(f"faces: has {f.shape[0]} faces, the render hit face {fid.max()}")
        if f.size and (f.min() < 0 or f.max() >= vals.shape[0]):
            raise ValueError(f"values: expected {f.max() + 1} or more rows, got {vals.shape[0]}")
        w = self.barycentric[v, u].astype(np.float64)
        tri = vals.astype(np.float64)[f[fid]]  # (P, 3) or (P, 3, C)
        out = np.einsum("pk,pk...->p...", w, tri)
        return out.astype(np.float32), np.stack((u, v), axis=1).astype(np.int32)


@dataclass(frozen=True, eq=False)
class Visibility:
    """Which nodes of a tissue the camera sees.

    Attributes:
        visible: (N,) bool, true on the surface nodes the camera sees.
        code: (N,) int8 why: 0 visible, 1 outside the image or depth range, 2 facing away,
            3 occluded, -1 not a surface node. Tests run in that order and stop at the first
            that fails, so "occluded" is only decided for in-view, front-facing nodes.
        fraction: visible surface nodes / surface nodes.
    """

    visible: np.ndarray
    code: np.ndarray
    fraction: float

    @property
    def num_visible(self) -> int:
        return int(self.visible.sum())

    @property
    def in_view(self) -> np.ndarray:
        """(N,) bool: surface nodes inside the image and depth range."""
        return (self.code >= CODE_VISIBLE) & (self.code != CODE_OUTSIDE_VIEW)

    @property
    def back_facing(self) -> np.ndarray:
        return self.code == CODE_BACK_FACING

    @property
    def occluded(self) -> np.ndarray:
        return self.code == CODE_OCCLUDED


class _Object:
    """One ray-castable mesh: its Warp arrays and, for a tissue, what visibility needs."""

    def __init__(self, shape: TriangleMesh, tet: TetMesh | None, device: str) -> None:
        self.faces = shape.faces
        self.num_vertices = shape.num_vertices
        self.tet = tet
        self.points = wp.array(shape.vertices, dtype=wp.vec3, device=device)
        self.indices = wp.array(shape.faces.reshape(-1), dtype=wp.int32, device=device)
        self.mesh = wp.Mesh(points=self.points, indices=self.indices)
        if tet is not None:
            # For each surface node, the faces around it (CSR), to build its normal in the kernel.
            surf = tet.surface_nodes
            slot = np.full(tet.num_nodes, -1, dtype=np.int64)
            slot[surf] = np.arange(surf.size)
            owner = slot[tet.faces.reshape(-1)]
            order = np.argsort(owner, kind="stable")
            start = np.zeros(surf.size + 1, dtype=np.int32)
            start[1:] = np.cumsum(np.bincount(owner, minlength=surf.size))
            star = (order // 3).astype(np.int32)
            self.host = (surf.astype(np.int32), start, star)  # for `BatchVisibility`
            self.surface = wp.array(surf, dtype=wp.int32, device=device)
            self.star_start = wp.array(start, dtype=wp.int32, device=device)
            self.star_faces = wp.array(star, dtype=wp.int32, device=device)
            self.code = wp.empty(surf.size, dtype=wp.int8, device=device)

    def refit(self, positions: np.ndarray) -> None:
        self.points.assign(positions)
        self.mesh.refit()


class Scene:
    """Named triangle meshes that camera rays can hit, on one Warp device.

    Args:
        device: "cpu" or "cuda[:k]", where the meshes live and the rays are cast.

    Example::

        scene = Scene()
        scene.set("tissue", mesh)                 # a TetMesh: its boundary, at rest
        scene.set("board", board(top=-0.005))     # any TriangleMesh
        scene.update("tissue", mesh.nodes + u)    # deformed: refit only
        vis = scene.visible_nodes(camera, "tissue")
        img = scene.render(camera)
    """

    def __init__(self, device: str = "cpu") -> None:
        self.device = check_device(device)
        self._objects: dict[str, _Object] = {}
        self._ids: wp.array | None = None
        self._buffers: dict = {}

    @property
    def names(self) -> tuple[str, ...]:
        """Object names in insertion order: a render's object ids index this tuple."""
        return tuple(self._objects)

    def __contains__(self, name: str) -> bool:
        return name in self._objects

    def __len__(self) -> int:
        return len(self._objects)

    def _get(self, name: str) -> _Object:
        if name not in self._objects:
            raise ValueError(f"name: expected one of {self.names}, got {name!r}")
        return self._objects[name]

    def set(self, name: str, shape: TriangleMesh | TetMesh, positions=None) -> None:
        """Add object `name`, or replace it (a refit when the faces are unchanged).

        `shape` is a `TriangleMesh` or a `TetMesh` (its boundary, whose nodes `visible_nodes`
        can then query); `positions` optionally moves its vertices (V, 3) / nodes (N, 3).
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"name: expected a non-empty string, got {name!r}")
        if isinstance(shape, TetMesh):
            tet, tri = shape, tissue_surface(shape, positions)
        elif isinstance(shape, TriangleMesh):
            tet = None
            tri = shape
            if positions is not None:
                tri = TriangleMesh(check_positions(positions, shape.num_vertices), shape.faces)
        else:
            raise ValueError(
                f"shape: expected a TriangleMesh or TetMesh, got {type(shape).__name__}"
            )
        old = self._objects.get(name)
        if (
            old is not None
            and old.tet is tet
            and old.num_vertices == tri.num_vertices
            and old.faces.shape == tri.faces.shape
            and np.array_equal(old.faces, tri.faces)
        ):
            old.refit(tri.vertices)
            return
        self._objects[name] = _Object(tri, tet, self.device)
        self._ids = None

    def update(self, name: str, positions) -> None:
        """Move the vertices (or tissue nodes) of `name` to `positions`; refits its BVH."""
        obj = self._get(name)
        obj.refit(check_positions(positions, obj.num_vertices))

    def remove(self, name: str) -> None:
        self._get(name)
        del self._objects[name]
        self._ids = None

    def _mesh_ids(self) -> wp.array:
        if self._ids is None:
            ids = np.array([o.mesh.id for o in self._objects.values()], dtype=np.uint64)
            self._ids = wp.array(ids, dtype=wp.uint64, device=self.device)
        return self._ids

    def _buffer(self, key: str, shape: tuple, dtype) -> wp.array:
        b = self._buffers.get(key)
        if b is None or b.shape != shape:
            b = wp.empty(shape, dtype=dtype, device=self.device)
            self._buffers[key] = b
        return b

    def render(self, camera: Camera, stereo_baseline: float | None = None) -> DepthRender:
        """Ray-cast the depth and label images of `camera` (see `DepthRender`).

        With `stereo_baseline` (m), also mark the pixels the second imager of a stereo pair, at
        that distance along the camera's +x (the D435's right imager: 0.050 m), cannot see:
        the holes a stereo camera leaves beside occluding edges.
        """
        _check_camera(camera)
        if stereo_baseline is not None:
            _check_real(stereo_baseline, "stereo_baseline", 1e-6, 10.0)
        if not self._objects:
            raise ValueError("scene: has no objects to render; add some with set()")
        k = camera.intrinsics
        hw = (k.height, k.width)
        depth = self._buffer("depth", hw, float)
        obj = self._buffer("obj", hw, wp.int32)
        face = self._buffer("face", hw, wp.int32)
        bary = self._buffer("bary", (*hw, 2), float)
        cos_inc = self._buffer("cos", hw, float)
        rot = _mat33(camera.pose[:3, :3])
        origin = _vec3(camera.position)
        intr = _intrinsics(k)
        ids = self._mesh_ids()
        wp.launch(
            kernels.render_kernel,
            dim=hw,
            inputs=[ids, rot, origin, intr, MAX_RAY_LENGTH],
            outputs=[depth, obj, face, bary, cos_inc],
            device=self.device,
        )
        shadow = None
        if stereo_baseline is not None:
            sh = self._buffer("shadow", hw, wp.uint8)
            second = camera.position + stereo_baseline * camera.pose[:3, 0]
            wp.launch(
                kernels.shadow_kernel,
                dim=hw,
                inputs=[ids, rot, origin, _vec3(second), intr, _shadow_eps(k.max_depth), depth],
                outputs=[sh],
                device=self.device,
            )
            shadow = sh.numpy().astype(bool)
        uv = bary.numpy()
        b = np.empty((*hw, 3), dtype=np.float32)
        b[..., :2] = uv
        b[..., 2] = 1.0 - uv[..., 0] - uv[..., 1]
        oid = np.array(obj.numpy())
        b[oid < 0] = 0.0
        return DepthRender(
            depth=np.array(depth.numpy()),
            object_id=oid,
            face_id=np.array(face.numpy()),
            barycentric=b,
            cos_incidence=np.array(cos_inc.numpy()),
            names=self.names,
            shadow=shadow,
        )

    def visible_nodes(
        self,
        camera: Camera,
        name: str,
        max_cos: float = FACING_COS,
        eps: float = OCCLUSION_EPS,
        facing: str = "face",
    ) -> Visibility:
        """Which surface nodes of tissue `name`, at its current positions, `camera` sees.

        A surface node is visible when (1) it projects inside the image (nearest pixel centre)
        with a depth in the camera's range, (2) it faces the camera: cos(n, node - eye) <
        `max_cos` for the normal n of at least one of its faces (`facing="face"`), or for its
        area-weighted vertex normal (`facing="vertex"`), and (3) the ray from the optical
        centre to it hits no object, the tissue itself included, closer than its distance -
        `eps`. The per-face test is the default because a vertex normal is wrong at sharp edges
        (a box corner's normal can point away from a camera that sees the corner); either way
        the ray test alone would hide nodes seen from behind, the facing test settles the
        grazing cases within `eps` and saves their rays. `max_cos` = 2 turns the facing test off.
        """
        _check_camera(camera)
        obj = self._get(name)
        if obj.tet is None:
            raise ValueError(f"name: {name!r} is a TriangleMesh; visibility needs a TetMesh")
        max_cos = _check_real(max_cos, "max_cos", -1.0, 2.0)
        eps = _check_real(eps, "eps", 0.0, 1.0)
        if facing not in FACING_MODES:
            raise ValueError(f"facing: expected one of {FACING_MODES}, got {facing!r}")
        k = camera.intrinsics
        wp.launch(
            kernels.visibility_kernel,
            dim=obj.tet.surface_nodes.size,
            inputs=[
                self._mesh_ids(),
                obj.points,
                obj.surface,
                obj.star_start,
                obj.star_faces,
                obj.indices,
                _mat33(camera.pose[:3, :3].T),
                _vec3(camera.position),
                *_view_args(k, max_cos, facing, eps),
            ],
            outputs=[obj.code],
            device=self.device,
        )
        surf_code = obj.code.numpy()
        code = np.full(obj.tet.num_nodes, CODE_NOT_SURFACE, dtype=np.int8)
        code[obj.tet.surface_nodes] = surf_code
        visible = code == CODE_VISIBLE
        frac = float(np.count_nonzero(surf_code == CODE_VISIBLE)) / surf_code.size
        return Visibility(visible=visible, code=code, fraction=frac)


class BatchVisibility:
    """`Scene.visible_nodes` for one tissue in each of many scenes, in one kernel launch.

    The scenes live on this device; each names its tissue `name` and its own camera (poses
    may differ, intrinsics must be the same). Pair (scene, surface node) runs the arithmetic of
    `Scene.visible_nodes`, so the result equals one `visible_nodes` call per scene. The packed
    connectivity of the tissues is kept and rebuilt only when some scene holds a new tissue;
    the mesh ids and camera poses are gathered on each call (cheap).
    """

    def __init__(self, device: str = "cpu") -> None:
        self.device = check_device(device)
        self._tissues: list = []
        self._packed: tuple | None = None
        self._ids_key: tuple | None = None
        self._ids: tuple | None = None
        self._cam_key: tuple | None = None
        self._cams: tuple | None = None

    def _pack(self, tissues: list[_Object]) -> tuple:
        if len(tissues) == len(self._tissues) and all(
            a is b for a, b in zip(tissues, self._tissues, strict=True)
        ):
            return self._packed
        sizes = np.array([t.host[0].size for t in tissues], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        scene = np.repeat(np.arange(len(tissues), dtype=np.int32), sizes)
        nodes = np.concatenate([t.host[0] for t in tissues])
        stars = [t.host[2] for t in tissues]
        star_base = np.concatenate([[0], np.cumsum([s.size for s in stars])[:-1]])
        start = np.concatenate(
            [t.host[1][:-1] + b for t, b in zip(tissues, star_base, strict=True)]
            + [np.array([star_base[-1] + stars[-1].size])]
        ).astype(np.int32)
        dev = self.device
        self._packed = (
            offsets,
            wp.array(scene, dtype=wp.int32, device=dev),
            wp.array(nodes, dtype=wp.int32, device=dev),
            wp.array(start, dtype=wp.int32, device=dev),
            wp.array(np.concatenate(stars).astype(np.int32), dtype=wp.int32, device=dev),
            wp.empty(int(offsets[-1]), dtype=wp.int8, device=dev),
        )
        self._tissues = list(tissues)
        return self._packed

    def _mesh_ids(self, scenes: list[Scene]) -> tuple:
        key = tuple(tuple(o.mesh.id for o in s._objects.values()) for s in scenes)
        if key != self._ids_key:
            width = max(len(k) for k in key)
            ids = np.zeros((len(key), width), dtype=np.uint64)
            for i, k in enumerate(key):
                ids[i, : len(k)] = k
            counts = np.array([len(k) for k in key], dtype=np.int32)
            dev = self.device
            self._ids = (
                wp.array(ids, dtype=wp.uint64, device=dev),
                wp.array(counts, dtype=wp.int32, device=dev),
            )
            self._ids_key = key
        return self._ids

    def _cameras(self, cameras: list[Camera]) -> tuple:
        key = tuple((c.pose.tobytes(), c.position.tobytes()) for c in cameras)
        if key != self._cam_key:
            rot = np.stack([np.asarray(c.pose[:3, :3].T, dtype=np.float32) for c in cameras])
            pos = np.stack([np.asarray(c.position, dtype=np.float32) for c in cameras])
            dev = self.device
            self._cams = (
                wp.array(rot, dtype=wp.mat33, device=dev),
                wp.array(pos, dtype=wp.vec3, device=dev),
            )
            self._cam_key = key
        return self._cams

    def __call__(
        self,
        scenes: Sequence[Scene],
        cameras: Sequence[Camera],
        name: str,
        max_cos: float = FACING_COS,
        eps: float = OCCLUSION_EPS,
        facing: str = "face",
    ) -> list[Visibility]:
        """One `Visibility` of tissue `name` per scene, seen by the camera of the same index."""
        scenes, cameras = list(scenes), [_check_camera(c) for c in cameras]
        if not scenes or len(cameras) != len(scenes):
            raise ValueError(f"cameras: expected one per scene ({len(scenes)}), got {len(cameras)}")
        if any(not isinstance(s, Scene) or s.device != self.device for s in scenes):
            raise ValueError(f"scenes: expected Scene objects on device {self.device!r}")
        k = cameras[0].intrinsics
        if any(c.intrinsics != k for c in cameras):
            raise ValueError("cameras: expected the same intrinsics for all scenes")
        tissues = [s._get(name) for s in scenes]
        if any(t.tet is None for t in tissues):
            raise ValueError(f"name: {name!r} is a TriangleMesh; visibility needs a TetMesh")
        max_cos = _check_real(max_cos, "max_cos", -1.0, 2.0)
        eps = _check_real(eps, "eps", 0.0, 1.0)
        if facing not in FACING_MODES:
            raise ValueError(f"facing: expected one of {FACING_MODES}, got {facing!r}")
        offsets, pair_scene, nodes, start, stars, code = self._pack(tissues)
        ids, counts = self._mesh_ids(scenes)
        rot, pos = self._cameras(cameras)
        tissue_ids = wp.array(
            np.array([t.mesh.id for t in tissues], dtype=np.uint64),
            dtype=wp.uint64,
            device=self.device,
        )
        if code.shape[0]:
            wp.launch(
                kernels.batch_visibility_kernel,
                dim=code.shape[0],
                inputs=[
                    ids,
                    counts,
                    tissue_ids,
                    pair_scene,
                    nodes,
                    start,
                    stars,
                    rot,
                    pos,
                    *_view_args(k, max_cos, facing, eps),
                ],
                outputs=[code],
                device=self.device,
            )
        codes = code.numpy()
        out = []
        for i, t in enumerate(tissues):
            surf_code = codes[offsets[i] : offsets[i + 1]]
            full = np.full(t.tet.num_nodes, CODE_NOT_SURFACE, dtype=np.int8)
            full[t.tet.surface_nodes] = surf_code
            frac = float(np.count_nonzero(surf_code == CODE_VISIBLE)) / surf_code.size
            out.append(Visibility(visible=full == CODE_VISIBLE, code=full, fraction=frac))
        return out


def _shadow_eps(max_depth: float) -> float:
    # The hit point is rebuilt from a float32 depth, so its error grows with range.
    return max(OCCLUSION_EPS, 1e-5 * max_depth)


def _scene_of(objects, device: str) -> Scene:
    scene = Scene(device)
    if isinstance(objects, Mapping):
        items = list(objects.items())
    elif isinstance(objects, Sequence) and not isinstance(objects, str):
        items = [(str(i), o) for i, o in enumerate(objects)]
    else:
        raise ValueError(
            f"objects: expected a sequence or mapping of TriangleMesh, got {type(objects).__name__}"
        )
    if not items:
        raise ValueError("objects: expected at least one mesh")
    for name, shape in items:
        if not isinstance(shape, TriangleMesh | TetMesh):
            raise ValueError(
                f"objects[{name!r}]: expected a TriangleMesh or TetMesh, got {type(shape).__name__}"
            )
        scene.set(str(name), shape)
    return scene


def render_depth(
    camera: Camera,
    objects: Sequence[TriangleMesh] | Mapping[str, TriangleMesh],
    device: str = "cpu",
    stereo_baseline: float | None = None,
) -> DepthRender:
    """Ray-cast `objects` (a list, whose object ids are list positions and names "0", "1",
    ...; or a name -> mesh mapping) with `camera`. A deformed tissue enters as
    `tissue_surface(mesh, positions)`. One-shot: builds the BVHs each call (see `Scene`)."""
    _check_camera(camera)
    device = check_device(device)
    return _scene_of(objects, device).render(camera, stereo_baseline)


def label_image(
    camera: Camera,
    objects: Sequence[TriangleMesh] | Mapping[str, TriangleMesh],
    device: str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """(object id, face id) seen at each pixel, (H, W) int32 each, -1 where nothing is hit."""
    r = render_depth(camera, objects, device)
    return r.object_id, r.face_id


def visible_nodes(
    camera: Camera,
    mesh: TetMesh,
    positions=None,
    occluders: Sequence[TriangleMesh] = (),
    device: str = "cpu",
    max_cos: float = FACING_COS,
    eps: float = OCCLUSION_EPS,
    facing: str = "face",
) -> Visibility:
    """Surface nodes of `mesh` at `positions` (N, 3; rest if None) that `camera` sees, with
    `occluders` (triangle meshes: board, tool) in the way. See `Scene.visible_nodes`; one-shot:
    keep a `Scene` and `update` it to refit instead of rebuilding the BVH every call."""
    _check_camera(camera)
    device = check_device(device)
    if not isinstance(mesh, TetMesh):
        raise ValueError(f"mesh: expected a dissect_env.tissue.TetMesh, got {type(mesh).__name__}")
    occ = list(occluders) if isinstance(occluders, Sequence) else None
    if occ is None or not all(isinstance(o, TriangleMesh) for o in occ):
        raise ValueError("occluders: expected a sequence of TriangleMesh")
    scene = Scene(device)
    scene.set("tissue", mesh, positions)
    for i, o in enumerate(occ):
        scene.set(f"occluder{i}", o)
    return scene.visible_nodes(camera, "tissue", max_cos, eps, facing)
