"""Unilateral frictionless contact of dissect_env.sim with a rigid obstacle (board, capsule)."""

from __future__ import annotations

import numpy as np
import pytest

from dissect_env.sim import (
    BatchSolver,
    BoundaryConditions,
    Material,
    Obstacle,
    StaticSolver,
    displacement_grasp,
    select_grasp_nodes,
)
from dissect_env.sim.solver import nodal_weights
from dissect_env.tissue import box_mesh
from dissect_env.tissue.phantoms import PHANTOMS, phantom

TOL = 1e-4  # the default Obstacle.tolerance: 0.1 mm


def _slab():
    mesh = box_mesh((0.06, 0.04, 0.01), (6, 4, 2), origin=(-0.03, -0.02, 0.0))
    x = mesh.nodes.astype(np.float64)
    corners = [(-0.03, -0.02, 0.0), (0.03, -0.02, 0.0), (-0.03, 0.02, 0.0)]
    fixed = np.array([np.argmin(np.linalg.norm(x - np.array(c), axis=1)) for c in corners])
    return mesh, fixed.astype(np.int32)


def test_slab_rests_on_board_and_board_carries_its_weight():
    mesh, fixed = _slab()
    mat = Material(5e3, 0.45, model="neohookean", density=1000.0)
    g = np.array([0.0, 0.0, -9.81])
    solver = StaticSolver(mesh, mat)
    free_fall = solver.solve(BoundaryConditions(fixed_nodes=fixed, gravity=g))
    assert free_fall.converged and free_fall.contact_force is None
    # Held at three corners only, the slab sags far through the plane z = 0 ...
    assert (mesh.nodes[:, 2] + free_fall.displacement[:, 2]).min() < -0.01
    bcs = BoundaryConditions(fixed_nodes=fixed, gravity=g, obstacle=Obstacle.board())
    res = solver.solve(bcs)
    assert res.converged, res.message
    z = mesh.nodes[:, 2] + res.displacement[:, 2]
    # ... but not with the board under it.
    assert z.min() >= -TOL and res.penetration <= TOL
    assert res.penetration == pytest.approx(max(0.0, -float(z.min())), abs=1e-9)
    fc = res.contact_force.astype(np.float64)
    assert np.abs(fc[:, :2]).max() == 0.0  # frictionless: along the board's normal only
    assert (fc[:, 2] >= 0).all()
    weight = nodal_weights(mesh, mat.density, g)
    reaction = solver.internal_forces(res.displacement).astype(np.float64) - weight
    # Board plus the three corners carry the whole weight; the board nearly all of it.
    total_weight = -weight[:, 2].sum()
    assert fc[:, 2].sum() + reaction[fixed, 2].sum() == pytest.approx(total_weight, rel=2e-3)
    assert fc[:, 2].sum() > 0.9 * total_weight
    # The solver's equilibrium is the one of the energy: the energy-consistent residual
    # (elastic + contact - weight) vanishes on the free nodes.
    r = solver.residual(res.displacement, bcs).astype(np.float64)
    assert np.linalg.norm(r) <= 1e-3 * np.linalg.norm(weight)


def test_soft_penalty_is_stiffened_to_the_tolerance():
    mesh, fixed = _slab()
    mat = Material(5e3, 0.45, model="neohookean", density=1000.0)
    soft = Obstacle.board(stiffness=0.1)
    first = StaticSolver(mesh, mat)._solve_one(
        BoundaryConditions(fixed_nodes=fixed, gravity=(0, 0, -9.81), obstacle=soft), None
    )
    assert first.converged and first.penetration > TOL  # too soft on its own
    res = StaticSolver(mesh, mat).solve(
        BoundaryConditions(fixed_nodes=fixed, gravity=(0, 0, -9.81), obstacle=soft)
    )
    assert res.converged, res.message
    assert res.penetration <= TOL
    assert res.newton_iterations > first.newton_iterations


