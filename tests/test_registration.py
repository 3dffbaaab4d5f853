"""dissect_env.sensing.registration: non-rigid registration of the rest surface to a cloud."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from dissect_env.sensing.registration import Registration, RegistrationConfig, register_surface
from dissect_env.tissue import box_mesh

EYE = np.array([0.1, -0.2, 0.4])


@pytest.fixture(scope="module")
def block():
    return box_mesh((0.06, 0.04, 0.02), (15, 10, 5), origin=(-0.03, -0.02, 0.0))


@pytest.fixture(scope="module")
def plate():
    return box_mesh((0.08, 0.04, 0.006), (20, 10, 2), origin=(-0.04, -0.02, 0.0))


def seen_cloud(mesh, deformed, count=30000, seed=0, eye=EYE):
    """Points sampled evenly on the deformed surface where it faces `eye` (no occlusion test)."""
    tm = trimesh.Trimesh(deformed, mesh.faces, process=False)
    pts, fi = trimesh.sample.sample_surface_even(tm, count, seed=seed)
    keep = np.einsum("ij,ij->i", tm.face_normals[fi], eye - pts) > 0
    return pts[keep]


def rigid(mesh):
    x = mesh.nodes.astype(np.float64)
    r = Rotation.from_rotvec([0.05, -0.03, 0.08]).as_matrix()
    c = x.mean(axis=0)
    return (x - c) @ r.T + c + np.array([0.004, -0.003, 0.006])


def test_rigid_motion_recovered(block):
    moved = rigid(block)
    cloud = seen_cloud(block, moved)
    reg = register_surface(
        block.nodes, block.faces, cloud, config=RegistrationConfig(viewpoint=tuple(EYE))
    )
    assert isinstance(reg, Registration)
    assert reg.displacement.dtype == np.float32 and reg.displacement.shape == (block.num_nodes, 3)
    assert np.isfinite(reg.displacement).all()
    err = np.linalg.norm(reg.displacement - (moved - block.nodes), axis=1)[reg.matched]
    assert np.median(err) < 0.5e-3
    assert reg.residual < 0.1e-3
    # Every node on a face the camera sees is matched; unmatched ones have zero displacement.
    normals = block.vertex_normals(moved)
    seen = block.surface_mask() & (np.einsum("ij,ij->i", normals, EYE - moved) > 0.2)
    assert reg.matched[seen].all()
    assert not reg.matched[~block.surface_mask()].any()
    assert (reg.displacement[~reg.matched] == 0).all()
    # The bottom, turned away from the camera, is not matched.
    assert not reg.matched[block.bottom_nodes(0.9)].any()  # edge nodes lie on seen sides too


def bend(mesh, amount):
    """A smooth lift of the +x end of a plate, `amount` metres at the tip, roughly isometric."""
    x = mesh.nodes.astype(np.float64)
    x0, length = x[:, 0].min(), np.ptp(x[:, 0])
    s = (x[:, 0] - x0) / length
    angle = amount / length * s  # the mid-surface's slope grows along the plate
    out = x.copy()
    # Mid-surface arc with that slope, by integrating its tangent; offsets along the normal.
    grid = np.linspace(0.0, 1.0, 401)
    ang = amount / length * grid
    cx = np.concatenate([[0], np.cumsum(np.cos(ang[1:]) * np.diff(grid))]) * length
    cz = np.concatenate([[0], np.cumsum(np.sin(ang[1:]) * np.diff(grid))]) * length
    px, pz = np.interp(s, grid, cx), np.interp(s, grid, cz)
    out[:, 0] = x0 + px - np.sin(angle) * x[:, 2]
    out[:, 2] = pz + np.cos(angle) * x[:, 2]
    return out


def test_smooth_bend_upper_part_visible(plate):
    deformed = bend(plate, 0.03)
    true = deformed - plate.nodes
    assert np.linalg.norm(true, axis=1).max() > 0.015  # a real deformation, not a nudge
    top = np.array([0.0, 0.0, 0.5])
    cloud = seen_cloud(plate, deformed, eye=top)
    tm = trimesh.Trimesh(deformed, plate.faces, process=False)
    pts, fi = trimesh.sample.sample_surface_even(tm, 30000, seed=1)
    cloud = pts[tm.face_normals[fi][:, 2] > 0.7]  # the upper face only
    reg = register_surface(plate.nodes, plate.faces, cloud, config=RegistrationConfig())
    err = np.linalg.norm(reg.displacement - true, axis=1)
    upper = plate.surface_mask() & (plate.nodes[:, 2] > 0.0059)
    assert reg.matched[upper].mean() > 0.9
    assert np.median(err[reg.matched]) < 1.5e-3
    assert np.percentile(err[reg.matched], 90) < 3e-3
    # Hidden bottom: never matched, zero displacement.
    bottom = plate.bottom_nodes()
    assert bottom.sum() > 50 and not reg.matched[bottom].any()
    assert (reg.displacement[bottom] == 0).all()
    # Normal error is small: the shape is found even where sliding is not observable.
    assert reg.residual < 0.2e-3


def test_noise_and_outliers(block):
    moved = rigid(block)
    rng = np.random.default_rng(3)
    cloud = seen_cloud(block, moved)
    cloud = cloud + rng.normal(0.0, 0.5e-3, cloud.shape)
    tool = moved[np.argmax(moved[:, 2])] + np.array([0.0, 0.0, 0.025])
    cluster = tool + rng.normal(0.0, 0.004, (800, 3))
    cloud = np.concatenate([cloud, cluster])
    reg = register_surface(
        block.nodes, block.faces, cloud, config=RegistrationConfig(viewpoint=tuple(EYE))
    )
    err = np.linalg.norm(reg.displacement - (moved - block.nodes), axis=1)[reg.matched]
    assert reg.matched.sum() > 250
    assert np.median(err) < 0.8e-3
    assert np.percentile(err, 90) < 1.5e-3
    assert np.isfinite(reg.residual) and reg.residual < 0.5e-3


def test_init_displacement_and_candidates(block):
    moved = rigid(block)
    cloud = seen_cloud(block, moved)
    cfg = RegistrationConfig(viewpoint=tuple(EYE))
    start = moved - block.nodes
    reg = register_surface(block.nodes, block.faces, cloud, config=cfg, init_displacement=start)
    err = np.linalg.norm(reg.displacement - start, axis=1)[reg.matched]
    assert np.median(err) < 0.2e-3 and reg.iterations <= 12
    cand = block.surface_mask() & (block.nodes[:, 0] > 0.0)
    reg = register_surface(block.nodes, block.faces, cloud, candidates=cand, config=cfg)
    assert reg.matched.any() and not reg.matched[~cand].any()


def test_bad_inputs(block):
    nodes, faces = block.nodes, block.faces
    cloud = seen_cloud(block, block.nodes.astype(np.float64), count=2000)
    with_nan = nodes.astype(np.float64)
    with_nan[3, 1] = np.nan
    cases = [
        (dict(rest_nodes=nodes[:, :2]), "rest_nodes"),
        (dict(rest_nodes=with_nan), "rest_nodes"),
        (dict(faces=faces.astype(float)), "faces"),
        (dict(faces=faces + nodes.shape[0]), "faces"),
        (dict(faces=np.zeros((0, 3), int)), "faces"),
        (dict(cloud=np.zeros((0, 3))), "cloud"),
        (dict(cloud=np.full((10, 3), np.nan)), "cloud"),
        (dict(cloud=cloud[:, :2]), "cloud"),
        (dict(candidates=np.ones(3, bool)), "candidates"),
        (dict(candidates=np.ones(nodes.shape[0], int)), "candidates"),
        (dict(init_displacement=np.zeros((4, 3))), "init_displacement"),
        (dict(config="fast"), "config"),
    ]
    for kwargs, name in cases:
        args = dict(rest_nodes=nodes, faces=faces, cloud=cloud) | kwargs
        with pytest.raises(ValueError, match=name):
            register_surface(**args)
    for field, value in [
        ("stiffness", ()),
        ("stiffness", (1.0, 3.0)),
        ("iterations", 0),
        ("max_distance", -1.0),
        ("initial_scale", 0.001),
        ("normal_cos", 1.5),
        ("voxel_size", float("nan")),
        ("normal_neighbors", 2),
        ("viewpoint", (0.0, 1.0)),
        ("anderson", -1),
        ("max_scale", 0.5),
    ]:
        with pytest.raises(ValueError, match=field):
            RegistrationConfig(**{field: value})


def test_no_overlap_returns_nothing_matched(block):
    far = seen_cloud(block, block.nodes + np.array([0.5, 0.0, 0.0]), count=3000)
    cfg = RegistrationConfig(initial_scale=0.01)  # far beyond any robust scale
    reg = register_surface(block.nodes, block.faces, far, config=cfg)
    assert not reg.matched.any() and reg.residual == 0.0
    assert np.isfinite(reg.displacement).all() and (reg.displacement == 0).all()
