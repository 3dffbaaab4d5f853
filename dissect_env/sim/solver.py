"""Static equilibrium of one tissue: `StaticSolver(mesh, material).solve(bcs)` -> `SolveResult`.

The solver keeps its Warp arrays between solves (so repeated solves on one tissue pay no setup),
and exposes the pieces a gradient-based method needs at a given state: energy, internal forces,
residual and tangent stiffness (a later adjoint solve uses `tangent` and `residual`).

With an obstacle (`BoundaryConditions.obstacle`, penalty contact, see `dissect_env.sim.contact`)
a converged solve whose deepest node lies more than `Obstacle.tolerance` below the obstacle is
solved again from its result with the penalty `_STIFFEN` times stiffer, up to `_STIFFEN_TRIES`
times; if the penetration still exceeds the tolerance the result says it did not converge.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from dissect_env.sim.assembly import mesh_topology
from dissect_env.sim.boundary import BoundaryConditions
from dissect_env.sim.material import Material
from dissect_env.sim.newton import Engine, SolverOptions, TissueSetup
from dissect_env.sim.result import SolveResult
from dissect_env.tissue.mesh import TetMesh

# Penalty stiffening when a converged solve leaves a node deeper than the tolerance.
_STIFFEN = 10.0
_STIFFEN_TRIES = 3


def make_options(options: SolverOptions | None, overrides: dict) -> SolverOptions:
    opt = options or SolverOptions()
    if overrides:
        names = {f.name for f in dataclasses.fields(SolverOptions)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(
                f"options: unknown solver option(s) {unknown}; expected some of {sorted(names)}"
            )
        opt = dataclasses.replace(opt, **overrides)
    return opt


def check_device(device: str) -> str:
    if not isinstance(device, str) or not (device == "cpu" or device.startswith("cuda")):
        raise ValueError(f"device: expected 'cpu' or 'cuda[:k]', got {device!r}")
    if device.startswith("cuda"):
        import warp as wp

        if not wp.is_cuda_available():
            raise ValueError(f"device: {device!r} requested but Warp finds no CUDA device")
    return device


def nodal_weights(mesh: TetMesh, density: float, gravity: np.ndarray) -> np.ndarray:
    """(N, 3) nodal weights in N of a linear tet mesh: each node carries a quarter of each tet."""
    per = (density * mesh.volumes() / 4.0)[:, None] * np.asarray(gravity, np.float64)[None, :]
    w = np.zeros((mesh.num_nodes, 3))
    for a in range(4):
        np.add.at(w, mesh.tets[:, a], per)
    return w


def tissue_setup(
    mesh: TetMesh, material: Material, bcs: BoundaryConditions, x0: np.ndarray | SolveResult | None
) -> TissueSetup:
    """Check `bcs` and `x0` against `mesh` and turn them into the engine's per-node arrays."""
    if not isinstance(bcs, BoundaryConditions):
        raise ValueError(f"bcs: expected a BoundaryConditions, got {type(bcs).__name__}")
    n = mesh.num_nodes
    bcs.validate_for(n)
    constrained = np.zeros(n, dtype=np.int32)
    constrained[bcs.fixed_nodes] = 1
    constrained[bcs.prescribed_nodes] = 1
    target = np.zeros((n, 3), dtype=np.float32)
    target[bcs.prescribed_nodes] = bcs.prescribed_displacement
    f_ext = np.zeros((n, 3), dtype=np.float64)
    if bcs.forces is not None:
        f_ext += bcs.forces
    if bcs.gravity is not None and material.density > 0:
        f_ext += nodal_weights(mesh, material.density, bcs.gravity)
    if isinstance(x0, SolveResult):
        x0 = x0.displacement
    if x0 is not None:
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (n, 3):
            raise ValueError(f"x0: expected shape ({n}, 3), got {x0.shape}")
        if not np.isfinite(x0).all():
            raise ValueError("x0: contains NaN or infinite values")
        x0 = x0.astype(np.float32)
    return TissueSetup(constrained, target, f_ext.astype(np.float32), x0, bcs.obstacle)


