"""TissueRetraction-v0: grasp a tissue flap and retract it to expose its dissection line."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces

from dissect_env.envs import rewards
from dissect_env.envs.base import Command, Motion, SceneConfig, TissueSceneEnv, _Snapshot
from dissect_env.envs.geometry import GreenStrain, exposure_groups, farthest_point_sampling
from dissect_env.envs.layout import (
    Layout,
    make_layout,
    phantom_layout,
    random_layout,
    sample_attachments,
)
from dissect_env.envs.rewards import RewardWeights
from dissect_env.sim import Material, SolveResult
from dissect_env.tissue import PHANTOMS, TissueConfig

Range = tuple[float, float]
TISSUES = ("random", "phantom")

_REST_BOUND = 0.15  # m: a tissue fits the 300 mm BA-Net grid, centred at the origin
_DISP_BOUND = 0.30  # m: no node moves farther than the workspace allows
_LAYOUT_ATTEMPTS = 8


def _env_tissue() -> TissueConfig:
    # Smaller and thinner than the paper's range (45-105 mm, 6-20 mm): 35-80 mm across, 6-10 mm
    # thick, about 1-3k tets, so that a step stays cheap and the flap can be peeled by one grasp.
    return TissueConfig(radius=(0.022, 0.030), thickness=(0.006, 0.010))


@dataclass(frozen=True)
class TissueRetractionConfig(SceneConfig):
    """Settings of TissueRetraction-v0 (SI units; see `SceneConfig` for robot, camera, solver).

    Attributes:
        tissue: "random" (a random flap, paper III-A) or "phantom" (the paper's RAB phantoms).
        tissue_config: ranges of the random flaps.
        phantoms: phantom names drawn from when `tissue` is "phantom".
        attached_fraction: share of the surface nodes grown as the attachment region (Eq. 1),
            before it is restricted to the underside.
        layout_jitter: random turn (rad) of the attachment centre about the camera's far side.
        young, poisson: ranges of the material (the paper's 3-30 kPa, 0.40-0.45).
        material_model: "neohookean_log" by default (Neo-Hookean with a log volume barrier):
            the paper's StVK softens and collapses under the compression a fold puts on the
            inside of the bend, and the stable Neo-Hookean without the barrier lets hinge tets
            collapse onto the solver's det F guard, where the solve then fails.
        num_points: K, surface points tracked in the observation (farthest-point sampled).
        exposure_radius: a dissection-line node counts as exposed when the camera sees it or a
            free underside node within this rest distance of it (the opening at the line).
        exposure_threshold: success when the exposure reaches it without damage.
        strain_threshold: max principal Green strain near the attachments above which the damage
            cost grows.
        damage_strain: strain near the attachments that tears the tissue (terminal).
        joint_margin: share of a joint's range, from a limit, where the joint-limit cost starts.
        tool_start: mean start of the tool tip relative to the tissue's top centre (m).
        tool_start_noise: half-width of the uniform noise on it (m).
        max_episode_steps: truncation.
        reward_weights: weight of each reward term.
    """

    tissue: str = "random"
    tissue_config: TissueConfig = field(default_factory=_env_tissue)
    phantoms: tuple[str, ...] = tuple(PHANTOMS)
    attached_fraction: Range = (0.05, 0.20)
    layout_jitter: float = 0.5
    young: Range = (3e3, 30e3)
    poisson: Range = (0.40, 0.45)
    material_model: str = "neohookean_log"
    num_points: int = 64
    exposure_radius: float = 0.008
    exposure_threshold: float = 0.5
    strain_threshold: float = 1.0
    damage_strain: float = 2.0
    joint_margin: float = 0.02
    tool_start: tuple[float, float, float] = (0.0, -0.01, 0.025)
    tool_start_noise: float = 0.01
    max_episode_steps: int = 100
    reward_weights: RewardWeights = field(default_factory=RewardWeights)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.tissue not in TISSUES:
            raise ValueError(f"tissue: expected one of {TISSUES}, got {self.tissue!r}")
        if not isinstance(self.tissue_config, TissueConfig):
            raise ValueError("tissue_config: expected a dissect_env.tissue.TissueConfig")
        bad = [p for p in self.phantoms if p not in PHANTOMS]
        if not self.phantoms or bad:
            raise ValueError(
                f"phantoms: expected names from {sorted(PHANTOMS)}, got {self.phantoms}"
            )
        lo, hi = self.attached_fraction
        if not 0 < lo <= hi < 1:
            raise ValueError(f"attached_fraction: expected 0 < lo <= hi < 1, got {(lo, hi)}")
        for name in ("young", "poisson"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and 0 < lo <= hi):
                raise ValueError(f"{name}: expected a positive range, got {(lo, hi)}")
        if self.poisson[1] >= 0.5:
            raise ValueError(f"poisson: expected values below 0.5, got {self.poisson}")
        if not (isinstance(self.num_points, int) and self.num_points >= 1):
            raise ValueError(f"num_points: expected an int >= 1, got {self.num_points!r}")
        if not 0 < self.exposure_threshold <= 1:
            raise ValueError(
                f"exposure_threshold: expected a value in (0, 1], got {self.exposure_threshold}"
            )
        if not 0 <= self.strain_threshold < self.damage_strain:
            raise ValueError("strain_threshold, damage_strain: expected 0 <= threshold < damage")
        if not (isinstance(self.max_episode_steps, int) and self.max_episode_steps >= 1):
            raise ValueError(
                f"max_episode_steps: expected an int >= 1, got {self.max_episode_steps}"
            )
        if not isinstance(self.reward_weights, RewardWeights):
            raise ValueError("reward_weights: expected a RewardWeights")


def default_config() -> TissueRetractionConfig:
    """The settings of TissueRetraction-v0 (a fresh instance; change it with `.replace`)."""
    return TissueRetractionConfig()


def make_config(
    config: TissueRetractionConfig | None = None, **overrides
) -> TissueRetractionConfig:
    """`config` (default `default_config()`) with keyword overrides of its fields (checked)."""
    config = default_config() if config is None else config
    if not isinstance(config, TissueRetractionConfig):
        raise ValueError(f"config: expected a TissueRetractionConfig, got {type(config).__name__}")
    if overrides:
        names = {f.name for f in dataclasses.fields(TissueRetractionConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"overrides: unknown config fields {unknown}")
        config = dataclasses.replace(config, **overrides)
    return config


@dataclass
class _Pending:
    """A step between its robot/grasp update and its FEM solve (see TissueSceneEnv)."""

    snapshot: _Snapshot
    command: Command
    motion: Motion
    event: str
    request: tuple | None


class TissueRetractionEnv(TissueSceneEnv):
    """Retract a tissue flap with a dVRK PSM until the camera sees its dissection line.

    ## Description

    A tissue flap (a random tissue of the paper's Section III-A, or one of its silicone
    phantoms) lies on the anatomy, attached to it over a hidden part of its underside. The
    attached region is the ground-truth boundary condition (fixed nodes) of a static FEM model;
    its border inside the contact surface is the **dissection line**, where a surgeon cuts. A
    PSM, whose remote centre of motion sits at a port above the scene, must grasp the flap and
    lift it so that a depth camera sees the line, without tearing the tissue. The flap is
    turned so that the camera, 0.45 m away at 45 degrees of elevation, looks from its free side
    (see `dissect_env.envs.layout`). The grasp, the static solve of each step (undone when it
    fails), release and rest, and the camera model are those of `TissueSceneEnv`
    (`dissect_env.envs.base`); gravity is off (no contact model holds the flap up).

    ## Action space

    `Box(-1, 1, (4,), float32)`:

    | index | meaning | unit |
    |---|---|---|
    | 0-2 | tool-tip velocity along world x, y, z (move = a * max_step, norm <= max_step) | 5 mm |
    | 3 | jaw: > 0 closes (grasps), <= 0 opens (releases) | - |

    The target is clipped to the workspace box; IK (position only, warm-started) and the joint
    speed limits turn it into joints within limits; what could not be reached is reported in
    `info["reach_error"]` (and costs). NaN or infinite entries are replaced (no motion along
    that axis; the jaw keeps its state) and out-of-range values are clipped; `info` reports
    both (`action_invalid`, `action_clipped`).

    ## Observation space

    `Dict` of fixed-shape float32 `Box`es (SB3's `MultiInputPolicy` takes it):

    | key | shape | meaning |
    |---|---|---|
    | `joints` | (6,) | PSM joints (rad; insertion m) |
    | `tool_tip` | (3,) | tool-tip position, world (m) |
    | `jaw` | (1,) | jaw opening angle (rad) |
    | `grasped` | (1,) | 1 while tissue is held |
    | `tissue_rest` | (3K,) | rest positions of K tracked surface nodes, x y z per point (m) |
    | `tissue_displacement` | (3K,) | their displacement where the camera sees them, else 0 (m) |
    | `tissue_visible` | (K,) | 1 where the camera sees them |

    The point arrays are flat (point-major) because SB3's `MultiInputPolicy` expects 1-D
    vectors or images. Why tracked points: the K nodes are fixed per episode by farthest-point
    sampling of the rest surface, so each entry keeps its meaning through the episode (a
    policy can relate a point's rest position, which the pre-operative model gives, to its
    observed motion); it is the information BA-Net uses (rest geometry + visible
    displacement), it is 7K numbers rather than a depth image's 400k, and it hides nothing a
    depth camera with tracking would see.
    The attachments are privileged: they are in `info` at reset, never in the observation
    (`dissect_env.wrappers.BANetObservation` adds BA-Net's estimate instead).

    ## Rewards

    The reward is the sum of the weighted terms of `dissect_env.envs.rewards`, each reported in
    `info["reward_terms"]` (weights: `config.reward_weights`):

    | term | value | default weight |
    |---|---|---|
    | `exposure` | fraction of dissection-line nodes exposed | 1 |
    | `progress` | its change since the last step | 10 |
    | `success` | 1 on the success step | 10 |
    | `damage` | -(max principal Green strain near the attachments - `strain_threshold`)+ | 5 |
    | `damaged` | -1 when that strain passes `damage_strain` (terminal) | 10 |
    | `joint_limit` | -(fraction of joints within `joint_margin` of a limit) | 0.1 |
    | `reach` | -(m the tip missed its clipped target by: RCM, joint limits, speeds) | 20 |
    | `workspace` | -(m the command was clipped by to stay in the workspace) | 20 |
    | `solver_failure` | -1 when the static solve failed (the step was undone) | 1 |
    | `approach` | -(m from the tip to the tissue) while nothing is grasped | 2 |

    "Near the attachments" means the tets that touch an attached node. At the peel front the
    first ring of elements concentrates the strain, whose value there is set by the 4.7 mm mesh
    rather than by the material: `damage_strain` = 2 was chosen so that a gentle peel up to the
    success exposure stays below it while a straight pull or a stretch of the flap passes it.

    ## Episode end

    Success: exposure >= `exposure_threshold` (0.5) without damage. Terminated on success or
    damage; truncated after `max_episode_steps` (100) steps.

    ## Exposure

    A dissection-line node is exposed when the camera sees it or a free underside node within
    `exposure_radius` (8 mm) of it: visibility is ray cast on the deformed surface with the tool
    and the board as occluders (the tissue hides itself). The neighbourhood matters because the
    attached region clamps the flap: the surface bends up from the line with zero slope, so the
    line itself stays hidden behind the fold's heel until the first row of elements is sheared
    far beyond what tissue tolerates, while the opening one element away from it is what a
    surgeon sees.

    ## Arguments

    `gym.make("TissueRetraction-v0", config=None, render_mode=None, **overrides)`: `config` is a
    `TissueRetractionConfig` (default `default_config()`); keyword overrides replace its fields
    (e.g. `exposure_threshold=0.6`). `render_mode="rgb_array"` draws the camera view and a 3D
    view (matplotlib, slower than a step). `psm` (keyword) shares an arm model built by
    another env with the same port (what the vector env does). `depth_image()` and
    `point_cloud()` give the
    camera's data; `info` at reset holds the mesh, the attachments and the dissection line
    (privileged), and the camera's position (`camera_position`, world m: the calibrated
    extrinsics a robot knows).

    ## Version history

    | version | change |
    |---|---|
    | v0 | first version |
    """

    def __init__(
        self,
        config: TissueRetractionConfig | None = None,
        render_mode: str | None = None,
        *,
        psm=None,
        **overrides,
    ):
        config = make_config(config, **overrides)
        super().__init__(config, render_mode, psm)
        self.config: TissueRetractionConfig = config
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self._own_solver = True
        self.layout: Layout | None = None
        self._steps = 0

    def _make_observation_space(self) -> spaces.Dict:
        k = self.config.num_points
        lo, hi = self._q_lower.astype(np.float32), self._q_upper.astype(np.float32)
        wl = np.asarray(self.config.workspace_low, np.float32) - 0.05
        wh = np.asarray(self.config.workspace_high, np.float32) + 0.05
        f32 = np.float32
        return spaces.Dict(
            {
                "joints": spaces.Box(lo, hi, dtype=f32),
                "tool_tip": spaces.Box(wl, wh, dtype=f32),
                "jaw": spaces.Box(0.0, max(self.config.jaw_open, 1e-3), shape=(1,), dtype=f32),
                "grasped": spaces.Box(0.0, 1.0, shape=(1,), dtype=f32),
                "tissue_rest": spaces.Box(-_REST_BOUND, _REST_BOUND, shape=(3 * k,), dtype=f32),
                "tissue_displacement": spaces.Box(
                    -_DISP_BOUND, _DISP_BOUND, shape=(3 * k,), dtype=f32
                ),
                "tissue_visible": spaces.Box(0.0, 1.0, shape=(k,), dtype=f32),
            }
        )

    # ------------------------------------------------------------------ reset
    def _sample_layout(self, rng: np.random.Generator) -> Layout:
        """A tissue with attachments and a dissection line (redrawn, from the same stream, in
        the rare case that the mesher rejects a shape or the line comes out empty)."""
        cfg = self.config
        for _ in range(_LAYOUT_ATTEMPTS):
            try:
                if cfg.tissue == "phantom":
                    layout = phantom_layout(
                        rng, cfg.camera_azimuth, cfg.layout_jitter, cfg.phantoms
                    )
                else:
                    layout = random_layout(
                        cfg.tissue_config,
                        rng,
                        cfg.attached_fraction,
                        cfg.camera_azimuth,
                        cfg.layout_jitter,
                    )
            except ValueError:  # MeshError is a ValueError
                continue
            if layout.line.any():
                return layout
        raise RuntimeError(f"reset: no usable tissue in {_LAYOUT_ATTEMPTS} draws; check the config")

    def _sample_material(self, rng: np.random.Generator) -> Material:
        cfg = self.config
        return Material(
            young=float(rng.uniform(*cfg.young)),
            poisson=float(rng.uniform(*cfg.poisson)),
            model=cfg.material_model,
        )

    def resample_attachments(self, rng: np.random.Generator) -> Layout:
        """New attachments on the current mesh (the vector env keeps meshes between episodes)."""
        cfg = self.config
        mesh = self.layout.mesh
        if cfg.tissue == "phantom":
            return self.layout
        attached = sample_attachments(
            mesh, rng, cfg.attached_fraction, cfg.camera_azimuth, cfg.layout_jitter
        )
        return make_layout(mesh, attached, self.layout.source)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Draw a tissue, its attachments, its material and the tool's start from the seed.

        ``options={"keep_mesh": True}`` keeps the current mesh and material and draws only new
        attachments and a new tool start (what the vector env does with
        ``resample_tissue=False``).
        """
        super().reset(seed=seed)
        rng = self.np_random
        keep_mesh = bool(options and options.get("keep_mesh")) and self.layout is not None
        layout = self.resample_attachments(rng) if keep_mesh else self._sample_layout(rng)
        material = self.material if keep_mesh else self._sample_material(rng)
        self._load(layout, material, rng)
        obs = self._observation()
        info = self._step_info(None, None, "", None, True)
        info.update(
            mesh=layout.mesh,
            attached=layout.attached.copy(),
            dissection_line=layout.line.copy(),
            tracked_nodes=self._tracked.copy(),
            camera_position=self.camera.position.astype(np.float64),
            young=material.young,
            poisson=material.poisson,
            source=layout.source,
        )
        return obs, info

    def _load(self, layout: Layout, material: Material, rng: np.random.Generator) -> None:
        cfg = self.config
        self.layout = layout
        self._set_tissue(layout.mesh, layout.attached, material, own_solver=self._own_solver)
        mesh = layout.mesh
        free_under = layout.underside & ~layout.attached
        self._groups = exposure_groups(mesh, layout.line, free_under, cfg.exposure_radius)
        near = np.isin(mesh.tets, np.flatnonzero(layout.attached)).any(axis=1)
        self._strain = GreenStrain(mesh, mesh.tets[near])
        surf = mesh.surface_nodes
        x = mesh.nodes[surf].astype(np.float64)
        start = int(np.argmin(np.linalg.norm(x - x.mean(axis=0), axis=1)))
        self._tracked = surf[farthest_point_sampling(x, cfg.num_points, start)].astype(np.int64)
        top = float(mesh.nodes[:, 2].max())
        noise = rng.uniform(-cfg.tool_start_noise, cfg.tool_start_noise, size=3)
        self._reset_robot(np.asarray(cfg.tool_start) + np.array([0.0, 0.0, top]) + noise)
        self._steps = 0
        self._observe()
        self._exposure = self._compute_exposure()
        self._best_exposure = self._exposure
        self._max_strain = 0.0

    # ------------------------------------------------------------------ step
    def step(self, action):
        pending = self._begin_step(action)
        result = self._solve(pending.request) if pending.request is not None else None
        return self._finish_step(pending, result)

    def _begin_step(self, action) -> _Pending:
        if self.layout is None:
            raise RuntimeError("step: call reset() before step()")
        snapshot = self._snapshot()
        command = self._command(action)
        motion = self._move_tool(command.delta)
        event = self._apply_jaw(command.close)
        return _Pending(snapshot, command, motion, event, self._solve_request())

    def _finish_step(self, pending: _Pending, result: SolveResult | None):
        converged = self._after_solve(pending, result)
        self._observe()
        positions = self.positions
        strain = self._strain.max(positions)
        distance = 0.0 if self.is_grasping else self.surface_distance()
        return self._conclude(pending, result, converged, strain, distance)

    def _after_solve(self, pending: _Pending, result: SolveResult | None) -> bool:
        """Take (or undo) the step's solve; True when it converged (or none was needed)."""
        converged = True
        if pending.request is not None:
            converged = self._accept(result, pending.snapshot)
        self._steps += 1
        return converged

    def _conclude(
        self,
        pending: _Pending,
        result: SolveResult | None,
        converged: bool,
        strain: float,
        distance: float,
    ):
        """Exposure, reward, end and observation of a step whose visibility is up to date,
        given the max strain near the attachments and the tip's distance to the surface (0
        while grasping); the vector env computes those for all its sub-envs at once."""
        previous = self._exposure
        self._exposure = self._compute_exposure()
        self._best_exposure = max(self._best_exposure, self._exposure)
        self._max_strain = float(strain)
        cfg = self.config
        torn = self._max_strain > cfg.damage_strain
        reached = self._exposure >= cfg.exposure_threshold and not torn
        grasping = self.is_grasping
        motion = pending.motion
        values = {
            "exposure": rewards.exposure(self._exposure),
            "progress": rewards.progress(self._exposure, previous),
            "success": rewards.success(reached),
            "damage": rewards.damage(self._max_strain, cfg.strain_threshold),
            "damaged": rewards.damaged(torn),
            "joint_limit": rewards.joint_limit(
                self.q, self._q_lower, self._q_upper, cfg.joint_margin
            ),
            "reach": rewards.reach(motion.reach_error if converged else 0.0),
            "workspace": rewards.workspace(motion.workspace_excess),
            "solver_failure": rewards.solver_failure(not converged),
            "approach": rewards.approach(distance, grasping),
        }
        reward, terms = rewards.combine(values, cfg.reward_weights)
        terminated = bool(reached or torn)
        truncated = bool(self._steps >= cfg.max_episode_steps and not terminated)
        info = self._step_info(pending, result, pending.event, converged, False)
        info.update(
            reward_terms=terms,
            success=bool(reached),
            damaged=bool(torn),
            surface_distance=float(distance),
        )
        return self._observation(), reward, terminated, truncated, info

    def _compute_exposure(self) -> float:
        if self._groups.count == 0:
            return 0.0
        return float(self._groups.any(self._visibility.visible).mean())

    # ------------------------------------------------------------------ observation / info
    def _observation(self) -> dict[str, np.ndarray]:
        k = self._tracked
        vis = self._visibility.visible[k]
        disp = np.where(vis[:, None], self.u[k], 0.0)
        lo, hi = self.observation_space["tool_tip"].low, self.observation_space["tool_tip"].high
        ql, qh = self.observation_space["joints"].low, self.observation_space["joints"].high
        f32 = np.float32
        return {
            "joints": np.clip(self.q.astype(f32), ql, qh),
            "tool_tip": np.clip(self.tip.astype(f32), lo, hi),
            "jaw": np.array([self.jaw_angle], dtype=f32),
            "grasped": np.array([1.0 if self.is_grasping else 0.0], dtype=f32),
            "tissue_rest": np.clip(self.mesh.nodes[k], -_REST_BOUND, _REST_BOUND).ravel(),
            "tissue_displacement": np.clip(disp, -_DISP_BOUND, _DISP_BOUND).astype(f32).ravel(),
            "tissue_visible": vis.astype(f32),
        }

    def _step_info(self, pending, result, event, converged, at_reset) -> dict:
        motion = pending.motion if pending is not None else None
        command = pending.command if pending is not None else None
        return {
            "step": self._steps,
            "exposure": self._exposure,
            "best_exposure": self._best_exposure,
            "max_strain": self._max_strain,
            "is_grasping": self.is_grasping,
            "grasped_count": int(self.grasped.size),
            "grasp_event": event,
            "solver_converged": True if converged is None else bool(converged),
            "newton_iterations": int(result.newton_iterations) if result is not None else 0,
            "linear_iterations": int(result.linear_iterations) if result is not None else 0,
            "solver_residual": float(result.residual) if result is not None else 0.0,
            "reach_error": motion.reach_error if motion is not None else 0.0,
            "ik_success": motion.ik_success if motion is not None else True,
            "workspace_excess": motion.workspace_excess if motion is not None else 0.0,
            "action_clipped": command.clipped if command is not None else False,
            "action_invalid": command.invalid if command is not None else False,
            "visible_fraction": float(self._visibility.fraction),
        }

    @property
    def ground_truth(self) -> Layout:
        """The privileged layout: mesh, attachments, underside and dissection line."""
        return self.layout

    def observed_state(self) -> tuple:
        """(mesh, visible (N,) bool, displacement (N, 3)): what BA-Net is given."""
        return self.mesh, self._visibility.visible.copy(), self.u.copy()

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from dissect_env.envs.render import draw_frame

        return draw_frame(self)
