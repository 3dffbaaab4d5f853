"""Random tissues, phantoms and region sampling (paper Section III-A, IV-B)."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from dissect_env.tissue import (
    PHANTOMS,
    RAB,
    MeshError,
    RegionWeights,
    TissueConfig,
    generate_tissue,
    mesh_quality,
    phantom,
    sample_region,
)
from dissect_env.tissue.random_tissue import bend
from dissect_env.tissue.regions import VISIBLE_BOUNDS, SurfaceGeodesics

SEEDS = range(8)


@pytest.fixture(scope="module")
def tissues():
    return [generate_tissue(rng=s) for s in SEEDS]


def test_tissues_are_valid_meshes(tissues):
    for mesh in tissues:
        assert (mesh.volumes() > 0).all()
        surf = mesh.to_trimesh()
        assert surf.is_watertight and surf.is_winding_consistent
        assert surf.volume == pytest.approx(mesh.volumes().sum(), rel=1e-4)
        q = mesh_quality(mesh)
        assert q.min_dihedral_deg > 8.0
        assert q.min_radius_ratio > 0.1


def test_edge_lengths_near_voxel_size(tissues):
    means = [m.edge_lengths().mean() for m in tissues]
    assert np.allclose(means, 0.3 / 64, rtol=0.08)
    for m in tissues:
        el = m.edge_lengths()
        assert el.min() > 0.25 * 0.0047 and el.max() < 3.0 * 0.0047


def test_thickness_below_20mm():
    flat = dataclasses.replace(
        TissueConfig(), twist=(0, 0), bend=(0, 0), thickness=(0.0195, 0.0199)
    )
    for seed in range(3):
        mesh = generate_tissue(flat, rng=seed)
        assert 0.0195 - 1e-6 <= np.ptp(mesh.nodes[:, 2]) < 0.020
    # With twist and bend, measure the thickness as the distance from each top node to the
    # bottom surface.
    for mesh in [generate_tissue(rng=s) for s in range(3)]:
        top = mesh.vertex_normals()[:, 2] > 0.9
        bottom = mesh.bottom_nodes(0.9)
        d = np.linalg.norm(mesh.nodes[top][:, None] - mesh.nodes[bottom][None], axis=2).min(1)
        assert d.max() < 0.020


def test_same_seed_same_mesh_and_fits_grid(tissues):
    again = generate_tissue(rng=3)
    assert np.array_equal(again.nodes, tissues[3].nodes)
    assert np.array_equal(again.tets, tissues[3].tets)
    assert tissues[3].nodes.shape != tissues[4].nodes.shape
    for m in tissues:
        centre = 0.5 * (m.nodes.min(0) + m.nodes.max(0))
        assert np.allclose(centre, 0.0, atol=1e-6)
        assert (np.ptp(m.nodes, axis=0) < 0.3 - 0.04).all()


def test_too_large_tissue_raises():
    big = dataclasses.replace(TissueConfig(), radius=(0.14, 0.15), edge_length=0.02)
    with pytest.raises(MeshError, match="does not fit"):
        generate_tissue(big, rng=0)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="thickness"):
        TissueConfig(thickness=(0.01, 0.03))
    with pytest.raises(ValueError, match="radius"):
        TissueConfig(radius=(0.05, 0.01))
    with pytest.raises(ValueError, match="rng"):
        generate_tissue(rng="seed")
    with pytest.raises(ValueError, match="config"):
        generate_tissue(config={"radius": (0.01, 0.02)})


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 1.0])
def test_region_fraction_exact(tissues, fraction):
    mesh = tissues[0]
    mask = sample_region(mesh, fraction, rng=1)
    assert abs(int(mask.sum()) - fraction * mesh.surface_nodes.size) <= 1
    assert not mask[~mesh.surface_mask()].any()


@pytest.mark.parametrize("fraction", [0.05, 0.5, 1.0])
def test_region_within_a_mask(tissues, fraction):
    mesh = tissues[0]
    bottom = mesh.bottom_nodes()
    mask = sample_region(mesh, fraction, rng=3, within=bottom)
    assert not mask[~bottom].any()
    assert abs(int(mask.sum()) - fraction * bottom[mesh.surface_nodes].sum()) <= 1
    with pytest.raises(ValueError, match="within"):
        sample_region(mesh, 0.2, rng=3, within=np.zeros(mesh.num_nodes, dtype=bool))
    with pytest.raises(ValueError, match="within"):
        sample_region(mesh, 0.2, rng=3, within=bottom[:5])


def test_region_same_seed_same_mask(tissues):
    a = sample_region(tissues[1], 0.2, rng=7)
    b = sample_region(tissues[1], 0.2, rng=7)
    c = sample_region(tissues[1], 0.2, rng=8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def _surface_components(mesh, mask):
    f = mesh.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[mask[e[:, 0]] & mask[e[:, 1]]]
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(mesh.num_nodes,) * 2)
    _, labels = connected_components(g, directed=False)
    return np.unique(labels[mask]).size


@pytest.mark.parametrize("seed", range(6))
def test_region_connected_without_noise(tissues, seed):
    mesh = tissues[seed]
    for frac in (0.05, 0.25, 0.5):
        mask = sample_region(mesh, frac, rng=seed, weights=RegionWeights(1.0, 1.5, 0.0))
        assert _surface_components(mesh, mask) == 1


def test_noise_can_split_regions(tissues):
    # With a dominant Perlin term, some draws give several components (paper Fig. 4a).
    splits = [
        _surface_components(m, sample_region(m, 0.3, rng=s, weights=RegionWeights(0.1, 0.1, 2.0)))
        for s, m in enumerate(tissues)
    ]
    assert max(splits) > 1


def test_region_bad_inputs(tissues):
    mesh = tissues[0]
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="fraction"):
            sample_region(mesh, bad, rng=0)
    interior = int(np.flatnonzero(~mesh.surface_mask())[0])
    with pytest.raises(ValueError, match="center"):
        sample_region(mesh, 0.2, rng=0, center=interior)
    with pytest.raises(ValueError, match="positions"):
        sample_region(mesh, 0.2, rng=0, positions=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="w_n"):
        RegionWeights(1.0, -1.0, 0.0)


def test_geodesic_exceeds_straight_line_on_bent_shape():
    cfg = dataclasses.replace(
        TissueConfig(),
        twist=(0, 0),
        bend=(3.0, 3.0),
        outline_noise=(0, 0),
        thickness=(0.008, 0.008),
    )
    bent = generate_tissue(cfg, rng=0)
    flat = generate_tissue(dataclasses.replace(cfg, bend=(0, 0)), rng=0)
    assert np.array_equal(bent.tets, flat.tets)  # same draws, same node numbering
    s = flat.surface_nodes
    y = flat.nodes.astype(np.float64)
    top = s[y[s, 2] > y[:, 2].max() - 1e-6]
    # The two top nodes farthest apart: the two ends of the flap.
    d = np.linalg.norm(y[top][:, None] - y[top][None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    a, b = int(top[i]), int(top[j])
    flat_geo = SurfaceGeodesics.build(flat).distance(a)[np.searchsorted(s, b)]
    assert flat_geo == pytest.approx(d[i, j], rel=0.05)  # on a plane: the straight line
    x = bent.nodes.astype(np.float64)
    bent_geo = SurfaceGeodesics.build(bent).distance(a)[np.searchsorted(s, b)]
    # Bending keeps the mid-surface length; the top face shortens by at most (R - t/2) / R.
    assert 0.8 * flat_geo < bent_geo < 1.2 * flat_geo
    assert bent_geo > 1.3 * np.linalg.norm(x[a] - x[b])


def test_bend_keeps_thickness():
    x = np.array([[0.0, 0, 0], [0.0, 0, 0.01], [0.05, 0, 0], [0.05, 0, 0.01], [-0.05, 0, 0]])
    y = bend(x, 1.0)
    assert np.linalg.norm(y[2] - y[3]) == pytest.approx(0.01)
    assert np.linalg.norm(y[0] - y[1]) == pytest.approx(0.01)


def test_visible_region_on_deformed_positions(tissues):
    mesh = tissues[2]
    lifted = mesh.nodes + np.array([0, 0, 0.01], dtype=np.float32)
    w = RegionWeights(1.0, 0.3, 0.0)
    a = sample_region(mesh, 0.4, rng=3, weights=w, bounds=VISIBLE_BOUNDS)
    b = sample_region(mesh, 0.4, rng=3, weights=w, bounds=VISIBLE_BOUNDS, positions=lifted)
    assert np.array_equal(a, b)  # geodesics and normals do not change under a translation
    squashed = mesh.nodes * np.array([1.0, 1.0, 0.2], dtype=np.float32)
    c = sample_region(mesh, 0.4, rng=3, weights=w, bounds=VISIBLE_BOUNDS, positions=squashed)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("name", sorted(PHANTOMS))
def test_phantoms(name):
    spec = PHANTOMS[name]
    for k, cfg in enumerate(spec.configs):
        mesh, attached = phantom(name, k)
        assert np.ptp(mesh.nodes[:, 2]) == pytest.approx(spec.thickness, rel=1e-5)
        assert mesh.nodes[:, 2].min() == pytest.approx(0.0, abs=1e-7)
        assert (np.abs(mesh.nodes[:, :2]) < RAB.size / 2).all()  # on the board
        assert attached.any() and np.allclose(mesh.nodes[attached, 2], 0.0, atol=1e-7)
        # Grasp points lie on the phantom and away from the stitches.
        for gx, gy in cfg.grasp_points:
            d = np.linalg.norm(mesh.nodes[:, :2] - np.array([gx, gy]), axis=1)
            assert d.min() < 0.005
            assert np.linalg.norm(mesh.nodes[attached, :2] - [gx, gy], axis=1).min() > 0.012
        pre, pre_attached = phantom(name, k, predeformed=True)
        assert np.array_equal(pre_attached, attached)
        assert mesh_quality(pre).min_dihedral_deg > 8.0
        assert np.ptp(pre.nodes[:, 2]) > spec.thickness + 0.005
        assert np.allclose(pre.nodes[attached, 2], 0.0, atol=1e-7)  # stitches off the capsule


def test_phantom_bad_inputs():
    with pytest.raises(ValueError, match="name"):
        phantom("square")
    with pytest.raises(ValueError, match="config"):
        phantom("circle", 5)
    with pytest.raises(ValueError, match="hole"):
        RAB.hole_position((7, 0))