def _circle_lift(predeformed: bool):
    spec = PHANTOMS["circle"]
    cfg = spec.configs[0]
    mesh, attached = phantom("circle", 0, predeformed=predeformed)
    x = mesh.nodes
    surf = mesh.surface_nodes
    gp = np.asarray(cfg.grasp_points[0])
    near = surf[np.linalg.norm(x[surf, :2] - gp, axis=1) < 0.004]
    grasp = select_grasp_nodes(mesh, x[near[np.argmax(x[near, 2])]], 0.004)
    if predeformed:
        board = Obstacle.from_height_function(cfg.capsule.height_at, (-0.075, 0.075, -0.075, 0.075))
    else:
        board = Obstacle.board()
    return mesh, spec, np.flatnonzero(attached), grasp, board


@pytest.mark.parametrize(
    ("predeformed", "model"), [(False, "neohookean"), (True, "neohookean_log")]
)
def test_lifted_phantom_stays_above_board(predeformed, model):
    mesh, spec, fixed, grasp, board = _circle_lift(predeformed)
    mat = Material(spec.young, 0.45, model=model, density=1070.0)
    solver = StaticSolver(mesh, mat)
    free = np.ones(mesh.num_nodes, dtype=bool)
    free[fixed] = free[grasp] = False
    gaps = {}
    for ob in (None, board):
        bcs = displacement_grasp(mesh, fixed, grasp, (0, 0, 0.04), (0, 0, -9.81), obstacle=ob)
        res = solver.solve(bcs)
        assert res.converged, res.message
        gaps[ob is None] = board.gap(mesh.nodes + res.displacement)[free]
    # Without contact the free part near the attachments sags through the board by mm.
    assert gaps[True].min() < -1e-3
    assert gaps[False].min() >= -TOL
    # Lifted 40 mm at the grasp: the grasped side leaves the board.
    assert gaps[False].max() > 0.02


def _fd_setup():
    mesh = box_mesh((0.03, 0.02, 0.01), (3, 2, 2), origin=(-0.015, -0.01, -0.004))
    rng = np.random.default_rng(3)
    u = rng.normal(scale=1e-3, size=(mesh.num_nodes, 3))
    heights = 0.002 + 0.003 * rng.random((13, 9))
    ob = Obstacle(
        plane_point=(0.0, 0.0, -0.001),
        plane_normal=(0.2, -0.1, 1.0),
        heights=heights,
        grid_origin=(-0.012, -0.008),
        grid_spacing=0.002,
    )
    return mesh, u, ob


def test_contact_energy_gradient_matches_finite_differences():
    mesh, u, ob = _fd_setup()
    solver = StaticSolver(mesh, Material(10e3, 0.4, model="neohookean"))
    bcs = BoundaryConditions(obstacle=ob)
    x = mesh.nodes + u
    gap = ob.gap(x)
    assert (gap < -1e-4).sum() >= 10 and (gap > 1e-4).sum() >= 10  # both sides are tested
    fc = solver.contact_forces(u, bcs).astype(np.float64)
    assert np.abs(fc[gap > 0]).max() == 0.0 and np.abs(fc[gap < 0]).min(initial=1.0) >= 0
    assert np.linalg.norm(fc[gap < -TOL], axis=1).min() > 0
    plain = BoundaryConditions()
    rng = np.random.default_rng(4)
    h = 1e-6
    for _ in range(3):
        v = rng.normal(size=u.shape)
        contact = [
            solver.energy(u + s * h * v, bcs) - solver.energy(u + s * h * v, plain) for s in (1, -1)
        ]
        fd = (contact[0] - contact[1]) / (2 * h)
        assert fd == pytest.approx(-(fc * v).sum(), rel=2e-3)
        total = (solver.energy(u + h * v, bcs) - solver.energy(u - h * v, bcs)) / (2 * h)
        assert total == pytest.approx((solver.residual(u, bcs) * v).sum(), rel=2e-3)


