"""The simulator behind the tissue environments: FEM tissue + kinematic PSM + depth camera.

`TissueSceneEnv` owns one tissue (mesh, attachments, material, static solver), one dVRK PSM
whose remote centre of motion sits at a port above the scene, the camera, and the ray-cast
scene (tissue, board, tool) that decides what the camera sees. A task subclass chooses the
tissue at reset and turns the state into observations, rewards and terminations; the pieces
of a step are methods here so that the vector env can batch the FEM solves of many tissues:

    snapshot = self._snapshot()          # to undo the step if the solve fails
    command = self._command(action)      # clip / sanitize
    motion = self._move_tool(command.delta)
    event = self._apply_jaw(command.close)
    request = self._solve_request()      # BoundaryConditions + warm start, or None
    ... solve (alone, or batched with other tissues) ...
    converged = self._accept(result, snapshot)
    visibility = self._observe()

Physics and conventions (SI units; world z up; the tissue's rest bounding box centred at the
origin; the board's top just below the tissue's lowest node):

- The tissue is at rest under its boundary conditions when nothing is grasped (zero
  displacement; with `gravity` > 0 the sag computed once at reset). There is no contact model:
  neither the tool nor the board pushes the tissue.
- Grasp: closing the jaw when the tool tip is within `grasp_distance` of the deformed surface
  grasps the free surface nodes within `jaw_radius` of the tip (deformed positions). They then
  follow the tip rigidly: their displacement is their position at grasp time plus the tip's
  motion since then, minus their rest position. Opening the jaw releases them.
- Each step with a grasp solves the static equilibrium warm-started from the last state. A solve
  that does not converge is undone: the tool, the jaw and the tissue stay where they were, and
  the step reports it (`solver_converged` False).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch

from dissect_env.envs.geometry import point_surface_distance
from dissect_env.sensing import Scene, board, instrument_mesh
from dissect_env.sim import (
    SOLVE_ERRORS,
    BoundaryConditions,
    Material,
    SolveResult,
    SolverOptions,
    StaticSolver,
)
from dissect_env.tissue import TetMesh
from robots import PSM, TOOL_TIP_LENGTH, Camera, base_pose_from_port
from robots.camera import CameraIntrinsics, D435_DEPTH_848x480

Vec3 = tuple[float, float, float]


def _env_solver_options() -> SolverOptions:
    # A 1e-3 relative residual is far below what the camera or the reward can tell apart, and a
    # cap of 60 Newton iterations bounds the time of a step that cannot converge. (A cap of 30
    # loses no converged solve with the direct solver, but with the CG that CUDA uses some
    # converge only after 30-56 iterations: 22 failures in 744 scripted-policy solves against 8.)
    # A grasped flap that buckles or folds under the tool crawls along a soft mode: up to 3
    # doublings of a crawling Newton's full step (see SolverOptions.max_expansions) turned the
    # 16 failed solves of 742 on the scripted policy's grasps into none. With the doublings a
    # crawl is better continued than restarted at half the load: at 1024 sub-envs the stall
    # rule (halve after 25 iterations without the residual halving) threw away load steps
    # that were within about 1e-5 J of their solution: of the 18 solves that failed with it,
    # 16 converged alone without it (27-50 iterations). So it never fires within the env's cap.
    return SolverOptions(rtol=1e-3, max_iterations=60, max_expansions=3, stall_iterations=60)


@dataclass(frozen=True)
class SceneConfig:
    """Robot, camera, grasp and solver settings shared by the tissue environments (SI units).

    Attributes:
        dt: control period (s); with the PSM's 50 mm/s tool speed limit it caps a step at 5 mm.
        max_step: largest tool-tip move per step (m).
        port: the PSM's remote centre of motion in the world (m).
        port_target: point the zero-joint shaft aims at.
        workspace_low, workspace_high: box the commanded tool tip is clipped to, relative to the
            origin; the lower z is raised to the board's top.
        jaw_radius: free surface nodes within this distance of the tip are grasped (the paper's
            grasps hold the nodes within 4-10 mm).
        grasp_distance: the jaw only grasps when the tip is this close to the deformed surface.
        jaw_open: jaw opening angle when open (rad); closed is 0.
        camera_distance, camera_elevation, camera_azimuth: the depth camera looks at the origin
            from this distance (m) and elevation above the horizontal (rad); its viewing
            direction in the xy plane is at `camera_azimuth` from +x (pi/2: it looks along +y).
        intrinsics: the camera's depth stream (a D435 at 848 x 480 by default).
        board_gap: the board's top lies this far below the tissue's lowest node (m).
        gravity: magnitude of gravity (m/s^2) along -z; 0 (default) because without a contact
            model the free part of the flap would sag through the anatomy beneath it.
        solver: Newton settings of the static solves.
        device: "cpu" or "cuda": where the FEM solve and the ray casting run (the arm's
            kinematics always runs on the CPU).
    """

    dt: float = 0.1
    max_step: float = 0.005
    port: Vec3 = (0.10, 0.0, 0.10)
    port_target: Vec3 = (0.0, 0.0, 0.0)
    workspace_low: Vec3 = (-0.07, -0.07, -0.02)
    workspace_high: Vec3 = (0.07, 0.07, 0.10)
    jaw_radius: float = 0.010
    grasp_distance: float = 0.003
    jaw_open: float = 0.8
    camera_distance: float = 0.45
    camera_elevation: float = math.radians(45.0)
    camera_azimuth: float = math.radians(90.0)
    intrinsics: CameraIntrinsics = D435_DEPTH_848x480
    board_gap: float = 5e-4
    gravity: float = 0.0
    solver: SolverOptions = field(default_factory=_env_solver_options)
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("dt", "max_step", "jaw_radius", "grasp_distance", "camera_distance"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        for name in ("board_gap", "gravity"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a number >= 0, got {v!r}")
        if not 0 < self.camera_elevation <= math.pi / 2:
            raise ValueError(
                f"camera_elevation: expected an angle in (0, pi/2] rad, got {self.camera_elevation}"
            )
        for name in ("port", "port_target", "workspace_low", "workspace_high"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
        if not (np.asarray(self.workspace_low) < np.asarray(self.workspace_high)).all():
            raise ValueError("workspace_low, workspace_high: expected low < high on every axis")
        if not isinstance(self.solver, SolverOptions):
            raise ValueError(f"solver: expected a SolverOptions, got {type(self.solver).__name__}")
        if self.device not in ("cpu", "cuda") and not str(self.device).startswith("cuda:"):
            raise ValueError(f"device: expected 'cpu' or 'cuda', got {self.device!r}")

    def replace(self, **changes):
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def make_camera(config: SceneConfig, intrinsics: CameraIntrinsics | None = None) -> Camera:
    """The scene camera of `config` (optionally with other intrinsics, e.g. for rendering)."""
    az, el, dist = config.camera_azimuth, config.camera_elevation, config.camera_distance
    forward = np.array([math.cos(az), math.sin(az), 0.0])
    eye = -dist * math.cos(el) * forward + np.array([0.0, 0.0, dist * math.sin(el)])
    # Looking straight down, world "up" is parallel to the view; use the forward direction.
    up = (0.0, 0.0, 1.0) if el < math.pi / 2 - 1e-6 else tuple(forward)
    return Camera.look_at(eye, (0.0, 0.0, 0.0), up, intrinsics or config.intrinsics)


@dataclass(frozen=True)
class Command:
    """A sanitized action: the tip move (m), the jaw command, and what had to be fixed."""

    delta: np.ndarray
    close: bool
    clipped: bool
    invalid: bool


@dataclass(frozen=True)
class Motion:
    """Outcome of one tool move."""

    target: np.ndarray
    reached: np.ndarray
    reach_error: float
    workspace_excess: float
    ik_success: bool


@dataclass
class _Snapshot:
    q: np.ndarray
    tip: np.ndarray
    jaw_closed: bool
    grasped: np.ndarray
    anchor: np.ndarray
    tip_at_grasp: np.ndarray


class _ToolShape:
    """The instrument mesh of `sensing.instrument_mesh` (shaft cylinder, two jaw capsules),
    rebuilt each step by moving template vertices instead of meshing again: a part's template
    lies along +z from 0 to 1, and its vertices beyond an end keep their offset from it (the
    capsules' caps), so the cross-sections keep their radius whatever the part's length."""

    def __init__(self) -> None:
        from dissect_env.sensing import JAW_RADIUS, SHAFT_RADIUS, capsule, cylinder

        origin, unit = (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)
        self.parts = [cylinder(origin, unit, SHAFT_RADIUS, 12)] + [
            capsule(origin, unit, JAW_RADIUS, 12, rings=2) for _ in range(2)
        ]
        offsets = np.cumsum([0] + [p.num_vertices for p in self.parts[:-1]])
        self.faces = np.concatenate([p.faces + o for p, o in zip(self.parts, offsets, strict=True)])
        self.local = [p.vertices.astype(np.float64) for p in self.parts]

    def vertices(self, rcm, wrist, jaws) -> np.ndarray:
        """(V, 3) float32 vertices of one tool (`vertices_batch` with one tool)."""
        pts = [np.asarray(p, dtype=np.float64)[None] for p in (rcm, wrist, *jaws)]
        return self.vertices_batch(*pts)[0]

    def vertices_batch(self, rcm, wrist, jaw0, jaw1) -> np.ndarray:
        """(B, V, 3) float32 vertices of B tools from their points, each (B, 3) float64."""
        out = []
        for local, (a, b) in zip(
            self.local, [(rcm, wrist), (wrist, jaw0), (wrist, jaw1)], strict=True
        ):
            axis = b - a
            length = np.maximum(np.sqrt((axis * axis).sum(axis=1)), 1e-9)
            w = axis / length[:, None]
            helper = np.where(
                (np.abs(w[:, 0]) < 0.9)[:, None], np.array([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]
            )
            e1 = np.cross(w, helper)
            e1 /= np.sqrt((e1 * e1).sum(axis=1))[:, None]
            e2 = np.cross(w, e1)
            z = local[None, :, 2]
            ln = length[:, None]
            z = np.where(z >= 1.0, z - 1.0 + ln, np.where(z <= 0.0, z, z * ln))
            out.append(
                a[:, None]
                + local[None, :, :1] * e1[:, None]
                + local[None, :, 1:2] * e2[:, None]
                + z[..., None] * w[:, None]
            )
        return np.concatenate(out, axis=1).astype(np.float32)

    def mesh(self, rcm, wrist, jaws):
        from dissect_env.sensing import TriangleMesh

        return TriangleMesh(self.vertices(rcm, wrist, jaws), self.faces)


def tool_points_batch(frames: np.ndarray, jaw_angles) -> tuple[np.ndarray, ...]:
    """`robots.tool_points` of B arms: (rcm, wrist, jaw0, jaw1), each (B, 3) float64, from
    link poses (B, 8, 4, 4) and jaw angles (B,); the same arithmetic, arm by arm."""
    f = np.asarray(frames, dtype=np.float64)
    half = [0.5 * float(a) for a in jaw_angles]
    cos = np.array([math.cos(h) for h in half])[:, None]
    sin = np.array([math.sin(h) for h in half])[:, None]
    yaw, along, across = f[:, 6, :3, 3], f[:, 7, :3, 2], f[:, 7, :3, 1]
    jaws = [yaw + TOOL_TIP_LENGTH * (cos * along + (s * sin) * across) for s in (1.0, -1.0)]
    return f[:, 0, :3, 3].copy(), f[:, 4, :3, 3].copy(), *jaws


_TOOL = _ToolShape()


class TissueSceneEnv(gym.Env):
    """Base class: one FEM tissue, one PSM, one depth camera; see the module docstring.

    Subclasses call `_set_tissue` and `_reset_robot` in `reset`, and the step pieces in `step`.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: SceneConfig, render_mode: str | None = None, psm: PSM | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.config = config
        self.render_mode = render_mode
        self.camera = make_camera(config)
        # One arm's kinematics is cheapest on the CPU whatever `device` is (the vector env
        # batches the arms of all its tissues into one call, and gives them one shared `psm`:
        # the model is read-only once built, and building it takes about 50 ms).
        base = base_pose_from_port(config.port, config.port_target)
        if psm is None:
            psm = PSM(base, device="cpu", dtype=torch.float64, backend="dh")
        elif not (isinstance(psm, PSM) and np.allclose(psm.base_pose, base, atol=1e-12)):
            raise ValueError("psm: expected a PSM whose base pose is the config's port")
        self.psm = psm
        self._q_lower, self._q_upper = self.psm.joint_limits
        self.mesh: TetMesh | None = None
        self.attached: np.ndarray | None = None
        self.material: Material | None = None
        self._solver: StaticSolver | None = None
        self._scene: Scene | None = None
        self._u_rest: np.ndarray | None = None
        self._visibility = None
        self._frames: np.ndarray | None = None  # link poses computed for `_frames_q`
        self._frames_q: np.ndarray | None = None

    # ------------------------------------------------------------------ tissue and robot
    def _set_tissue(
        self, mesh: TetMesh, attached: np.ndarray, material: Material, own_solver: bool = True
    ) -> None:
        """Load a tissue: build its solver (unless a vector env solves for it) and scene."""
        self.mesh = mesh
        self.attached = np.asarray(attached, dtype=bool)
        self._fixed = np.flatnonzero(self.attached).astype(np.int32)
        self.material = material
        cfg = self.config
        self._gravity = None if cfg.gravity == 0 else np.array([0.0, 0.0, -cfg.gravity])
        self._solver = (
            StaticSolver(mesh, material, device=cfg.device, options=cfg.solver)
            if own_solver
            else None
        )
        self._board_top = float(mesh.nodes[:, 2].min()) - cfg.board_gap
        self._u_rest = np.zeros((mesh.num_nodes, 3), dtype=np.float32)
        if self._gravity is not None:
            solver = self._solver or StaticSolver(mesh, material, cfg.device, cfg.solver)
            res = solver.solve(self._rest_bcs())
            if res.converged:  # otherwise the flap starts undeformed
                self._u_rest = np.asarray(res.displacement, dtype=np.float32)
        self.u = self._u_rest.copy()
        self._scene = Scene(cfg.device)
        self._scene.set("tissue", mesh)
        self._scene.set("board", board(top=self._board_top))
        self.grasped = np.zeros(0, dtype=np.int32)
        self._anchor = np.zeros((0, 3))
        self._tip_at_grasp = np.zeros(3)

    def _rest_bcs(self) -> BoundaryConditions:
        return BoundaryConditions(fixed_nodes=self._fixed, gravity=self._gravity)

    def _reset_robot(self, tip: np.ndarray) -> None:
        """Put the tool tip at `tip` (IK from the closed-form guess) with the jaw open."""
        res = self.psm.inverse_kinematics(np.asarray(tip, dtype=np.float64)[None])
        self.q = np.asarray(res.q[0], dtype=np.float64)
        self.tip = self._fk(self.q)
        self.jaw_closed = False

    def _fk(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(self.psm.forward_kinematics(q[None])[0, :3, 3], dtype=np.float64)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) float32 deformed node positions."""
        return self.mesh.nodes + self.u

    @property
    def displacement(self) -> np.ndarray:
        """(N, 3) float32 copy of the current displacement."""
        return self.u.copy()

    @property
    def jaw_angle(self) -> float:
        return 0.0 if self.jaw_closed else self.config.jaw_open

    @property
    def is_grasping(self) -> bool:
        return self.grasped.size > 0

    @property
    def visibility(self):
        """The last `dissect_env.sensing.Visibility` of the tissue (None before reset)."""
        return self._visibility

    # ------------------------------------------------------------------ step pieces
    def _snapshot(self) -> _Snapshot:
        return _Snapshot(
            self.q.copy(),
            self.tip.copy(),
            self.jaw_closed,
            self.grasped.copy(),
            self._anchor.copy(),
            self._tip_at_grasp.copy(),
        )

    def _restore(self, s: _Snapshot) -> None:
        self.q, self.tip, self.jaw_closed = s.q, s.tip, s.jaw_closed
        self.grasped, self._anchor, self._tip_at_grasp = s.grasped, s.anchor, s.tip_at_grasp

    def _command(self, action) -> Command:
        """Turn an action [vx, vy, vz, jaw] in [-1, 1] into a tip move and a jaw command.

        NaN or infinite entries are replaced (no motion along that axis; the jaw keeps its
        state) and out-of-range ones clipped; both are reported. The move is at most
        `max_step` long (the Cartesian speed limit).
        """
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise ValueError(f"action: expected shape (4,), got {a.shape}")
        bad = ~np.isfinite(a)
        clipped = bool(np.any(np.abs(np.where(bad, 0.0, a)) > 1.0))
        jaw = self.jaw_closed if bad[3] else bool(a[3] > 0.0)
        a = np.clip(np.where(bad, 0.0, a), -1.0, 1.0)
        delta = a[:3] * self.config.max_step
        norm = float(np.linalg.norm(delta))
        if norm > self.config.max_step:
            delta *= self.config.max_step / norm
        return Command(delta, jaw, clipped, bool(bad.any()))

    def _workspace(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.asarray(self.config.workspace_low, dtype=np.float64).copy()
        hi = np.asarray(self.config.workspace_high, dtype=np.float64)
        lo[2] = max(lo[2], self._board_top)
        return lo, hi

    def _tool_target(self, delta: np.ndarray) -> tuple[np.ndarray, float]:
        """The commanded tip (tip + delta clipped to the workspace) and how far it was clipped."""
        lo, hi = self._workspace()
        wanted = self.tip + delta
        target = np.clip(wanted, lo, hi)
        return target, float(np.linalg.norm(wanted - target))

    def _set_joints(
        self, q: np.ndarray, target: np.ndarray, excess: float, ik_ok: bool, frames=None
    ) -> Motion:
        """Move the arm to joints `q` (within limits) and report how far the tip is from
        `target`. `frames`, the (8, 4, 4) link poses at `q` (computed here if None), give the
        tip and are kept for the camera step."""
        self.q = np.asarray(q, dtype=np.float64)
        if frames is None:
            frames = np.asarray(self.psm.link_poses(self.q[None])[0], dtype=np.float64)
        self._frames, self._frames_q = frames, self.q.copy()
        self.tip = frames[7, :3, 3].copy()
        err = float(np.linalg.norm(self.tip - target))
        return Motion(target, self.tip.copy(), err, excess, bool(ik_ok))

    def _move_tool(self, delta: np.ndarray) -> Motion:
        """IK toward tip + delta (clipped to the workspace), within joint limits and speeds."""
        target, excess = self._tool_target(delta)
        ik = self.psm.inverse_kinematics(target[None], q0=self.q[None], restarts=0)
        q_next = self.psm.limit_joint_step(self.q[None], ik.q, self.config.dt)[0]
        return self._set_joints(q_next, target, excess, bool(ik.success[0]))

    def surface_distance(self, point: np.ndarray | None = None) -> float:
        """Distance (m) from `point` (the tool tip by default) to the deformed tissue surface."""
        p = self.tip if point is None else np.asarray(point, dtype=np.float64)
        return point_surface_distance(self.mesh, self.positions, p)

    def _apply_jaw(self, close: bool) -> str:
        """Open or close the jaw; returns "grasped", "missed", "released" or ""."""
        if close and not self.jaw_closed:
            self.jaw_closed = True
            if self.surface_distance() > self.config.grasp_distance:
                return "missed"
            x = self.positions.astype(np.float64)
            surf = self.mesh.surface_nodes
            near = surf[np.linalg.norm(x[surf] - self.tip, axis=1) <= self.config.jaw_radius]
            near = near[~self.attached[near]]
            if near.size == 0:
                return "missed"
            self.grasped = np.sort(near).astype(np.int32)
            self._anchor = x[self.grasped].copy()
            self._tip_at_grasp = self.tip.copy()
            return "grasped"
        if not close and self.jaw_closed:
            self.jaw_closed = False
            released = self.is_grasping
            self.grasped = np.zeros(0, dtype=np.int32)
            self._anchor = np.zeros((0, 3))
            if released:
                self.u = self._u_rest.copy()  # the free tissue returns to rest
                return "released"
        return ""

    def _grasp_bcs(self) -> BoundaryConditions:
        target = self._anchor + (self.tip - self._tip_at_grasp)
        disp = target - self.mesh.nodes[self.grasped].astype(np.float64)
        return BoundaryConditions(
            fixed_nodes=self._fixed,
            prescribed_nodes=self.grasped,
            prescribed_displacement=disp,
            gravity=self._gravity,
        )

    def _solve_request(self) -> tuple[BoundaryConditions, np.ndarray] | None:
        """The static problem of this step (boundary conditions, warm start), None if none."""
        if not self.is_grasping:
            return None
        return self._grasp_bcs(), self.u

    def _solve(self, request) -> SolveResult | None:
        """Solve `request` with this env's own solver; None means the solve raised."""
        bcs, x0 = request
        try:
            return self._solver.solve(bcs, x0=x0)
        except SOLVE_ERRORS:
            return None

    def _accept(self, result: SolveResult | None, snapshot: _Snapshot) -> bool:
        """Take a converged, finite solution; otherwise undo the step's robot and grasp."""
        ok = (
            result is not None and result.converged and bool(np.isfinite(result.displacement).all())
        )
        if ok:
            self.u = np.asarray(result.displacement, dtype=np.float32).copy()
        else:
            self._restore(snapshot)
        return ok

    # ------------------------------------------------------------------ camera
    def _current_frames(self) -> np.ndarray | None:
        """The kept (8, 4, 4) link poses if they belong to the current joints, else None."""
        if self._frames is None or self._frames_q is None:
            return None
        return self._frames if np.array_equal(self._frames_q, self.q) else None

    def _link_frames(self) -> np.ndarray:
        """(8, 4, 4) link poses at the current joints (the kept ones when still valid)."""
        frames = self._current_frames()
        if frames is None:
            frames = np.asarray(self.psm.link_poses(self.q[None])[0], dtype=np.float64)
        return frames

    def _tool_points(self, frames: np.ndarray | None = None) -> list[np.ndarray]:
        """RCM, wrist and the two jaw tips (world, m) at the current joints."""
        pts = tool_points_batch(self._link_frames()[None], [self.jaw_angle])
        return [p[0] for p in pts]

    def _tool_mesh(self):
        """The instrument's triangle mesh (shaft and jaws) at the current joints."""
        rcm, wrist, *jaws = self._tool_points()
        return instrument_mesh(rcm, wrist, jaws)

    def _update_scene(self, positions: np.ndarray, tool_vertices: np.ndarray) -> None:
        """Move the ray-cast tissue to `positions` and the tool to `tool_vertices` (refits)."""
        self._scene.update("tissue", positions)
        if "tool" in self._scene:
            self._scene.update("tool", tool_vertices)
        else:
            from dissect_env.sensing import TriangleMesh

            self._scene.set("tool", TriangleMesh(tool_vertices, _TOOL.faces))

    def _observe(self):
        """Update the ray-cast scene (deformed tissue, tool) and the tissue's visibility.

        The vector env does the same for all its sub-envs at once (one ray-cast launch).
        """
        pts = tool_points_batch(self._link_frames()[None], [self.jaw_angle])
        self._update_scene(self.positions, _TOOL.vertices_batch(*pts)[0])
        self._visibility = self._scene.visible_nodes(self.camera, "tissue")
        return self._visibility

    def _camera_image(self, noise: bool, seed: int):
        from dissect_env.sensing import D435_BASELINE, simulate_d435

        img = self._scene.render(self.camera, stereo_baseline=D435_BASELINE if noise else None)
        if not noise:
            return img.depth.astype(np.float32), img
        counts = simulate_d435(img, self.camera, np.random.default_rng(seed))
        return counts.astype(np.float32) * np.float32(self.camera.intrinsics.depth_unit), img

    def depth_image(self, noise: bool = False, seed: int = 0) -> np.ndarray:
        """(H, W) float32 depth (m, 0 = no data) of the scene camera; with `noise`, D435-like
        errors drawn from `seed` (a separate stream: the episode's randomness is untouched)."""
        return self._camera_image(noise, seed)[0]

    def point_cloud(self, noise: bool = False, seed: int = 0, tissue_only: bool = True):
        """(P, 3) float32 world points the camera sees (of the tissue only, by default)."""
        from dissect_env.sensing import depth_to_point_cloud

        depth, img = self._camera_image(noise, seed)
        mask = img.mask("tissue") if tissue_only else None
        return depth_to_point_cloud(self.camera, depth, mask=mask)
