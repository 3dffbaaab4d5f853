"""Many tissues in one solve: different meshes, materials and boundary conditions.

The tissues are concatenated into one disjoint system, so every kernel launch covers all their
tets or nodes and a GPU stays busy; each tissue still has its own load steps, line search and
convergence test, and its result equals the one it gets alone (bit for bit on CPU).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dissect_env.sim.assembly import concatenate, mesh_topology
from dissect_env.sim.boundary import BoundaryConditions
from dissect_env.sim.material import Material
from dissect_env.sim.newton import Engine, SolverOptions
from dissect_env.sim.solver import (
    SolveResult,
    check_device,
    enforce_penetration,
    make_options,
    tissue_setup,
)
from dissect_env.tissue.mesh import TetMesh


class BatchSolver:
    """Static equilibrium of a fixed list of tissues, solved together.

    Args:
        meshes: the tissues (the same mesh object may appear several times).
        materials: one Material for all, or one per mesh.
        device: "cpu" or "cuda".
        options: Newton settings; keyword arguments override single fields.
    """

    def __init__(
        self,
        meshes: Sequence[TetMesh],
        materials: Material | Sequence[Material],
        device: str = "cpu",
        options: SolverOptions | None = None,
        **overrides,
    ):
        meshes = list(meshes)
        if not meshes or not all(isinstance(m, TetMesh) for m in meshes):
            raise ValueError("meshes: expected a non-empty sequence of TetMesh")
        if isinstance(materials, Material):
            materials = [materials] * len(meshes)
        materials = list(materials)
        if len(materials) != len(meshes) or not all(isinstance(m, Material) for m in materials):
            raise ValueError(
                f"materials: expected one Material or {len(meshes)} of them, got {len(materials)}"
            )
        self.meshes, self.materials = meshes, materials
        self.device = check_device(device)
        self.options = make_options(options, overrides)
        self._engine: Engine | None = None

    def __len__(self) -> int:
        return len(self.meshes)

    @property
    def engine(self) -> Engine:
        if self._engine is None:
            topo = concatenate([mesh_topology(m) for m in self.meshes])
            mats = self.materials
            self._engine = Engine(
                topo,
                np.array([m.code for m in mats]),
                np.array([m.mu for m in mats]),
                np.array([m.lam for m in mats]),
                self.device,
                self.options,
            )
        return self._engine

    def solve(
        self,
        bcs: Sequence[BoundaryConditions | None],
        x0: Sequence[np.ndarray | SolveResult | None] | None = None,
    ) -> list[SolveResult | None]:
        """One SolveResult per tissue, in order; a tissue whose `bcs` entry is None is left
        out of this solve (no work; its result is None)."""
        bcs = list(bcs)
        if len(bcs) != len(self.meshes):
            raise ValueError(f"bcs: expected {len(self.meshes)} BoundaryConditions, got {len(bcs)}")
        x0 = [None] * len(bcs) if x0 is None else list(x0)
        if len(x0) != len(bcs):
            raise ValueError(f"x0: expected None or {len(bcs)} entries, got {len(x0)}")
        if all(b is None for b in bcs):
            return [None] * len(bcs)
        results = self._solve_all(bcs, x0)
        if all(b is None or b.obstacle is None for b in bcs):
            return results
        return enforce_penetration(self._solve_all, bcs, results)

    def _solve_all(self, bcs, x0) -> list[SolveResult]:
        setups = [
            None if b is None else tissue_setup(m, mat, b, x)
            for m, mat, b, x in zip(self.meshes, self.materials, bcs, x0, strict=True)
        ]
        return self.engine.solve(setups)


def solve_batch(
    meshes: Sequence[TetMesh],
    materials: Material | Sequence[Material],
    bcs: Sequence[BoundaryConditions],
    x0: Sequence[np.ndarray | SolveResult | None] | None = None,
    device: str = "cpu",
    options: SolverOptions | None = None,
    **overrides,
) -> list[SolveResult]:
    """Solve many tissues in one call (builds a BatchSolver; keep one to reuse its arrays)."""
    return BatchSolver(meshes, materials, device, options, **overrides).solve(bcs, x0)
