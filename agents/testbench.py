"""Replanning test bench: try candidate plans on a digital twin, run the best one on the env.

The paper's second use of BA-Net (Sections I and VI-B). A plan is a list of tool-tip
waypoints, each with the jaw state held while moving to it (closed = grasp, open = release).
The bench

1. builds candidates: from rest, the grasp planner's best grasp points times several peel
   angles; while grasping, continuations of the peel about the estimated hinge, and regrasps
   (back to the grasp point, release, and a new grasp point's peel);
2. simulates each on the twin from its current state and scores it (`score_terms`: predicted
   exposure of the estimated dissection line, predicted strain near the estimated attachments,
   damage) and drops the unreachable ones (IK of every waypoint);
3. executes the best plan on the env one step at a time, keeping the twin in step with the
   env's robot and grasp, and compares the twin's deformation with the env's after every
   step (AVE, mm, over the visible nodes);
4. replans, after re-estimating the boundary conditions from the current view, when the AVE
   passes `ave_threshold` or the twin's predicted strain passes `safety_strain`, and (BA-Net
   twins) once `estimate_after` steps into the first grasp: BA-Net reads attachments off a
   deformation, so the twin's first estimate, from the undeformed flap, would hold little:
   BA-Net twins start from the scene's prior instead (`first_estimate`, `agents.prior`).

`twin=None` (the "none" baseline) runs the first candidate, unscored and without replanning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.grasp_planner import (
    GraspPlanner,
    GraspPlannerConfig,
    grasp_candidates,
    hinge_point,
    peel_arc,
    run_plan,
    score_terms,
)
from agents.prior import camera_prior
from agents.twin import DigitalTwin, TwinConfig, twin_error_mm

FIRST_ESTIMATES = ("camera", "prediction")


@dataclass(frozen=True)
class CandidatePlan:
    """Tool-tip waypoints (W, 3) with the jaw state (W,) held while moving to each; a grasp
    that misses sends the tool back to waypoint `restart`."""

    name: str
    waypoints: np.ndarray
    close: np.ndarray
    restart: int = 0

    def __post_init__(self) -> None:
        w = np.asarray(self.waypoints)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] == 0 or not np.isfinite(w).all():
            raise ValueError(f"waypoints: expected a finite (W, 3) array, got {w.shape}")
        if np.asarray(self.close).shape != (w.shape[0],):
            raise ValueError(f"close: expected shape ({w.shape[0]},)")
        if not 0 <= self.restart < w.shape[0]:
            raise ValueError(f"restart: expected an index in [0, {w.shape[0]}), got {self.restart}")


@dataclass(frozen=True)
class PlanScore:
    plan: CandidatePlan
    score: float
    exposure: float
    max_strain: float
    reachable: bool


@dataclass(frozen=True)
class BenchConfig:
    """Settings of the test bench (metres, radians; AVE in mm).

    Attributes:
        arc_angles: peel angles tried for each grasp point.
        top_grasps: grasp points (best of the grasp planner) turned into plans.
        continue_angles: extra peel angles tried when replanning while grasping.
        hover: height above the grasp point the tool passes.
        tolerance: a waypoint counts as reached within it.
        ave_threshold: twin-vs-real AVE (mm) above which the bench replans.
        safety_strain: twin strain above which the bench replans.
        max_replans: replans per episode.
        cooldown: steps between two replans.
        estimate_after: with a BA-Net twin, re-estimate and replan this many steps into the
            episode's first grasp (the step that closes the jaw counts; 0: only on the other
            triggers). Neither `cooldown` nor `max_replans` holds it back; it counts as a
            replan and starts a cooldown.
        first_estimate: a BA-Net twin's boundary conditions before its first re-estimate:
            "camera" (the scene's prior, `agents.prior.camera_prior`, as probabilities 0 or 1)
            or "prediction" (BA-Net's prediction of the undeformed flap).
        regrasp: while grasping, also try releasing and grasping anew elsewhere.
        reach_cost: score lost by a plan with an unreachable waypoint.
        grasp: the grasp planner's settings (and the scoring weights).
    """

    arc_angles: tuple[float, ...] = (math.radians(110.0), math.radians(140.0))
    top_grasps: int = 2
    continue_angles: tuple[float, ...] = (math.radians(15.0), math.radians(35.0))
    hover: float = 0.010
    tolerance: float = 0.0005
    ave_threshold: float = 3.0
    safety_strain: float = 1.6
    max_replans: int = 3
    cooldown: int = 3
    estimate_after: int = 2
    first_estimate: str = "camera"
    regrasp: bool = True
    reach_cost: float = 1.0
    grasp: GraspPlannerConfig = field(default_factory=GraspPlannerConfig)

    def __post_init__(self) -> None:
        if not self.arc_angles or not (isinstance(self.top_grasps, int) and self.top_grasps >= 1):
            raise ValueError("arc_angles, top_grasps: expected angles and an int >= 1")
        if not self.ave_threshold > 0 or not self.safety_strain > 0:
            raise ValueError("ave_threshold, safety_strain: expected positive values")
        if self.max_replans < 0 or self.cooldown < 0 or self.estimate_after < 0:
            raise ValueError("max_replans, cooldown, estimate_after: expected values >= 0")
        if self.first_estimate not in FIRST_ESTIMATES:
            raise ValueError(
                f"first_estimate: expected one of {FIRST_ESTIMATES}, got {self.first_estimate!r}"
            )


@dataclass(frozen=True)
class BenchEpisode:
    """Outcome of one test-bench episode."""

    seed: int
    success: bool
    damaged: bool
    steps: int
    replans: int
    ave_mm: tuple[float, ...]
    """Twin-vs-real AVE after each step while grasping (empty without a twin)."""
    best_exposure: float
    replan_reasons: tuple[str, ...] = ()
    """Why each replan happened: "discrepancy", "safety", "estimate" (the first grasp's view)
    or "exhausted"."""

    @property
    def mean_ave(self) -> float:
        return float(np.mean(self.ave_mm)) if self.ave_mm else float("nan")


def _toward(tip: np.ndarray, target: np.ndarray, close: bool, max_step: float) -> np.ndarray:
    move = (np.asarray(target) - tip) / max_step
    norm = float(np.linalg.norm(move))
    if norm > 1.0:
        move /= norm
    return np.array([*move, 1.0 if close else -1.0], dtype=np.float32)


class ReplanningTestBench:
    """Plans on a twin and executes on the env; see the module docstring.

    Args:
        twin_config: the twin's boundary-condition source, or None for no twin.
        config: the bench settings.
        predictor: a `banet.predict.AttachmentPredictor` (needed by the BA-Net sources, and by
            the no-twin baseline, which plans from BA-Net's estimate).
    """

    def __init__(
        self,
        twin_config: TwinConfig | None,
        config: BenchConfig | None = None,
        predictor=None,
    ):
        self.twin_config = twin_config
        self.config = BenchConfig() if config is None else config
        self.predictor = predictor
        self.planner = GraspPlanner(self.config.grasp)
        self.twin: DigitalTwin | None = None
        self.replans: list[int] = []
        needs = twin_config is None or twin_config.source.startswith("banet")
        if needs and predictor is None:
            raise ValueError("predictor: the BA-Net sources (and no twin) need a predictor")

    # ------------------------------------------------------------------ estimate
    def _probabilities(self, env) -> np.ndarray | None:
        if self.predictor is None:
            return None
        mesh, visible, displacement = env.unwrapped.observed_state()
        return self.predictor.predict(mesh, visible, displacement).probabilities

    def _make_twin(self, env) -> DigitalTwin:
        cfg = self.twin_config or TwinConfig(source="banet")
        banet = self.twin_config is not None and cfg.source.startswith("banet")
        if banet and self.config.first_estimate == "camera":
            base = env.unwrapped
            prob = camera_prior(base.mesh, base.camera.position, cfg.prior_share).astype(float)
        else:
            prob = self._probabilities(env)
        return DigitalTwin.from_env(env, cfg, probabilities=prob)

    # ------------------------------------------------------------------ candidates
    def candidates(self, env, twin: DigitalTwin, visible=None) -> list[CandidatePlan]:
        """Plans from the current state (see the module docstring)."""
        base = env.unwrapped
        cfg = self.config
        tip = np.asarray(base.tip, dtype=np.float64)
        if twin.is_grasping:
            rest = twin.mesh.nodes[twin.grasped].astype(np.float64).mean(axis=0)
            hinge = hinge_point(twin.mesh, twin.estimated, twin.line, rest)
            out = []
            for a in cfg.continue_angles:
                path = peel_arc(tip, hinge, a, cfg.grasp.arc_step)
                out.append(
                    CandidatePlan(f"continue{math.degrees(a):.0f}", path, np.ones(len(path), bool))
                )
            back = peel_arc(tip, hinge, -cfg.continue_angles[0], cfg.grasp.arc_step)
            out.append(CandidatePlan("ease", back, np.ones(len(back), bool)))
            if cfg.regrasp and self.twin_config is not None:
                out += self._regrasps(env, twin, tip, visible)
            return out
        return self._grasps(env, twin, visible)

    def _grasps(self, env, twin: DigitalTwin, visible=None) -> list[CandidatePlan]:
        """From rest: hover, descend, close and peel, for the best grasp points and angles."""
        cfg = self.config
        if visible is None:
            visible = env.unwrapped.visibility.visible
        if self.twin_config is None:
            ranked = [int(n) for n in grasp_candidates(twin.mesh, twin.estimated, visible, 1)]
        else:
            ranked = [g.node for g in self.planner.rank(twin, visible)[: cfg.top_grasps]]
        out = []
        for node in ranked:
            for a in cfg.arc_angles:
                point, path = self.planner.peel_for(twin, node, a)
                hover = point + np.array([0.0, 0.0, cfg.hover])
                way = np.vstack([hover, point, point, path])
                close = np.array([False, False, True] + [True] * len(path))
                out.append(CandidatePlan(f"grasp{node}_arc{math.degrees(a):.0f}", way, close))
        return out

    def _regrasps(self, env, twin: DigitalTwin, tip: np.ndarray, visible) -> list[CandidatePlan]:
        """While grasping: straight back to where the grasp began, open there, then one of
        `_grasps`' plans (a missed new grasp restarts at its hover point)."""
        start = np.asarray(twin.tip_at_grasp, dtype=np.float64)
        count = max(1, math.ceil(np.linalg.norm(start - tip) / self.config.grasp.arc_step))
        back = tip + (start - tip) * (np.arange(1, count + 1) / count)[:, None]
        head = np.vstack([back, start])
        shut = np.array([True] * count + [False])
        out = []
        for plan in self._grasps(env, twin, visible):
            out.append(
                CandidatePlan(
                    f"re{plan.name}",
                    np.vstack([head, plan.waypoints]),
                    np.concatenate([shut, plan.close]),
                    restart=len(head),
                )
            )
        return out

    # ------------------------------------------------------------------ scoring
    def reachable(self, env, waypoints: np.ndarray) -> bool:
        """Every waypoint inside the workspace and reached by the arm's IK."""
        base = env.unwrapped
        lo, hi = base._workspace()
        w = np.asarray(waypoints, dtype=np.float64)
        if ((w < lo - 1e-9) | (w > hi + 1e-9)).any():
            return False
        ik = base.psm.inverse_kinematics(w, q0=np.repeat(base.q[None], len(w), 0), restarts=0)
        return bool(np.asarray(ik.success).all())

    def simulate(self, twin: DigitalTwin, plan: CandidatePlan) -> tuple[float, float, bool]:
        """(max exposure, max strain, all solved) predicted for `plan` from the twin's state;
        the twin is restored afterwards."""
        state = twin.save()
        try:
            return run_plan(twin, plan.waypoints, plan.close, self.config.grasp)
        finally:
            twin.restore(state)

    def plan(self, env, twin: DigitalTwin) -> list[PlanScore]:
        """Candidates scored on the twin, best first."""
        cfg = self.config
        scored = []
        for plan in self.candidates(env, twin):
            reach = self.reachable(env, plan.waypoints)
            exposure, strain, ok = self.simulate(twin, plan)
            score = score_terms(exposure, strain, ok, cfg.grasp) - cfg.reach_cost * (not reach)
            scored.append(PlanScore(plan, score, exposure, strain, reach))
        order = sorted(range(len(scored)), key=lambda i: -scored[i].score)
        return [scored[i] for i in order]

    # ------------------------------------------------------------------ episode
    def run_episode(self, env, seed: int, record: list | None = None) -> BenchEpisode:
        """One episode on `env` reset with `seed`; `record` (a list) receives, per step,
        (env displacement, twin displacement, visible) for figures."""
        cfg = self.config
        base = env.unwrapped
        env.reset(seed=int(seed))
        twin = self._make_twin(env)
        self.twin = twin
        use_twin = self.twin_config is not None
        plan = self.plan(env, twin)[0].plan if use_twin else self.candidates(env, twin)[0]
        index, steps, replans, last_replan = 0, 0, 0, -cfg.cooldown
        banet = use_twin and self.twin_config.source.startswith("banet")
        pending_estimate = banet and cfg.estimate_after > 0
        grasp_steps = 0
        aves: list[float] = []
        reasons: list[str] = []
        info: dict = {}
        max_step = base.config.max_step
        while True:
            target, close = plan.waypoints[index], bool(plan.close[index])
            action = _toward(base.tip, target, close, max_step)
            _, _, terminated, truncated, info = env.step(action)
            steps += 1
            if use_twin:
                twin.sync(env)
                twin.solve_tip(base.tip)
                if base.is_grasping:
                    aves.append(twin_error_mm(twin, env))
                if record is not None:
                    record.append((base.u.copy(), twin.displacement, base.visibility.visible))
            if terminated or truncated:
                break
            reached = np.linalg.norm(base.tip - target) <= cfg.tolerance
            if reached or not info.get("solver_converged", True):
                index += 1
            if close and not base.is_grasping and index > 0 and plan.close[index - 1]:
                index = plan.restart  # the grasp missed: approach again
            grasp_steps = grasp_steps + 1 if base.is_grasping else 0
            exhausted = index >= len(plan.waypoints)
            reason = "exhausted" if exhausted else ""
            if use_twin and base.is_grasping and twin.max_strain() > cfg.safety_strain:
                reason = "safety"
            if use_twin and base.is_grasping and aves and aves[-1] > cfg.ave_threshold:
                reason = "discrepancy"
            can = use_twin and replans < cfg.max_replans and steps - last_replan >= cfg.cooldown
            if pending_estimate and grasp_steps >= cfg.estimate_after:
                pending_estimate, reason, can = False, "estimate", True
            trigger = reason in ("safety", "discrepancy", "estimate")
            if (trigger or exhausted) and can:
                if banet:
                    twin.estimate(self._probabilities(env))  # the new view's prediction
                    twin.sync(env)
                    twin.solve_tip(base.tip)
                plan, index = self.plan(env, twin)[0].plan, 0
                replans += 1
                last_replan = steps
                reasons.append(reason)
            elif exhausted:
                plan = CandidatePlan("hold", base.tip[None].copy(), np.array([close]))
                index = 0
        self.replans.append(replans)
        return BenchEpisode(
            int(seed),
            bool(info.get("success", False)),
            bool(info.get("damaged", False)),
            steps,
            replans,
            tuple(aves),
            float(info.get("best_exposure", 0.0)),
            tuple(reasons),
        )
