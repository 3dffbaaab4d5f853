"""Warp kernels of the ray caster: one ray per pixel (depth, labels), one per surface node
(visibility), one per hit point toward the second stereo imager (shadow).

A scene is an array of Warp mesh ids; each ray queries every mesh with the nearest hit so far
as its maximum distance, so the first hit over all objects wins and far meshes prune early.
Camera rays start at the optical centre; directions are unit vectors, so `t` is a distance.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

# Visibility codes, one per surface node (see scene.Visibility).
VISIBLE = wp.constant(0)
OUTSIDE_VIEW = wp.constant(1)
BACK_FACING = wp.constant(2)
OCCLUDED = wp.constant(3)


@wp.struct
class Intrinsics:
    """Pinhole intrinsics of the image: focal lengths, principal point and size (px)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: float
    height: float


@wp.struct
class ViewTest:
    """Settings of the node visibility tests: depth range (m), facing cosine, mode, ray slack."""

    min_depth: float
    max_depth: float
    max_cos: float
    per_face: int
    eps: float


@wp.func
def pixel_ray(u: float, v: float, intr: Intrinsics, cam_rot: wp.mat33) -> wp.vec3:
    """World direction (not normalised, camera-frame z = 1) of the ray through pixel (u, v)."""
    return cam_rot * wp.vec3((u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, 1.0)


@wp.kernel
def render_kernel(
    meshes: wp.array(dtype=wp.uint64),
    cam_rot: wp.mat33,
    origin: wp.vec3,
    intr: Intrinsics,
    max_t: float,
    depth: wp.array2d(dtype=float),
    obj: wp.array2d(dtype=wp.int32),
    face: wp.array2d(dtype=wp.int32),
    bary: wp.array3d(dtype=float),
    cos_incidence: wp.array2d(dtype=float),
):
    v, u = wp.tid()
    ray = pixel_ray(float(u), float(v), intr, cam_rot)
    inv_len = 1.0 / wp.length(ray)
    d = ray * inv_len
    best = max_t
    hit_obj = wp.int32(-1)
    hit_face = wp.int32(-1)
    bu = wp.float32(0.0)
    bv = wp.float32(0.0)
    normal = wp.vec3(0.0, 0.0, 0.0)
    for k in range(meshes.shape[0]):
        q = wp.mesh_query_ray(meshes[k], origin, d, best)
        if q.result and q.t < best:
            best = q.t
            hit_obj = k
            hit_face = q.face
            bu = q.u
            bv = q.v
            normal = q.normal
    if hit_obj >= 0:
        depth[v, u] = best * inv_len  # camera-frame z: the ray's z component is inv_len
        n_len = wp.length(normal)
        c = wp.float32(0.0)
        if n_len > 0.0:
            c = wp.abs(wp.dot(normal, d)) / n_len
        cos_incidence[v, u] = c
    else:
        depth[v, u] = 0.0
        cos_incidence[v, u] = 0.0
    obj[v, u] = wp.int32(hit_obj)
    face[v, u] = wp.int32(hit_face)
    bary[v, u, 0] = bu
    bary[v, u, 1] = bv


@wp.func
def _view_and_facing(
    points: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.int32),
    x: wp.vec3,
    star_lo: int,
    star_hi: int,
    star_faces: wp.array(dtype=wp.int32),
    world_to_cam: wp.mat33,
    origin: wp.vec3,
    intr: Intrinsics,
    test: ViewTest,
):
    """OUTSIDE_VIEW, BACK_FACING, or VISIBLE when the node at `x` still needs the occlusion
    test; the faces star_faces[star_lo:star_hi] around it are read at `points`."""
    rel = x - origin
    pc = world_to_cam * rel
    z = pc[2]
    if z < test.min_depth or z > test.max_depth:
        return OUTSIDE_VIEW
    u = intr.fx * pc[0] / z + intr.cx
    v = intr.fy * pc[1] / z + intr.cy
    # Nearest pixel centre inside the image, as robots.camera.Camera.in_view.
    if u < -0.5 or u >= intr.width - 0.5 or v < -0.5 or v >= intr.height - 0.5:
        return OUTSIDE_VIEW
    # Facing test on the faces around the node at the current positions: either some face
    # faces the camera (per_face), or the area-weighted vertex normal does.
    d = rel / wp.length(rel)
    n = wp.vec3(0.0, 0.0, 0.0)
    best = wp.float32(2.0)
    for s in range(star_lo, star_hi):
        f = star_faces[s]
        p0 = points[faces[3 * f]]
        nf = wp.cross(points[faces[3 * f + 1]] - p0, points[faces[3 * f + 2]] - p0)
        n += nf
        nf_len = wp.length(nf)
        if nf_len > 0.0:
            best = wp.min(best, wp.dot(nf, d) / nf_len)
    if test.per_face == 0:
        n_len = wp.length(n)
        best = wp.float32(2.0)
        if n_len > 0.0:
            best = wp.dot(n, d) / n_len
    if best >= test.max_cos:
        return BACK_FACING
    return VISIBLE


