"""One batched FEM solve per step over the tissues of many sub-envs, one slot each.

`SlotSolver` keeps a `BatchSolver` over the current tissue of every slot (sub-env) and solves
the step's problems together; the slots without a problem are left out of the solve (no work
for them, see `BatchSolver.solve`). The batched
solver is rebuilt (a few ms per tissue) only when a slot that must solve holds a tissue it was
not built with: a sub-env reset onto a new tissue needs no solve until its tool grasps, so the
rebuilds of all the sub-envs reset meanwhile happen at once. With ``resample_tissue=False``
(every sub-env keeps its tissue) the solver is built once.

The vector env runs one in its process; the sharded env with ``central_solve=True`` runs one
in the parent for the sub-envs of all its shards (`dissect_env.envs.sharded`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dissect_env.sim import (
    SOLVE_ERRORS,
    BatchSolver,
    BoundaryConditions,
    Material,
    SolveResult,
    SolverOptions,
)
from dissect_env.tissue import TetMesh


@dataclass(frozen=True, eq=False)
class SlotTissue:
    """A slot's tissue: its mesh and material."""

    mesh: TetMesh
    material: Material


class SlotSolver:
    """The batched static solves of `num_slots` sub-envs; see the module docstring.

    Args:
        num_slots: number of slots (>= 1).
        device: "cpu" or "cuda", where the batched solver runs.
        options: its Newton settings.
    """

    def __init__(self, num_slots: int, device: str, options: SolverOptions):
        if isinstance(num_slots, bool) or not isinstance(num_slots, int) or num_slots < 1:
            raise ValueError(f"num_slots: expected an int >= 1, got {num_slots!r}")
        self.num_slots = num_slots
        self.device = device
        self.options = options
        self.tissues: list[SlotTissue | None] = [None] * num_slots
        self._built: list[SlotTissue | None] = [None] * num_slots
        self._solver: BatchSolver | None = None
        self.solve_seconds = 0.0
        self.build_seconds = 0.0
        self.builds = 0

    def holds(self, i: int, mesh: TetMesh, material: Material) -> bool:
        """Whether slot `i`'s current tissue is `mesh` with `material` (the same objects)."""
        t = self.tissues[i]
        return t is not None and t.mesh is mesh and t.material is material

    def set_tissue(self, i: int, tissue: SlotTissue) -> None:
        """Give slot `i` a new tissue (the solver takes it at its next rebuild)."""
        self.tissues[i] = tissue

    def knows(self, i: int) -> bool:
        """Whether the batched solver was built with slot `i`'s current tissue."""
        return self._solver is not None and self._built[i] is self.tissues[i]

    def meshes_in_use(self) -> set[int]:
        """The ids of the meshes the slots or the built solver hold."""
        return {id(t.mesh) for t in (*self.tissues, *self._built) if t is not None}

    def prepare(self) -> bool:
        """Build the batched solver now for the slots' current tissues, unless it holds them
        all already (e.g. before timing steps); True if it built."""
        if self._solver is not None and all(self.knows(i) for i in range(self.num_slots)):
            return False
        self._rebuild()
        return True

    def _rebuild(self) -> BatchSolver:
        missing = [i for i, t in enumerate(self.tissues) if t is None]
        if missing:
            raise ValueError(f"slots {missing[:8]}: no tissue set (reset every sub-env first)")
        start = time.perf_counter()
        tissues = list(self.tissues)
        solver = BatchSolver(
            [t.mesh for t in tissues],
            [t.material for t in tissues],
            device=self.device,
            options=self.options,
        )
        solver.engine  # noqa: B018 (build the device arrays now, to time them)
        self._solver, self._built = solver, tissues
        self.build_seconds += time.perf_counter() - start
        self.builds += 1
        return solver

    def solve(
        self, problems: list[tuple[BoundaryConditions, np.ndarray] | None]
    ) -> list[SolveResult | None]:
        """One result per slot: a `SolveResult` where `problems` has (boundary conditions,
        warm start), None for the slots without a problem and for all when the batched build
        or solve raised (the steps then report a solver failure)."""
        if len(problems) != self.num_slots:
            raise ValueError(f"problems: expected {self.num_slots} entries, got {len(problems)}")
        solving = [i for i, p in enumerate(problems) if p is not None]
        if not solving:
            return [None] * self.num_slots
        solver = self._solver
        try:
            if solver is None or not all(self.knows(i) for i in solving):
                solver = self._rebuild()
        except SOLVE_ERRORS:
            return [None] * self.num_slots
        bcs = [None if p is None else p[0] for p in problems]
        x0 = [None if p is None else p[1] for p in problems]
        start = time.perf_counter()
        try:
            solved = solver.solve(bcs, x0)
        except SOLVE_ERRORS:
            solved = [None] * self.num_slots
        self.solve_seconds += time.perf_counter() - start
        return solved
