"""Grasp-point planner: where to grasp the flap, chosen by simulating a peel on the twin.

Candidates are free (not estimated-attached) surface nodes that face up and that the camera
sees, spread by farthest-point sampling. Each is scored by simulating the standard peel of
`peel_arc` on a `DigitalTwin` (the grasp point turns up and back about the nearest point of the
estimated dissection line): predicted exposure of the line, minus the predicted strain near the
estimated attachments beyond `strain_threshold`, and a large cost when the twin predicts damage
or cannot solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dissect_env.envs.geometry import farthest_point_sampling


@dataclass(frozen=True)
class GraspPlannerConfig:
    """Settings of the grasp-point planner (metres, radians).

    Attributes:
        num_candidates: grasp nodes tried.
        arc_angle: turn of the standard peel used to score a grasp.
        arc_step: spacing of the peel's waypoints.
        grasp_offset: height above the node where the jaw closes.
        strain_threshold: predicted strain above which the score drops (the env's 1.0).
        damage_strain: predicted strain counted as damage (the env's 2.0).
        success_exposure: predicted exposure at which a simulated peel stops (the env's
            success threshold: the real episode ends there, so later strain does not count).
        strain_weight, damage_cost, failure_cost: score terms.
    """

    num_candidates: int = 6
    arc_angle: float = math.radians(130.0)
    arc_step: float = 0.004
    grasp_offset: float = 0.001
    strain_threshold: float = 1.0
    damage_strain: float = 2.0
    success_exposure: float = 0.5
    strain_weight: float = 0.5
    damage_cost: float = 2.0
    failure_cost: float = 0.5

    def __post_init__(self) -> None:
        if not (isinstance(self.num_candidates, int) and self.num_candidates >= 1):
            raise ValueError(f"num_candidates: expected an int >= 1, got {self.num_candidates!r}")
        for name in ("arc_angle", "arc_step"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive value, got {getattr(self, name)}")


def hinge_point(mesh, estimated: np.ndarray, line: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The point the flap turns about: the estimated line node nearest to `point` (else the
    nearest estimated node; with no estimate, the lowest node below `point`'s far side)."""
    x = mesh.nodes.astype(np.float64)
    pool = np.flatnonzero(line) if line.any() else np.flatnonzero(estimated)
    if pool.size == 0:  # no estimate at all: turn about the tissue's far edge (y max)
        far = x[np.argmax(x[:, 1])]
        return np.array([point[0], far[1], x[:, 2].min()])
    return x[pool[np.argmin(np.linalg.norm(x[pool] - point, axis=1))]]


def peel_arc(start: np.ndarray, hinge: np.ndarray, angle: float, step: float) -> np.ndarray:
    """(W, 3) tool-tip waypoints turning `start` up and back about `hinge` by `angle`."""
    start = np.asarray(start, dtype=np.float64)
    rel = start - hinge
    horizontal = np.array([rel[0], rel[1], 0.0])
    radius = float(np.linalg.norm(horizontal))
    if radius < 1e-6:
        horizontal, radius = np.array([0.0, -1.0, 0.0]), 1e-6
    away = horizontal / radius
    height = float(rel[2])
    count = max(1, math.ceil(math.hypot(radius, height) * abs(angle) / step))
    phi = angle * np.arange(1, count + 1) / count
    pts = hinge + (radius * np.cos(phi) - height * np.sin(phi))[:, None] * away
    pts = pts + (radius * np.sin(phi) + height * np.cos(phi))[:, None] * np.array([0, 0, 1.0])
    return pts


def grasp_candidates(
    mesh, estimated: np.ndarray, visible: np.ndarray | None, count: int
) -> np.ndarray:
    """(C,) int64 grasp nodes: free, up-facing surface nodes the camera sees, spread apart."""
    up = (mesh.vertex_normals()[:, 2] > 0.5) & ~np.asarray(estimated, dtype=bool)
    pool = up & np.asarray(visible, dtype=bool) if visible is not None else up
    if not pool.any():
        pool = up if up.any() else mesh.surface_mask() & ~estimated
    nodes = np.flatnonzero(pool)
    x = mesh.nodes[nodes].astype(np.float64)
    est = np.flatnonzero(estimated)
    # Start from the node farthest from the estimate: the scripted policy's choice.
    start = 0
    if est.size:
        d = np.linalg.norm(x[:, None] - mesh.nodes[est][None].astype(np.float64), axis=2)
        start = int(np.argmax(d.min(axis=1)))
    idx = farthest_point_sampling(x, min(count, nodes.size), start)
    return nodes[idx].astype(np.int64)


@dataclass(frozen=True)
class GraspScore:
    """A scored grasp candidate."""

    node: int
    score: float
    exposure: float
    max_strain: float
    converged: bool


def run_plan(twin, waypoints, close, config) -> tuple[float, float, bool]:
    """(max predicted exposure, max predicted strain, all solved) of moving the twin's tool
    through `waypoints` with the jaw commands `close` (a closing jaw grasps there, an opening
    one releases), stopping early on damage or success; the twin is left where it ends."""
    best, strain, ok = 0.0, 0.0, True
    for p, shut in zip(waypoints, close, strict=True):
        if shut and not twin.is_grasping:
            if not twin.grasp(p):
                return 0.0, 0.0, False
            continue
        if not shut and twin.is_grasping:
            twin.release()
        if twin.is_grasping:
            ok &= twin.solve_tip(p)
            strain = max(strain, twin.max_strain())
            best = max(best, twin.exposure())
            if strain > config.damage_strain or best >= config.success_exposure:
                break
    return best, strain, ok


def simulate_peel(twin, grasp_point: np.ndarray, waypoints: np.ndarray, config) -> tuple:
    """`run_plan` of grasping at `grasp_point` (after releasing any grasp) and moving through
    `waypoints`; the twin's state is restored afterwards."""
    state = twin.save()
    try:
        twin.release()
        points = [np.asarray(grasp_point), *np.asarray(waypoints)]
        return run_plan(twin, points, [True] * len(points), config)
    finally:
        twin.restore(state)


def score_terms(exposure: float, strain: float, ok: bool, config) -> float:
    """The planners' score: exposure - strain excess - damage and failure costs."""
    score = exposure - config.strain_weight * max(0.0, strain - config.strain_threshold)
    score -= config.damage_cost * (strain > config.damage_strain)
    return score - config.failure_cost * (not ok)


class GraspPlanner:
    """Ranks grasp points on a twin; see the module docstring."""

    def __init__(self, config: GraspPlannerConfig | None = None):
        self.config = GraspPlannerConfig() if config is None else config

    def peel_for(self, twin, node: int, angle: float | None = None) -> tuple:
        """(grasp point, waypoints) of the standard peel from `node`."""
        cfg = self.config
        x = twin.mesh.nodes.astype(np.float64)
        point = x[node] + np.array([0.0, 0.0, cfg.grasp_offset])
        hinge = hinge_point(twin.mesh, twin.estimated, twin.line, point)
        return point, peel_arc(
            point, hinge, cfg.arc_angle if angle is None else angle, cfg.arc_step
        )

    def rank(self, twin, visible: np.ndarray | None = None) -> list[GraspScore]:
        """Candidates scored on `twin`, best first (ties keep the candidate order)."""
        cfg = self.config
        out = []
        for node in grasp_candidates(twin.mesh, twin.estimated, visible, cfg.num_candidates):
            point, path = self.peel_for(twin, int(node))
            exposure, strain, ok = simulate_peel(twin, point, path, cfg)
            out.append(
                GraspScore(int(node), score_terms(exposure, strain, ok, cfg), exposure, strain, ok)
            )
        order = sorted(range(len(out)), key=lambda i: -out[i].score)
        return [out[i] for i in order]
