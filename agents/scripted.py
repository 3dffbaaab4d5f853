"""A scripted retraction policy: grasp away from the (predicted) attachments, peel the flap up.

At reset the policy estimates the attached nodes, from BA-Net's per-node probabilities in
``info["banet_probabilities"]`` (`dissect_env.wrappers.BANetObservation`), from the scene's prior
alone (`camera_prior`: the camera faces the flap's free end) or, as an oracle, from the ground
truth in ``info["attached"]``. BA-Net reads attachments off a deformation, and the flap at reset
is undeformed, so with BA-Net the policy first probes: it grasps where the scene's prior puts the
free end (`probe_at`), lifts by `probe_lift`, takes the prediction of that deformed view, puts
the flap back and releases it, and plans again; two steps into the retraction it plans once more
from that larger deformation (`recheck_steps`), and if the new plan grasps elsewhere it retraces
its arc, releases and regrasps. The plan grasps the top-surface node farthest from
the estimated attachments and moves the tool tip along an arc about the estimated dissection
line: the grasp point turns up and back about the line point nearest to it, which lifts and
peels the flap away from the attachments while keeping its distance to them (a straight pull
would stretch and tear it).

    policy = ScriptedRetraction()
    obs, info = env.reset(seed=0)
    policy.reset(obs, info)
    while not done:
        obs, reward, term, trunc, info = env.step(policy.act(obs, info))
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agents.prior import camera_position, camera_prior
from dissect_env.envs.geometry import dissection_line

SOURCES = ("auto", "banet", "oracle", "prior")
PROBE_AT = ("camera", "prediction")


@dataclass(frozen=True)
class ScriptedConfig:
    """Settings of the scripted policy (metres, radians).

    Attributes:
        source: where the attachment estimate comes from: "banet" (the wrapper's info),
            "oracle" (the ground truth in the reset info), "prior" (`camera_prior` alone, no
            probe: the baseline that shows what BA-Net's evidence adds) or "auto" (BA-Net when
            present, else the oracle).
        threshold: BA-Net probability at which a node counts as attached.
        hover: height above the grasp point the tool passes before it descends.
        grasp_offset: height above the grasp node where the jaw closes (the env grasps within
            3 mm of the surface).
        arc_angle: how far the grasp point turns about the line.
        arc_step: spacing of the arc's waypoints (one per step when below the env's 5 mm).
        tolerance: distance at which a waypoint counts as reached.
        max_step: the env's largest tip move per step (its `max_step`).
        probe_lift: with the BA-Net source, the straight lift of the probing grasp whose view
            the plan is made from (0: no probe; the first plan is the reset prediction's). It
            must exceed the wrapper's `min_displacement` (1 mm) for that view to count as
            deformed; larger probes above an attachment damage the flap (README: the lifts
            tried).
        probe_at: with the BA-Net source, where the probing grasp goes: "camera" (planned
            from `camera_prior`, the scene's prior) or "prediction" (from the reset prediction,
            whose undeformed view carries no evidence: there the probe tore the flap in 4 of
            50 episodes, and the policy succeeded in 68 %; README).
        prior_share: the far share of the flap's extent that `camera_prior` takes as attached.
        recheck_steps: with the BA-Net source, every this many steps of the retraction the
            policy plans again from that (larger) deformation, `rechecks` times per episode
            (0: never). It keeps its grasp and continues along the new plan's arc, unless the
            new grasp node lies more than `regrasp_distance` from the current one: then it
            retraces its arc back to the grasp point, releases and grasps anew (at most
            `regrasps` times per episode). It reads the wrapper's current
            ``info["banet_probabilities"]``: with `predict_every` > 1 or a fusion other than
            "last", that is an older or a fused prediction.
        rechecks, regrasps, regrasp_distance: see `recheck_steps`.
    """

    source: str = "auto"
    threshold: float = 0.5
    hover: float = 0.010
    grasp_offset: float = 0.001
    arc_angle: float = math.radians(130.0)
    arc_step: float = 0.004
    tolerance: float = 0.0005
    max_step: float = 0.005
    probe_lift: float = 0.003
    probe_at: str = "camera"
    prior_share: float = 0.25
    recheck_steps: int = 2
    rechecks: int = 1
    regrasps: int = 1
    regrasp_distance: float = 0.008

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        if self.probe_at not in PROBE_AT:
            raise ValueError(f"probe_at: expected one of {PROBE_AT}, got {self.probe_at!r}")
        if not 0 < self.prior_share < 1:
            raise ValueError(f"prior_share: expected a value in (0, 1), got {self.prior_share}")
        if not 0 < self.threshold < 1:
            raise ValueError(f"threshold: expected a value in (0, 1), got {self.threshold}")
        for name in ("hover", "arc_angle", "arc_step", "tolerance", "max_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive value, got {getattr(self, name)}")
        if not self.probe_lift >= 0:
            raise ValueError(f"probe_lift: expected a length >= 0, got {self.probe_lift}")
        for name in ("recheck_steps", "rechecks", "regrasps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 0):
                raise ValueError(f"{name}: expected an int >= 0, got {value!r}")
        if not self.regrasp_distance > 0:
            raise ValueError(
                f"regrasp_distance: expected a positive length, got {self.regrasp_distance}"
            )


@dataclass(frozen=True)
class Plan:
    """Where to grasp and how to peel, in world coordinates at rest."""

    grasp_node: int
    grasp_point: np.ndarray
    hinge: np.ndarray
    waypoints: np.ndarray
    estimated: np.ndarray


def resolved_source(info: dict, config: ScriptedConfig) -> str:
    """ "banet" or "oracle": the estimate's source for this info (see `ScriptedConfig.source`)."""
    if config.source == "auto":
        return "banet" if "banet_probabilities" in info else "oracle"
    return config.source


def _probabilities(info: dict) -> np.ndarray:
    """BA-Net's (N,) per-node probabilities from the wrapper's info, or a clear error."""
    if "banet_probabilities" not in info:
        raise ValueError("info: the banet source needs BANetObservation's banet_probabilities")
    return np.asarray(info["banet_probabilities"], dtype=np.float64)


def estimate_attachments(info: dict, mesh, config: ScriptedConfig) -> np.ndarray:
    """(N,) bool estimated attached surface nodes from the reset info (see `source`)."""
    source = resolved_source(info, config)
    surface = mesh.surface_mask()
    if source == "prior":
        return camera_prior(mesh, camera_position(info), config.prior_share) & surface
    if source == "oracle":
        if "attached" not in info:
            raise ValueError("info: the oracle source needs info['attached'] (reset info)")
        return np.asarray(info["attached"], dtype=bool) & surface
    prob = _probabilities(info)
    est = (prob >= config.threshold) & surface
    if not est.any():  # nothing confident: take the most likely 5 % of the surface
        surf = np.flatnonzero(surface)
        count = max(1, surf.size // 20)
        est = np.zeros_like(surface)
        est[surf[np.argsort(-prob[surf], kind="stable")[:count]]] = True
    return est


def plan_retraction(
    mesh, estimated: np.ndarray, config: ScriptedConfig, node: int | None = None
) -> Plan:
    """Grasp node, hinge point and the tip's arc for a flap at rest with `estimated`
    attachments; `node` fixes the grasp node (a grasp already held) instead of choosing it."""
    x = mesh.nodes.astype(np.float64)
    underside = mesh.bottom_nodes()
    est = estimated & underside if (estimated & underside).any() else estimated
    att = np.flatnonzero(est)
    if node is None:
        top = (mesh.vertex_normals()[:, 2] > 0.5) & ~est
        if not top.any():
            top = mesh.surface_mask() & ~est
        candidates = np.flatnonzero(top)
        d = np.linalg.norm(x[candidates, None] - x[None, att], axis=2).min(axis=1)
        node = int(candidates[np.argmax(d)])
    line = np.flatnonzero(dissection_line(mesh, est, underside))
    if line.size == 0:
        line = att
    p0 = x[node] + np.array([0.0, 0.0, config.grasp_offset])
    hinge = x[line[np.argmin(np.linalg.norm(x[line] - x[node], axis=1))]]
    rel = p0 - hinge
    horizontal = np.array([rel[0], rel[1], 0.0])
    radius = float(np.linalg.norm(horizontal))
    if radius < 1e-6:  # grasp point straight above the hinge: peel towards the camera side
        horizontal, radius = np.array([0.0, -1.0, 0.0]), 1e-6
    away = horizontal / radius
    up = np.array([0.0, 0.0, 1.0])
    height = float(rel[2])
    reach = math.hypot(radius, height)
    count = max(1, math.ceil(reach * config.arc_angle / config.arc_step))
    phi = config.arc_angle * np.arange(1, count + 1) / count
    pts = hinge + (radius * np.cos(phi) - height * np.sin(phi))[:, None] * away
    pts += (radius * np.sin(phi) + height * np.cos(phi))[:, None] * up
    return Plan(node, p0, hinge, pts, est)


class ScriptedRetraction:
    """Approach, grasp and peel; see the module docstring. Call `reset` after each env reset."""

    def __init__(self, config: ScriptedConfig | None = None):
        self.config = ScriptedConfig() if config is None else config
        self.plan: Plan | None = None
        self.phase = "idle"

    def reset(self, obs: dict, info: dict) -> Plan:
        """Plan the episode from the reset observation and info (mesh and estimate)."""
        if "mesh" not in info:
            raise ValueError("info: expected the reset info of TissueRetraction (with 'mesh')")
        self._mesh, cfg = info["mesh"], self.config
        banet = resolved_source(info, cfg) == "banet"
        if banet:
            _probabilities(info)  # checked now, though the probe may not read it yet
        self._probing = banet and cfg.probe_lift > 0
        first = cfg
        if self._probing and cfg.probe_at == "camera":  # the probe goes where the prior says
            first = replace(cfg, source="prior")
        self.plan = plan_retraction(self._mesh, estimate_attachments(info, self._mesh, first), cfg)
        self.phase = "approach"
        self._index = 0
        self._lift_steps = 0
        self._rechecks = cfg.rechecks if banet and cfg.recheck_steps > 0 else 0
        self._regrasps = cfg.regrasps
        self._retract_steps = 0
        self._retrace: list[np.ndarray] = []
        self._trail: list[np.ndarray] = []
        return self.plan

    def _probe(self, tip: np.ndarray, info: dict) -> np.ndarray:
        """The probing grasp's next action: lift, re-plan from the deformed view, lower, and
        release (which hands over to the new plan's approach)."""
        cfg, plan = self.config, self.plan
        if self.phase == "probe_lift":
            top = plan.grasp_point + np.array([0.0, 0.0, cfg.probe_lift])
            self._lift_steps += 1
            # (a lift the robot cannot finish, clipped by its IK, ends after twice its steps)
            budget = 2 * math.ceil(cfg.probe_lift / cfg.max_step) + 2
            if np.linalg.norm(top - tip) > cfg.tolerance and self._lift_steps <= budget:
                return self._toward(tip, top, 1.0)
            self._rest_point = plan.grasp_point
            self.plan = plan_retraction(
                self._mesh, estimate_attachments(info, self._mesh, cfg), cfg
            )
            self.phase = "probe_lower"
        if np.linalg.norm(self._rest_point - tip) > cfg.tolerance:
            return self._toward(tip, self._rest_point, 1.0)
        self.phase, self._probing = "approach", False
        return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)

    def _recheck_plan(self, tip: np.ndarray, info: dict) -> None:
        """Plan again from the current view (see `ScriptedConfig.recheck_steps`): switch to the
        new arc from its waypoint nearest the tip, or retrace and regrasp."""
        self._rechecks -= 1
        self._retract_steps = 0
        cfg, plan = self.config, self.plan
        est = estimate_attachments(info, self._mesh, cfg)
        new = plan_retraction(self._mesh, est, cfg)
        moved = np.linalg.norm(new.grasp_point - plan.grasp_point) > cfg.regrasp_distance
        if moved and self._regrasps > 0:
            self._regrasps -= 1
            self._retrace = [*self._trail[::-1], plan.grasp_point]
            self._retrace_budget = 2 * len(self._retrace) + 2  # IK may clip a waypoint
            self._next_plan = new
            self.phase = "retrace"
            return
        if moved:  # no regrasp left: keep the current arc
            return
        # Same grasp: the held node's arc about the new hinge, from its waypoint nearest the tip.
        self.plan = plan_retraction(self._mesh, est, cfg, node=plan.grasp_node)
        self._index = int(np.argmin(np.linalg.norm(self.plan.waypoints - tip, axis=1)))

    def _retrace_step(self, tip: np.ndarray) -> np.ndarray:
        """Back along the executed arc to the grasp point, then release for the new plan."""
        cfg = self.config
        while self._retrace and np.linalg.norm(self._retrace[0] - tip) <= cfg.tolerance:
            self._retrace.pop(0)
        self._retrace_budget -= 1
        if self._retrace and self._retrace_budget >= 0:
            return self._toward(tip, self._retrace[0], 1.0)
        self.plan, self._index, self.phase = self._next_plan, 0, "approach"
        self._trail = []
        return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)

    def _toward(self, tip: np.ndarray, target: np.ndarray, jaw: float) -> np.ndarray:
        move = (target - tip) / self.config.max_step
        norm = float(np.linalg.norm(move))
        if norm > 1.0:
            move /= norm
        return np.array([*move, jaw], dtype=np.float32)

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        """The next action [vx, vy, vz, jaw] for observation `obs` (and the last step's info)."""
        if self.plan is None:
            raise RuntimeError("act: call reset(obs, info) after the env's reset first")
        info = info or {}
        cfg, plan = self.config, self.plan
        tip = np.asarray(obs["tool_tip"], dtype=np.float64)
        if self.phase == "approach":
            hover = plan.grasp_point + np.array([0.0, 0.0, cfg.hover])
            if np.linalg.norm(hover - tip) <= 2 * cfg.tolerance:
                self.phase = "descend"
            else:
                return self._toward(tip, hover, -1.0)
        if self.phase == "descend":
            if np.linalg.norm(plan.grasp_point - tip) <= cfg.tolerance:
                self.phase = "close"
            else:
                return self._toward(tip, plan.grasp_point, -1.0)
        if self.phase == "close":
            self.phase = "check"
            return np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)
        if self.phase == "check":
            if obs["grasped"][0] > 0.5:
                self.phase = "probe_lift" if self._probing else "retract"
            else:  # missed: open, hover again and retry
                self.phase = "approach"
                return np.array([0.0, 0.0, 0.0, -1.0], dtype=np.float32)
        if self.phase.startswith("probe"):
            return self._probe(tip, info)
        if self.phase == "retrace":
            return self._retrace_step(tip)
        if self.phase == "retract":
            if self._rechecks > 0 and self._retract_steps >= cfg.recheck_steps:
                self._recheck_plan(tip, info)
                if self.phase == "retrace":
                    return self._retrace_step(tip)
                plan = self.plan
            self._retract_steps += 1
            self._trail.append(tip.copy())  # where the grasp has been, for a retrace
            if not info.get("solver_converged", True):
                self._index += 1  # that waypoint could not be solved: aim at the next one
            while self._index < len(plan.waypoints) and (
                np.linalg.norm(plan.waypoints[self._index] - tip) <= cfg.tolerance
            ):
                self._index += 1
            if self._index >= len(plan.waypoints):
                self.phase = "hold"
            else:
                return self._toward(tip, plan.waypoints[self._index], 1.0)
        return np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)


