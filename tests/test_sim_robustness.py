"""Hard cases of dissect_env.sim: a tissue held only by its grasp, ill-posed supports, loads
that collapse tets (which must fail fast and say why), large rotations under a force, a
grasped flap whose Newton crawls along a soft mode."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dissect_env.envs.base import SceneConfig
from dissect_env.sim import (
    BoundaryConditions,
    Material,
    SolverOptions,
    StaticSolver,
    displacement_grasp,
    force_grasp,
    select_grasp_nodes,
    solve_batch,
)
from dissect_env.tissue import TetMesh, box_mesh
from dissect_env.tissue.mesh import signed_volumes


def _rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _free_flap():
    """A small slab with nothing fixed, grasped near one end."""
    mesh = box_mesh((0.06, 0.04, 0.01), (6, 4, 1))
    grasp = select_grasp_nodes(mesh, (0.05, 0.02, 0.01), 0.012)
    return mesh, grasp


def _clamped_slab():
    mesh = box_mesh((0.12, 0.08, 0.01), (12, 8, 2))
    x = mesh.nodes
    fixed = np.flatnonzero((x[:, 2] < 1e-6) & (x[:, 0] < 0.04))
    grasp = select_grasp_nodes(mesh, (0.10, 0.04, 0.01), 0.012)
    return mesh, fixed, grasp


def _relative_residual(solver, res, bcs):
    """|r_free| / max(|f_ext|, |reaction|), recomputed from the returned displacement."""
    f_int = solver.internal_forces(res.displacement).astype(np.float64)
    r = solver.residual(res.displacement, bcs).astype(np.float64)
    f_ext = np.zeros_like(f_int) if bcs.forces is None else bcs.forces.astype(np.float64)
    cons = bcs.constrained_nodes
    return np.linalg.norm(r) / max(np.linalg.norm(f_ext), np.linalg.norm(f_int[cons] - f_ext[cons]))


@pytest.mark.parametrize("model", ["stvk", "neohookean", "neohookean_log"])
def test_free_tissue_follows_a_rigid_grasp_motion(model):
    """Nothing fixed (the paper's Zero baseline), grasp turned by 150 degrees and lifted: the
    equilibrium is the rigid motion itself, found at once."""
    mesh, grasp = _free_flap()
    x = mesh.nodes.astype(np.float64)
    centre = x[grasp].mean(axis=0)
    rigid = (x - centre) @ _rotation_y(150.0).T + centre + np.array([0.0, 0.0, 0.03]) - x
    res = StaticSolver(mesh, Material(10e3, 0.45, model=model)).solve(
        displacement_grasp(mesh, [], grasp, rigid[grasp])
    )
    assert res.converged, res.message
    assert res.newton_iterations <= 2
    assert np.abs(res.displacement - rigid).max() < 1e-6


def test_free_tissue_with_a_deformed_grasp_converges_without_inversion():
    """The Zero baseline with a grasp that is also stretched by 10 %: a well-posed problem
    (six grasped nodes, not collinear) that the straight load path used to collapse."""
    mesh, grasp = _free_flap()
    x = mesh.nodes.astype(np.float64)
    centre = x[grasp].mean(axis=0)
    moved = (x[grasp] - centre) @ _rotation_y(150.0).T * 1.1 + centre + (0.0, 0.0, 0.03)
    bcs = displacement_grasp(mesh, [], grasp, moved - x[grasp])
    solver = StaticSolver(mesh, Material(10e3, 0.45, model="stvk"))
    res = solver.solve(bcs)
    assert res.converged, res.message
    assert res.newton_iterations <= 20
    assert _relative_residual(solver, res, bcs) <= solver.options.rtol
    assert signed_volumes(x + res.displacement, mesh.tets).min() > 0
    assert np.allclose(res.displacement[grasp], moved - x[grasp], atol=1e-7)


def test_too_few_supporting_nodes_are_reported_as_ill_posed():
    mesh, grasp = _free_flap()
    x = mesh.nodes
    solver = StaticSolver(mesh, Material(10e3, 0.45))
    two = grasp[:2]
    line = np.flatnonzero((np.abs(x[:, 1] - 0.02) < 1e-6) & (x[:, 2] > 0.01 - 1e-6))
    assert line.size >= 3
    cases = [
        displacement_grasp(mesh, [], two, (0.0, 0.0, 0.01)),
        displacement_grasp(mesh, [], line, (0.0, 0.0, 0.01)),  # all on one line
        force_grasp(mesh, [], grasp, (0.0, 0.0, 0.1)),  # nothing held at all
    ]
    for bcs in cases:
        res = solver.solve(bcs)
        assert not res.converged and "ill-posed" in res.message, res.message
        assert res.newton_iterations == 0 and np.isfinite(res.displacement).all()


def test_collapsing_displacement_load_fails_fast_and_says_why():
    """A grasp dragged through the clamped region cannot be reached with valid tets."""
    mesh, fixed, grasp = _clamped_slab()
    res = StaticSolver(mesh, Material(10e3, 0.45, model="stvk")).solve(
        displacement_grasp(mesh, fixed, grasp, (-0.2, 0.0, -0.05))
    )
    assert not res.converged
    assert "det F" in res.message and "min_jacobian" in res.message, res.message
    assert res.newton_iterations <= 60
    x = mesh.nodes.astype(np.float64)
    assert signed_volumes(x + res.displacement, mesh.tets).min() > 0


def test_collapsing_force_load_fails_fast_and_says_why():
    """StVK carries only a limited compressive stress: past it the hinge tets collapse, and
    no amount of load stepping finds an equilibrium with valid tets."""
    mesh, fixed, grasp = _clamped_slab()
    res = StaticSolver(mesh, Material(10e3, 0.45, model="stvk")).solve(
        force_grasp(mesh, fixed, grasp, (-2.0, 0.0, -2.0))
    )
    assert not res.converged and "collapse" in res.message, res.message
    assert res.newton_iterations <= 80
    assert np.isfinite(res.displacement).all()


def test_large_rotation_under_a_force_converges():
    """A 0.7 N pull bends the flap over by about 100 mm: many Newton iterations in one load
    step, which must not be cut while the residual keeps falling."""
    mesh, fixed, grasp = _clamped_slab()
    bcs = force_grasp(mesh, fixed, grasp, (-0.5, 0.0, -0.5))
    solver = StaticSolver(mesh, Material(10e3, 0.45, model="neohookean"))
    res = solver.solve(bcs)
    assert res.converged, res.message
    assert res.newton_iterations <= 80
    assert _relative_residual(solver, res, bcs) <= solver.options.rtol
    x = mesh.nodes.astype(np.float64)
    assert signed_volumes(x + res.displacement, mesh.tets).min() > 0
    assert np.linalg.norm(res.displacement[grasp].mean(axis=0)) > 0.08


def _random_tissue_lift(seed: int):
    """A random tissue, 30 % of it attached, grasped (7 mm) at the top surface node farthest
    from the attachments and lifted by 40 mm."""
    from dissect_env.tissue import generate_tissue, sample_region

    rng = np.random.default_rng(seed)
    mesh = generate_tissue(rng=rng)
    attached = sample_region(mesh, 0.3, rng)
    x = mesh.nodes.astype(np.float64)
    top = mesh.surface_nodes[mesh.vertex_normals()[mesh.surface_nodes, 2] > 0.5]
    dist = np.linalg.norm(x[top][:, None] - x[attached][None], axis=2).min(axis=1)
    grasp = select_grasp_nodes(mesh, x[top[np.argmax(dist)]], 0.007)
    return mesh, displacement_grasp(mesh, np.flatnonzero(attached), grasp, (0.0, 0.0, 0.04))


@pytest.mark.parametrize("seed", [2, 5, 6, 7])
def test_log_barrier_lifts_random_tissues_where_hinge_tets_would_collapse(seed):
    """Lifts on which the stable Neo-Hookean (finite energy as det F -> 0) ends at the det F
    floor ("tets collapse on the load path"): with the log barrier they converge, and the
    hinge tets stay well away from the floor."""
    mesh, bcs = _random_tissue_lift(seed)
    solver = StaticSolver(mesh, Material(10e3, 0.45, model="neohookean_log"))
    res = solver.solve(bcs)
    assert res.converged, res.message
    assert _relative_residual(solver, res, bcs) <= 1.5 * solver.options.rtol
    x = mesh.nodes.astype(np.float64)
    ratio = signed_volumes(x + res.displacement, mesh.tets) / signed_volumes(x, mesh.tets)
    assert ratio.min() > 10 * solver.options.min_jacobian


def test_warm_start_outside_the_log_barrier_domain_is_reported():
    """An x0 with a collapsed tet has infinite log-barrier energy: nothing to descend from."""
    mesh, fixed, grasp = _clamped_slab()
    x = mesh.nodes.astype(np.float64)
    x0 = x @ np.diag([-1.0, 0.0, 0.0]).T  # flattens every tet onto the plane x = 0
    solver = StaticSolver(mesh, Material(10e3, 0.45, model="neohookean_log"))
    res = solver.solve(displacement_grasp(mesh, fixed, grasp, (0.0, 0.0, 0.01)), x0=x0)
    assert not res.converged and "outside the material's domain" in res.message, res.message
    assert res.newton_iterations == 0 and np.isfinite(res.displacement).all()


def _captured_grasp(name: str):
    """A grasp problem of the env captured in tests/data/<name>.npz: mesh, material, supports
    and the warm start."""
    d = np.load(Path(__file__).parent / "data" / f"{name}.npz")
    mesh = TetMesh.from_arrays(d["nodes"], d["tets"])
    material = Material(
        float(d["young"]), float(d["poisson"]), float(d["density"]), str(d["model"])
    )
    bcs = BoundaryConditions(
        fixed_nodes=d["fixed_nodes"],
        prescribed_nodes=d["prescribed_nodes"],
        prescribed_displacement=d["prescribed_displacement"],
    )
    return mesh, material, bcs, d["x0"]


def _crawling_grasp():
    """A problem of the env (32 sub-envs, the scripted policy, pool seed 0) on which Newton
    crawls: a grasped flap that folds, the residual flat near 2e-2 for 60 iterations."""
    return _captured_grasp("crawling_grasp")


@pytest.mark.parametrize("linear_solver", ["direct", "cg"])
def test_longer_steps_end_a_crawl_along_a_soft_mode(linear_solver):
    mesh, material, bcs, x0 = _crawling_grasp()
    results = {}
    for expansions in (0, 3):
        options = SolverOptions(
            rtol=1e-3, max_iterations=60, max_expansions=expansions, linear_solver=linear_solver
        )
        results[expansions] = StaticSolver(mesh, material, options=options).solve(bcs, x0=x0)
    crawl, expanded = results[0], results[3]
    # Without expansions the direct solver stalls at the cap; the CG's looser steps get
    # through, but only after 55 iterations.
    assert crawl.newton_iterations >= 50
    if linear_solver == "direct":
        assert not crawl.converged and "stalled" in crawl.message
    assert expanded.converged and expanded.residual <= 1e-3
    assert expanded.newton_iterations <= crawl.newton_iterations // 2 + 5
    # No higher in energy than where the crawl ended (the same equilibrium where the CG's
    # crawl gets there), the grasp on target.
    assert expanded.energy_history[-1] <= crawl.energy_history[-1] + 1e-8
    moved = expanded.displacement[bcs.prescribed_nodes]
    assert np.allclose(moved, bcs.prescribed_displacement, atol=1e-6)
    assert np.isfinite(expanded.displacement).all()


@pytest.mark.parametrize("linear_solver", ["direct", "cg"])
def test_a_crawl_is_continued_rather_than_halved(linear_solver):
    # A problem of the env at 1024 sub-envs (pool seed 0, the scripted policy): its full load
    # step crawls to within 1e-5 J of its solution, but the stall rule (25 iterations without
    # the residual halving) restarts it at half the load, again and again, up to the cap.
    mesh, material, bcs, x0 = _captured_grasp("stalled_grasp")
    env_options = replace(SceneConfig().solver, linear_solver=linear_solver)
    halving = StaticSolver(mesh, material, options=replace(env_options, stall_iterations=25))
    stalled = halving.solve(bcs, x0=x0)
    assert not stalled.converged and "stalled" in stalled.message
    assert stalled.newton_iterations == env_options.max_iterations
    solved = StaticSolver(mesh, material, options=env_options).solve(bcs, x0=x0)
    assert solved.converged and solved.residual <= env_options.rtol
    assert solved.newton_iterations <= 40
    moved = solved.displacement[bcs.prescribed_nodes]
    assert np.allclose(moved, bcs.prescribed_displacement, atol=1e-6)


def test_env_solver_options_expand_crawling_steps():
    assert SceneConfig().solver.max_expansions == 3
    # No load-step halving on a stall within the env's cap (see the test above).
    assert SceneConfig().solver.stall_iterations >= SceneConfig().solver.max_iterations
    assert SolverOptions().max_expansions == 0  # the data pipeline's solves stay as they were


def test_expanded_solves_in_a_batch_equal_the_single_solves():
    mesh, material, bcs, x0 = _crawling_grasp()
    options = SolverOptions(rtol=1e-3, max_iterations=60, max_expansions=3)
    single = StaticSolver(mesh, material, options=options).solve(bcs, x0=x0)
    cold = StaticSolver(mesh, material, options=options).solve(bcs)
    batch = solve_batch([mesh, mesh], [material, material], [bcs, bcs], [x0, None], options=options)
    for one, many in zip((single, cold), batch, strict=True):
        assert many.converged == one.converged
        assert many.newton_iterations == one.newton_iterations
        assert np.array_equal(many.displacement, one.displacement)


@pytest.mark.parametrize(
    "kwargs", [{"max_expansions": -1}, {"expand_after": 0}, {"max_expansions": 2.5}]
)
def test_bad_expansion_options_are_refused(kwargs):
    with pytest.raises(ValueError, match="max_expansions, expand_after"):
        SolverOptions(**kwargs)