def _too_deep(b: BoundaryConditions | None, r: SolveResult | None) -> bool:
    """A converged tissue (not left out of the solve) sunk beyond its obstacle's tolerance."""
    return (
        b is not None
        and b.obstacle is not None
        and r.converged
        and r.penetration > b.obstacle.tolerance
    )


def enforce_penetration(solve, bcs: list[BoundaryConditions], results: list[SolveResult]):
    """Re-solve (warm) the converged tissues that sink deeper than their obstacle's tolerance
    with a stiffer penalty; `solve(bcs_list, x0_list)` solves the tissues whose boundary
    conditions are not None. Counts accumulate."""
    bcs, results = list(bcs), list(results)
    for _ in range(_STIFFEN_TRIES):
        deep = [_too_deep(b, r) for b, r in zip(bcs, results, strict=True)]
        if not any(deep):
            break
        bcs = [
            dataclasses.replace(
                b, obstacle=b.obstacle.with_stiffness(_STIFFEN * b.obstacle.stiffness)
            )
            if d
            else b
            for b, d in zip(bcs, deep, strict=True)
        ]
        again = solve([b if d else None for b, d in zip(bcs, deep, strict=True)], results)
        results = [
            dataclasses.replace(
                a,
                newton_iterations=r.newton_iterations + a.newton_iterations,
                linear_iterations=r.linear_iterations + a.linear_iterations,
                factorizations=r.factorizations + a.factorizations,
                energy_history=np.concatenate([r.energy_history, a.energy_history]),
                history_step=np.concatenate(
                    [r.history_step, a.history_step + r.history_step.max(initial=-1) + 1]
                ),
                load_steps=r.load_steps + a.load_steps,
            )
            if d
            else r
            for r, a, d in zip(results, again, deep, strict=True)
        ]
    out = []
    for b, r in zip(bcs, results, strict=True):
        if _too_deep(b, r):
            r = dataclasses.replace(
                r,
                converged=False,
                message=(
                    f"not converged: a node lies {r.penetration * 1e3:.3g} mm below the "
                    f"obstacle, beyond its tolerance {b.obstacle.tolerance * 1e3:.3g} mm, with "
                    f"the penalty stiffened {_STIFFEN_TRIES} times"
                ),
            )
        out.append(r)
    return out


