"""Static solves of dissect_env.sim: beam theory, large lifts, material agreement, failures."""

from __future__ import annotations

import numpy as np
import pytest

from dissect_env.sim import (
    BoundaryConditions,
    Material,
    SolverOptions,
    StaticSolver,
    displacement_grasp,
    force_grasp,
    select_grasp_nodes,
)
from dissect_env.sim.solver import nodal_weights
from dissect_env.tissue import box_mesh
from dissect_env.tissue.mesh import signed_volumes


def _slab(divisions=(12, 8, 2)):
    """The benchmark tissue, coarser: clamped over the bottom third, grasped near the far end."""
    mesh = box_mesh((0.12, 0.08, 0.01), divisions)
    x = mesh.nodes
    fixed = np.flatnonzero((x[:, 2] < 1e-6) & (x[:, 0] < 0.04))
    grasp = select_grasp_nodes(mesh, (0.10, 0.04, 0.01), 0.012)
    return mesh, fixed, grasp


def _free_residual_check(solver, res, bcs, rtol):
    """Recompute the documented convergence measure from the returned displacement."""
    f_int = solver.internal_forces(res.displacement).astype(np.float64)
    r = solver.residual(res.displacement, bcs).astype(np.float64)
    cons = bcs.constrained_nodes
    f_ext = np.zeros_like(f_int) if bcs.forces is None else bcs.forces.astype(np.float64)
    reaction = f_int[cons] - f_ext[cons]
    ref = max(np.linalg.norm(f_ext), np.linalg.norm(reaction))
    return np.linalg.norm(r) / ref


def test_cantilever_matches_beam_theory_under_refinement():
    length, side, young, nu, load = 0.1, 0.01, 10e3, 0.3, 1e-4
    inertia = side**4 / 12
    theory = load * length**3 / (3 * young * inertia)
    errors = []
    for n in (1, 2, 4):
        mesh = box_mesh((length, side, side), (10 * n, n, n))
        x = mesh.nodes
        fixed = np.flatnonzero(x[:, 0] < 1e-6)
        tip = np.flatnonzero(x[:, 0] > length - 1e-6)
        forces = np.zeros((mesh.num_nodes, 3))
        forces[tip, 2] = load / tip.size
        res = StaticSolver(mesh, Material(young, nu, model="linear")).solve(
            BoundaryConditions(fixed_nodes=fixed, forces=forces)
        )
        assert res.converged, res.message
        errors.append(abs(res.displacement[tip, 2].mean() - theory) / theory)
    # Linear tets are stiff in bending (locking); the error must fall with refinement.
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.3
    assert errors[2] < 0.6 * errors[1]


@pytest.mark.parametrize("model", ["stvk", "neohookean", "neohookean_log"])
def test_lift_40mm_converges_without_inversion(model):
    mesh, fixed, grasp = _slab()
    bcs = displacement_grasp(mesh, fixed, grasp, (0.0, 0.0, 0.04))
    solver = StaticSolver(mesh, Material(10e3, 0.45, model=model))
    res = solver.solve(bcs)
    assert res.converged, res.message
    assert res.residual <= solver.options.rtol
    assert _free_residual_check(solver, res, bcs, solver.options.rtol) <= 1.5e-4
    np.testing.assert_allclose(
        res.displacement[grasp], np.tile([0, 0, 0.04], (grasp.size, 1)), atol=1e-7
    )
    assert np.abs(res.displacement[fixed]).max() == 0.0
    x = mesh.nodes.astype(np.float64)
    ratio = signed_volumes(x + res.displacement, mesh.tets) / signed_volumes(x, mesh.tets)
    assert ratio.min() > 0.05
    # The flap really moved: the free end rose by a comparable amount.
    assert res.displacement[:, 2].max() > 0.035
    # Energy decreases over the Newton iterations of each load step once the grasp is placed
    # (the first entry of a step is taken before the grasp moves).
    hist, step = res.energy_history, res.history_step
    assert hist.size == step.size >= res.newton_iterations
    for s in np.unique(step):
        e = hist[step == s][1:]
        assert np.all(np.diff(e) <= 1e-6 * np.abs(e).max())