def test_batch_with_obstacles_equals_single_solves():
    mesh, fixed = _slab()
    cap = PHANTOMS["circle"].configs[0].capsule
    ridge = Obstacle.from_height_function(
        lambda xy: 0.3 * cap.height_at(xy + np.asarray(cap.center)), (-0.04, 0.04, -0.03, 0.03)
    )
    mats = [
        Material(5e3, 0.45, model="neohookean", density=1000.0),
        Material(8e3, 0.40, model="neohookean_log", density=1000.0),
        Material(5e3, 0.45, model="neohookean", density=1000.0),
    ]
    lifted = mesh.nodes[:, 2] > 0.009
    grasp = np.flatnonzero(lifted & (mesh.nodes[:, 0] > 0.02)).astype(np.int32)
    bcs = [
        BoundaryConditions(fixed_nodes=fixed, gravity=(0, 0, -9.81), obstacle=Obstacle.board()),
        displacement_grasp(mesh, fixed, grasp, (0, 0, 0.01), (0, 0, -9.81), obstacle=ridge),
        BoundaryConditions(fixed_nodes=fixed, gravity=(0, 0, -2.0)),
    ]
    batch = BatchSolver([mesh] * 3, mats).solve(bcs)
    for mat, b, got in zip(mats, bcs, batch, strict=True):
        alone = StaticSolver(mesh, mat).solve(b)
        assert alone.converged and got.converged, (alone.message, got.message)
        np.testing.assert_array_equal(got.displacement, alone.displacement)
        assert got.newton_iterations == alone.newton_iterations
        if b.obstacle is None:
            assert got.contact_force is None
        else:
            np.testing.assert_array_equal(got.contact_force, alone.contact_force)
            assert got.penetration <= TOL
    assert np.abs(batch[1].contact_force).sum() > 0  # the ridge pushes the slab
    # Left out of the solve (None), the ridge tissue changes nothing for the other two.
    part = BatchSolver([mesh] * 3, mats).solve([bcs[0], None, bcs[2]])
    assert part[1] is None
    for i in (0, 2):
        np.testing.assert_array_equal(part[i].displacement, batch[i].displacement)


def test_a_cg_batch_with_an_obstacle_keeps_the_loose_first_solve():
    """The batch's CG has one tolerance: without an obstacle a load step's first iteration is
    solved tightly (cg_rtol * cg_jump_factor), but a batch holding a tissue against an
    obstacle keeps the residual-driven rule, whose loose first solve that tissue needs."""
    from dissect_env.sim.newton import _StepState

    mesh, _ = _slab()
    engine = BatchSolver([mesh] * 2, Material(5e3, 0.45), linear_solver="cg").engine
    state, mask = _StepState(2, np.ones(2)), np.ones(2, dtype=bool)
    gap, tol = np.ones(2), np.full(2, 1e-4)  # both tissues in a load step's first iteration
    opt = engine.options
    engine.set_obstacles([None, None])
    assert engine._forcing(mask, gap, tol, state) == pytest.approx(opt.cg_rtol * opt.cg_jump_factor)
    engine.set_obstacles([Obstacle.board(), None])
    assert engine._forcing(mask, gap, tol, state) == pytest.approx(opt.cg_rtol)
    assert engine._forcing(np.array([False, True]), gap, tol, state) == pytest.approx(
        opt.cg_rtol * opt.cg_jump_factor
    )  # the obstacle tissue not in this solve


def test_obstacle_rejects_bad_input():
    with pytest.raises(ValueError, match="plane"):
        Obstacle()
    with pytest.raises(ValueError, match="plane_normal"):
        Obstacle(plane_point=(0, 0, 0), plane_normal=(0, 0, 0))
    with pytest.raises(ValueError, match="heights"):
        Obstacle(heights=np.zeros(5), grid_spacing=0.001)
    with pytest.raises(ValueError, match="grid_spacing"):
        Obstacle(heights=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="stiffness"):
        Obstacle.board(stiffness=-1.0)
    with pytest.raises(ValueError, match="obstacle"):
        BoundaryConditions(obstacle="board")


def test_draped_phantom_rests_on_capsule_and_board():
    # Lift 0: stitched, grasp closed, gravity, capsule and board. The gap used to be formed
    # from absolute float32 positions (~1e-9 m lost, ~1e-4 N per node: a node's weight) and
    # this solve stalled at a relative residual of 0.26.
    mesh, spec, fixed, grasp, capsule = _circle_lift(True)
    mat = Material(spec.young, 0.45, model="neohookean_log", density=1070.0)
    solver = StaticSolver(mesh, mat)
    g = np.array([0.0, 0.0, -9.81])
    bcs = displacement_grasp(mesh, fixed, grasp, (0, 0, 0), g, obstacle=capsule)
    res = solver.solve(bcs)
    assert res.converged, res.message
    assert np.abs(res.displacement).max() < 1e-4  # gravity only presses it on
    weight = nodal_weights(mesh, mat.density, g)
    held = np.union1d(fixed, grasp)
    reaction = solver.internal_forces(res.displacement).astype(np.float64) - weight
    fc = res.contact_force.astype(np.float64)
    total = -weight[:, 2].sum()
    assert fc[:, 2].sum() + reaction[held, 2].sum() == pytest.approx(total, rel=2e-3)
    assert fc[:, 2].sum() > 0.8 * total  # the support carries it, not the stitches


