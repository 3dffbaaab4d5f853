"""Batched Newton solver for static equilibrium: the engine behind StaticSolver and BatchSolver.

For each tissue it minimises the total potential energy
    Pi(u) = sum_e V_e W(grad u) - f_ext . u
over displacements u that satisfy the Dirichlet conditions, by Newton's method:

- Well-posedness. Fewer than three constrained nodes, or all on one line, leave a rigid motion
  free and the tangent singular: such a tissue is reported ill-posed before any iteration.
- Rigid start. Where every constrained node moves and their motion is close to a rigid one (a
  tissue held only by its grasp), u0 is first moved by the best rigid fit of that motion
  (`dissect_env.sim.rigid`): straight-line load steps would drag a rotating grasp through the
  tissue and collapse the tets next to it.
- Load path. The load goes from the starting state u0 to the target in load steps: constrained
  nodes move from u0 to their prescribed values, free-node loads from f_int(u0) (zero for a
  cold start) to the given forces and weights. A step that fails is retried at half the
  increment; quick steps let the next one grow. A step fails when it has used
  `max_step_iterations`, when its residual has not halved for `stall_iterations`, when a tet at
  the det F floor cut three Newton steps in a row to 1/16 or less, or when a move of the
  constrained nodes gets less than `min_step_fraction` of the load further. The solve gives
  up when the increment falls below `min_step_fraction`, or when more than
  `max_collapse_retries` steps failed at the det F floor (the load path runs into collapsing
  tets: on the paper's tissues this is where StVK's compressive stress peaks, or a grasp is
  pulled into an attachment; smaller steps then only home in on where it happens).
- Newton step. K d = -r on free nodes, with d on constrained nodes equal to the remaining jump
  to their target (its effect on the free nodes, -K_fc d_c, moves to the right-hand side), so the
  first iteration of a step is the linearised response to the new load. K is the sum of
  per-element tangents, each projected to positive semidefinite ("adaptive": projected until the
  residual is small, then exact for quadratic convergence, back to projected if the exact one is
  not positive definite or gives no descent). With a direct solver a factorization is reused
  (chord step, no tangent evaluation) while the residual keeps falling by `chord_ratio` per
  iteration; with CG every iteration takes a fresh tangent and preconditioner.
- Line search. Backtracking from step 1: a step must leave a finite energy (the log-barrier
  Neo-Hookean is +inf at det F <= 1e-6, so with it no accepted state has a collapsed or
  inverted tet, even with `prevent_inversion` off), and no step may take a tet's det F below
  `min_jacobian`; an iteration that still moves constrained nodes accepts the longest such
  step (and a partial move cuts the load step to where the nodes got), otherwise Armijo's
  condition Pi(u + a d) <= Pi(u) + c a r.d must hold (energy differences are computed per
  element from the increment, so they keep their precision in float32 near convergence).
- Convergence of a tissue: the constrained nodes are at their targets and
      |r_free|_2 <= rtol * max(|f_ext|_2, |R|_2),
  where r_free is the out-of-balance force on free nodes and R the reaction force on the
  constrained nodes: the residual is measured relative to the load that the tissue carries, which
  for a displacement-driven grasp is the reaction at the grasp and the attachments. Float32
  limits how small |r_free| can get: rounding the displacements to float32 alone moves each
  element force by about 6e-8 V (2 mu + lam) |grad N|^2 |u|; when |r_free| is below the root
  sum of squares of that estimate the tissue counts as converged too ("at float32 precision",
  which happens for stiff bending with a tiny load, or for a tissue that the grasp moves
  rigidly, where the reactions are themselves at that level). The scale does not collapse
  for the near-rigid motions of a tissue held only by its grasp: the grasp's own deformation
  carries reactions well above the noise, and element-force scales vanish with the reactions
  (the strain energy is the reactions' work).

Contact. With an obstacle in the boundary conditions (`dissect_env.sim.contact`), its penalty
energy, gradient and per-node Hessian block join Pi, r and K on the free nodes: the load path,
Newton step, line search and convergence test stay as above, with the contact force counted as
part of r (so a tissue lying on the board balances its weight by it). The first iteration of
a load step leaves the contact Hessian out: nodes resting on the board would otherwise be held
there in both directions by the linearised penalty, and a lift would tear the tets above them
(on the circle phantom lifted 40 mm this took the solve from 64 to 23 Newton iterations). With
contact every iteration takes a fresh tangent (no chord steps): the active set changes (23 to
16 on the same lift).

Tissues in a batch share every kernel launch but keep their own load steps, step lengths,
projection flags and convergence; a converged tissue drops out of the launches.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from dissect_env.sim import kernels
from dissect_env.sim.assembly import Topology, chunk_ranges
from dissect_env.sim.contact import Obstacle, node_lengths
from dissect_env.sim.linear import make_linear_solver
from dissect_env.sim.result import SolveResult
from dissect_env.sim.rigid import pins_rigid_motions, rigid_start

_CHUNK = 256
# Residual norm below which float32 rounding decides, as a multiple of the estimated noise.
_ROUNDING = 1.0
# Each element's energy change carries float32 rounding of about this fraction of itself.
_ENERGY_ROUNDING = 1e-6
# A load step is given up after this many consecutive Newton steps that a tet at the det F
# floor cut to at most this fraction of the Newton step.
_CREEP_ITERATIONS = 3
_CREEP_STEP = 1.0 / 16.0
_NP_DTYPE = {wp.float32: np.float32, wp.int32: np.int32, wp.vec3: np.float32}


@dataclass(frozen=True)
class SolverOptions:
    """Settings of the Newton solve (defaults suit the paper's tissues, 3-30 kPa, mm meshes).

    Attributes:
        rtol: convergence tolerance on |r_free| relative to the load (see module docstring).
        step_rtol: looser tolerance for intermediate load steps.
        max_iterations: Newton iterations allowed in total per tissue.
        max_step_iterations: Newton iterations allowed per load step before it is halved.
        stall_iterations: a load step is also halved when its residual has not fallen below
            half its best value for this many iterations (Newton crawls: large rotations
            under a force need long steps, a crawl needs a smaller one). The env, whose
            solves double a crawling step (`max_expansions`), sets it to its cap instead: there
            a halved load step threw away crawls that were nearly at their solution.
        load_steps: number of equal load steps to start with; None chooses from
            `max_step_displacement`.
        max_step_displacement: largest constrained-node move per initial load step (m).
        min_step_fraction: smallest load increment, as a fraction of the whole load, before the
            solve gives up.
        projection: "adaptive", "always" or "never" (PSD projection of element tangents).
        adaptive_switch: relative residual below which "adaptive" tries the exact tangent.
        eigenvalue_filter: "clamp" negative element eigenvalues to zero, or take their "abs"
            (Chen et al. 2024); the same on the benchmark lift.
        prevent_inversion: reject steps that invert a tet (when none is inverted yet).
        min_jacobian: with `prevent_inversion`, the smallest volume ratio det F a step may
            leave in any tet.
        armijo: sufficient-decrease constant of the line search.
        max_backtracks: halvings of the step before a line search fails.
        chord_ratio: with a direct solver, a factorization is reused for further steps (chord
            steps) while each reduces the residual norm at least by this factor.
        chord_steps: allow them (direct solvers only); False refactors at every iteration.
        extrapolate: start each load step after the first from the secant extrapolation of
            the previous one; None: only with the CG solver, where it saves Newton iterations
            (with chord steps on CPU it does not pay).
        linear_solver: "auto" (direct on CPU, CG on CUDA), "direct" (level Cholesky, CPU),
            "superlu" (CPU) or "cg" (Warp CG, any device).
        cg_rtol: relative tolerance of the CG solves (the loosest one with `cg_forcing`).
        cg_min_rtol: the strictest CG tolerance `cg_forcing` may ask for.
        cg_forcing: for a batch with a tissue against an obstacle, choose each CG tolerance
            from the Newton residual (inexact Newton): about the residual itself far from the
            solution, what the last step needs near it. On by default: with the fixed
            tolerances instead, Newton stalled on lifts against a contact (on the circle
            phantom, 6 of 18 grasps stalled at their 10 mm lift, 200 iterations; with forcing
            all 108 lift solves converged). Batches without an obstacle keep the fixed
            tolerances, which on the env's grasps (32 sub-envs, 16 steps, the scripted policy)
            took 615 CG iterations of the batch per step and a largest Newton count per step
            of 5.8 on average, against 874 and 8.8 with forcing
            (`examples/results/solver-2026-12-19/vector_cg_tolerances.txt`).
        cg_jump_factor: with the fixed tolerances, `cg_rtol` is multiplied by this in the
            first iteration of a load step (0.01 took the benchmark lift from 20 to 13 Newton
            and 1100 to 1020 CG iterations).
        cg_max_iterations: iteration cap of a CG solve.
        cg_skip_idle: the CG's matrix products skip the tissues of a batch that take no
            Newton step in an iteration (converged, or waiting); see `linear.WarpCGSolver`.
        rigid_start: where every constrained node moves and their motion is close to rigid
            (a tissue held only by the grasp), start from the whole tissue moved by the best
            rigid fit of that motion (see `dissect_env.sim.rigid`).
        max_collapse_retries: load steps that may fail because a tet reached the det F
            floor (`min_jacobian`) before the solve gives up: such a load path runs into a
            collapse, and smaller steps only home in on where.
        max_expansions: doublings of an accepted full step that a crawling Newton may take
            while each lowers the energy further (0: none, the default, which keeps the data
            pipeline's samples as they were; the env uses 3). A tissue that buckles or
            folds slides along a soft mode: projected Newton takes full steps of about the
            same length, the energy falls by about the same amount each time and the
            residual stays flat near 1e-2, until the iteration cap. On the env's grasps (32
            sub-envs x 50 steps, the scripted policy, direct solver) 16 solves failed that
            way and a step's largest Newton count averaged 19.0; with 3 doublings none failed
            and it averaged 7.5 (`examples/results/solver-2026-12-20/`).
        expand_after: a load step counts as crawling, and may expand, once this many of its
            iterations (the current one included) have passed since its residual last halved.
    """

    rtol: float = 1e-4
    step_rtol: float = 1e-2
    max_iterations: int = 200
    max_step_iterations: int = 50
    stall_iterations: int = 25
    load_steps: int | None = None
    max_step_displacement: float = 0.02
    min_step_fraction: float = 1.0 / 256.0
    projection: str = "adaptive"
    adaptive_switch: float = 1e-2
    eigenvalue_filter: str = "clamp"
    prevent_inversion: bool = True
    min_jacobian: float = 1e-2
    armijo: float = 1e-4
    max_backtracks: int = 20
    chord_ratio: float = 0.25
    chord_steps: bool = True
    extrapolate: bool | None = None
    linear_solver: str = "auto"
    cg_rtol: float = 0.1
    cg_min_rtol: float = 1e-4
    cg_forcing: bool = True
    cg_jump_factor: float = 0.01
    cg_max_iterations: int = 2000
    cg_skip_idle: bool = True
    rigid_start: bool = True
    max_collapse_retries: int = 2
    max_expansions: int = 0
    expand_after: int = 3

    def __post_init__(self) -> None:
        if not 0 < self.rtol < 1:
            raise ValueError(f"rtol: expected a value in (0, 1), got {self.rtol}")
        if not 0 < self.step_rtol < 1:
            raise ValueError(f"step_rtol: expected a value in (0, 1), got {self.step_rtol}")
        if min(self.max_iterations, self.max_step_iterations, self.stall_iterations) < 1:
            raise ValueError(
                "max_iterations, max_step_iterations, stall_iterations: expected positive integers"
            )
        ints = [
            isinstance(v, int) and not isinstance(v, bool)
            for v in (self.max_expansions, self.expand_after)
        ]
        if not all(ints) or self.max_expansions < 0 or self.expand_after < 1:
            raise ValueError(
                f"max_expansions, expand_after: expected an integer >= 0 and one >= 1, got "
                f"{self.max_expansions} and {self.expand_after}"
            )
        if self.max_collapse_retries < 0:
            raise ValueError(
                f"max_collapse_retries: expected an integer >= 0, got {self.max_collapse_retries}"
            )
        if self.load_steps is not None and self.load_steps < 1:
            raise ValueError(f"load_steps: expected None or >= 1, got {self.load_steps}")
        if not self.max_step_displacement > 0:
            raise ValueError("max_step_displacement: expected a positive length in metres")
        if self.projection not in ("adaptive", "always", "never"):
            raise ValueError(
                f"projection: expected 'adaptive', 'always' or 'never', got {self.projection!r}"
            )
        if self.eigenvalue_filter not in ("clamp", "abs"):
            raise ValueError(
                f"eigenvalue_filter: expected 'clamp' or 'abs', got {self.eigenvalue_filter!r}"
            )
        if self.linear_solver not in ("auto", "direct", "superlu", "cg"):
            raise ValueError(
                f"linear_solver: expected 'auto', 'direct', 'superlu' or 'cg', got "
                f"{self.linear_solver!r}"
            )


def parse_solver_options(items, flag: str = "--option") -> dict:
    """SolverOptions fields from command-line KEY=VALUE items: a Python literal (False, 0.01,
    'cg') or else the bare text (cg). Raises ValueError naming `flag` for a malformed item or a
    key that is not a field."""
    names = [f.name for f in fields(SolverOptions)]
    out = {}
    for item in items:
        key, sep, text = str(item).partition("=")
        if not sep or key not in names:
            raise ValueError(f"{flag}: expected KEY=VALUE with KEY one of {names}, got {item!r}")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


@dataclass
class TissueSetup:
    """Per-solve inputs of one tissue, already checked: constrained flags and targets, loads."""

    constrained: np.ndarray  # (n,) int32, 1 on fixed or prescribed nodes
    target: np.ndarray  # (n, 3) float32 final displacement of constrained nodes
    f_ext: np.ndarray  # (n, 3) float32 final nodal load (forces + weight)
    x0: np.ndarray | None  # (n, 3) float32 warm start, or None
    obstacle: Obstacle | None = None


class _StepState:
    """Per-tissue bookkeeping of the load steps (host arrays of length T)."""

    def __init__(self, T: int, dt: np.ndarray):
        self.dt = dt.astype(np.float64)
        self.t_done = np.zeros(T)
        self.t_goal = np.minimum(1.0, self.dt)
        self.t_at = np.zeros(T)  # load fraction at which the constrained nodes stand
        self.running = np.ones(T, dtype=bool)
        self.step_it = np.zeros(T, dtype=np.int64)
        self.step_index = np.zeros(T, dtype=np.int64)
        self.rel_res = np.full(T, np.inf)
        self.force_project = np.zeros(T, dtype=bool)
        self.last_full = np.zeros(T, dtype=bool)
        self.need_factor = np.ones(T, dtype=bool)
        self.collapse = np.zeros(T, dtype=bool)  # the last line search was cut by det F
        self.creep = np.zeros(T, dtype=np.int64)  # consecutive tiny steps cut by det F
        self.collapses = np.zeros(T, dtype=np.int64)  # load steps failed that way
        self.mark_res = np.full(T, np.inf)  # residual when it last fell below half the mark
        self.mark_it = np.zeros(T, dtype=np.int64)  # and the step iteration it did
        self.stalled = np.zeros(T, dtype=bool)  # the last failed step stalled

    def advance(self, mask: np.ndarray) -> None:
        """The tissues in `mask` finished an intermediate step: set up the next one."""
        self.t_done = np.where(mask, self.t_goal, self.t_done)
        quick = mask & (self.step_it <= 4)
        self.dt = np.where(quick, np.minimum(2 * self.dt, 1.0), self.dt)
        self.t_goal = np.where(mask, np.minimum(1.0, self.t_done + self.dt), self.t_goal)
        # A last step shortened to reach the full load is halved from its own length.
        self.dt = np.where(mask, self.t_goal - self.t_done, self.dt)
        self._reset(mask)

    def restart(self, mask: np.ndarray) -> None:
        """The tissues in `mask` retry their step (dt already reduced)."""
        self.t_goal = np.where(mask, self.t_done + self.dt, self.t_goal)
        self._reset(mask)
        self.force_project |= mask
        self.need_factor |= mask

    def _reset(self, mask: np.ndarray) -> None:
        self.t_at = np.where(mask, self.t_done, self.t_at)
        self.step_it = np.where(mask, 0, self.step_it)
        self.creep = np.where(mask, 0, self.creep)
        self.mark_res = np.where(mask, np.inf, self.mark_res)
        self.mark_it = np.where(mask, 0, self.mark_it)
        self.step_index += mask
        self.force_project &= ~mask
        self.last_full &= ~mask
        self.rel_res = np.where(mask, np.inf, self.rel_res)


class Engine:
    """Device arrays of a fixed set of tissues (meshes + materials) and the Newton loop."""

    def __init__(
        self,
        topo: Topology,
        models: np.ndarray,
        mus: np.ndarray,
        lams: np.ndarray,
        device: str,
        options: SolverOptions,
    ):
        self.topo = topo
        self.device = wp.get_device(device)
        self.options = options
        d = self.device
        T, N, M = topo.num_tissues, topo.num_nodes, topo.num_tets
        self.T, self.N, self.M = T, N, M

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a), dtype=dtype, device=d)

        self.tets = arr(topo.tets, wp.vec4i)
        self.dm_inv = arr(topo.dm_inv, wp.mat33)
        self.vol = arr(topo.vol, float)
        self.tet_tissue = arr(np.repeat(np.arange(T), np.diff(topo.tet_offsets)), int)
        self.node_tissue_np = np.repeat(np.arange(T), np.diff(topo.node_offsets)).astype(np.int32)
        self.node_tissue = arr(self.node_tissue_np, int)
        self.node_ptr = arr(topo.node_ptr, int)
        self.node_src = arr(topo.node_src, int)
        self.block_row = arr(topo.block_row, int)
        self.block_col = arr(topo.cols, int)
        self.blk_ptr = arr(topo.blk_ptr, int)
        self.blk_src = arr(topo.blk_src, int)
        self.model = arr(models.astype(np.int32), int)
        # Tissues whose energy is +inf outside a domain (det F > 0 for the log barrier).
        self.bounded_domain = models.astype(np.int32) == kernels.MODEL_NEOHOOKEAN_LOG
        self.mu = arr(mus.astype(np.float32), float)
        self.lam = arr(lams.astype(np.float32), float)
        self.stiffness_scale = 2.0 * mus.astype(np.float64) + lams.astype(np.float64)
        self.node_len = node_lengths(topo.nodes, topo.tets, topo.vol)
        self.rest = arr(topo.nodes, wp.vec3)
        self.diag_index = arr(topo.diag_index, int)

        z3 = lambda: wp.zeros(N, dtype=wp.vec3, device=d)  # noqa: E731
        self.u, self.u_start, self.d, self.x = z3(), z3(), z3(), z3()
        self.rhs, self.jump, self.k_jump = z3(), z3(), z3()
        self.f_int, self.resid, self.f_ext, self.target = z3(), z3(), z3(), z3()
        self.f_base, self.f_delta, self.t_base, self.t_delta = z3(), z3(), z3(), z3()
        self.constrained = wp.zeros(N, dtype=int, device=d)
        self.tet_vals = wp.zeros((4, M), dtype=float, device=d)
        self.energy, self.d_energy = self.tet_vals[0], self.tet_vals[1]
        self.d_energy_abs, self.noise_sq = self.tet_vals[2], self.tet_vals[3]
        self.jac = wp.zeros(M, dtype=float, device=d)
        self.jac_new = wp.zeros(M, dtype=float, device=d)
        self.grad = wp.zeros(4 * M, dtype=wp.vec3, device=d)
        self.kblocks = wp.zeros(16 * M, dtype=wp.mat33, device=d)
        self.values = wp.zeros(topo.num_blocks, dtype=wp.mat33, device=d)
        self.node_vals = wp.zeros((8, N), dtype=float, device=d)
        self.contact_energy = self.node_vals[5]
        self.contact_force = wp.zeros(N, dtype=wp.vec3, device=d)
        self.contact_stiff = wp.zeros(N, dtype=wp.mat33, device=d)
        self.set_obstacles([None] * T)

        self.active = wp.zeros(T, dtype=int, device=d)
        self.project = wp.zeros(T, dtype=int, device=d)
        self.tangent_flag = wp.zeros(T, dtype=int, device=d)
        self.step = wp.zeros(T, dtype=float, device=d)
        self.load_t = wp.zeros(T, dtype=float, device=d)

        n_lo, n_hi, ns_lo, ns_hi = chunk_ranges(topo.node_offsets, _CHUNK)
        t_lo, t_hi, ts_lo, ts_hi = chunk_ranges(topo.tet_offsets, _CHUNK)
        self.node_chunks = (arr(n_lo, int), arr(n_hi, int), arr(ns_lo, int), arr(ns_hi, int))
        self.tet_chunks = (arr(t_lo, int), arr(t_hi, int), arr(ts_lo, int), arr(ts_hi, int))
        self.node_partial = wp.zeros((8, n_lo.size), dtype=wp.float64, device=d)
        self.tet_partial = wp.zeros((4, t_lo.size), dtype=wp.float64, device=d)
        self.jac_partial = wp.zeros(t_lo.size, dtype=float, device=d)
        self.node_sums = wp.zeros((8, T), dtype=wp.float64, device=d)
        self.tet_sums = wp.zeros((4, T), dtype=wp.float64, device=d)
        self.jac_min = wp.zeros(T, dtype=float, device=d)
        self.linear = make_linear_solver(
            options.linear_solver,
            topo,
            topo.nodes,
            d,
            rtol=options.cg_rtol,
            max_iterations=options.cg_max_iterations,
            skip_idle=options.cg_skip_idle,
        )
        self.extrapolate = (
            not self.linear.reusable if options.extrapolate is None else options.extrapolate
        )

    # ------------------------------------------------------------------ contact
    def set_obstacles(self, obstacles: list[Obstacle | None]) -> None:
        """Per-tissue obstacle parameters, node penalty stiffnesses and rest gaps for the next
        solves.

        The kernels measure every gap from the rest state (`kernels.height_field`): here, in
        float64, each node's plane and height-field gap at rest, and its height-field cell and
        position in it. A rest node within `tolerance` of a surface, below or above it, lies
        on it: its gap is measured from there (see `dissect_env.sim.contact`). Deeper ones are
        pushed out; higher ones fall onto it.
        """
        d, T, N = self.device, self.T, self.N
        offsets = self.topo.node_offsets
        # Without obstacles every array below stays zero (or one): skip the node-wide work.
        some = any(ob is not None for ob in obstacles)
        rest = np.asarray(self.topo.nodes, dtype=np.float64) if some else None
        k_node = np.zeros(N)
        plane_on = np.zeros(T, np.int32)
        plane_n = np.zeros((T, 3), np.float32)
        hf_off, hf_nx, hf_ny = (np.zeros(T, np.int32) for _ in range(3))
        hf_dx = np.ones(T, np.float32)
        grids = [np.zeros(1, np.float32)]
        rest_gap = np.zeros((N, 2))
        rest_cell = np.zeros((N, 2), np.int32)
        rest_frac = np.zeros((N, 2))
        rest_on = np.zeros(N, np.int32)
        start = 1
        for i, ob in enumerate(obstacles):
            if ob is None:
                continue
            sl = slice(offsets[i], offsets[i + 1])
            x = rest[sl]
            k_node[sl] = ob.stiffness * self.stiffness_scale[i] * self.node_len[sl]
            if ob.plane_point is not None:
                plane_on[i], plane_n[i] = 1, ob.plane_normal
                normal = ob.plane_normal.astype(np.float64)
                rest_gap[sl, 0] = (x - ob.plane_point.astype(np.float64)) @ normal
            if ob.heights is not None:
                nx, ny = ob.heights.shape
                hf_off[i], hf_nx[i], hf_ny[i] = start, nx, ny
                hf_dx[i] = ob.grid_spacing
                grids.append(ob.heights.ravel())
                start += ob.heights.size
                h, on = ob.height_at(x[:, :2])
                f = (x[:, :2] - ob.grid_origin.astype(np.float64)) / ob.grid_spacing
                cell = np.floor(f)
                # On the grid, the upper edges belong to the last cells (as in height_at).
                cell[on] = np.minimum(cell[on], np.array([nx - 2, ny - 2], dtype=np.float64))
                frac = f - cell
                rest_cell[sl] = cell.astype(np.int32)
                rest_frac[sl] = frac
                rest_on[sl] = on
                rest_gap[sl, 1] = np.where(on, x[:, 2] - h, x[:, 2])
        if some:
            tol = np.zeros(N)
            for i, ob in enumerate(obstacles):
                if ob is not None:
                    tol[offsets[i] : offsets[i + 1]] = ob.tolerance
            measured = rest_gap.copy()
            measured[:, 1] = np.where(rest_on != 0, measured[:, 1], 0.0)  # off the grid: no gap
            rest_offset = np.where(np.abs(measured) <= tol[:, None], measured, 0.0)
            rest_gap -= rest_offset
            # float32 fractions just below 1 would round to 1: keep them in their cell.
            rest_frac = np.minimum(rest_frac, np.nextafter(np.float32(1), np.float32(0)))
        self.tissue_contact = np.array([ob is not None for ob in obstacles], dtype=bool)
        self.contact_on = bool(self.tissue_contact.any())
        self.obstacles = list(obstacles)

        def arr(a, dtype):
            return wp.array(np.ascontiguousarray(a), dtype=dtype, device=d)

        # Built with its arrays: the struct holds them, so it stays valid until the next call.
        geo = kernels.ContactGeometry()
        geo.k_node = arr(k_node.astype(np.float32), float)
        geo.plane_on = arr(plane_on, int)
        geo.plane_n = arr(plane_n, wp.vec3)
        geo.hf_off = arr(hf_off, int)
        geo.hf_nx = arr(hf_nx, int)
        geo.hf_ny = arr(hf_ny, int)
        geo.hf_dx = arr(hf_dx, float)
        geo.hf_vals = arr(np.concatenate(grids).astype(np.float32), float)
        geo.rest_gap = arr(rest_gap.astype(np.float32), wp.vec2)
        geo.rest_cell = arr(rest_cell, wp.vec2i)
        geo.rest_frac = arr(rest_frac.astype(np.float32), wp.vec2)
        geo.rest_on = arr(rest_on, int)
        self.contact_geometry = geo

    def _contact_forces(self) -> None:
        """Penalty forces, energy and Hessian blocks at u; adds the gradient to the residual."""
        self._launch(
            kernels.eval_contact,
            self.N,
            [
                self.u,
                self.node_tissue,
                self.active,
                self.constrained,
                self.contact_geometry,
                self.resid,
                self.contact_force,
                self.contact_stiff,
                self.contact_energy,
            ],
        )

    # ------------------------------------------------------------------ small helpers
    def _launch(self, kernel, dim, inputs):
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def _set(self, warr: wp.array, values: np.ndarray) -> None:
        warr.assign(np.ascontiguousarray(values, dtype=_NP_DTYPE[warr.dtype]))

    def _node_sums(self, rows: int) -> np.ndarray:
        lo, hi, s_lo, s_hi = self.node_chunks
        self._launch(
            kernels.chunk_sums, (rows, lo.shape[0]), [self.node_vals, lo, hi, self.node_partial]
        )
        self._launch(
            kernels.segment_sums, (rows, self.T), [self.node_partial, s_lo, s_hi, self.node_sums]
        )
        return self.node_sums.numpy()[:rows].copy()  # .numpy() is a view on CPU

    def _tet_sums(self) -> np.ndarray:
        lo, hi, s_lo, s_hi = self.tet_chunks
        self._launch(
            kernels.chunk_sums, (4, lo.shape[0]), [self.tet_vals, lo, hi, self.tet_partial]
        )
        self._launch(
            kernels.segment_sums, (4, self.T), [self.tet_partial, s_lo, s_hi, self.tet_sums]
        )
        return self.tet_sums.numpy().copy()

    def _min_jac(self, values: wp.array) -> np.ndarray:
        lo, hi, s_lo, s_hi = self.tet_chunks
        self._launch(kernels.min_per_chunk, lo.shape[0], [values, lo, hi, self.jac_partial])
        self._launch(kernels.min_per_segment, self.T, [self.jac_partial, s_lo, s_hi, self.jac_min])
        return self.jac_min.numpy().copy()

    def _evaluate(self, mask: np.ndarray, project: np.ndarray, tangent: np.ndarray) -> None:
        self._set(self.active, mask.astype(np.int32))
        mode = 2 if self.options.eigenvalue_filter == "abs" else 1
        self._set(self.project, np.where(project, mode, 0).astype(np.int32))
        self._set(self.tangent_flag, tangent.astype(np.int32))
        self._launch(
            kernels.eval_elements,
            self.M,
            [
                self.u,
                self.tets,
                self.dm_inv,
                self.vol,
                self.tet_tissue,
                self.model,
                self.mu,
                self.lam,
                self.project,
                self.active,
                self.tangent_flag,
                self.energy,
                self.noise_sq,
                self.jac,
                self.grad,
                self.kblocks,
            ],
        )
        self._launch(
            kernels.gather_forces,
            self.N,
            [
                self.node_ptr,
                self.node_src,
                self.grad,
                self.node_tissue,
                self.active,
                self.f_ext,
                self.constrained,
                self.f_int,
                self.resid,
            ],
        )
        if self.contact_on:
            self._contact_forces()

    def _apply_load(self, mask: np.ndarray, t: np.ndarray) -> None:
        """f_ext and targets of the tissues in `mask` at load fraction t (per tissue)."""
        self._set(self.active, mask.astype(np.int32))
        self._set(self.load_t, t.astype(np.float32))
        for out, base, delta in (
            (self.f_ext, self.f_base, self.f_delta),
            (self.target, self.t_base, self.t_delta),
        ):
            self._launch(
                kernels.axpy_per_tissue,
                self.N,
                [base, delta, self.node_tissue, self.load_t, self.active, out],
            )

    def _copy_state(self, src: wp.array, dst: wp.array, mask: np.ndarray) -> None:
        self._set(self.active, mask.astype(np.int32))
        self._launch(kernels.masked_copy, self.N, [src, self.node_tissue, self.active, dst])

    # ------------------------------------------------------------------ the solve
    def solve(self, setups: list[TissueSetup | None]) -> list[SolveResult | None]:
        """One result per tissue; a None setup leaves its tissue idle (no work, result None),
        so a batch whose tissues do not all need a solve pays only for those that do."""
        opt = self.options
        T = self.T
        off = self.topo.node_offsets
        cons = np.zeros(self.N, dtype=np.int32)
        tgt = np.zeros((self.N, 3), dtype=np.float32)
        fext = np.zeros((self.N, 3), dtype=np.float32)
        u0 = np.zeros((self.N, 3), dtype=np.float32)
        warm = np.zeros(T, dtype=bool)
        idle = np.array([s is None for s in setups], dtype=bool)
        posed = np.flatnonzero(~idle)
        for i in posed:
            s, sl = setups[i], slice(off[i], off[i + 1])
            cons[sl], tgt[sl], fext[sl] = s.constrained, s.target, s.f_ext
            if s.x0 is not None:
                u0[sl], warm[i] = s.x0, True
        cmask = cons[:, None] != 0
        rest = self.topo.nodes
        held = np.ones(T, dtype=bool)
        for i in posed:
            sl = slice(off[i], off[i + 1])
            c = cons[sl] != 0
            held[i] = pins_rigid_motions(rest[sl][c].astype(np.float64) + u0[sl][c])
            if opt.rigid_start and held[i]:
                moved = rigid_start(rest[sl], u0[sl], c, tgt[sl])
                if moved is not None:
                    u0[sl] = moved
        self.set_obstacles([None if s is None else s.obstacle for s in setups])
        self._set(self.constrained, cons)
        self.linear.set_constraints(cons, posed)
        self._set(self.u, u0)
        # Load path: constrained nodes from u0 to target; free-node loads from f_int(u0).
        self._set(self.t_base, np.where(cmask, u0, 0.0))
        self._set(self.t_delta, np.where(cmask, tgt - u0, 0.0))
        f0 = np.zeros_like(fext)
        loaded = np.zeros(T, dtype=bool)
        loaded[posed] = [np.any(fext[off[i] : off[i + 1]] != 0) for i in posed]
        if (warm & loaded).any():
            self._set(self.f_ext, np.zeros_like(fext))
            self._evaluate(warm & loaded, np.ones(T), np.zeros(T))
            f0 = np.where((warm & loaded)[self.node_tissue_np][:, None], self.f_int.numpy(), 0.0)
        self._set(self.f_base, np.where(cmask, fext, f0))
        self._set(self.f_delta, np.where(cmask, 0.0, fext - f0))

        # Per-tissue state of the load stepping.
        jump = np.abs(np.where(cmask, tgt - u0, 0.0))
        max_jump = np.zeros(T)
        max_jump[posed] = [jump[off[i] : off[i + 1]].max(initial=0.0) for i in posed]
        if opt.load_steps is None:
            n_steps = np.maximum(1, np.ceil(max_jump / opt.max_step_displacement))
        else:
            n_steps = np.full(T, opt.load_steps)
        dt = 1.0 / n_steps
        st = _StepState(T, dt)
        converged = np.zeros(T, dtype=bool)
        message = [""] * T
        newton_it = np.zeros(T, dtype=np.int64)
        linear_it = np.zeros(T, dtype=np.int64)
        factor_count = np.zeros(T, dtype=np.int64)
        steps_done = np.zeros(T, dtype=np.int64)
        history: list[list[tuple[float, int]]] = [[] for _ in range(T)]
        prev_r = np.full(T, np.inf)
        chord = np.zeros(T, dtype=bool)  # the last direction reused an older factorization

        fnorm = np.zeros(T)
        fnorm[posed] = [np.abs(fext[off[i] : off[i + 1]]).max(initial=0.0) for i in posed]
        st.running &= ~idle
        trivial = (max_jump == 0) & (fnorm == 0) & ~warm & ~idle
        st.running &= ~trivial
        converged |= trivial
        for i in np.flatnonzero(trivial):
            message[i] = "no load: zero displacement"
            st.rel_res[i] = 0.0
        loose = st.running & ~held
        st.running &= ~loose
        for i in np.flatnonzero(loose):
            n_cons = int(cons[off[i] : off[i + 1]].sum())
            message[i] = (
                f"not solved: ill-posed, the tissue can move rigidly (its {n_cons} fixed or "
                "prescribed nodes are fewer than 3 or all on one line; at least 3 non-collinear "
                "ones are needed)"
            )
        check = st.running & warm & self.bounded_domain
        if check.any():
            # A warm start with a tet outside the material's domain has no finite energy to
            # descend from: say so instead of failing every load step.
            self._evaluate(check, np.zeros(T, dtype=bool), np.zeros(T, dtype=bool))
            outside = check & ~np.isfinite(self._tet_sums()[0])
            st.running &= ~outside
            for i in np.flatnonzero(outside):
                message[i] = (
                    "not solved: the start state x0 has tets outside the material's domain "
                    "(infinite energy: det F <= 1e-6 under neohookean_log)"
                )
        self._apply_load(st.running, st.t_goal)
        self._copy_state(self.u, self.u_start, st.running)

        while st.running.any():
            running = st.running
            if opt.projection == "always":
                project = np.ones(T, dtype=bool)
            elif opt.projection == "never":
                project = np.zeros(T, dtype=bool)
            else:
                project = st.force_project | ~st.last_full | (st.rel_res > opt.adaptive_switch)
            if not (self.linear.reusable and opt.chord_steps):
                st.need_factor[:] = True
            # No chord steps with contact: an old factorization misses the nodes that came into
            # contact since (on the clover lifted 40 mm: 102 Newton iterations with, 38 without).
            st.need_factor |= self.tissue_contact
            tangent = running & st.need_factor
            self._evaluate(running, project, tangent)
            self._launch(
                kernels.constrained_jump,
                self.N,
                [self.target, self.u, self.constrained, self.node_tissue, self.active, self.jump],
            )
            self._launch(
                kernels.state_measures,
                self.N,
                [
                    self.resid,
                    self.f_int,
                    self.f_ext,
                    self.jump,
                    self.u,
                    self.constrained,
                    self.node_tissue,
                    self.active,
                    self.node_vals,
                ],
            )
            sums = self._node_sums(6 if self.contact_on else 5)
            tsums = self._tet_sums()
            w_int = tsums[0] + (sums[5] if self.contact_on else 0.0)
            floor = _ROUNDING * np.sqrt(np.maximum(tsums[3], 0.0))
            r_norm = np.sqrt(sums[0])
            ref = np.maximum(np.sqrt(sums[2]), np.sqrt(sums[1]))
            gap = np.sqrt(sums[3])
            energy = w_int - sums[4]
            rel = np.where(
                ref > 0, r_norm / np.where(ref > 0, ref, 1.0), np.where(r_norm > 0, np.inf, 0.0)
            )
            st.rel_res = np.where(running, rel, st.rel_res)
            halved = running & (rel < 0.5 * st.mark_res)
            st.mark_res = np.where(halved, rel, st.mark_res)
            st.mark_it = np.where(halved, st.step_it, st.mark_it)
            final = st.t_goal >= 1.0
            tol = np.where(final, opt.rtol, max(opt.rtol, opt.step_rtol))
            bad = running & ~(np.isfinite(energy) & np.isfinite(r_norm))
            at_floor = r_norm <= floor
            step_ok = running & ~bad & (gap == 0) & ((st.rel_res <= tol) | at_floor)
            for i in np.flatnonzero(running):
                history[i].append((float(energy[i]), int(st.step_index[i])))
            # A chord step that barely reduced the residual asks for a fresh tangent.
            slow = running & chord & ~tangent & (r_norm > opt.chord_ratio * prev_r)
            prev_r = np.where(running, r_norm, prev_r)

            done = step_ok & final
            converged |= done
            st.running &= ~done
            steps_done += done
            for i in np.flatnonzero(done):
                message[i] = (
                    "converged"
                    if st.rel_res[i] <= tol[i]
                    else "converged to float32 precision (the residual is at the level "
                    "that rounding of the displacements alone causes)"
                )
            advance = step_ok & ~final
            if advance.any():
                steps_done += advance
                old_dt = st.t_goal - st.t_done
                st.advance(advance)
                prev_r = np.where(advance, np.inf, prev_r)
                self._apply_load(advance, st.t_goal)
                ratio = (st.t_goal - st.t_done) / np.where(old_dt > 0, old_dt, 1.0)
                self._next_step_start(advance, ratio, st)
            over = st.running & ~step_ok & ((st.step_it >= opt.max_step_iterations) | bad)
            over |= st.running & ~step_ok & (st.creep >= _CREEP_ITERATIONS)
            # No halving of the residual for a while: Newton crawls, a smaller step may not.
            stall = st.running & ~step_ok & (st.step_it - st.mark_it >= opt.stall_iterations)
            st.stalled = np.where(over | stall, stall & ~over, st.stalled)
            over |= stall
            out_of_budget = st.running & ~step_ok & (newton_it >= opt.max_iterations)
            self._retry(over & ~out_of_budget, st, message)
            for i in np.flatnonzero(out_of_budget):
                st.running[i] = False
                message[i] = (
                    f"not converged: {self._reason(st, i)}{opt.max_iterations} Newton "
                    f"iterations used, relative residual {st.rel_res[i]:.2e}"
                )
            solving = st.running & ~step_ok & ~over & ~out_of_budget
            if slow.any():
                # Redo the iteration with a fresh tangent rather than take another poor step.
                st.need_factor |= slow & solving
                solving &= ~slow
            if not solving.any():
                continue

            # Factorize where a fresh tangent was evaluated.
            fresh = solving & tangent
            if fresh.any():
                self._set(self.active, fresh.astype(np.int32))
                self._launch(
                    kernels.gather_blocks,
                    self.topo.num_blocks,
                    [
                        self.block_row,
                        self.block_col,
                        self.blk_ptr,
                        self.blk_src,
                        self.kblocks,
                        self.node_tissue,
                        self.active,
                        self.constrained,
                        self.values,
                    ],
                )
                # The first iteration of a load step (the constrained nodes still to move) takes
                # the contact-free tangent: with it, nodes resting on the obstacle would be
                # held there in both directions and a lift would tear the tets above them.
                settled = fresh & (gap == 0) & self.tissue_contact
                if settled.any():
                    self._set(self.active, settled.astype(np.int32))
                    self._launch(
                        kernels.add_node_blocks,
                        self.N,
                        [
                            self.diag_index,
                            self.contact_stiff,
                            self.node_tissue,
                            self.active,
                            self.constrained,
                            self.values,
                        ],
                    )
                fac_ok = self.linear.factorize(self.values, fresh)
                factor_count += fresh
                broken = fresh & ~fac_ok
                st.need_factor = np.where(fresh, ~fac_ok, st.need_factor)
                # Not SPD: an exact tangent away from a stable state; use the projected one.
                st.force_project |= broken & ~project
                singular = broken & (project | (opt.projection == "never"))
                for i in np.flatnonzero(singular):
                    st.running[i] = False
                    message[i] = (
                        "not converged: singular tangent (is the tissue held by enough "
                        "fixed or prescribed nodes?)"
                    )
                solving &= ~broken
                if not solving.any():
                    continue
            chord = np.where(solving, ~fresh, chord)

            # Newton (or chord) direction.
            self._set(self.active, solving.astype(np.int32))
            self._launch(
                kernels.element_matvec,
                self.N,
                [
                    self.node_ptr,
                    self.node_src,
                    self.tets,
                    self.kblocks,
                    self.jump,
                    self.node_tissue,
                    self.active,
                    self.k_jump,
                ],
            )
            self._launch(
                kernels.newton_rhs,
                self.N,
                [
                    self.resid,
                    self.k_jump,
                    self.constrained,
                    self.node_tissue,
                    self.active,
                    self.rhs,
                ],
            )
            lin_it, lin_ok = self.linear.solve(
                self.rhs, self.x, solving, rtol=self._forcing(solving, gap, tol, st)
            )
            self._set(self.active, solving.astype(np.int32))
            self._launch(
                kernels.add_jump, self.N, [self.x, self.jump, self.node_tissue, self.active, self.d]
            )
            linear_it += lin_it
            newton_it += solving
            st.step_it += solving
            self._launch(
                kernels.direction_measures,
                self.N,
                [self.resid, self.f_ext, self.d, self.node_tissue, self.active, self.node_vals],
            )
            dsums = self._node_sums(2)
            slope, f_dot_d = dsums[0], dsums[1]
            jumping = gap > 0
            descent = np.isfinite(slope) & ((slope < 0) | jumping) & lin_ok
            # Not a descent direction: refactor (projected) and redo the iteration.
            redo = solving & ~descent
            st.force_project |= redo
            st.need_factor |= redo
            search = solving & descent
            crawling = st.step_it - st.mark_it >= opt.expand_after
            alpha = self._line_search(search, slope, f_dot_d, jumping, expand=crawling)
            # A partial jump that takes the constrained nodes less than the smallest load
            # increment further would shrink the load step below it: count it as failed.
            crawl = search & jumping & (alpha < 1.0)
            crawl &= alpha * (st.t_goal - st.t_at) < opt.min_step_fraction
            alpha = np.where(crawl, 0.0, alpha)
            st.collapse = np.where(search, self.collapse_limited & (alpha < 1.0), st.collapse)
            # Steps cut short again and again by a tet at the det F floor mean the load path
            # runs into a collapse: give the load step up early instead of creeping on.
            creep = search & ~jumping & st.collapse & (alpha <= _CREEP_STEP)
            st.creep = np.where(search, np.where(creep, st.creep + 1, 0), st.creep)
            accepted = search & (alpha > 0)
            # After a jump the state is far from balance: project the next tangent again.
            st.last_full = np.where(solving, accepted & (alpha >= 1.0) & ~jumping, st.last_full)
            # A shortened step means the model was poor: take a fresh tangent next time.
            # (A doubled step keeps the factorization: forcing a fresh one after it made the
            # crawling test case stall again with the direct solver.)
            st.need_factor |= accepted & (alpha < 1.0)
            if accepted.any():
                self._set(self.active, accepted.astype(np.int32))
                self._set(self.step, alpha.astype(np.float32))
                self._launch(
                    kernels.axpy_per_tissue,
                    self.N,
                    [self.u, self.d, self.node_tissue, self.step, self.active, self.u],
                )
                jumped = accepted & jumping
                if jumped.any():
                    self._after_jump(jumped, alpha, st)
            failed_ls = search & (alpha <= 0)
            # A failed search with a chord direction only needs a fresh tangent.
            st.need_factor |= failed_ls
            self._retry(failed_ls & ~chord, st, message)

        u_all = self.u.numpy()
        fc_all = None
        if self.contact_on:
            # The contact forces at the final state of every tissue (the last evaluation of a
            # tissue that stopped unconverged may predate its last step).
            self._evaluate(~idle, np.zeros(T, dtype=bool), np.zeros(T, dtype=bool))
            fc_all = self.contact_force.numpy()
        outcomes: list[SolveResult | None] = []
        for i in range(T):
            if idle[i]:
                outcomes.append(None)
                continue
            disp = u_all[off[i] : off[i + 1]].copy()
            if not np.isfinite(disp).all():  # never expected: only finite states are accepted
                disp = np.zeros_like(disp)
                converged[i] = False
                message[i] = "non-finite displacement replaced by zeros; " + message[i]
            self.linear.release(i)
            hist = np.array([h[0] for h in history[i]], dtype=np.float64)
            hstep = np.array([h[1] for h in history[i]], dtype=np.int32)
            res = float(st.rel_res[i]) if np.isfinite(st.rel_res[i]) else float("inf")
            ob = setups[i].obstacle
            fc, depth = None, 0.0
            if ob is not None and fc_all is not None:
                fc = fc_all[off[i] : off[i + 1]].copy()
                free = setups[i].constrained == 0
                x = self.topo.nodes[off[i] : off[i + 1]].astype(np.float64) + disp
                gap = ob.gap(x[free])
                depth = float(max(0.0, -gap.min(initial=np.inf)))
            outcomes.append(
                SolveResult(
                    displacement=disp,
                    converged=bool(converged[i]),
                    newton_iterations=int(newton_it[i]),
                    linear_iterations=int(linear_it[i]),
                    factorizations=int(factor_count[i]),
                    residual=res,
                    energy_history=hist,
                    history_step=hstep,
                    load_steps=int(steps_done[i]),
                    message=message[i] or "not converged",
                    contact_force=fc,
                    penetration=depth,
                )
            )
        return outcomes

    def _retry(self, mask: np.ndarray, st: _StepState, message: list[str]) -> None:
        """Halve the load increment of the tissues in `mask`, back at the step's start state,
        or stop them as failed when the increment is already at its minimum."""
        if not mask.any():
            return
        opt = self.options
        st.dt = np.where(mask, st.dt / 2.0, st.dt)
        st.collapses += mask & st.collapse
        give_up = mask & (st.dt < opt.min_step_fraction * (1 - 1e-9))
        # A load path that keeps running into a collapsing tet is not rescued by ever
        # smaller steps (they only home in on where it collapses).
        wrecked = mask & ~give_up & (st.collapses > opt.max_collapse_retries)
        for i in np.flatnonzero(give_up | wrecked):
            st.running[i] = False
            if wrecked[i]:
                what = f"{int(st.collapses[i])} load steps failed"
            else:
                what = f"load step fell below {opt.min_step_fraction:g} of the load"
            message[i] = (
                f"not converged: {self._reason(st, i)}{what} beyond load fraction "
                f"{st.t_done[i]:.3f} (relative residual {st.rel_res[i]:.2e})"
            )
        give_up |= wrecked
        retry = mask & ~give_up
        if not retry.any():
            return
        st.restart(retry)
        self._copy_state(self.u_start, self.u, retry)
        self._apply_load(retry, st.t_goal)

    def _reason(self, st: _StepState, i: int) -> str:
        """Why the last load step of tissue i failed, to lead its message ("" if not known)."""
        if st.collapse[i]:
            return (
                f"tets collapse on the load path (every further step would take a tet's "
                f"volume ratio det F below min_jacobian={self.options.min_jacobian:g}); "
            )
        if st.stalled[i]:
            return (
                f"Newton stalled (the residual stopped halving within "
                f"{self.options.stall_iterations} iterations, as near a buckling point); "
            )
        return ""

    def _after_jump(self, mask: np.ndarray, alpha: np.ndarray, st: _StepState) -> None:
        """The constrained nodes of the tissues in `mask` moved a fraction alpha of the way to
        their targets. A partial move shortens the load step to where they now stand (the
        rest of the step would start from a state out of balance); then they are put exactly
        on their targets."""
        st.t_at = np.where(mask, st.t_at + alpha * (st.t_goal - st.t_at), st.t_at)
        cut = mask & (alpha < 1.0)
        if cut.any():
            st.t_goal = np.where(cut, st.t_at, st.t_goal)
            st.dt = np.where(cut, np.maximum(st.t_goal - st.t_done, 1e-12), st.dt)
            self._apply_load(cut, st.t_goal)
        st.t_at = np.where(mask, st.t_goal, st.t_at)
        self._set(self.active, mask.astype(np.int32))
        self._launch(
            kernels.snap_constrained,
            self.N,
            [self.target, self.constrained, self.node_tissue, self.active, self.u],
        )

    def _next_step_start(self, mask: np.ndarray, ratio: np.ndarray, st: _StepState) -> None:
        """Keep the converged state as the new step's start and, with `extrapolate`, move on
        along the secant of the last step (as far as no tet inverts): a better first guess for
        large rotations than the tangent alone."""
        extrapolate = self.extrapolate
        if extrapolate:
            self._set(self.active, mask.astype(np.int32))
            self._set(self.step, ratio.astype(np.float32))
            self._launch(
                kernels.scaled_difference,
                self.N,
                [self.u, self.u_start, self.node_tissue, self.step, self.active, self.d],
            )
        self._copy_state(self.u, self.u_start, mask)
        if not extrapolate:
            return
        zeros = np.zeros(self.T)
        alpha = self._line_search(mask, zeros, zeros, np.ones(self.T, dtype=bool))
        accepted = mask & (alpha > 0)
        if accepted.any():
            self._set(self.active, accepted.astype(np.int32))
            self._set(self.step, alpha.astype(np.float32))
            self._launch(
                kernels.axpy_per_tissue,
                self.N,
                [self.u, self.d, self.node_tissue, self.step, self.active, self.u],
            )
            self._after_jump(accepted, alpha, st)

    def _forcing(self, mask, gap, tol, st: _StepState) -> float:
        """Relative tolerance of an iterative linear solve (inexact Newton): loose far from the
        solution, just tight enough to finish near it; the batch takes its strictest tissue."""
        opt = self.options
        if self.linear.reusable:
            return opt.cg_rtol
        # The first iteration of a load step spreads the grasp's move over the tissue; a rough
        # solve there costs more Newton iterations than the CG iterations it saves.
        jumping = gap > 0
        if opt.cg_forcing and (mask & self.tissue_contact).any():
            # Against an obstacle that tight first solve stalls Newton (6 of 18 circle-phantom
            # grasps at 10 mm); the residual-driven tolerance converges them all. The batch's
            # CG has one tolerance, so a batch with such a tissue follows this rule throughout.
            rel = np.where(jumping, 1.0, st.rel_res)
            eta = np.maximum(0.5 * tol / np.maximum(rel, 1e-30), np.minimum(opt.cg_rtol, rel))
            eta = np.clip(eta, opt.cg_min_rtol, opt.cg_rtol)
        else:
            eta = np.where(jumping, opt.cg_rtol * opt.cg_jump_factor, opt.cg_rtol)
        return float(eta[mask].min())

    def _increments(self, mask: np.ndarray, step: np.ndarray):
        """Per tissue in `mask`: the strain energy change from u to u + step * d, the sum of
        its per-tet magnitudes, and the smallest det F at u + step * d."""
        self._set(self.active, mask.astype(np.int32))
        self._set(self.step, step.astype(np.float32))
        self._launch(
            kernels.eval_increment,
            self.M,
            [
                self.u,
                self.d,
                self.tets,
                self.dm_inv,
                self.vol,
                self.tet_tissue,
                self.model,
                self.mu,
                self.lam,
                self.step,
                self.active,
                self.d_energy,
                self.d_energy_abs,
                self.jac_new,
            ],
        )
        tsums = self._tet_sums()
        dw, dw_abs = tsums[1], tsums[2]
        if self.contact_on:
            self._launch(
                kernels.contact_increment,
                self.N,
                [
                    self.u,
                    self.d,
                    self.node_tissue,
                    self.step,
                    self.active,
                    self.constrained,
                    self.contact_geometry,
                    self.node_vals,
                ],
            )
            nsums = self._node_sums(2)
            dw, dw_abs = dw + nsums[0], dw_abs + nsums[1]
        return dw, dw_abs, self._min_jac(self.jac_new)

    def _line_search(self, mask, slope, f_dot_d, jumping, expand=None) -> np.ndarray:
        """Per-tissue step length in (0, 1], or 0 where no acceptable step was found; the
        tissues in `expand` whose full step passed may take up to 2**max_expansions."""
        opt = self.options
        T = self.T
        alpha = np.zeros(T)
        self.collapse_limited = np.zeros(T, dtype=bool)
        if not mask.any():
            return alpha
        jmin_now = self._min_jac(self.jac)
        trial = np.where(mask, 1.0, 0.0)
        change = np.zeros(T)  # the potential energy change of the accepted step
        pending = mask.copy()
        for _ in range(opt.max_backtracks):
            dw, dw_abs, jmin = self._increments(pending, trial)
            d_pi = dw - trial * f_dot_d
            ok = np.isfinite(d_pi)
            if opt.prevent_inversion:
                valid = self._keeps_tets(jmin, jmin_now)
                self.collapse_limited |= pending & ~valid
                ok &= valid
            # Below the energy's float32 rounding the Armijo test is decided by noise, so it
            # is granted.
            noise = _ENERGY_ROUNDING * dw_abs
            armijo = d_pi <= opt.armijo * trial * slope + noise
            ok &= jumping | armijo
            good = pending & ok
            alpha = np.where(good, trial, alpha)
            change = np.where(good, d_pi, change)
            pending &= ~ok
            if not pending.any():
                break
            trial = np.where(pending, trial * 0.5, trial)
        if expand is not None and opt.max_expansions > 0:
            grow = expand & (alpha == 1.0) & ~jumping
            alpha = self._expand(grow, alpha, change, f_dot_d, jmin_now)
        return alpha

    def _keeps_tets(self, jmin: np.ndarray, jmin_now: np.ndarray) -> np.ndarray:
        """Per tissue: whether a trial step leaves no tet below min_jacobian (nor below the
        current smallest det F if that is lower already); flatter tets are near inversion and
        float32 cannot tell the sign of their volume."""
        floor = np.minimum(self.options.min_jacobian, jmin_now)
        return (jmin >= floor) | (jmin_now <= 0)

    def _expand(self, mask, alpha, change, f_dot_d, jmin_now) -> np.ndarray:
        """Double the accepted full steps of `mask` while each doubling lowers the energy
        further: a crawling Newton (a tissue sliding along a soft mode, the residual flat and
        the energy falling by the same amount each iteration) then covers the slide in fewer
        iterations."""
        opt = self.options
        pending = mask.copy()
        best = change.copy()
        for _ in range(opt.max_expansions):
            if not pending.any():
                break
            trial = np.where(pending, 2.0 * alpha, alpha)
            dw, dw_abs, jmin = self._increments(pending, trial)
            d_pi = dw - trial * f_dot_d
            # Lower by more than the energy's float32 rounding, so that a doubling is never
            # taken on noise alone.
            ok = np.isfinite(d_pi) & (d_pi < best - _ENERGY_ROUNDING * dw_abs)
            if opt.prevent_inversion:
                ok &= self._keeps_tets(jmin, jmin_now)
            good = pending & ok
            alpha = np.where(good, trial, alpha)
            best = np.where(good, d_pi, best)
            pending &= ok
        return alpha