@wp.kernel
def visibility_kernel(
    meshes: wp.array(dtype=wp.uint64),
    points: wp.array(dtype=wp.vec3),
    nodes: wp.array(dtype=wp.int32),
    star_start: wp.array(dtype=wp.int32),
    star_faces: wp.array(dtype=wp.int32),
    faces: wp.array(dtype=wp.int32),
    world_to_cam: wp.mat33,
    origin: wp.vec3,
    intr: Intrinsics,
    test: ViewTest,
    code: wp.array(dtype=wp.int8),
):
    i = wp.tid()
    x = points[nodes[i]]
    c = _view_and_facing(
        points, faces, x, star_start[i], star_start[i + 1], star_faces, world_to_cam, origin,
        intr, test,
    )  # fmt: skip
    if c != VISIBLE:
        code[i] = wp.int8(c)
        return
    rel = x - origin
    dist = wp.length(rel)
    limit = dist - test.eps
    if limit > 0.0:
        for k in range(meshes.shape[0]):
            q = wp.mesh_query_ray(meshes[k], origin, rel / dist, limit)
            if q.result:
                code[i] = wp.int8(OCCLUDED)
                return
    code[i] = wp.int8(VISIBLE)


@wp.kernel
def shadow_kernel(
    meshes: wp.array(dtype=wp.uint64),
    cam_rot: wp.mat33,
    origin: wp.vec3,
    second: wp.vec3,
    intr: Intrinsics,
    eps: float,
    depth: wp.array2d(dtype=float),
    shadow: wp.array2d(dtype=wp.uint8),
):
    # A hit point is shadowed when the second imager (same orientation, at `second`) does not
    # see it: outside its image, or another surface lies between them.
    v, u = wp.tid()
    z = depth[v, u]
    if z <= 0.0:
        shadow[v, u] = wp.uint8(0)
        return
    p = origin + pixel_ray(float(u), float(v), intr, cam_rot) * z
    rel = p - second
    pc = wp.transpose(cam_rot) * rel
    out = pc[2] <= 0.0
    if not out:
        us = intr.fx * pc[0] / pc[2] + intr.cx
        vs = intr.fy * pc[1] / pc[2] + intr.cy
        out = us < -0.5 or us >= intr.width - 0.5 or vs < -0.5 or vs >= intr.height - 0.5
    if not out:
        dist = wp.length(rel)
        limit = dist - eps
        if limit > 0.0:
            d = rel / dist
            for k in range(meshes.shape[0]):
                q = wp.mesh_query_ray(meshes[k], second, d, limit)
                if q.result:
                    out = True
    if out:
        shadow[v, u] = wp.uint8(1)
    else:
        shadow[v, u] = wp.uint8(0)


@wp.kernel
def batch_visibility_kernel(
    scene_meshes: wp.array2d(dtype=wp.uint64),
    scene_counts: wp.array(dtype=wp.int32),
    tissues: wp.array(dtype=wp.uint64),
    pair_scene: wp.array(dtype=wp.int32),
    nodes: wp.array(dtype=wp.int32),
    star_start: wp.array(dtype=wp.int32),
    star_faces: wp.array(dtype=wp.int32),
    world_to_cam: wp.array(dtype=wp.mat33),
    origins: wp.array(dtype=wp.vec3),
    intr: Intrinsics,
    test: ViewTest,
    code: wp.array(dtype=wp.int8),
):
    # visibility_kernel over (scene, surface node) pairs of many scenes: pair i is node
    # nodes[i] of the tissue mesh tissues[s] (s = pair_scene[i]), whose points and faces are
    # read from the Warp mesh itself; star_start[i]..star_start[i + 1] index star_faces (faces
    # of that tissue). The same tests as visibility_kernel (`_view_and_facing`), so the same codes.
    i = wp.tid()
    s = pair_scene[i]
    tm = wp.mesh_get(tissues[s])
    points = tm.points
    faces = tm.indices
    origin = origins[s]
    x = points[nodes[i]]
    c = _view_and_facing(
        points, faces, x, star_start[i], star_start[i + 1], star_faces, world_to_cam[s], origin,
        intr, test,
    )  # fmt: skip
    if c != VISIBLE:
        code[i] = wp.int8(c)
        return
    rel = x - origin
    dist = wp.length(rel)
    limit = dist - test.eps
    if limit > 0.0:
        for k in range(scene_counts[s]):
            q = wp.mesh_query_ray(scene_meshes[s, k], origin, rel / dist, limit)
            if q.result:
                code[i] = wp.int8(OCCLUDED)
                return
    code[i] = wp.int8(VISIBLE)