class RandomPolicy:
    """Uniformly random actions from the env's action space (a baseline)."""

    def __init__(self, action_space, seed: int = 0):
        self.low = np.asarray(action_space.low, dtype=np.float32)
        self.high = np.asarray(action_space.high, dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def reset(self, obs: dict, info: dict) -> None:
        return None

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(np.float32)


def sub_env(obs: dict, infos: dict, i: int) -> tuple[dict, dict]:
    """Sub-env `i`'s observation and info out of a vector env's batched ones (its top-level
    info entries; the nested ones such as "final_info" are left out)."""
    o = {k: v[i] for k, v in obs.items()}
    info = {k: v[i] for k, v in infos.items() if not k.startswith("_") and not isinstance(v, dict)}
    return o, info


class ScriptedVectorPolicy:
    """One `ScriptedRetraction` per sub-env of a vector env with "SameStep" autoreset.

        policy = ScriptedVectorPolicy(venv.num_envs, ScriptedConfig(source="oracle"))
        obs, infos = venv.reset(seed=0)
        policy.reset(obs, infos)
        for _ in range(steps):
            obs, rewards, terms, truncs, infos = venv.step(policy.act(obs))
            policy.observe(obs, terms, truncs, infos)

    A sub-env that ended is re-planned from the observation and info of its next episode (what
    a SameStep vector env returns in the ending step).
    """

    def __init__(self, num_envs: int, config: ScriptedConfig | None = None):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected an int >= 1, got {num_envs!r}")
        self.policies = [ScriptedRetraction(config) for _ in range(num_envs)]
        self.last: list[dict] = [{} for _ in range(num_envs)]

    def reset(self, obs: dict, infos: dict) -> None:
        """Plan every sub-env's retraction after a reset of the vector env."""
        for i, p in enumerate(self.policies):
            o, info = sub_env(obs, infos, i)
            p.reset(o, info)
            self.last[i] = info

    def act(self, obs: dict) -> np.ndarray:
        """(num_envs, 4) actions for the current observations."""
        return np.stack(
            [p.act(sub_env(obs, {}, i)[0], self.last[i]) for i, p in enumerate(self.policies)]
        )

    def observe(self, obs: dict, terms: np.ndarray, truncs: np.ndarray, infos: dict) -> None:
        """Take a step's outcome: keep each sub-env's info, re-plan those that ended."""
        for i, p in enumerate(self.policies):
            o, info = sub_env(obs, infos, i)
            if terms[i] or truncs[i]:
                p.reset(o, info)
            self.last[i] = info