def test_stvk_and_neohookean_agree_at_small_strain_only():
    mesh, fixed, grasp = _slab()
    disp = {}
    for lift in (0.0005, 0.04):
        for model in ("stvk", "neohookean", "neohookean_log", "linear"):
            if model == "linear" and lift > 0.001:
                continue
            bcs = displacement_grasp(mesh, fixed, grasp, (0.0, 0.0, lift))
            res = StaticSolver(mesh, Material(8e3, 0.42, model=model), rtol=1e-6).solve(bcs)
            assert res.converged, res.message
            disp[model, lift] = res.displacement.astype(np.float64)
    small = np.abs(disp["stvk", 0.0005]).max()
    assert np.abs(disp["stvk", 0.0005] - disp["neohookean", 0.0005]).max() < 0.01 * small
    assert np.abs(disp["stvk", 0.0005] - disp["linear", 0.0005]).max() < 0.01 * small
    assert np.abs(disp["neohookean_log", 0.0005] - disp["linear", 0.0005]).max() < 0.01 * small
    # ... and they are different models: at a 40 mm lift they part by more than that.
    large = np.abs(disp["stvk", 0.04]).max()
    assert np.abs(disp["stvk", 0.04] - disp["neohookean", 0.04]).max() > 0.01 * large
    assert np.abs(disp["stvk", 0.04] - disp["neohookean_log", 0.04]).max() > 0.01 * large


def test_warm_start_matches_cold_start():
    mesh, fixed, grasp = _slab()
    solver = StaticSolver(mesh, Material(10e3, 0.45))
    r35 = solver.solve(displacement_grasp(mesh, fixed, grasp, (0, 0, 0.035)))
    bcs = displacement_grasp(mesh, fixed, grasp, (0, 0, 0.04))
    warm = solver.solve(bcs, x0=r35)
    cold = StaticSolver(mesh, Material(10e3, 0.45)).solve(bcs)
    assert warm.converged and cold.converged
    assert warm.newton_iterations < cold.newton_iterations
    assert np.abs(warm.displacement - cold.displacement).max() < 1e-3 * 0.04


def test_direct_and_cg_solvers_agree():
    mesh, fixed, grasp = _slab((8, 6, 2))
    bcs = displacement_grasp(mesh, fixed, grasp, (0, 0, 0.02))
    a = StaticSolver(mesh, Material(10e3, 0.45), linear_solver="direct", rtol=1e-5).solve(bcs)
    b = StaticSolver(mesh, Material(10e3, 0.45), linear_solver="cg", rtol=1e-5).solve(bcs)
    c = StaticSolver(mesh, Material(10e3, 0.45), linear_solver="superlu", rtol=1e-5).solve(bcs)
    assert a.converged and b.converged and c.converged
    assert np.abs(a.displacement - b.displacement).max() < 1e-3 * 0.02
    assert np.abs(a.displacement - c.displacement).max() < 1e-3 * 0.02


def test_force_grasp_and_gravity_equilibrium():
    mesh, fixed, grasp = _slab()
    mat = Material(10e3, 0.45, density=1000.0, model="neohookean")
    bcs = force_grasp(mesh, fixed, grasp, (0.0, 0.0, 0.05), gravity=(0.0, 0.0, -9.81))
    solver = StaticSolver(mesh, mat)
    res = solver.solve(bcs)
    assert res.converged, res.message
    # Global balance: the attachments hold the applied force plus the weight of the free nodes
    # (the weight lumped on the attachment nodes goes straight into them).
    f_int = solver.internal_forces(res.displacement).astype(np.float64)
    weights = nodal_weights(mesh, mat.density, np.array([0.0, 0.0, -9.81]))
    free = np.setdiff1d(np.arange(mesh.num_nodes), fixed)
    applied = np.array([0.0, 0.0, 0.05]) + weights[free].sum(axis=0)
    np.testing.assert_allclose(
        f_int[fixed].sum(axis=0), -applied, atol=2e-3 * np.abs(applied).max()
    )
    sag = solver.solve(BoundaryConditions(fixed_nodes=fixed, gravity=(0.0, 0.0, -9.81)))
    assert sag.converged and sag.displacement[grasp, 2].mean() < 0.0
    assert res.displacement[grasp, 2].mean() > sag.displacement[grasp, 2].mean() + 1e-3


def test_failures_are_reported_without_nan():
    mesh, fixed, grasp = _slab()
    mat = Material(10e3, 0.45)
    # Too few iterations for a large lift.
    res = StaticSolver(mesh, mat, max_iterations=2).solve(
        displacement_grasp(mesh, fixed, grasp, (0, 0, 0.04))
    )
    assert not res.converged and "not converged" in res.message
    assert np.isfinite(res.displacement).all() and np.isfinite(res.residual)
    # An unsupported tissue under a force has no equilibrium.
    free = StaticSolver(mesh, mat).solve(force_grasp(mesh, [], grasp, (0, 0, 1.0)))
    assert not free.converged and np.isfinite(free.displacement).all()
    # A grasp dragged through the clamped region cannot be reached without inverting tets.
    absurd = StaticSolver(mesh, mat, max_iterations=60).solve(
        displacement_grasp(mesh, fixed, grasp, (-0.2, 0.0, -0.05))
    )
    assert not absurd.converged
    assert np.isfinite(absurd.displacement).all()
    x = mesh.nodes.astype(np.float64)
    assert signed_volumes(x + absurd.displacement, mesh.tets).min() > 0


