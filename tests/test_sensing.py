"""dissect_env.sensing: ray-cast depth and labels, node visibility, D435 noise, point clouds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from dissect_env.sensing import (
    CODE_BACK_FACING,
    CODE_NOT_SURFACE,
    CODE_OCCLUDED,
    CODE_OUTSIDE_VIEW,
    CODE_VISIBLE,
    NOISELESS,
    DepthNoise,
    Scene,
    TriangleMesh,
    board,
    box,
    capsule,
    cylinder,
    depth_to_point_cloud,
    instrument_mesh,
    label_image,
    merge,
    noisy_depth,
    quad,
    quantize_depth,
    render_depth,
    simulate_d435,
    tissue_surface,
    visible_nodes,
)
from dissect_env.tissue import TetMesh, box_mesh
from robots.camera import Camera, CameraIntrinsics, D435_DEPTH_848x480

SMALL = CameraIntrinsics(64, 48, fx=50.0, fy=50.0, cx=31.5, cy=23.5, min_depth=0.1, max_depth=2.0)
EYE_HEIGHT = 0.5


def top_camera(intrinsics: CameraIntrinsics = SMALL, height: float = EYE_HEIGHT) -> Camera:
    """Looking straight down at the origin from `height`, image up along +y."""
    return Camera.look_at((0.0, 0.0, height), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                          intrinsics=intrinsics)  # fmt: skip


def slab(size=(0.1, 0.1, 0.02), divisions=(10, 10, 2), origin=(-0.05, -0.05, 0.0)) -> TetMesh:
    return box_mesh(size, divisions, origin)


def ray_hits_box(eye: np.ndarray, points: np.ndarray, lo, hi) -> np.ndarray:
    """(P,) bool: the open segment eye -> point passes through the box (slab test, NumPy)."""
    d = points - eye
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(lo) - eye) / d
        t1 = (np.asarray(hi) - eye) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return (tmax >= tmin) & (tmin < 1.0) & (tmax > 0.0)


def pixel_rays(camera: Camera) -> np.ndarray:
    """(H, W, 3) world directions with camera-frame z = 1 through every pixel centre."""
    k = camera.intrinsics
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    dc = np.stack(((u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)), axis=-1)
    return dc @ camera.pose[:3, :3].T


# ----------------------------------------------------------------------------- depth images
def test_flat_square_depth_is_the_analytic_plane_distance():
    cam = Camera.look_at((0.05, -0.2, 0.25), (0.01, 0.02, 0.0), intrinsics=SMALL)
    square = quad((-0.08, -0.08, 0.0), (0.16, 0.0, 0.0), (0.0, 0.16, 0.0), divisions=(3, 5))
    r = render_depth(cam, [square])

    rays = pixel_rays(cam)
    s = -cam.position[2] / rays[..., 2]  # camera-frame depth where each ray meets z = 0
    p = cam.position + rays * s[..., None]
    inside = (np.abs(p[..., 0]) < 0.08) & (np.abs(p[..., 1]) < 0.08) & (s > 0)
    border = np.abs(np.abs(p[..., :2]) - 0.08).min(axis=-1) < 1e-6
    assert inside.sum() > 400 and (~inside).sum() > 200  # the square fills part of the image
    np.testing.assert_array_equal(r.hit[~border], inside[~border])
    np.testing.assert_allclose(r.depth[inside], s[inside], atol=2e-6)
    assert (r.depth[~r.hit] == 0).all() and (r.object_id[~r.hit] == -1).all()
    assert (r.face_id[inside] >= 0).all() and r.face_id.max() < square.num_faces
    # cos of the incidence angle: the ray against the plane normal +z
    expect_cos = np.abs(rays[..., 2]) / np.linalg.norm(rays, axis=-1)
    np.testing.assert_allclose(r.cos_incidence[inside], expect_cos[inside], atol=1e-5)
    # the barycentric hit points are the back-projected depth points
    hits, pix = r.surface_values("0", square.faces, square.vertices)
    np.testing.assert_array_equal(pix, np.argwhere(r.hit)[:, ::-1])
    back = depth_to_point_cloud(cam, r.depth, mask=r.hit)
    np.testing.assert_allclose(hits, back, atol=1e-5)


def test_nearest_object_wins_and_labels_say_which():
    cam = top_camera()
    plate = quad((-1.0, -1.0, 0.0), (2.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    block = box((-0.02, -0.03, 0.05), (0.04, 0.02, 0.1))
    objs = {"plate": plate, "block": block}
    r = render_depth(cam, objs)
    # block first or second in the list: the nearer one is seen either way
    r2 = render_depth(cam, {"block": block, "plate": plate})
    np.testing.assert_allclose(r.depth, r2.depth, atol=1e-7)
    rays = pixel_rays(cam)
    s_top = (EYE_HEIGHT - 0.1) / -rays[..., 2]
    p = cam.position + rays * s_top[..., None]
    on_block = (p[..., 0] > -0.02) & (p[..., 0] < 0.04) & (p[..., 1] > -0.03) & (p[..., 1] < 0.02)
    assert 20 < on_block.sum() < 0.5 * on_block.size
    edge = np.zeros_like(on_block)
    edge[1:] |= on_block[1:] != on_block[:-1]
    edge[:-1] |= on_block[1:] != on_block[:-1]
    edge[:, 1:] |= on_block[:, 1:] != on_block[:, :-1]
    edge[:, :-1] |= on_block[:, 1:] != on_block[:, :-1]
    inner = on_block & ~edge
    np.testing.assert_array_equal(r.mask("block")[~edge], on_block[~edge])
    np.testing.assert_allclose(r.depth[inner], EYE_HEIGHT - 0.1, atol=2e-6)
    outer = ~on_block & ~edge
    np.testing.assert_allclose(r.depth[outer], EYE_HEIGHT, atol=2e-6)
    obj, face = label_image(cam, objs)
    np.testing.assert_array_equal(obj, r.object_id)
    assert set(np.unique(obj)) == {0, 1}
    # top of the block: faces 2 and 3 of `box` (z = hi)
    assert set(np.unique(face[inner])) <= {2, 3}


def test_deformed_tissue_renders_at_its_positions_and_gives_rest_correspondence():
    mesh = slab()
    cam = top_camera()
    lift = np.array([0.003, -0.002, 0.04], dtype=np.float32)
    r = render_depth(cam, {"tissue": tissue_surface(mesh, mesh.nodes + lift)})
    centre = r.depth[SMALL.height // 2, SMALL.width // 2]
    assert centre == pytest.approx(EYE_HEIGHT - 0.02 - 0.04, abs=2e-6)
    rest, _ = r.surface_values("tissue", mesh.faces, mesh.nodes)
    seen = depth_to_point_cloud(cam, r.depth, mask=r.mask("tissue"))
    np.testing.assert_allclose(rest + lift, seen, atol=1e-5)


def test_scene_refit_follows_moved_vertices():
    cam = top_camera()
    scene = Scene()
    plate = quad((0.1, 0.1, 0.0), (0.1, 0.0, 0.0), (0.0, 0.1, 0.0), divisions=(4, 4))
    scene.set("plate", plate)
    centre = (SMALL.height // 2, SMALL.width // 2)
    before = scene.render(cam)
    assert before.depth[centre] == 0.0 and before.hit.sum() > 50
    # into the middle and up: outside the old bounding boxes, found only after the refit
    moved = plate.vertices + np.float32([-0.15, -0.15, 0.15])
    scene.update("plate", moved)
    after = scene.render(cam)
    fresh = render_depth(cam, {"plate": TriangleMesh(moved, plate.faces)})
    np.testing.assert_array_equal(after.depth, fresh.depth)
    assert after.depth[centre] == pytest.approx(EYE_HEIGHT - 0.15, abs=2e-6)
    assert after.hit.sum() > before.hit.sum()
    # set() with the same faces refits too; with other faces it rebuilds
    scene.set("plate", TriangleMesh(plate.vertices, plate.faces))
    np.testing.assert_array_equal(scene.render(cam).depth, before.depth)
    scene.set("plate", quad((-1.0, -1.0, 0.05), (2.0, 0.0, 0.0), (0.0, 2.0, 0.0)))
    np.testing.assert_allclose(scene.render(cam).depth, EYE_HEIGHT - 0.05, atol=2e-6)
    scene.remove("plate")
    with pytest.raises(ValueError, match="no objects"):
        scene.render(cam)


# ----------------------------------------------------------------------------- visibility
def top_nodes(mesh: TetMesh) -> np.ndarray:
    return np.isclose(mesh.nodes[:, 2], mesh.nodes[:, 2].max())


def test_a_box_over_half_the_tissue_hides_exactly_the_nodes_in_its_shadow():
    mesh = slab()
    cam = top_camera()
    lo, hi = (-0.2, -0.2, 0.1), (0.004, 0.2, 0.12)
    vis = visible_nodes(cam, mesh, occluders=[box(lo, hi)])
    shadowed = ray_hits_box(cam.position, mesh.nodes.astype(np.float64), lo, hi)
    expected = top_nodes(mesh) & ~shadowed
    assert 40 < expected.sum() < top_nodes(mesh).sum() - 40  # about half the top is hidden
    np.testing.assert_array_equal(vis.visible, expected)
    np.testing.assert_array_equal(vis.occluded, top_nodes(mesh) & shadowed)
    assert vis.fraction == pytest.approx(expected.sum() / mesh.surface_nodes.size)
    free = visible_nodes(cam, mesh)
    np.testing.assert_array_equal(free.visible, top_nodes(mesh))
    assert free.fraction > vis.fraction


def test_bottom_nodes_are_never_visible_from_above_by_normal_or_by_ray():
    mesh = slab()
    cam = Camera.look_at((0.05, -0.2, 0.4), (0.0, 0.0, 0.0), intrinsics=SMALL)
    bottom = mesh.bottom_nodes()
    assert bottom.sum() > 50
    inner_bottom = bottom & (np.abs(mesh.nodes[:, :2]) < 0.045).all(axis=1)
    vis = visible_nodes(cam, mesh)
    assert (vis.code[inner_bottom] == CODE_BACK_FACING).all()
    # only the bottom edges of the two walls that face this camera (y = -0.05 and x = -0.05)
    near_walls = np.isclose(mesh.nodes[:, 1], -0.05) | np.isclose(mesh.nodes[:, 0], -0.05)
    assert vis.visible[bottom].any() and not vis.visible[bottom & ~near_walls].any()
    assert vis.visible[top_nodes(mesh)].all()
    # the near side wall faces this camera (from -y, above) and is visible
    near_wall = np.isclose(mesh.nodes[:, 1], -0.05) & (mesh.nodes[:, 2] > 0.005)
    assert vis.visible[near_wall].all()
    assert (vis.code[~mesh.surface_mask()] == CODE_NOT_SURFACE).all()
    # without the facing test, the tissue's own top surface blocks the rays to the bottom
    raw = visible_nodes(cam, mesh, max_cos=2.0)
    assert (raw.code[inner_bottom] == CODE_OCCLUDED).all()
    np.testing.assert_array_equal(raw.visible[top_nodes(mesh)], True)
    # a vertex normal can point away at a sharp corner the camera sees; any face still faces it
    by_vertex = visible_nodes(cam, mesh, facing="vertex")
    assert not by_vertex.visible[inner_bottom].any()
    assert (by_vertex.visible <= vis.visible).all()


def test_a_node_behind_another_part_of_the_same_tissue_is_hidden():
    # a fold: a 1 mm layer 1 mm above the first, over its middle
    lower = slab((0.1, 0.1, 0.01), (10, 10, 1), (-0.05, -0.05, 0.0))
    lo, hi = (-0.025, -0.06, 0.011), (0.025, 0.06, 0.012)
    upper = slab((0.05, 0.12, 0.001), (5, 12, 1), lo)
    nodes = np.concatenate([lower.nodes, upper.nodes])
    tets = np.concatenate([lower.tets, upper.tets + lower.num_nodes])
    mesh = TetMesh.from_arrays(nodes, tets)
    cam = top_camera()
    vis = visible_nodes(cam, mesh)
    lower_top = np.zeros(mesh.num_nodes, dtype=bool)
    lower_top[: lower.num_nodes] = np.isclose(lower.nodes[:, 2], 0.01)
    behind = lower_top & ray_hits_box(cam.position, mesh.nodes.astype(np.float64), lo, hi)
    assert behind.sum() >= 40
    assert (vis.code[behind] == CODE_OCCLUDED).all()
    np.testing.assert_array_equal(vis.visible[lower_top], ~behind[lower_top])
    upper_top = np.zeros(mesh.num_nodes, dtype=bool)
    upper_top[lower.num_nodes :] = np.isclose(upper.nodes[:, 2], 0.012)
    assert vis.visible[upper_top].all()


def test_nodes_outside_the_image_or_the_depth_range_are_not_visible():
    mesh = slab((1.0, 0.04, 0.01), (50, 2, 1), (-0.5, -0.02, 0.0))
    cam = top_camera()
    vis = visible_nodes(cam, mesh)
    uv, z = cam.project(mesh.nodes)
    out = ~cam.in_view(uv, z) & top_nodes(mesh)
    assert out.sum() > 10
    assert (vis.code[out] == CODE_OUTSIDE_VIEW).all()
    np.testing.assert_array_equal(vis.visible, top_nodes(mesh) & cam.in_view(uv, z))
    assert vis.in_view[top_nodes(mesh)].sum() == (top_nodes(mesh) & ~out).sum()
    near = top_camera(CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5, min_depth=0.495))
    assert not visible_nodes(near, mesh).visible.any()  # every node is nearer than 0.495 m


def test_scene_visibility_follows_refits_of_tissue_and_tool():
    mesh = slab()
    cam = top_camera()
    shaft = instrument_mesh((-0.2, 0.0, 0.15), (-0.01, 0.0, 0.06), [(0.01, 0.005, 0.05)])
    away = TriangleMesh(shaft.vertices + np.float32([0.0, 0.5, 0.0]), shaft.faces)
    scene = Scene()
    scene.set("tissue", mesh)
    scene.set("tool", away)
    free = visible_nodes(cam, mesh).visible
    np.testing.assert_array_equal(scene.visible_nodes(cam, "tissue").visible, free)
    # the tool moves over the tissue: the nodes under it are hidden
    scene.update("tool", shaft.vertices)
    with_tool = scene.visible_nodes(cam, "tissue")
    hidden = free & ~with_tool.visible
    assert hidden.sum() >= 5 and (with_tool.code[hidden] == CODE_OCCLUDED).all()
    np.testing.assert_array_equal(
        with_tool.visible, visible_nodes(cam, mesh, occluders=[shaft]).visible
    )
    # the tissue slides and lifts under the tool: the result follows the new positions
    x = mesh.nodes + np.float32([0.03, 0.01, 0.02])
    x[:, 2] += 0.02 * (x[:, 0] > 0.04)
    scene.update("tissue", x)
    moved = scene.visible_nodes(cam, "tissue")
    np.testing.assert_array_equal(moved.visible, visible_nodes(cam, mesh, x, [shaft]).visible)
    assert (moved.visible != with_tool.visible).any()
    fresh = render_depth(cam, {"tissue": tissue_surface(mesh, x), "tool": shaft})
    np.testing.assert_array_equal(scene.render(cam).object_id, fresh.object_id)


@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_batch_visibility_equals_one_query_per_scene(device):
    from dissect_env.sensing.scene import BatchVisibility

    if device == "cuda" and not wp.is_cuda_available():
        pytest.skip("no CUDA device")
    shaft = instrument_mesh((-0.2, 0.0, 0.15), (-0.01, 0.0, 0.06), [(0.01, 0.005, 0.05)])
    meshes = [slab(), slab(divisions=(6, 8, 2)), slab(size=(0.08, 0.06, 0.03))]
    cams = [top_camera(), Camera.look_at((0.05, -0.2, 0.4), (0.0, 0.0, 0.0), intrinsics=SMALL)]
    scenes = []
    for k, m in enumerate(meshes):
        scene = Scene(device)
        scene.set("tissue", m, m.nodes + np.float32([0.0, 0.0, 0.005 * k]))
        if k != 1:  # scenes with different numbers of objects
            scene.set("tool", shaft)
        scene.set("board", board(top=-0.001))
        scenes.append(scene)
    batch = BatchVisibility(device)
    for rnd in range(3):
        cameras = [cams[(k + rnd) % 2] for k in range(len(scenes))]
        got = batch(scenes, cameras, "tissue")
        assert len(got) == len(scenes)
        for scene, cam, vis in zip(scenes, cameras, got, strict=True):
            ref = scene.visible_nodes(cam, "tissue")
            np.testing.assert_array_equal(vis.code, ref.code)
            np.testing.assert_array_equal(vis.visible, ref.visible)
            assert vis.fraction == ref.fraction
        assert any(v.num_visible > 0 for v in got) and any((v.code == 3).any() for v in got)
        # refit a tissue, then replace one (the packed connectivity is rebuilt)
        x = meshes[0].nodes + np.float32([0.01, 0.0, 0.02 * (rnd + 1)])
        scenes[0].update("tissue", x)
        if rnd == 1:
            meshes[2] = slab(divisions=(5, 5, 1))
            scenes[2].set("tissue", meshes[2])
    with pytest.raises(ValueError, match="cameras"):
        batch(scenes, cams[:1], "tissue")
    with pytest.raises(ValueError, match="name"):
        batch(scenes, [cams[0]] * 3, "board")


# ----------------------------------------------------------------------------- shapes
def enclosed_volume(m: TriangleMesh) -> float:
    p = m.vertices.astype(np.float64)[m.faces]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def is_closed(m: TriangleMesh) -> bool:
    e = m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).astype(np.int64)
    fwd = set(map(tuple, e))
    return len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)


def test_occluder_shapes_are_closed_outward_and_of_the_right_size():
    p0, p1, r, n = np.array([0.01, 0.02, 0.03]), np.array([0.05, -0.04, 0.13]), 0.004, 12
    length = np.linalg.norm(p1 - p0)
    prism = 0.5 * n * r * r * math.sin(2 * math.pi / n) * length
    cyl = cylinder(p0, p1, r, segments=n)
    assert is_closed(cyl)
    assert enclosed_volume(cyl) == pytest.approx(prism, rel=1e-5)
    cap = capsule(p0, p1, r, segments=32, rings=8)
    assert is_closed(cap)
    exact = math.pi * r * r * length + 4 / 3 * math.pi * r**3
    assert 0.96 * exact < enclosed_volume(cap) < exact  # inscribed polyhedron
    b = board((0.3, 0.2), thickness=0.01, top=-0.005)
    assert is_closed(b) and enclosed_volume(b) == pytest.approx(0.3 * 0.2 * 0.01, rel=1e-5)
    assert b.vertices[:, 2].max() == pytest.approx(-0.005)
    tool = instrument_mesh(p0, p1, [p1 + np.array([0.01, 0, 0]), p1 + np.array([0, 0.01, 0])])
    assert is_closed(tool) and enclosed_volume(tool) > 0
    q = quad((0, 0, 0), (0.1, 0, 0), (0, 0.2, 0), divisions=(2, 3))
    assert q.num_faces == 12 and (q.face_normals()[:, 2] > 0.999).all()
    assert merge([cyl, q]).num_faces == cyl.num_faces + 12


# ----------------------------------------------------------------------------- noise
def wall_render(distance: float, intrinsics: CameraIntrinsics = SMALL):
    cam = top_camera(intrinsics, distance)
    wall = quad((-5.0, -5.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0))
    return cam, render_depth(cam, [wall])


def test_depth_noise_sigma_follows_the_quadratic_rms_formula():
    k = CameraIntrinsics(160, 120, fx=426.2, fy=426.2, cx=79.5, cy=59.5)
    noise = DepthNoise(edge_dropout=0.0)
    sig = float(noise.sigma(0.45, D435_DEPTH_848x480.fx))
    assert 1e-3 < sig < 2e-3  # documented: about 1.4 mm at 0.45 m at 848 x 480
    for distance in (0.45, 0.9):
        cam, r = wall_render(distance, k)
        d = noisy_depth(r, cam, np.random.default_rng(3), noise)
        assert (d > 0).all()  # head-on, no edges: nothing dropped
        err = d.astype(np.float64) - r.depth
        expect = noise.coefficient(k.fx) * distance**2
        assert err.std() == pytest.approx(expect, rel=0.03)
        assert abs(err.mean()) < 4 * expect / math.sqrt(err.size)
    # tilted plane: the error divided by sigma(z) is a unit normal at every depth
    cam = Camera.look_at((0.0, -0.5, 0.5), (0.0, 0.0, 0.0), intrinsics=k)
    r = render_depth(cam, [quad((-5.0, -5.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0))])
    d = noisy_depth(r, cam, 11, noise)
    ok = d > 0
    assert np.ptp(r.depth[ok]) > 0.2
    z = (d[ok] - r.depth[ok]) / noise.sigma(r.depth[ok], k.fx)
    assert z.std() == pytest.approx(1.0, rel=0.03)


def test_same_seed_same_noise_other_seed_other_noise():
    cam, r = wall_render(0.45)
    a = simulate_d435(r, cam, 5)
    b = simulate_d435(r, cam, np.random.default_rng(5))
    c = simulate_d435(r, cam, 6)
    assert a.dtype == np.uint16
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()
    # integer mm: the noiseless image is the rounded ideal depth
    q = simulate_d435(r, cam, 0, NOISELESS)
    np.testing.assert_array_equal(q, np.rint(r.depth * 1000).astype(np.uint16))
    pts = depth_to_point_cloud(cam, q)
    assert np.abs(pts[:, 2]).max() <= 0.0005 + 1e-6


def test_grazing_and_edge_dropout_follow_their_probabilities():
    k = CameraIntrinsics(160, 120, fx=100.0, fy=100.0, cx=79.5, cy=59.5, min_depth=0.05)
    cam = Camera.look_at((0.0, -0.6, 0.12), (0.0, 0.0, 0.0), intrinsics=k)
    r = render_depth(cam, [quad((-5.0, -5.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0))])
    noise = DepthNoise(subpixel=0.0, edge_dropout=0.0)
    angle = np.degrees(np.arccos(r.cos_incidence[r.hit]))
    assert angle.min() < 70 and angle.max() > 80
    p = np.clip((angle - 70.0) / 15.0, 0.0, 1.0)
    drops = np.stack([noisy_depth(r, cam, s, noise)[r.hit] == 0 for s in range(8)])
    assert drops.mean() == pytest.approx(p.mean(), abs=0.01)
    assert not drops[:, angle < 69.9].any() and drops[:, angle > 85.1].all()

    cam = top_camera()
    objs = [
        quad((-1.0, -1.0, 0.0), (2.0, 0.0, 0.0), (0.0, 2.0, 0.0)),
        box((-0.05,) * 3, (0.05,) * 3),
    ]
    r = render_depth(cam, objs)
    d = noisy_depth(r, cam, 0, DepthNoise(subpixel=0.0, edge_dropout=1.0))
    obj = r.object_id
    edge = np.zeros_like(r.hit)
    edge[1:] |= obj[1:] != obj[:-1]
    edge[:-1] |= obj[1:] != obj[:-1]
    edge[:, 1:] |= obj[:, 1:] != obj[:, :-1]
    edge[:, :-1] |= obj[:, 1:] != obj[:, :-1]
    assert edge.sum() > 40
    np.testing.assert_array_equal(d == 0, edge)


def test_stereo_shadow_marks_what_the_second_imager_cannot_see():
    cam = top_camera(height=0.45)
    floor = quad((-1.0, -1.0, 0.0), (2.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    r = render_depth(cam, [floor], stereo_baseline=0.05)
    # a floor point at column u is seen by the right imager at u - fx B / z: the left band
    band = np.arange(SMALL.width) < SMALL.fx * 0.05 / 0.45 - 0.5
    np.testing.assert_array_equal(r.shadow, np.broadcast_to(band, r.shadow.shape))
    r = render_depth(
        cam, [floor, box((-0.02, -0.02, 0.0), (0.02, 0.02, 0.15))], stereo_baseline=0.05
    )
    behind = r.shadow & ~band
    assert behind.sum() > 5
    assert (r.object_id[behind] == 0).all()  # only floor pixels fall in the shadow
    cols = np.nonzero(r.mask("1").any(axis=0))[0]
    assert (np.nonzero(behind.any(axis=0))[0] < cols.min()).all()  # on the box's left side
    d = noisy_depth(r, cam, 0, DepthNoise(subpixel=0.0, edge_dropout=0.0))
    assert (d[r.shadow] == 0).all()
    assert render_depth(cam, [floor]).shadow is None


def test_point_cloud_in_the_board_frame_and_mask():
    cam, r = wall_render(0.45)
    frame = np.eye(4)
    frame[:3, 3] = (0.01, 0.02, -0.03)  # the board frame sits 3 cm below the world origin
    pts = depth_to_point_cloud(cam, r.depth, frame=frame)
    assert pts.shape == (SMALL.width * SMALL.height, 3)
    np.testing.assert_allclose(pts[:, 2], 0.03, atol=1e-6)
    mask = np.zeros(r.depth.shape, dtype=bool)
    mask[10:20, 5:9] = True
    sub, pix = depth_to_point_cloud(cam, quantize_depth(r.depth), mask=mask, return_pixels=True)
    assert sub.shape == (40, 3) and pix[:, 0].min() == 5 and pix[:, 1].max() == 19
    np.testing.assert_allclose(sub[:, 2], 0.0, atol=6e-4)


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_value_errors():
    mesh = slab((0.02, 0.02, 0.01), (2, 2, 1))
    cam = top_camera()
    with pytest.raises(ValueError, match="device"):
        Scene(device="gpu")
    with pytest.raises(ValueError, match="camera"):
        visible_nodes("camera", mesh)
    with pytest.raises(ValueError, match="positions"):
        visible_nodes(cam, mesh, positions=np.zeros((3, 3)))
    bad = mesh.nodes.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="positions"):
        visible_nodes(cam, mesh, positions=bad)
    with pytest.raises(ValueError, match="occluders"):
        visible_nodes(cam, mesh, occluders=[np.zeros((3, 3))])
    with pytest.raises(ValueError, match="max_cos"):
        visible_nodes(cam, mesh, max_cos=3.0)
    with pytest.raises(ValueError, match="facing"):
        visible_nodes(cam, mesh, facing="normal")
    with pytest.raises(ValueError, match="objects"):
        render_depth(cam, [])
    with pytest.raises(ValueError, match="faces"):
        TriangleMesh(np.zeros((3, 3)), [[0, 1, 3]])
    with pytest.raises(ValueError, match="p0, p1"):
        cylinder((0, 0, 0), (0, 0, 0), 0.01)
    with pytest.raises(ValueError, match="radius"):
        capsule((0, 0, 0), (0, 0, 1), -0.01)
    scene = Scene()
    scene.set("board", board())
    with pytest.raises(ValueError, match="name"):
        scene.update("tissue", mesh.nodes)
    with pytest.raises(ValueError, match="TetMesh"):
        scene.visible_nodes(cam, "board")
    with pytest.raises(ValueError, match="positions"):
        scene.update("board", np.zeros((7, 3)))
    with pytest.raises(ValueError, match="stereo_baseline"):
        scene.render(cam, stereo_baseline=-1.0)
    r = scene.render(cam)
    with pytest.raises(ValueError, match="rng"):
        noisy_depth(r, cam, None)
    with pytest.raises(ValueError, match="render"):
        noisy_depth(r, top_camera(D435_DEPTH_848x480), 0)
    with pytest.raises(ValueError, match="edge_dropout"):
        DepthNoise(edge_dropout=1.5)
    with pytest.raises(ValueError, match="grazing"):
        DepthNoise(grazing_start=1.0, grazing_end=0.5)
    with pytest.raises(ValueError, match="NaN"):
        quantize_depth(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="mask"):
        depth_to_point_cloud(cam, r.depth, mask=np.ones((2, 2), dtype=bool))
    with pytest.raises(ValueError, match="frame"):
        depth_to_point_cloud(cam, r.depth, frame=np.ones((4, 4)))
    with pytest.raises(ValueError, match="name"):
        r.mask("tool")
    assert CODE_VISIBLE == 0


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_cuda_gives_the_cpu_results():
    mesh = slab()
    cam = Camera.look_at((0.05, -0.2, 0.4), (0.0, 0.0, 0.0), intrinsics=SMALL)
    shaft = instrument_mesh((-0.2, 0.0, 0.15), (-0.01, 0.0, 0.06), [(0.01, 0.005, 0.05)])
    x = mesh.nodes + np.float32([0.0, 0.0, 0.01])
    a = visible_nodes(cam, mesh, x, [shaft], device="cpu")
    b = visible_nodes(cam, mesh, x, [shaft], device="cuda")
    np.testing.assert_array_equal(a.code, b.code)
    objs = {"tissue": tissue_surface(mesh, x), "tool": shaft, "board": board(top=-0.001)}
    ra = render_depth(cam, objs, device="cpu", stereo_baseline=0.05)
    rb = render_depth(cam, objs, device="cuda", stereo_baseline=0.05)
    np.testing.assert_array_equal(ra.object_id, rb.object_id)
    np.testing.assert_allclose(ra.depth, rb.depth, atol=1e-6)
    assert (ra.shadow != rb.shadow).mean() < 0.01
