"""A digital twin of the tissue: the env's simulator with estimated boundary conditions.

The twin has the env's mesh, material and solver settings but not its attachments: its fixed
nodes come from a boundary-condition source (the paper's Section VI-B use of BA-Net):

| source | fixed nodes |
|---|---|
| "banet" | surface nodes whose BA-Net probability is >= `threshold` |
| "banet_weighted" | one twin per probability level in `levels`; the prediction is their mean, so
  each node's displacement is weighted by how likely it is to be attached |
| "zero" | none (the flap follows the tool rigidly) |
| "all" | the whole lowest surface (`TetMesh.bottom_nodes`) |
| "prior" | the scene's prior (`agents.prior.camera_prior`: the far end from the camera) |
| "oracle" | the ground truth (privileged; the twin then matches the env to solver tolerance) |

`sync` copies the robot's grasp (grasped nodes, their anchor, the tip) from the env, `solve_tip`
predicts the deformation for a tool-tip position, and `estimate` swaps the boundary conditions
when a new view gives a new prediction. `save`/`restore` let a planner try a plan and go back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.prior import camera_prior
from dissect_env.envs.geometry import GreenStrain, dissection_line, exposure_groups
from dissect_env.sensing import Scene, board
from dissect_env.sim import SOLVE_ERRORS, BoundaryConditions, StaticSolver

SOURCES = ("banet", "banet_weighted", "zero", "all", "prior", "oracle")


@dataclass(frozen=True)
class TwinConfig:
    """How the twin gets its boundary conditions.

    Attributes:
        source: one of `SOURCES`.
        threshold: BA-Net probability at which a node counts as attached ("banet"), and the
            level whose set the planner treats as the estimate ("banet_weighted").
        levels: probability levels of the "banet_weighted" twins (each fixes p >= level).
        prior_share: the far share of the flap that the "prior" source fixes (`camera_prior`).
    """

    source: str = "banet"
    threshold: float = 0.5
    levels: tuple[float, ...] = (0.3, 0.5, 0.7)
    prior_share: float = 0.25

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        if not 0 < self.threshold < 1:
            raise ValueError(f"threshold: expected a value in (0, 1), got {self.threshold}")
        if not self.levels or not all(0 < v < 1 for v in self.levels):
            raise ValueError(f"levels: expected values in (0, 1), got {self.levels}")
        if not 0 < self.prior_share < 1:
            raise ValueError(f"prior_share: expected a value in (0, 1), got {self.prior_share}")


def fixed_sets(
    config: TwinConfig,
    mesh,
    probabilities: np.ndarray | None = None,
    attached: np.ndarray | None = None,
    camera_position: np.ndarray | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """The twin's fixed-node masks (one per simulated twin) and the estimate a planner uses
    (`camera_position`, world m, for the "prior" source)."""
    n = mesh.num_nodes
    surface = mesh.surface_mask()
    src = config.source
    if src in ("banet", "banet_weighted"):
        if probabilities is None:
            raise ValueError(f"probabilities: the {src!r} source needs BA-Net's (N,) probabilities")
        p = np.nan_to_num(np.asarray(probabilities, dtype=np.float64), nan=0.0)
        if p.shape != (n,):
            raise ValueError(f"probabilities: expected shape ({n},), got {p.shape}")
        estimate = (p >= config.threshold) & surface
        if src == "banet":
            return [estimate], estimate
        return [(p >= level) & surface for level in config.levels], estimate
    if src == "zero":
        empty = np.zeros(n, dtype=bool)
        return [empty], empty
    if src == "all":
        bottom = mesh.bottom_nodes()
        return [bottom], bottom
    if src == "prior":
        if camera_position is None:
            raise ValueError("camera_position: the 'prior' source needs the camera's position")
        prior = camera_prior(mesh, camera_position, config.prior_share) & surface
        return [prior], prior
    if attached is None:
        raise ValueError("attached: the 'oracle' source needs the ground-truth (N,) bool mask")
    att = np.asarray(attached, dtype=bool)
    if att.shape != (n,):
        raise ValueError(f"attached: expected shape ({n},), got {att.shape}")
    return [att.copy()], att.copy()


@dataclass(frozen=True)
class TwinState:
    """What `save` keeps: per-twin displacements and the grasp."""

    u: tuple[np.ndarray, ...]
    grasped: np.ndarray
    anchor: np.ndarray
    tip_at_grasp: np.ndarray
    tip: np.ndarray


class DigitalTwin:
    """The env's tissue simulated with estimated boundary conditions; see the module docstring.

    Args:
        mesh, material: the tissue (known pre-operatively, like the env's).
        config: the boundary-condition source.
        underside: (N,) bool contact surface of the flap (where a dissection line can be).
        probabilities, attached: BA-Net's per-node probabilities / the ground truth, as the
            source needs.
        solver_options: Newton settings (the env's, so that an oracle twin matches it).
        jaw_radius: nodes within it of the tip are grasped by a simulated grasp.
        exposure_radius: as the env's (a line node counts as exposed when a free underside node
            this close to it is seen).
        camera: the scene camera (for the predicted exposure); None disables it.
        device: "cpu" or "cuda".
    """

    def __init__(
        self,
        mesh,
        material,
        config: TwinConfig,
        underside: np.ndarray,
        probabilities: np.ndarray | None = None,
        attached: np.ndarray | None = None,
        solver_options=None,
        jaw_radius: float = 0.010,
        exposure_radius: float = 0.008,
        camera=None,
        board_gap: float = 5e-4,
        device: str = "cpu",
    ):
        if not isinstance(config, TwinConfig):
            raise ValueError(f"config: expected a TwinConfig, got {type(config).__name__}")
        under = np.asarray(underside, dtype=bool)
        if under.shape != (mesh.num_nodes,):
            raise ValueError(f"underside: expected shape ({mesh.num_nodes},), got {under.shape}")
        self.mesh = mesh
        self.material = material
        self.config = config
        self.underside = under
        self.jaw_radius = float(jaw_radius)
        self.exposure_radius = float(exposure_radius)
        self.camera = camera
        self.solver = StaticSolver(mesh, material, device=device, options=solver_options)
        self._scene = None
        if camera is not None:
            self._scene = Scene(device)
            self._scene.set("tissue", mesh)
            self._scene.set("board", board(top=float(mesh.nodes[:, 2].min()) - board_gap))
        self.grasped = np.zeros(0, dtype=np.int32)
        self._anchor = np.zeros((0, 3))
        self._tip_at_grasp = np.zeros(3)
        self.tip = np.zeros(3)
        self.last_converged = True
        self.estimate(probabilities, attached)

    @classmethod
    def from_env(cls, env, config: TwinConfig, probabilities=None, attached=None) -> DigitalTwin:
        """A twin of `env`'s current tissue (TissueRetraction), in step with its grasp."""
        base = env.unwrapped
        cfg = base.config
        if config.source == "oracle" and attached is None:
            attached = base.ground_truth.attached
        twin = cls(
            base.mesh,
            base.material,
            config,
            base.ground_truth.underside,
            probabilities=probabilities,
            attached=attached,
            solver_options=cfg.solver,
            jaw_radius=cfg.jaw_radius,
            exposure_radius=getattr(cfg, "exposure_radius", 0.008),
            camera=base.camera,
            board_gap=cfg.board_gap,
            device=cfg.device,
        )
        twin.sync(env)
        return twin

    # ------------------------------------------------------------------ estimate
    def estimate(self, probabilities=None, attached=None) -> None:
        """Set the boundary conditions from a (new) prediction; keeps the current grasp."""
        cam = None if self.camera is None else self.camera.position
        self.fixed, self.estimated = fixed_sets(
            self.config, self.mesh, probabilities, attached, camera_position=cam
        )
        n = self.mesh.num_nodes
        # Warm start the new twins from the current prediction (a re-estimate mid-grasp).
        start = np.mean(self.u, axis=0) if getattr(self, "u", None) else np.zeros((n, 3))
        self.u = [np.array(start, dtype=np.float64) for _ in self.fixed]
        est, under = self.estimated, self.underside
        self.line = dissection_line(self.mesh, est, under)
        self._groups = exposure_groups(self.mesh, self.line, under & ~est, self.exposure_radius)
        near = np.isin(self.mesh.tets, np.flatnonzero(est)).any(axis=1)
        self._strain = GreenStrain(self.mesh, self.mesh.tets[near]) if near.any() else None

    # ------------------------------------------------------------------ state
    @property
    def displacement(self) -> np.ndarray:
        """(N, 3) float32 predicted displacement (mean over the twins)."""
        return np.mean(self.u, axis=0).astype(np.float32)

    @property
    def positions(self) -> np.ndarray:
        return (self.mesh.nodes + self.displacement).astype(np.float32)

    @property
    def tip_at_grasp(self) -> np.ndarray:
        """(3,) where the tool tip was when the current grasp closed."""
        return self._tip_at_grasp.copy()

    @property
    def is_grasping(self) -> bool:
        return self.grasped.size > 0

    def save(self) -> TwinState:
        return TwinState(
            tuple(u.copy() for u in self.u),
            self.grasped.copy(),
            self._anchor.copy(),
            self._tip_at_grasp.copy(),
            self.tip.copy(),
        )

    def restore(self, state: TwinState) -> None:
        self.u = [u.copy() for u in state.u]
        self.grasped, self._anchor = state.grasped.copy(), state.anchor.copy()
        self._tip_at_grasp, self.tip = state.tip_at_grasp.copy(), state.tip.copy()

    def sync(self, env) -> None:
        """Take the env's robot and grasp: the same grasped nodes, anchor and tool tip."""
        base = env.unwrapped
        self.tip = np.asarray(base.tip, dtype=np.float64).copy()
        if base.is_grasping:
            changed = not np.array_equal(self.grasped, base.grasped)
            self.grasped = np.asarray(base.grasped, dtype=np.int32).copy()
            self._anchor = np.asarray(base._anchor, dtype=np.float64).copy()
            self._tip_at_grasp = np.asarray(base._tip_at_grasp, dtype=np.float64).copy()
            if changed:  # a new grasp starts from the env's state (its anchor is the real one)
                self.u = [np.asarray(base.u, np.float64).copy() for _ in self.u]
        else:
            self.release()

    def release(self) -> None:
        """Open the jaw: the free tissue returns to rest."""
        self.grasped = np.zeros(0, dtype=np.int32)
        self._anchor = np.zeros((0, 3))
        self.u = [np.zeros_like(u) for u in self.u]

    def grasp(self, tip: np.ndarray) -> bool:
        """Close the jaw at `tip` (simulated): grasps the free surface nodes within the jaw."""
        tip = np.asarray(tip, dtype=np.float64)
        x = self.positions.astype(np.float64)
        surf = self.mesh.surface_nodes
        near = surf[np.linalg.norm(x[surf] - tip, axis=1) <= self.jaw_radius]
        near = near[~self.estimated[near]]
        self.tip = tip.copy()
        if near.size == 0:
            return False
        self.grasped = np.sort(near).astype(np.int32)
        self._anchor = x[self.grasped].copy()
        self._tip_at_grasp = tip.copy()
        return True

    def solve_tip(self, tip: np.ndarray) -> bool:
        """Move the tip to `tip` and solve each twin, warm-started; False if one failed (its
        state is then kept)."""
        self.tip = np.asarray(tip, dtype=np.float64).copy()
        if not self.is_grasping:
            self.release()
            self.last_converged = True
            return True
        target = self._anchor + (self.tip - self._tip_at_grasp)
        disp = target - self.mesh.nodes[self.grasped].astype(np.float64)
        ok = True
        for k, fixed in enumerate(self.fixed):
            free = fixed.copy()
            free[self.grasped] = False  # a grasped node is prescribed, not fixed
            bcs = BoundaryConditions(
                fixed_nodes=np.flatnonzero(free).astype(np.int32),
                prescribed_nodes=self.grasped,
                prescribed_displacement=disp,
            )
            try:
                res = self.solver.solve(bcs, x0=self.u[k])
            except SOLVE_ERRORS:
                res = None
            if res is not None and res.converged and np.isfinite(res.displacement).all():
                self.u[k] = np.asarray(res.displacement, dtype=np.float64).copy()
            else:
                ok = False
        self.last_converged = ok
        return ok

    # ------------------------------------------------------------------ predictions
    def exposure(self) -> float:
        """Predicted fraction of the estimated dissection line the camera would see."""
        if self._scene is None or self._groups.count == 0:
            return 0.0
        self._scene.update("tissue", self.positions)
        vis = self._scene.visible_nodes(self.camera, "tissue").visible
        return float(self._groups.any(vis).mean())

    def max_strain(self) -> float:
        """Predicted largest principal Green strain near the estimated attachments."""
        if self._strain is None:
            return 0.0
        return float(self._strain.max(self.positions))


def twin_error_mm(twin: DigitalTwin, env) -> float:
    """AVE (mm): mean distance between the twin's and the env's displacement over the nodes the
    camera sees (0 when it sees none)."""
    base = env.unwrapped
    visible = base.visibility.visible
    if not visible.any():
        return 0.0
    diff = twin.displacement[visible].astype(np.float64) - base.u[visible]
    return float(1e3 * np.linalg.norm(diff, axis=1).mean())
