"""Batched solves of dissect_env.sim equal one-at-a-time solves; CPU equals CUDA when present."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from dissect_env.sim import (
    BatchSolver,
    BoundaryConditions,
    Material,
    StaticSolver,
    displacement_grasp,
    force_grasp,
    select_grasp_nodes,
    solve_batch,
)
from dissect_env.tissue import box_mesh


def _cases():
    """Three tissues that differ in mesh, material model and kind of boundary condition."""
    slab = box_mesh((0.12, 0.08, 0.01), (12, 8, 2))
    thick = box_mesh((0.10, 0.06, 0.02), (10, 6, 3))
    cases = []
    for mesh, mat, kind in (
        (slab, Material(10e3, 0.45, model="stvk"), "lift"),
        (thick, Material(25e3, 0.40, model="neohookean"), "force"),
        (slab, Material(4e3, 0.43, density=1000.0, model="neohookean_log"), "sag"),
    ):
        x = mesh.nodes
        top = float(x[:, 2].max())
        fixed = np.flatnonzero((x[:, 2] < 1e-6) & (x[:, 0] < 0.04))
        grasp = select_grasp_nodes(mesh, (0.09, 0.03, top), 0.012)
        if kind == "lift":
            bcs = displacement_grasp(mesh, fixed, grasp, (0.0, 0.005, 0.03))
        elif kind == "force":
            bcs = force_grasp(mesh, fixed, grasp, (0.02, 0.0, 0.2))
        else:
            bcs = BoundaryConditions(fixed_nodes=fixed, gravity=(0.0, 0.0, -2.0))
        cases.append((mesh, mat, bcs))
    return cases


def test_batch_equals_sequential():
    cases = _cases()
    batch = solve_batch([c[0] for c in cases], [c[1] for c in cases], [c[2] for c in cases])
    for (mesh, mat, bcs), got in zip(cases, batch, strict=True):
        alone = StaticSolver(mesh, mat).solve(bcs)
        assert alone.converged and got.converged, (alone.message, got.message)
        scale = np.abs(alone.displacement).max()
        assert scale > 1e-3
        assert np.abs(got.displacement - alone.displacement).max() <= 1e-5 * scale
        assert got.newton_iterations == alone.newton_iterations


@pytest.mark.parametrize("linear_solver", ["direct", "cg"])
def test_tissues_left_out_of_a_batch_solve_get_none_and_change_nothing(linear_solver):
    """A None in `bcs` leaves that tissue out: the others get the results of the full batch
    (bit for bit with the direct solver; the batched CG's stopping test, every 10
    iterations over the batch, makes them differ within its tolerance), and a batch of None
    solves nothing."""
    cases = _cases()
    meshes, mats, bcs = ([c[k] for c in cases] for k in range(3))
    solver = BatchSolver(meshes, mats, linear_solver=linear_solver)
    full = solver.solve(bcs)

    def same(a, b):
        if linear_solver == "direct":
            np.testing.assert_array_equal(a.displacement, b.displacement)
            assert a.newton_iterations == b.newton_iterations
        else:
            scale = np.abs(b.displacement).max()
            assert np.abs(a.displacement - b.displacement).max() <= 1e-3 * scale

    part = solver.solve([bcs[0], None, bcs[2]])
    assert part[1] is None and all(r.converged for r in full + part[::2])
    for i in (0, 2):
        same(part[i], full[i])
    assert solver.solve([None, None, None]) == [None, None, None]
    again = solver.solve([None, bcs[1], None])  # the idle ones kept nothing stale
    same(again[1], full[1])


def test_batch_warm_start_and_repeated_mesh():
    slab = box_mesh((0.12, 0.08, 0.01), (10, 6, 2))
    x = slab.nodes
    fixed = np.flatnonzero((x[:, 2] < 1e-6) & (x[:, 0] < 0.04))
    grasp = select_grasp_nodes(slab, (0.1, 0.04, 0.01), 0.013)
    lifts = [0.01, 0.02, 0.03]
    solver = BatchSolver([slab] * 3, Material(10e3, 0.45))
    first = solver.solve([displacement_grasp(slab, fixed, grasp, (0, 0, h)) for h in lifts])
    second = solver.solve(
        [displacement_grasp(slab, fixed, grasp, (0, 0, h + 0.005)) for h in lifts], x0=first
    )
    for h, res in zip(lifts, second, strict=True):
        assert res.converged, res.message
        ref = StaticSolver(slab, Material(10e3, 0.45)).solve(
            displacement_grasp(slab, fixed, grasp, (0, 0, h + 0.005))
        )
        assert np.abs(res.displacement - ref.displacement).max() <= 1e-3 * (h + 0.005)
    with pytest.raises(ValueError, match="bcs"):
        solver.solve(first[:2])


@pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
def test_cpu_equals_cuda():
    cases = _cases()
    meshes, mats, bcs = ([c[i] for c in cases] for i in range(3))
    cpu = solve_batch(meshes, mats, bcs, device="cpu", rtol=1e-6)
    gpu = solve_batch(meshes, mats, bcs, device="cuda", rtol=1e-6)
    for a, b in zip(cpu, gpu, strict=True):
        assert a.converged and b.converged, (a.message, b.message)
        scale = np.abs(a.displacement).max()
        assert np.abs(a.displacement - b.displacement).max() <= 1e-3 * scale


_CUDA = pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=_CUDA)])
def test_cg_skipping_idle_tissues_gives_the_same_solutions(device):
    """The batched CG with the idle tissues' rows skipped (the default) solves each tissue as
    the full products do, and as the direct solver (CPU) does."""
    cases = _cases()
    meshes, mats, bcs = ([c[i] for c in cases] for i in range(3))
    runs = {
        skip: solve_batch(
            meshes, mats, bcs, device=device, linear_solver="cg", cg_skip_idle=skip, rtol=1e-5
        )
        for skip in (True, False)
    }
    direct = solve_batch(meshes, mats, bcs, rtol=1e-5)
    assert len({r.newton_iterations for r in runs[True]}) > 1  # tissues finish apart
    for a, b, ref in zip(runs[True], runs[False], direct, strict=True):
        assert a.converged and b.converged, (a.message, b.message)
        scale = np.abs(ref.displacement).max()
        assert np.abs(a.displacement - b.displacement).max() <= 1e-4 * scale
        assert np.abs(a.displacement - ref.displacement).max() <= 1e-3 * scale


def test_concatenated_topology_holds_each_part_shifted_by_its_offsets():
    """`assembly.concatenate` (vectorised) keeps each part's index arrays, shifted by the
    nodes, tets, blocks or entries before it, and its float arrays unchanged."""
    from dissect_env.sim.assembly import concatenate, mesh_topology

    a = mesh_topology(box_mesh((0.12, 0.08, 0.01), (6, 4, 2)))
    b = mesh_topology(box_mesh((0.10, 0.06, 0.02), (5, 3, 3)))
    parts = [a, b, a]
    cat = concatenate(parts)
    n, t, k = cat.node_offsets, cat.tet_offsets, cat.block_offsets
    assert n[-1] == cat.num_nodes == 2 * a.num_nodes + b.num_nodes
    for i, p in enumerate(parts):
        nodes, tets, blocks = slice(n[i], n[i + 1]), slice(t[i], t[i + 1]), slice(k[i], k[i + 1])
        np.testing.assert_array_equal(cat.nodes[nodes], p.nodes)
        np.testing.assert_array_equal(cat.dm_inv[tets], p.dm_inv)
        np.testing.assert_array_equal(cat.tets[tets], p.tets + n[i])
        np.testing.assert_array_equal(cat.cols[blocks], p.cols + n[i])
        np.testing.assert_array_equal(cat.block_row[blocks], p.block_row + n[i])
        np.testing.assert_array_equal(cat.diag_index[nodes], p.diag_index + k[i])
        np.testing.assert_array_equal(cat.row_ptr[n[i] : n[i + 1] + 1], p.row_ptr + k[i])
        np.testing.assert_array_equal(cat.blk_ptr[k[i] : k[i + 1] + 1], p.blk_ptr + 16 * t[i])
        np.testing.assert_array_equal(cat.blk_src[16 * t[i] : 16 * t[i + 1]], p.blk_src + 16 * t[i])
        np.testing.assert_array_equal(cat.node_ptr[n[i] : n[i + 1] + 1], p.node_ptr + 4 * t[i])
        np.testing.assert_array_equal(cat.node_src[4 * t[i] : 4 * t[i + 1]], p.node_src + 4 * t[i])
    assert all(getattr(cat, f).dtype == np.int32 for f in ("tets", "cols", "blk_src", "row_ptr"))