class StaticSolver:
    """Static equilibrium of one tissue under changing boundary conditions.

    Args:
        mesh: the tissue.
        material: its constitutive model and constants.
        device: "cpu" or "cuda" (Warp device string).
        options: Newton settings; keyword arguments override single fields
            (e.g. ``StaticSolver(mesh, mat, rtol=1e-6)``).
    """

    def __init__(
        self,
        mesh: TetMesh,
        material: Material,
        device: str = "cpu",
        options: SolverOptions | None = None,
        **overrides,
    ):
        if not isinstance(mesh, TetMesh):
            raise ValueError(f"mesh: expected a TetMesh, got {type(mesh).__name__}")
        if not isinstance(material, Material):
            raise ValueError(f"material: expected a Material, got {type(material).__name__}")
        self.mesh, self.material = mesh, material
        self.device = check_device(device)
        self.options = make_options(options, overrides)
        self._engine: Engine | None = None

    @property
    def engine(self) -> Engine:
        if self._engine is None:
            m = self.material
            self._engine = Engine(
                mesh_topology(self.mesh),
                np.array([m.code]),
                np.array([m.mu]),
                np.array([m.lam]),
                self.device,
                self.options,
            )
        return self._engine

    def solve(
        self, bcs: BoundaryConditions, x0: np.ndarray | SolveResult | None = None
    ) -> SolveResult:
        """Equilibrium displacement under `bcs`, starting from `x0` (zero when None)."""
        result = self._solve_one(bcs, x0)
        if bcs.obstacle is None:
            return result
        return enforce_penetration(lambda b, x: [self._solve_one(b[0], x[0])], [bcs], [result])[0]

    def _solve_one(self, bcs, x0) -> SolveResult:
        setup = tissue_setup(self.mesh, self.material, bcs, x0)
        return self.engine.solve([setup])[0]

    # ------------------------------------------------------------- state functions
    def _state(self, displacement: np.ndarray, project: bool, tangent: bool, obstacle=None):
        u = np.asarray(displacement, dtype=np.float64)
        if u.shape != (self.mesh.num_nodes, 3) or not np.isfinite(u).all():
            raise ValueError(
                f"displacement: expected a finite ({self.mesh.num_nodes}, 3) array, "
                f"got shape {u.shape}"
            )
        eng = self.engine
        eng._set(eng.u, u.astype(np.float32))
        eng._set(eng.f_ext, np.zeros((eng.N, 3)))
        eng._set(eng.constrained, np.zeros(eng.N))
        eng.set_obstacles([obstacle])
        eng._evaluate(np.ones(1, dtype=bool), np.array([project]), np.array([tangent]))
        return eng

    def energy(self, displacement: np.ndarray, bcs: BoundaryConditions | None = None) -> float:
        """Total potential energy (J): strain energy minus the work of forces and weight, plus
        the obstacle's penalty energy (on every node); +inf where a tet is outside the
        material's domain (det F <= 1e-6 under neohookean_log)."""
        eng = self._state(displacement, False, False, None if bcs is None else bcs.obstacle)
        w = float(eng.energy.numpy().astype(np.float64).sum())
        if eng.contact_on:
            w += float(eng.contact_energy.numpy().astype(np.float64).sum())
        if bcs is not None:
            setup = tissue_setup(self.mesh, self.material, bcs, None)
            w -= float((setup.f_ext.astype(np.float64) * np.asarray(displacement)).sum())
        return w

    def internal_forces(self, displacement: np.ndarray) -> np.ndarray:
        """(N, 3) float32 gradient of the strain energy with respect to the displacement (tets
        outside the material's domain, see `energy`, contribute none)."""
        return self._state(displacement, False, False).f_int.numpy().copy()

    def contact_forces(self, displacement: np.ndarray, bcs: BoundaryConditions) -> np.ndarray:
        """(N, 3) float32 force of `bcs.obstacle` on every node at `displacement` (zeros
        without an obstacle): minus the gradient of the penalty energy."""
        if not isinstance(bcs, BoundaryConditions):
            raise ValueError(f"bcs: expected a BoundaryConditions, got {type(bcs).__name__}")
        eng = self._state(displacement, False, False, bcs.obstacle)
        if not eng.contact_on:
            return np.zeros((self.mesh.num_nodes, 3), dtype=np.float32)
        return eng.contact_force.numpy().copy()

    def residual(self, displacement: np.ndarray, bcs: BoundaryConditions) -> np.ndarray:
        """(N, 3) float32 out-of-balance force f_int - f_ext - f_contact, zero on constrained
        nodes."""
        setup = tissue_setup(self.mesh, self.material, bcs, None)
        r = self.internal_forces(displacement) - setup.f_ext
        if bcs.obstacle is not None:
            r = r - self.contact_forces(displacement, bcs)
        r[setup.constrained != 0] = 0.0
        return r

    def tangent(self, displacement: np.ndarray, project: bool = False) -> sp.csr_matrix:
        """(3N, 3N) float64 tangent stiffness d f_int / d u, without boundary conditions;
        `project=True` gives the per-element PSD-projected matrix the Newton solver uses (the
        obstacle's penalty Hessian is not included)."""
        eng = self._state(displacement, project, True)
        topo = eng.topo
        kb = eng.kblocks.numpy().reshape(topo.num_tets, 4, 4, 3, 3).astype(np.float64)
        tets = topo.tets.astype(np.int64)
        dof = (3 * tets[:, :, None] + np.arange(3)).reshape(-1, 12)
        rows = np.repeat(dof, 12, axis=1).ravel()
        cols = np.tile(dof, (1, 12)).ravel()
        data = kb.transpose(0, 1, 3, 2, 4).reshape(-1)
        n = 3 * self.mesh.num_nodes
        return sp.coo_matrix((data, (rows, cols)), shape=(n, n)).tocsr()
