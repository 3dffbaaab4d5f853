"""Warp FEM tissue simulator: hyperelastic static equilibrium of tet meshes, batched, CPU or CUDA.

    from dissect_env.sim import Material, BoundaryConditions, StaticSolver
    res = StaticSolver(mesh, Material(young=10e3, poisson=0.45), device="cpu").solve(bcs)
    res.displacement, res.converged, res.newton_iterations, res.residual

See `newton` for the method and its convergence criterion, `linear` for the linear solvers and
their measured speed, `kernels` for the element formulation, `contact` for the obstacle
(the attachment board, the anatomy beneath: frictionless penalty contact).
"""

from dissect_env.sim.batch import BatchSolver, solve_batch
from dissect_env.sim.boundary import BoundaryConditions
from dissect_env.sim.contact import Obstacle
from dissect_env.sim.grasp import displacement_grasp, force_grasp, select_grasp_nodes
from dissect_env.sim.material import MODELS, Material
from dissect_env.sim.newton import SolverOptions
from dissect_env.sim.result import SOLVE_ERRORS
from dissect_env.sim.solver import SolveResult, StaticSolver

__all__ = [
    "MODELS",
    "SOLVE_ERRORS",
    "BatchSolver",
    "BoundaryConditions",
    "Material",
    "Obstacle",
    "SolveResult",
    "SolverOptions",
    "StaticSolver",
    "displacement_grasp",
    "force_grasp",
    "select_grasp_nodes",
    "solve_batch",
]
