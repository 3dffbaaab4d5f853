"""The grid symmetries (`banet.symmetry`) against voxelizing a mirrored or turned tissue."""

import numpy as np
import pytest
import torch
from small_samples import SMALL

from banet.data import open_dataset
from banet.generate import generate
from banet.grid import GridSpec
from banet.symmetry import (
    SYMMETRIES,
    Symmetry,
    invert_field,
    random_symmetry,
    symmetric_probabilities,
    transform_field,
    transform_input,
)
from banet.voxelize import _EXACT_BAND_VOXELS, label_grid, voxelize
from dissect_env.tissue.mesh import TetMesh


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("sym")
    generate(root / "d", 1, seed=404, config=SMALL, shard_size=1, progress=False)
    return open_dataset(root / "d", "all").raw(0)


def _linear_part(g: Symmetry) -> np.ndarray:
    """The 3x3 map of `g` on world vectors (as `transform_input` acts on the channels)."""
    m = np.eye(3)
    if g.swap:
        m = m[[1, 0, 2]]
    return np.diag([-1.0 if g.mirror_x else 1.0, -1.0 if g.mirror_y else 1.0, 1.0]) @ m


def _interior(a: np.ndarray, g: Symmetry) -> np.ndarray:
    """`a` without cell 0 along each mirrored axis: the mirror keeps that free-space plane in
    place, where voxelizing the mirrored tissue gives the far field of the other side."""
    cut = [slice(None)] * a.ndim
    for axis, on in ((-3, g.mirror_x), (-2, g.mirror_y)):
        if on:
            cut[axis] = slice(1, None)
    return a[tuple(cut)]


@pytest.mark.parametrize("g", SYMMETRIES[1:], ids=str)
def test_transforming_the_grid_equals_voxelizing_the_transformed_tissue(raw, g):
    nodes = raw["nodes"].astype(np.float64)
    centre = 0.5 * (nodes.min(0) + nodes.max(0))
    m = _linear_part(g)
    mesh2 = TetMesh.from_arrays((nodes - centre) @ m.T + centre, raw["tets"])
    u = np.where(raw["visible"][:, None], raw["displacement"].astype(np.float64), 0.0)
    expected = voxelize(mesh2, u @ m.T, raw["visible"])
    original = voxelize(TetMesh.from_arrays(raw["nodes"], raw["tets"]), u, raw["visible"])
    moved = transform_input(torch.from_numpy(original)[None], g)[0].numpy()
    new, moved = _interior(expected, g), _interior(moved, g)
    # Displacement channels and the SDF near the surface are exact up to the mirrored nodes'
    # rounding. Farther out the voxelizer's SDF is the distance to the closest point of the
    # nearest near-surface cell, an approximation whose distance-transform ties break one way:
    # there the two agree in sign and to within a voxel.
    assert np.abs(new[1:] - moved[1:]).max() < 1e-7
    h = GridSpec().voxel_size
    near = np.abs(new[0]) < _EXACT_BAND_VOXELS * h
    assert near.sum() > 200
    assert np.abs(new[0] - moved[0])[near].max() < 1e-6
    assert np.abs(new[0] - moved[0]).max() < h
    assert np.array_equal(np.sign(new[0]), np.sign(moved[0]))
    labels = label_grid(mesh2, raw["attached"])
    moved_labels = transform_field(torch.from_numpy(raw["label"][0]), g).numpy()
    assert moved_labels.sum() == raw["label"].sum() > 0
    assert np.array_equal(labels, moved_labels)


@pytest.mark.parametrize("g", SYMMETRIES, ids=str)
def test_invert_field_undoes_transform_field(g):
    f = torch.randn(2, 1, 8, 8, 4)
    assert torch.equal(invert_field(transform_field(f, g), g), f)


def test_the_group_has_eight_distinct_elements_with_the_identity_first():
    f = torch.randn(8, 8, 4)
    images = [transform_field(f, g) for g in SYMMETRIES]
    assert torch.equal(images[0], f)
    assert len({tuple(im.flatten().tolist()) for im in images}) == 8


def test_random_symmetry_transforms_input_and_label_alike():
    torch.manual_seed(0)
    y = (torch.rand(16, 1, 8, 8, 4) > 0.8).float()
    x = torch.cat([y, y, -y, 2 * y], dim=1)  # channel c a known multiple of the label
    gen = torch.Generator().manual_seed(3)
    xs, ys = random_symmetry(x, y, gen)
    codes = torch.randint(0, 8, (16,), generator=torch.Generator().manual_seed(3))
    assert len(set(codes.tolist())) > 1
    for i, c in enumerate(codes.tolist()):
        g = SYMMETRIES[c]
        assert torch.equal(ys[i], transform_field(y[i], g))
        assert torch.equal(xs[i : i + 1], transform_input(x[i : i + 1], g))
        assert torch.equal(xs[i, 0], ys[i, 0])  # the SDF channel moves with the label


def test_symmetric_probabilities_of_an_invariant_network_are_its_own():
    net = torch.nn.Conv3d(4, 1, 1)
    with torch.no_grad():
        net.weight.zero_()
        net.weight[0, 0] = 1.0  # reads only the SDF, which every symmetry just moves
    x = torch.randn(2, 4, 8, 8, 4)
    assert torch.allclose(symmetric_probabilities(net, x), torch.sigmoid(net(x)), atol=1e-6)


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="x must have shape"):
        transform_input(torch.zeros(1, 3, 4, 4, 4), SYMMETRIES[1])
    with pytest.raises(ValueError, match="field must end"):
        transform_field(torch.zeros(4, 5, 4), SYMMETRIES[1])
    with pytest.raises(ValueError, match="same items"):
        random_symmetry(torch.zeros(2, 4, 4, 4, 4), torch.zeros(3, 1, 4, 4, 4))