def test_no_load_gives_zero_without_iterations():
    mesh, fixed, _ = _slab((6, 4, 1))
    res = StaticSolver(mesh, Material()).solve(BoundaryConditions(fixed_nodes=fixed))
    assert res.converged and res.newton_iterations == 0
    assert not res.displacement.any()


def test_bad_input_is_rejected_before_work():
    mesh, fixed, _ = _slab((6, 4, 1))
    with pytest.raises(ValueError, match="young"):
        Material(young=-1.0)
    with pytest.raises(ValueError, match="poisson"):
        Material(poisson=0.5)
    with pytest.raises(ValueError, match="model"):
        Material(model="mooney")
    with pytest.raises(ValueError, match="prescribed_displacement"):
        BoundaryConditions(prescribed_nodes=[1, 2], prescribed_displacement=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="both fixed and prescribed"):
        BoundaryConditions(
            fixed_nodes=[1], prescribed_nodes=[1], prescribed_displacement=np.zeros((1, 3))
        )
    with pytest.raises(ValueError, match="fixed_nodes"):
        BoundaryConditions(fixed_nodes=[0, 0])
    solver = StaticSolver(mesh, Material())
    with pytest.raises(ValueError, match="out of range"):
        solver.solve(BoundaryConditions(fixed_nodes=[mesh.num_nodes]))
    with pytest.raises(ValueError, match="forces"):
        solver.solve(BoundaryConditions(forces=np.zeros((3, 3))))
    with pytest.raises(ValueError, match="x0"):
        solver.solve(BoundaryConditions(fixed_nodes=fixed), x0=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="x0"):
        solver.solve(BoundaryConditions(fixed_nodes=fixed), x0=np.full((mesh.num_nodes, 3), np.nan))
    with pytest.raises(ValueError, match="device"):
        StaticSolver(mesh, Material(), device="tpu")
    with pytest.raises(ValueError, match="options"):
        StaticSolver(mesh, Material(), tolerance=1e-3)
    with pytest.raises(ValueError, match="projection"):
        SolverOptions(projection="sometimes")
    with pytest.raises(ValueError, match="radius"):
        select_grasp_nodes(mesh, (0.1, 0.04, 0.5), 0.001)


def test_random_tissue_lift_with_level_and_sparse_direct_solvers():
    """An unstructured random flap: the level-block Cholesky ordering must hold there too."""
    from dissect_env.tissue import generate_tissue

    mesh = generate_tissue(rng=3)
    x = mesh.nodes
    bottom = np.flatnonzero(mesh.bottom_nodes())
    lo, hi = float(x[:, 0].min()), float(x[:, 0].max())
    fixed = bottom[x[bottom, 0] < lo + 0.35 * (hi - lo)]
    top = mesh.surface_nodes[~mesh.bottom_nodes()[mesh.surface_nodes]]
    cand = top[x[top, 0] > lo + 0.8 * (hi - lo)]
    grasp = select_grasp_nodes(mesh, x[cand[np.argmax(x[cand, 2])]], 0.008)
    bcs = displacement_grasp(mesh, fixed, grasp, (0.0, 0.0, 0.04))
    mat = Material(10e3, 0.45, model="neohookean")
    a = StaticSolver(mesh, mat, linear_solver="direct").solve(bcs)
    b = StaticSolver(mesh, mat, linear_solver="superlu").solve(bcs)
    assert a.converged and b.converged, (a.message, b.message)
    assert np.abs(a.displacement - b.displacement).max() < 1e-3 * 0.04


def test_parse_solver_options_reads_literals_and_bare_words_and_names_the_flag():
    from dissect_env.sim.newton import parse_solver_options

    got = parse_solver_options(["cg_forcing=False", "cg_rtol=0.01", "linear_solver=cg"])
    assert got == {"cg_forcing": False, "cg_rtol": 0.01, "linear_solver": "cg"}
    for bad in ("cg_forcing", "no_such_field=1"):
        with pytest.raises(ValueError, match="--solver-option"):
            parse_solver_options([bad], "--solver-option")
