"""`SolveResult`: what a static solve reports, shared by the engine and the solvers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# What a solve may raise on a problem it cannot handle (a singular system, a non-finite
# state); callers that must go on (an env step, a twin) catch these and report a failure.
SOLVE_ERRORS = (RuntimeError, ArithmeticError, np.linalg.LinAlgError)


@dataclass(frozen=True, eq=False)
class SolveResult:
    """Outcome of one static solve.

    Attributes:
        displacement: (N, 3) float32 metres; finite always. When `converged` is False it is the
            last accepted iterate (every accepted iterate is finite).
        converged: the final load step met the tolerance with all constrained nodes on target.
        newton_iterations: Newton iterations over all load steps.
        linear_iterations: CG iterations (iterative solver) or triangular solves (direct).
        factorizations: tangent factorizations (direct) or preconditioner builds (CG); with
            chord steps a direct solve may reuse one factorization for several iterations.
        residual: final |r_free| / max(|f_ext|, |reaction|) (see `dissect_env.sim.newton`).
        energy_history: (I,) float64 total potential energy (J) at each evaluated iterate.
        history_step: (I,) int32 load-step attempt each history entry belongs to; within one
            attempt the energy decreases once the constrained nodes have reached their target.
        load_steps: load steps completed.
        message: "converged", or why not, the cause first: supports that leave a rigid motion
            free ("ill-posed", no iterations spent), tets collapsing on the load path, a
            stalled Newton, or the iteration budget.
        contact_force: (N, 3) float32 force (N) the obstacle exerts on each node (normal to it:
            frictionless), or None without an obstacle; its sum is the total reaction.
        penetration: depth (m) of the deepest free node below the obstacle (0 without one).
    """

    displacement: np.ndarray
    converged: bool
    newton_iterations: int
    linear_iterations: int
    factorizations: int
    residual: float
    energy_history: np.ndarray
    history_step: np.ndarray
    load_steps: int
    message: str
    contact_force: np.ndarray | None = None
    penetration: float = 0.0

    def __post_init__(self) -> None:
        # Results are float32 and read-only whatever precision the engine worked in.
        for name in ("displacement", "contact_force"):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.float32).copy()
                value.setflags(write=False)
                object.__setattr__(self, name, value)