def test_contact_force_keeps_float32_precision_far_from_the_origin():
    # A slab draped on a slope 3 cm up, 5 cm off the origin (nodes mid-cell of the height
    # field's grid), slid by microns along it and pressed 10 nm in. Gaps formed from the
    # absolute float32 positions were off by ~1e-9 m here, the force by 10-50 %.
    mesh = box_mesh((0.02, 0.02, 0.004), (4, 4, 1), origin=(0.040125, 0.040125, 0.0))
    slope = (0.6, -0.3)

    def height(xy):
        return 0.03 + slope[0] * (xy[:, 0] - 0.05) + slope[1] * (xy[:, 1] - 0.05)

    rest = mesh.nodes.copy()
    rest[:, 2] += height(rest[:, :2].astype(np.float64)).astype(np.float32)
    mesh = type(mesh).from_arrays(rest, mesh.tets)
    ob = Obstacle.from_height_function(height, (0.035, 0.065, 0.035, 0.065), plane=False)
    x = mesh.nodes.astype(np.float64)
    h0, on = ob.height_at(x[:, :2])
    bottom = np.flatnonzero(on & (np.abs(x[:, 2] - h0) < 1e-6))
    assert bottom.size == 25
    u = np.random.default_rng(0).normal(scale=2e-6, size=rest.shape).astype(np.float32)
    h1 = ob.height_at(x[bottom, :2] + u[bottom, :2])[0]
    u[:, 2] = 0.0
    u[bottom, 2] = h1 - h0[bottom] - 1e-8
    solver = StaticSolver(mesh, Material(10e3, 0.4, model="neohookean"))
    fc = solver.contact_forces(u, BoundaryConditions(obstacle=ob)).astype(np.float64)
    k = solver.engine.contact_geometry.k_node.numpy().astype(np.float64)[bottom]
    gap = u[bottom, 2].astype(np.float64) - (h1 - h0[bottom])  # measured from rest
    assert (gap < 0).all()
    want = -k * gap  # -k g (-h_x, -h_y, 1)
    np.testing.assert_allclose(fc[bottom, 2], want, rtol=1e-3)
    np.testing.assert_allclose(fc[bottom, 0], -slope[0] * want, rtol=1e-3)
    np.testing.assert_allclose(fc[bottom, 1], -slope[1] * want, rtol=1e-3)


@pytest.mark.parametrize("z0", [5e-11, 0.0, -5e-11])
def test_plate_resting_on_the_board_feels_it_from_the_first_step(z0):
    # The rectangle phantom's flat bottom is meshed 6e-11 m above the board: a node within
    # the tolerance above the board rests on it as one below does, and a gap of exactly 0
    # counts as contact for the Hessian. Else the first Newton step is the plate's sag held
    # at three corners (cm), which 20 halvings of the line search do not shorten enough.
    mesh = box_mesh((0.06, 0.04, 0.005), (12, 8, 1), origin=(-0.03, -0.02, z0))
    x = mesh.nodes.astype(np.float64)
    corners = [(-0.03, -0.02, 0.0), (0.03, -0.02, 0.0), (-0.03, 0.02, 0.0)]
    fixed = np.array([np.argmin(np.linalg.norm(x - np.array(c), axis=1)) for c in corners])
    mat = Material(5e4, 0.45, model="neohookean_log", density=1070.0)
    g = (0.0, 0.0, -9.81)
    board = Obstacle.board(stiffness=1000.0)
    res = StaticSolver(mesh, mat).solve(
        BoundaryConditions(fixed_nodes=fixed, gravity=g, obstacle=board)
    )
    assert res.converged, res.message
    assert res.newton_iterations <= 5
    weight = -nodal_weights(mesh, mat.density, np.asarray(g))[:, 2].sum()
    assert res.contact_force[:, 2].sum() > 0.9 * weight
