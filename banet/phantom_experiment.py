"""`banet phantoms`: the paper's real-world phantom experiment (IV-B, Table II) in simulation.

What is simulated, and why each piece stands in for the paper's lab:

- *Reality.* The four silicone phantoms of `dissect_env.tissue.phantoms` (outlines, thickness,
  RAB stitchings, grasp points, snap-fit capsule) are simulated with a law BA-Net never saw in
  training: the compressible Neo-Hookean with a log barrier (``neohookean_log``; training data
  and the paper's network use other laws, see `banet.samples`), with gravity (density 1070
  kg/m^3, Ecoflex) and frictionless contact with the board (the plane z = 0) and, for
  pre-deformed starts, the capsule (`Obstacle.from_height_function`), so no node goes below
  them. Stiffness per phantom (the "shore hardness" of its silicone, `PhantomSpec.young`, the
  Smooth-On datasheet 100 % modulus): circle and clover Ecoflex 00-30, E = 69 kPa; rectangle
  and drop Ecoflex 00-50, E = 83 kPa; Poisson's ratio 0.45. The tool lifts the grasped nodes
  (surface nodes within `grasp_radius` of the top point above the grasp point) straight up
  from rest in `lift_step` (10 mm) steps up to `max_lift` (60 mm; "the maximum feasible
  extent": a series stops at the first lift whose solve does not converge; that lift is
  counted as failed and the lifts above it as not reached, both listed in the report).
- *Sensing.* A D435-like camera (`robots.camera.default_workspace_camera`, 848 x 480, 0.45 m
  from the board, 60 degrees elevation) ray casts the deformed phantom, the board, the capsule
  (pre-deformed starts) and the PSM: the arm's RCM sits at a fixed port (`port`), inverse
  kinematics puts the tool tip at the grasp (closed jaws), and the shaft, wrist and jaws
  occlude the phantom. Depth gets the D435 error model (`simulate_d435`); the tissue pixels
  (the segmentation is taken as perfect) are back-projected into the board frame.
- *Correspondence* (cloud -> displacement of the visible rest surface), two modes:
  ``"oracle"``: the ray caster's own answer, the visible surface nodes and their true
  displacement; ``"estimated"``: non-rigid registration of the rest surface to the noisy
  cloud (`dissect_env.sensing.registration.register_surface`, warm-started from the previous
  lift of the series), its matched nodes and their estimated displacement. The correspondence
  error is the mean distance (mm) between estimated and true displacement over matched nodes.
- *Prediction.* BA-Net (`banet.predict.AttachmentPredictor`) takes the rest mesh, the visible
  (matched) nodes and their displacement.
- *Digital twin* (the simulations with predicted or true attachments): the grasped nodes'
  displacement is prescribed (no force sensing, as in the paper), attachments fixed, gravity
  on, and -- as in the paper -- no board contact: "simulations fixing ground truth points do
  not take into account the constraint provided by the RAB", which is why a prediction that
  also fixes the board contact can beat AVE Same. Its law is `twin_model` (default the stable
  ``neohookean``; ``stvk``, the paper's, fails to converge beyond 30-50 mm lifts on these
  phantoms, measured on config 0 of every phantom).

Metrics (Table II):

- DSC and TPR on the voxel grids, prediction (>= `threshold`) against `label_grid` of the true
  attachments (`banet.metrics`), as `banet evaluate` does.
- AVE, as the paper defines it for the real experiment: "the error between each point in the
  acquired point cloud and the corresponding one in the deformed configuration [simulated with
  the predicted attachments], relative to the AVE at rest". Ours, per acquisition: the mean
  distance (mm) between every cloud point and the twin's position of the rest-surface point it
  corresponds to, minus the same mean at rest (the cloud of the rest equilibrium of the same
  series, `rest_equilibrium`: lift 0 with the grasp closed, gravity and contact, against the
  mesh the twin starts from), which holds the sensor noise and correspondence error (the
  paper's median AVE at rest was 4.8 mm). A rest solve that fails falls back to the undeformed
  mesh; the report counts them. The correspondence of a cloud point is, in oracle mode, the exact
  surface point its ray hit (barycentric on the hit face); in estimated mode the matched node
  nearest to it after registration. The difference can be negative.
- AVE Same: the same with the true attachments fixed in the twin.
- Contact as attached: the share of the free bottom nodes pressed on the board or capsule
  (non-zero contact force in the reality solve) that BA-Net predicts attached: the paper's
  observation that the network "predicts the whole area where the phantom is in contact with
  the RAB as attached".
- Grasp row: per phantom, configuration and start, the intersection of the predictions of all
  its grasp points at 4 cm (a node or cell is fixed only if every prediction fixes it); its
  AVE is the mean over those grasp points of the AVE of the twin with the intersection fixed.

Rows: per phantom (all lifts and both starts), Lift 2/4/6 cm, Flat, Pre-deformed, Grasp; the
median (25th-75th percentile) of each metric and the number of acquisitions, failures listed.

Known gaps to the lab: the simulated "reality" differs from the twin only by its law and by
the board contact, so AVE Same comes out far below the paper's 3-4 mm (measured: medians
0.0-1.6 mm per row on the full grid); there is no time-dependent silicone, no calibration
error and the tissue segmentation of the cloud is perfect. Gravity only presses the phantom
on its support at rest: the rest equilibria move it by at most ~0.03 mm (all 75 of the full
grid converge, 2-165 Newton iterations). Full grid, oracle mode, random weights, 2 workers
on a 2-core CPU: 256 s; the quick subset with both modes, 1 worker: about 25 s.

The grid runs one task per (phantom, configuration, start), all its grasp points and lifts, in
worker processes (spawn) like `banet evaluate`; every random draw (depth noise) comes from a
seed sequence of (seed, case), so the result does not depend on the number of workers.
Resume: with an output folder each finished group is saved at once per mode, atomically, as
``OUT/groups/<phantom>-c<config>-<start>-<mode>.npz`` (pickle-free: JSON records and the
figures' arrays) with its fingerprint (`group_fingerprint`: cache version, group, mode,
weights SHA-256 or random seed, every config field that affects it; not the device). A rerun
reuses the groups whose fingerprint matches, recomputes (and names) the others, and writes
the tables and figures from all; ``--fresh`` reuses none. The tables, CSVs and figures are
`banet.phantom_report`'s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from banet.metrics import check_threshold, dice_score, true_positive_rate
from banet.voxelize import label_grid
from dissect_env.fileio import atomic_savez
from dissect_env.sim import BoundaryConditions, Material, Obstacle, StaticSolver, displacement_grasp
from dissect_env.sim.material import MODELS
from dissect_env.tissue.mesh import TetMesh
from dissect_env.tissue.phantoms import PHANTOMS, RAB, Capsule, phantom

MODES = ("oracle", "estimated")
STARTS = ("flat", "predeformed")
PHANTOM_NAMES = ("circle", "clover", "rectangle", "drop")
BOARD_POSE = np.eye(4)
"""world_T_board: the simulation's world frame is the board frame (RAB top face z = 0)."""


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class ExperimentConfig:
    """The experiment grid and its simulation settings (SI units; defaults = the paper's grid).

    Attributes:
        phantoms: phantom names (`PHANTOMS`).
        configs: attachment configuration indices per phantom (each has 3).
        max_grasps: use at most this many grasp points per configuration (None: all, 3-4).
        starts: "flat" and/or "predeformed" (draped over the snap-fit capsule).
        lift_step: lift increment (m); acquisitions at every multiple up to `max_lift`.
        max_lift: highest lift attempted (m).
        report_lifts: lifts (m) that get their own table rows.
        intersection_lift: lift (m) of the Grasp (intersection) row.
        edge_length: target mesh edge length (m).
        stitch_radius: bottom nodes this close (x, y) to a used RAB hole are attached (m).
        grasp_radius: surface nodes this close to the grasp's top point are grasped (m).
        poisson, density: of the silicone (Pa/Pa, kg/m^3).
        reality_model: constitutive law of the simulated phantoms.
        twin_model: law of the digital twin that re-simulates with predicted/true attachments.
        twin_gravity: the twin applies gravity (it never has the board).
        port: the PSM's remote centre of motion in the board frame (m).
        noise: apply the D435 depth error model (else the ideal ray-cast depth).
        threshold: probability at or above which a node or cell is predicted attached (None:
            the model's decision threshold, `AttachmentPredictor.threshold`).
        seed: base seed of the depth noise.
    """

    phantoms: tuple[str, ...] = PHANTOM_NAMES
    configs: tuple[int, ...] = (0, 1, 2)
    max_grasps: int | None = None
    starts: tuple[str, ...] = STARTS
    lift_step: float = 0.010
    max_lift: float = 0.060
    report_lifts: tuple[float, ...] = (0.020, 0.040, 0.060)
    intersection_lift: float = 0.040
    edge_length: float = 0.0047
    stitch_radius: float = 0.007
    grasp_radius: float = 0.005
    poisson: float = 0.45
    density: float = 1070.0
    reality_model: str = "neohookean_log"
    twin_model: str = "neohookean"
    twin_gravity: bool = True
    port: tuple[float, float, float] = (0.06, -0.10, 0.17)
    noise: bool = True
    threshold: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.phantoms or any(p not in PHANTOMS for p in self.phantoms):
            raise ValueError(
                f"phantoms: expected names from {sorted(PHANTOMS)}, got {self.phantoms}"
            )
        if not self.configs or any(not (isinstance(c, int) and 0 <= c < 3) for c in self.configs):
            raise ValueError(f"configs: expected indices in [0, 3), got {self.configs}")
        if self.max_grasps is not None and not (
            isinstance(self.max_grasps, int) and self.max_grasps >= 1
        ):
            raise ValueError(f"max_grasps: expected None or an integer >= 1, got {self.max_grasps}")
        if not self.starts or any(s not in STARTS for s in self.starts):
            raise ValueError(f"starts: expected values from {STARTS}, got {self.starts}")
        for name in ("lift_step", "max_lift", "edge_length", "stitch_radius", "grasp_radius"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive length in metres, got {v!r}")
        if self.max_lift < self.lift_step:
            raise ValueError(
                f"max_lift: expected >= lift_step {self.lift_step}, got {self.max_lift}"
            )
        if self.max_lift > 0.15:
            raise ValueError(f"max_lift: expected at most 0.15 m, got {self.max_lift}")
        if not -1.0 < self.poisson < 0.5:
            raise ValueError(f"poisson: expected a ratio in (-1, 0.5), got {self.poisson}")
        if not self.density >= 0:
            raise ValueError(f"density: expected >= 0 kg/m^3, got {self.density}")
        for name in ("reality_model", "twin_model"):
            if getattr(self, name) not in MODELS:
                raise ValueError(f"{name}: expected one of {MODELS}, got {getattr(self, name)!r}")
        if self.threshold is not None:
            check_threshold(self.threshold)
        if len(self.port) != 3 or not all(math.isfinite(float(v)) for v in self.port):
            raise ValueError(f"port: expected 3 finite coordinates (m), got {self.port!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")

    @property
    def lifts(self) -> tuple[float, ...]:
        """Lifts (m) of a series, rest excluded: lift_step, 2 lift_step, ... <= max_lift."""
        n = math.floor(self.max_lift / self.lift_step + 1e-6)
        return tuple(round(k * self.lift_step, 6) for k in range(1, n + 1))

    def replace(self, **changes) -> ExperimentConfig:
        return dataclasses.replace(self, **changes)


def quick_config(seed: int = 0) -> ExperimentConfig:
    """The CI subset (under a minute on 2 cores): circle, configuration 0, two grasp points,
    flat and pre-deformed, lifts 20 and 40 mm, a coarser mesh (8 acquisitions per mode)."""
    return ExperimentConfig(
        phantoms=("circle",),
        configs=(0,),
        max_grasps=2,
        lift_step=0.020,
        max_lift=0.040,
        report_lifts=(0.020, 0.040),
        edge_length=0.006,
        seed=seed,
    )


@dataclass(frozen=True)
class Group:
    """One task of the grid: a phantom, an attachment configuration, a start and its grasps."""

    phantom: str
    config: int
    start: str
    grasps: tuple[int, ...]

    @property
    def key(self) -> str:
        return f"{self.phantom}-c{self.config}-{self.start}"


def experiment_grid(cfg: ExperimentConfig) -> list[Group]:
    """Every (phantom, configuration, start) of `cfg` with its grasp point indices."""
    groups = []
    for name in cfg.phantoms:
        spec = PHANTOMS[name]
        for c in cfg.configs:
            n = len(spec.configs[c].grasp_points)
            if cfg.max_grasps is not None:
                n = min(n, cfg.max_grasps)
            for start in cfg.starts:
                groups.append(Group(name, c, start, tuple(range(n))))
    return groups


def enumerate_cases(cfg: ExperimentConfig) -> list[tuple[str, int, str, int, float]]:
    """Every acquisition (phantom, configuration, start, grasp index, lift m) of the grid."""
    return [
        (g.phantom, g.config, g.start, k, lift)
        for g in experiment_grid(cfg)
        for k in g.grasps
        for lift in cfg.lifts
    ]


# ----------------------------------------------------------------------------- one setup
@dataclass(frozen=True, eq=False)
class Setup:
    """A phantom on the RAB, ready to lift: mesh, truth, obstacle, materials, grasps."""

    group: Group
    mesh: TetMesh
    attached: np.ndarray
    obstacle: Obstacle
    capsule: Capsule | None
    reality: Material
    twin: Material
    grasped: tuple[np.ndarray, ...]
    """Per grasp point, the grasped node indices (never attached)."""


def grasp_nodes(
    mesh: TetMesh, attached: np.ndarray, xy, radius: float, min_nodes: int = 3
) -> np.ndarray:
    """Free surface nodes within `radius` of the highest surface point above `xy` (at least
    the `min_nodes` nearest, so that the grasp holds the tissue against rigid motion)."""
    x = mesh.nodes.astype(np.float64)
    surf = mesh.surface_nodes[~attached[mesh.surface_nodes]]
    if surf.size < min_nodes:
        raise ValueError(f"xy: fewer than {min_nodes} free surface nodes to grasp at {xy}")
    d = np.linalg.norm(x[surf, :2] - np.asarray(xy, dtype=np.float64), axis=1)
    near = surf[d <= max(radius, 1.5 * d.min())]
    top = x[near[np.argmax(x[near, 2])]]
    dist = np.linalg.norm(x[surf] - top, axis=1)
    count = max(int((dist <= radius).sum()), min_nodes)
    return np.sort(surf[np.argsort(dist, kind="stable")[:count]]).astype(np.int32)


def make_setup(group: Group, cfg: ExperimentConfig) -> Setup:
    """Mesh the phantom of `group`, its stitched nodes, obstacle, materials and grasp nodes."""
    spec = PHANTOMS[group.phantom]
    pre = group.start == "predeformed"
    ac = spec.configs[group.config]
    mesh, attached = phantom(
        group.phantom, group.config, pre, cfg.edge_length, stitch_radius=cfg.stitch_radius
    )
    half = 0.5 * RAB.size + 0.005
    obstacle = (
        Obstacle.from_height_function(ac.capsule.height_at, (-half, half, -half, half))
        if pre
        else Obstacle.board()
    )
    reality = Material(spec.young, cfg.poisson, cfg.density, cfg.reality_model)
    twin = Material(spec.young, cfg.poisson, cfg.density, cfg.twin_model)
    grasped = tuple(
        grasp_nodes(mesh, attached, ac.grasp_points[k], cfg.grasp_radius) for k in group.grasps
    )
    return Setup(
        group, mesh, attached, obstacle, ac.capsule if pre else None, reality, twin, grasped
    )


_GRAVITY = np.array([0.0, 0.0, -9.81])


def reality_bcs(setup: Setup, grasp: int, lift: float) -> BoundaryConditions:
    """The phantom stitched, the grasped nodes of grasp slot `grasp` lifted by `lift` (m),
    gravity and the board/capsule contact."""
    return displacement_grasp(
        setup.mesh,
        np.flatnonzero(setup.attached),
        setup.grasped[grasp],
        (0.0, 0.0, lift),
        _GRAVITY,
        obstacle=setup.obstacle,
    )


def twin_bcs(setup: Setup, fixed: np.ndarray, grasp: int, lift: float, gravity: bool):
    """The twin: `fixed` (N,) bool attachments, the grasp lifted, no board contact."""
    return displacement_grasp(
        setup.mesh,
        np.flatnonzero(fixed),
        setup.grasped[grasp],
        (0.0, 0.0, lift),
        _GRAVITY if gravity else None,
    )


@dataclass(frozen=True, eq=False)
class RestState:
    """The phantom at rest on its support with the grasp closed (lift 0)."""

    displacement: np.ndarray
    """(N, 3) float32 rest displacement (m): the equilibrium, or zeros where it failed."""
    converged: bool
    info: dict
    """rest_converged, rest_newton, rest_max_mm (largest node displacement), rest_message."""


def rest_equilibrium(setup: Setup, grasp: int, solver: StaticSolver | None = None) -> RestState:
    """The reality at lift 0: stitched, the grasped nodes of slot `grasp` held where they
    are, gravity, frictionless board/capsule contact (`reality_bcs(setup, grasp, 0.0)`).

    The meshed shape is stress-free on its support, so gravity only presses it on: the
    rest displacement is microns (sag into the penalty and between supports). A solve that
    does not converge falls back to the undeformed mesh (zeros), `converged` False.
    """
    solver = StaticSolver(setup.mesh, setup.reality) if solver is None else solver
    res = solver.solve(reality_bcs(setup, grasp, 0.0))
    ok = bool(res.converged and np.isfinite(res.displacement).all())
    u = np.asarray(res.displacement, dtype=np.float32) if ok else np.zeros_like(setup.mesh.nodes)
    info = {
        "rest_converged": ok,
        "rest_newton": int(res.newton_iterations),
        "rest_max_mm": float(np.linalg.norm(u, axis=1).max() * 1e3),
        "rest_message": res.message,
    }
    return RestState(u, ok, info)


# ----------------------------------------------------------------------------- sensing
def _psm(port):
    import torch

    from robots import PSM, base_pose_from_port

    return PSM(
        base_pose_from_port(port, (0.0, 0.0, 0.0)), device="cpu", dtype=torch.float64, backend="dh"
    )


def tool_points(psm, tip: np.ndarray) -> tuple[list[np.ndarray], bool]:
    """RCM, wrist and the two (closed) jaw tips of `psm` with its tool tip IK'd onto `tip`.

    The geometry is `robots.tool_points` with the jaws closed, as the environment draws it.
    Where IK fails (target outside the joint limits) the tool is a straight shaft from the RCM
    to the tip; the second value says whether IK succeeded.
    """
    import robots

    res = psm.inverse_kinematics(np.asarray(tip, dtype=np.float64)[None])
    rcm = np.asarray(psm.rcm_position, dtype=np.float64).reshape(3)
    if not bool(np.asarray(res.success)[0]):
        axis = tip - rcm
        wrist = tip - 0.01 * axis / max(np.linalg.norm(axis), 1e-9)
        return [rcm, wrist, tip.copy(), tip.copy()], False
    return robots.tool_points(psm.link_poses(np.asarray(res.q)[:1])[0]), True


def capsule_mesh(capsule: Capsule, divisions: int = 48):
    """The snap-fit capsule's surface as a height-field triangle mesh (for the ray caster)."""
    from dissect_env.sensing import TriangleMesh, quad

    cx, cy = capsule.center
    half_l, half_w = 0.5 * capsule.length, 0.5 * capsule.width
    hx, hy = (half_w, half_l) if capsule.axis == "y" else (half_l, half_w)
    q = quad((cx - hx, cy - hy, 0.0), (2 * hx, 0, 0), (0, 2 * hy, 0), (divisions, divisions))
    v = q.vertices.astype(np.float64).copy()
    v[:, 2] = capsule.height_at(v[:, :2]) - 1e-4  # just under the draped phantom's bottom
    return TriangleMesh(v, q.faces)


@dataclass(frozen=True, eq=False)
class Observation:
    """What the camera gives for one deformed state."""

    visible: np.ndarray
    """(N,) bool surface nodes the camera sees (tool, board, capsule and tissue occluding)."""
    visible_without_tool: np.ndarray
    """(N,) bool the same with the tool taken out of the scene."""
    cloud: np.ndarray
    """(P, 3) float32 tissue points in the board frame (noisy depth when enabled)."""
    rest_points: np.ndarray
    """(P, 3) float32 the rest-surface point each cloud point's ray hit (oracle)."""
    hit_faces: np.ndarray
    """(P,) int32 the tissue face each cloud point's ray hit."""
    barycentric: np.ndarray
    """(P, 3) float32 barycentric coordinates of the hit on that face."""
    fraction: float
    ik_ok: bool


class Sensor:
    """The camera, the PSM and a ray-cast scene (board, capsule, tissue, tool) of one setup."""

    def __init__(self, setup: Setup, cfg: ExperimentConfig, device: str = "cpu"):
        from dissect_env.sensing import Scene, board
        from robots import default_workspace_camera

        self.setup, self.cfg = setup, cfg
        self.camera = default_workspace_camera()
        self.psm = _psm(cfg.port)
        self.scene = Scene(device)
        self.scene.set("board", board((RAB.size, RAB.size), RAB.thickness, top=0.0))
        if setup.capsule is not None:
            self.scene.set("capsule", capsule_mesh(setup.capsule))
        self.scene.set("tissue", setup.mesh)

    def observe(self, displacement: np.ndarray, grasp: int, rng, tool: bool = True) -> Observation:
        """Render the phantom deformed by `displacement` with the tool at grasp slot `grasp`."""
        from dissect_env.sensing import D435_BASELINE, depth_to_point_cloud, instrument_mesh
        from dissect_env.sensing.noise import simulate_d435

        mesh = self.setup.mesh
        x = mesh.nodes + np.asarray(displacement, dtype=np.float32)
        self.scene.update("tissue", x)
        if "tool" in self.scene:
            self.scene.remove("tool")
        without = self.scene.visible_nodes(self.camera, "tissue")
        ik_ok = True
        if tool:
            tip = x[self.setup.grasped[grasp]].astype(np.float64).mean(axis=0)
            (rcm, wrist, *jaws), ik_ok = tool_points(self.psm, tip)
            self.scene.set("tool", instrument_mesh(rcm, wrist, jaws))
        vis = self.scene.visible_nodes(self.camera, "tissue") if tool else without
        img = self.scene.render(
            self.camera, stereo_baseline=D435_BASELINE if self.cfg.noise else None
        )
        if self.cfg.noise:
            depth = simulate_d435(img, self.camera, rng)
        else:
            depth = img.depth
        keep = img.mask("tissue") & self.camera.valid_mask(depth)
        cloud = depth_to_point_cloud(self.camera, depth, mask=keep, frame=BOARD_POSE)
        rest, _ = img.surface_values("tissue", mesh.faces, mesh.nodes, mask=keep)
        v, u = np.nonzero(img.mask("tissue") & keep)
        return Observation(
            vis.visible,
            without.visible,
            cloud,
            rest,
            img.face_id[v, u].astype(np.int32),
            img.barycentric[v, u].astype(np.float32),
            vis.fraction,
            ik_ok,
        )


# ----------------------------------------------------------------------------- correspondence
@dataclass(frozen=True, eq=False)
class Correspondence:
    """Per-node displacement of the visible rest surface, and how each cloud point maps back."""

    visible: np.ndarray
    """(N,) bool nodes with a displacement (visible or matched surface nodes)."""
    displacement: np.ndarray
    """(N, 3) float32 displacement (m) of those nodes, zero elsewhere."""
    point_weights: tuple[np.ndarray, np.ndarray]
    """(P, 3) int node indices and (P, 3) weights: cloud point p corresponds to the rest-surface
    point sum_k w[p, k] X[idx[p, k]] (oracle: the hit face; estimated: one nearest node)."""
    residual: float = 0.0
    iterations: int = 0


def oracle_correspondence(mesh: TetMesh, displacement: np.ndarray, obs: Observation):
    """The simulation's own correspondence: the ray caster's visible nodes and their true
    displacement; each cloud point maps to the surface point its ray hit."""
    vis = np.asarray(obs.visible, dtype=bool)
    u = np.where(vis[:, None], np.asarray(displacement, dtype=np.float32), 0.0).astype(np.float32)
    idx = mesh.faces[obs.hit_faces].astype(np.int64)
    return Correspondence(vis, u, (idx, obs.barycentric.astype(np.float64)))


def registration_available() -> bool:
    """Whether the estimated mode's registration module can be imported."""
    try:
        import dissect_env.sensing.registration  # noqa: F401
    except ImportError:
        return False
    return True


def estimated_correspondence(
    mesh: TetMesh, obs: Observation, viewpoint, init_displacement=None, config=None
) -> Correspondence:
    """Non-rigid registration of the rest surface to the cloud: matched nodes and their
    estimated displacement; each cloud point maps to the nearest matched node (registered)."""
    from scipy.spatial import cKDTree

    from dissect_env.sensing.registration import RegistrationConfig, register_surface

    if config is None:
        config = RegistrationConfig(viewpoint=tuple(float(v) for v in viewpoint))
    reg = register_surface(
        mesh.nodes, mesh.faces, obs.cloud, None, config, init_displacement=init_displacement
    )
    matched = np.asarray(reg.matched, dtype=bool) & mesh.surface_mask()
    u = np.where(matched[:, None], np.asarray(reg.displacement, np.float32), 0.0).astype(np.float32)
    nodes = np.flatnonzero(matched)
    if nodes.size == 0:
        idx = np.zeros((obs.cloud.shape[0], 3), dtype=np.int64)
        w = np.full((obs.cloud.shape[0], 3), np.nan)
    else:
        tree = cKDTree(mesh.nodes[nodes].astype(np.float64) + u[nodes])
        _, near = tree.query(obs.cloud.astype(np.float64))
        idx = np.repeat(nodes[near][:, None], 3, axis=1).astype(np.int64)
        w = np.tile([1.0, 0.0, 0.0], (obs.cloud.shape[0], 1))
    return Correspondence(matched, u, (idx, w), float(reg.residual), int(reg.iterations))


def cloud_error(corr: Correspondence, cloud: np.ndarray, positions: np.ndarray) -> float:
    """Mean distance (m) between cloud points and the corresponding points at `positions`."""
    idx, w = corr.point_weights
    if cloud.shape[0] == 0 or not np.isfinite(w).all():
        return float("nan")
    p = np.einsum("pk,pkc->pc", w, np.asarray(positions, np.float64)[idx])
    return float(np.linalg.norm(cloud.astype(np.float64) - p, axis=1).mean())


# ----------------------------------------------------------------------------- one group
CSV_FIELDS = (
    "phantom",
    "config",
    "start",
    "grasp",
    "lift_mm",
    "mode",
    "status",
    "visible_fraction",
    "visible_nodes",
    "tool_occluded_nodes",
    "cloud_points",
    "ik_ok",
    "corr_error_mm",
    "registration_residual_mm",
    "dsc",
    "tpr",
    "predicted_nodes",
    "contact_nodes",
    "contact_as_attached",
    "ave_mm",
    "ave_same_mm",
    "ave_raw_mm",
    "ave_rest_mm",
    "penetration_mm",
    "reality_newton",
    "twin_converged",
    "same_converged",
    "rest_converged",
)


@dataclass
class GroupResult:
    """The records of one group: one dict per (grasp, lift, mode), intersections, figures."""

    key: str
    records: list[dict] = field(default_factory=list)
    intersections: list[dict] = field(default_factory=list)
    figures: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    rest: list[dict] = field(default_factory=list)
    """Per grasp, the rest equilibrium solve (`rest_equilibrium`): converged, iterations,
    largest displacement (mm), message."""


def _case_rng(cfg: ExperimentConfig, group: Group, grasp: int, step: int):
    g = (PHANTOM_NAMES.index(group.phantom), group.config, STARTS.index(group.start))
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, *g, grasp, step]))


def _grid_scores(pred: np.ndarray, label: np.ndarray) -> tuple[float, float]:
    return float(dice_score(pred[None], label[None])[0]), float(
        true_positive_rate(pred[None], label[None])[0]
    )


class _Twin:
    """Warm-started twin solves along one series (one per attachment source)."""

    def __init__(self, setup: Setup, cfg: ExperimentConfig, device: str):
        self.setup, self.cfg = setup, cfg
        self.solver = StaticSolver(setup.mesh, setup.twin, device=device)
        self.last: dict = {}

    def solve(self, key, fixed: np.ndarray, grasp: int, lift: float, x0=None):
        bcs = twin_bcs(self.setup, fixed, grasp, lift, self.cfg.twin_gravity)
        res = self.solver.solve(bcs, x0 if x0 is not None else self.last.get(key))
        ok = bool(res.converged and np.isfinite(res.displacement).all())
        if ok:
            self.last[key] = res
        return res, ok


def run_group(
    group: Group, cfg: ExperimentConfig, predictor, modes: tuple[str, ...], device: str = "cpu"
) -> GroupResult:
    """Lift every grasp of `group` through every lift; sense, correspond, predict, score."""
    t0 = time.perf_counter()
    setup = make_setup(group, cfg)
    mesh = setup.mesh
    sensor = Sensor(setup, cfg, device)
    reality = StaticSolver(mesh, setup.reality, device=device)
    twin = _Twin(setup, cfg, device)
    grid = predictor.grid
    label = label_grid(mesh, setup.attached, grid).astype(bool)
    surface = mesh.surface_mask()
    out = GroupResult(group.key)
    inter_lift = cfg.intersection_lift
    at_inter: dict[str, list] = {m: [] for m in modes}
    for slot, k in enumerate(group.grasps):
        grasped = setup.grasped[slot]
        base = {"phantom": group.phantom, "config": group.config, "start": group.start, "grasp": k}
        # At rest (lift 0) the grasp holds its nodes where they are, gravity presses the
        # phantom on its support: the rest equilibrium is the AVE's reference state (the
        # undeformed mesh where that solve fails, counted in the report).
        rest = rest_equilibrium(setup, slot, reality)
        out.rest.append({**base, **rest.info})
        u_rest = rest.displacement
        prev = None
        rest_obs = sensor.observe(u_rest, slot, _case_rng(cfg, group, k, 0))
        ave_rest, prev_reg = {}, {}
        for mode in modes:
            if mode == "oracle":
                c = oracle_correspondence(mesh, u_rest, rest_obs)
            else:
                c = estimated_correspondence(mesh, rest_obs, sensor.camera.position)
                prev_reg[mode] = c.displacement
            ave_rest[mode] = cloud_error(c, rest_obs.cloud, mesh.nodes)
        failed_at = None
        for step, lift in enumerate(cfg.lifts, start=1):
            lift_mm = round(lift * 1e3, 3)
            if failed_at is not None:
                for mode in modes:
                    out.records.append(
                        {**base, "lift_mm": lift_mm, "mode": mode, "status": "not_reached"}
                    )
                continue
            res = reality.solve(reality_bcs(setup, slot, lift), prev)
            if not res.converged and prev is not None:  # once more from rest
                res = reality.solve(reality_bcs(setup, slot, lift))
            if not (res.converged and np.isfinite(res.displacement).all()):
                failed_at = lift
                for mode in modes:
                    out.records.append(
                        {
                            **base,
                            "lift_mm": lift_mm,
                            "mode": mode,
                            "status": "reality_not_converged",
                            "reality_newton": res.newton_iterations,
                        }
                    )
                continue
            prev = res
            truth = np.asarray(res.displacement, dtype=np.float32)
            obs = sensor.observe(truth, slot, _case_rng(cfg, group, k, step))
            same, same_ok = twin.solve(("same", slot), setup.attached, slot, lift)
            cf = np.zeros(mesh.num_nodes) if res.contact_force is None else res.contact_force
            contact = (np.linalg.norm(cf, axis=1) > 0) & ~setup.attached
            contact[grasped] = False
            for mode in modes:
                rec = {
                    **base,
                    "lift_mm": lift_mm,
                    "mode": mode,
                    "status": "ok",
                    "visible_fraction": obs.fraction,
                    "visible_nodes": int(obs.visible.sum()),
                    "tool_occluded_nodes": int((obs.visible_without_tool & ~obs.visible).sum()),
                    "cloud_points": int(obs.cloud.shape[0]),
                    "ik_ok": obs.ik_ok,
                    "penetration_mm": res.penetration * 1e3,
                    "reality_newton": res.newton_iterations,
                    "contact_nodes": int(contact.sum()),
                    "rest_converged": rest.converged,
                }
                if mode == "oracle":
                    corr = oracle_correspondence(mesh, truth, obs)
                else:
                    corr = estimated_correspondence(
                        mesh, obs, sensor.camera.position, prev_reg.get(mode)
                    )
                    prev_reg[mode] = corr.displacement
                    rec["registration_residual_mm"] = corr.residual * 1e3
                m = corr.visible
                rec["corr_error_mm"] = (
                    float(np.linalg.norm(corr.displacement[m] - truth[m], axis=1).mean() * 1e3)
                    if m.any()
                    else float("nan")
                )
                if not m.any():
                    rec["status"] = "nothing_matched"
                pred = predictor.predict(mesh, m & surface, corr.displacement)
                pred_grid = pred.attached_grid(cfg.threshold)
                fixed = pred.attached_nodes(cfg.threshold, mesh)
                rec["dsc"], rec["tpr"] = _grid_scores(pred_grid, label)
                rec["predicted_nodes"] = int(fixed.sum())
                rec["contact_as_attached"] = (
                    float(fixed[contact].mean()) if contact.any() else float("nan")
                )
                tw, tw_ok = twin.solve(("pred", mode, slot), fixed, slot, lift)
                rec["twin_converged"], rec["same_converged"] = tw_ok, same_ok
                raw = (
                    cloud_error(corr, obs.cloud, mesh.nodes + tw.displacement) if tw_ok else np.nan
                )
                raw_same = (
                    cloud_error(corr, obs.cloud, mesh.nodes + same.displacement)
                    if same_ok
                    else np.nan
                )
                rec["ave_raw_mm"] = raw * 1e3
                rec["ave_rest_mm"] = ave_rest[mode] * 1e3
                rec["ave_mm"] = (raw - ave_rest[mode]) * 1e3
                rec["ave_same_mm"] = (raw_same - ave_rest[mode]) * 1e3
                if rec["status"] == "ok" and not (tw_ok and same_ok):
                    rec["status"] = "twin_not_converged"
                out.records.append(rec)
                if abs(lift - inter_lift) < 1e-9:
                    at_inter[mode].append(
                        {
                            "slot": slot,
                            "grid": pred_grid,
                            "fixed": fixed,
                            "corr": corr,
                            "cloud": obs.cloud,
                            "ave_rest": ave_rest[mode],
                            "x0": tw if tw_ok else None,
                        }
                    )
                    if slot == 0:
                        out.figures.append(
                            _figure_payload(
                                group,
                                setup,
                                k,
                                lift,
                                rest_obs,
                                obs,
                                pred_grid,
                                label,
                                grid,
                                tw.displacement if tw_ok else None,
                                same.displacement if same_ok else None,
                                rec,
                                mode,
                            )
                        )
    for mode in modes:
        out.intersections.append(
            _intersection(group, setup, twin, label, mode, at_inter[mode], inter_lift)
        )
    out.seconds = time.perf_counter() - t0
    return out


def _intersection(group, setup, twin, label, mode, items, lift) -> dict:
    """The Grasp row sample of one group and mode: intersection of its 4 cm predictions."""
    rec = {
        "phantom": group.phantom,
        "config": group.config,
        "start": group.start,
        "mode": mode,
        "grasps": len(items),
        "lift_mm": round(lift * 1e3, 3),
    }
    if len(items) < 2:
        rec["status"] = f"needs >= 2 grasps at {lift * 1e3:.0f} mm, have {len(items)}"
        return rec
    g = np.logical_and.reduce([it["grid"] for it in items])
    fixed = np.logical_and.reduce([it["fixed"] for it in items])
    rec["dsc"], rec["tpr"] = _grid_scores(g, label)
    errs, failed, first = [], 0, None
    for it in items:
        res, ok = twin.solve(("inter", mode, it["slot"]), fixed, it["slot"], lift, it["x0"])
        if not ok:
            failed += 1
            continue
        raw = cloud_error(it["corr"], it["cloud"], setup.mesh.nodes + res.displacement)
        errs.append(raw - it["ave_rest"])
        if first is None:
            first = (it["cloud"], res.displacement)
    rec["twin_failed"] = failed
    rec["ave_mm"] = float(np.mean(errs) * 1e3) if errs else float("nan")
    rec["status"] = "ok" if not failed else "twin_not_converged"
    rec["_figure"] = {
        "count": np.sum([it["grid"] for it in items], axis=0).astype(np.int16),
        "grid": g,
        "cloud": None if first is None else first[0],
        "twin": None if first is None else first[1],
    }
    return rec


def _figure_payload(
    group, setup, grasp, lift, rest_obs, obs, pred_grid, label, grid, tw, same, rec, mode
):
    from banet.voxelize import voxelize

    mesh = setup.mesh
    sdf = voxelize(mesh, np.zeros_like(mesh.nodes), np.zeros(mesh.num_nodes, bool), grid)[0]
    return {
        "title": f"{group.phantom} c{group.config} {group.start}, grasp {grasp}, "
        f"lift {lift * 1e3:.0f} mm",
        "key": group.key,
        "mode": mode,
        "inside": sdf < grid.voxel_size,
        "label": label,
        "pred": pred_grid,
        "cloud": obs.cloud,
        "nodes": mesh.nodes,
        "tets": mesh.tets,
        "twin": tw,
        "same": same,
        "grasp_xy": np.asarray(PHANTOMS[group.phantom].configs[group.config].grasp_points[grasp]),
        "dsc": rec.get("dsc"),
        "tpr": rec.get("tpr"),
        "ave": rec.get("ave_mm"),
    }


# ----------------------------------------------------------------------------- the whole grid
_WORKER: dict = {}


def _init_worker(weights: str, device: str, threads: int) -> None:
    import torch

    from banet.predict import AttachmentPredictor

    torch.set_num_threads(threads)
    _WORKER["predictor"] = AttachmentPredictor.from_pretrained(weights, device=device)


def _group_task(args) -> tuple[int, GroupResult, tuple[str, ...]]:
    index, group, cfg, modes, device = args
    return index, run_group(group, cfg, _WORKER["predictor"], modes, device), modes


@dataclass
class ExperimentResult:
    """Everything a report needs."""

    config: ExperimentConfig
    modes: tuple[str, ...]
    groups: list[GroupResult]
    seconds: float
    weights: str
    random_weights: bool
    workers: int
    quick: bool = False
    reused: int = 0
    """Group results (per mode) taken from the output folder's cache."""

    @property
    def records(self) -> list[dict]:
        return [r for g in self.groups for r in g.records]

    @property
    def intersections(self) -> list[dict]:
        return [r for g in self.groups for r in g.intersections]


def check_modes(mode: str) -> tuple[str, ...]:
    """Modes "oracle", "estimated" or "both" -> the modes to run; the estimated mode needs the
    registration module, checked here before any work."""
    if mode not in (*MODES, "both"):
        raise ValueError(f"mode: expected one of {(*MODES, 'both')}, got {mode!r}")
    modes = MODES if mode == "both" else (mode,)
    if "estimated" in modes and not registration_available():
        raise ValueError(
            "mode: 'estimated' needs dissect_env.sensing.registration, which cannot be "
            "imported here; run with --mode oracle"
        )
    return modes


def run_experiment(
    cfg: ExperimentConfig,
    weights: str | os.PathLike | None = None,
    random_weights: bool = False,
    mode: str = "both",
    device: str = "cpu",
    workers: int = 1,
    progress: bool = True,
    quick: bool = False,
    out: str | os.PathLike | None = None,
    fresh: bool = False,
    log=None,
) -> ExperimentResult:
    """Run the grid of `cfg`; one task per (phantom, configuration, start).

    With `out`, each finished group's result per mode is saved at once (atomically) under
    ``out/groups`` with the fingerprint of everything it depends on (`group_fingerprint`);
    a later run with the same `out` reuses those whose fingerprint matches and recomputes
    the others (`fresh`: reuses none). `log(text)` receives what was reused and why a cached
    result was recomputed.
    """
    from tqdm import tqdm

    if not isinstance(cfg, ExperimentConfig):
        raise ValueError(f"cfg: expected an ExperimentConfig, got {type(cfg).__name__}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    modes = check_modes(mode)
    if random_weights and weights is not None:
        raise ValueError("weights: give either a weights file or random_weights, not both")
    if weights is not None and not Path(weights).is_file():
        raise FileNotFoundError(f"weights: no weights file at {weights}")
    log = log or (lambda text: None)
    if cfg.threshold is None:  # the model's, resolved here so that the cache fingerprints it
        from banet.predict import DEFAULT_THRESHOLD, model_threshold

        try:
            cut = DEFAULT_THRESHOLD if random_weights else model_threshold(weights)
        except (ValueError, FileNotFoundError) as e:
            raise type(e)(f"weights: {str(e).removeprefix('path: ')}") from e
        cfg = dataclasses.replace(cfg, threshold=cut)
    start = time.perf_counter()
    groups = experiment_grid(cfg)
    wid = weights_id(weights, random_weights, cfg.seed)
    cache = None if out is None else Path(out) / "groups"
    parts: dict[tuple[int, str], dict] = {}
    if cache is not None:
        if fresh:
            log(f"--fresh: not reusing cached group results in {cache}")
        else:
            for i, g in enumerate(groups):
                for m in modes:
                    fp = group_fingerprint(cfg, g, m, wid)
                    part, why = load_group_part(group_path(cache, g, m), fp)
                    if part is not None:
                        parts[i, m] = part
                    elif why is not None:
                        log(f"recomputing {g.key}-{m}: {why}")
    reused = len(parts)
    todo = [(i, g, tuple(m for m in modes if (i, m) not in parts)) for i, g in enumerate(groups)]
    todo = [t for t in todo if t[2]]
    if cache is not None and reused:
        log(f"reusing {reused} of {len(groups) * len(modes)} group results from {cache}")

    def finished(i: int, result: GroupResult, run_modes: tuple[str, ...]) -> None:
        for m in run_modes:
            part = split_group_result(result, m, group_fingerprint(cfg, groups[i], m, wid))
            if cache is not None:
                save_group_part(group_path(cache, groups[i], m), part)
            parts[i, m] = decode_part(*encode_part(part))  # the form a reload gives

    path = None if weights is None else str(weights)
    used = 1
    if todo:
        with contextlib.ExitStack() as stack:
            if random_weights:
                from banet.model import random_weights_file

                path = stack.enter_context(random_weights_file(cfg.seed))
            from banet.predict import AttachmentPredictor

            predictor = AttachmentPredictor.from_pretrained(path, device=device)
            used = min(workers, len(todo))
            bar = tqdm(total=len(todo), desc="phantoms", disable=not progress)
            if used == 1:
                for i, g, run_modes in todo:
                    finished(i, run_group(g, cfg, predictor, run_modes, device), run_modes)
                    bar.update()
            else:
                from banet.predict import shipped_weights_path

                path = str(shipped_weights_path()) if path is None else path
                threads = max(1, (os.cpu_count() or 1) // used)
                tasks = [(i, g, cfg, run_modes, device) for i, g, run_modes in todo]
                # A worker whose set-up raises breaks the executor: every pending task then raises
                # BrokenProcessPool (the worker's traceback is on stderr) instead of hanging.
                with ProcessPoolExecutor(
                    used, mp.get_context("spawn"), _init_worker, (path, device, threads)
                ) as pool:
                    try:
                        for future in as_completed([pool.submit(_group_task, t) for t in tasks]):
                            finished(*future.result())
                            bar.update()
                    except BaseException:
                        pool.shutdown(wait=False, cancel_futures=True)  # not the other groups too
                        raise
            bar.close()
    results = [merge_group_parts(g, [parts[i, m] for m in modes]) for i, g in enumerate(groups)]
    if random_weights:
        label = "random (untrained)"
    else:
        label = str(weights) if weights is not None else str(path or "shipped")
    return ExperimentResult(
        cfg,
        modes,
        results,
        time.perf_counter() - start,
        label,
        random_weights,
        used,
        quick,
        reused=reused,
    )


# ----------------------------------------------------------------------------- resume cache
CACHE_VERSION = 2
"""Bump when a change of the code changes what a group computes (v2: rest equilibrium)."""

_NOT_FINGERPRINTED = ("phantoms", "configs", "starts", "max_grasps", "report_lifts")
"""Config fields that only choose groups (the group's own grasps are fingerprinted) or rows."""


def weights_id(weights, random_weights: bool, seed: int) -> str:
    """What identifies the network: the weights file's SHA-256, or the random network's
    seed (shipped weights: their file's)."""
    import hashlib

    if random_weights:
        return f"random-weights:seed={seed}"
    if weights is None:
        from banet.predict import shipped_weights_path

        weights = shipped_weights_path()
    digest = hashlib.sha256()
    with open(weights, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return f"sha256:{digest.hexdigest()}"


def group_fingerprint(cfg: ExperimentConfig, group: Group, mode: str, weights: str) -> dict:
    """Everything a group's result in `mode` depends on (JSON types): the cache version, the
    group, the mode, the network and every config field but those that select groups or
    rows. The device is left out: CPU and CUDA solve the same problem."""
    config = {
        f.name: getattr(cfg, f.name)
        for f in dataclasses.fields(cfg)
        if f.name not in _NOT_FINGERPRINTED
    }
    fp = {
        "version": CACHE_VERSION,
        "group": {
            "phantom": group.phantom,
            "config": group.config,
            "start": group.start,
            "grasps": list(group.grasps),
        },
        "mode": mode,
        "weights": weights,
        "config": config,
    }
    return json.loads(json.dumps(fp))


def group_path(cache: Path, group: Group, mode: str) -> Path:
    return Path(cache) / f"{group.key}-{mode}.npz"


def _fingerprint_diff(old: dict, new: dict) -> list[str]:
    names = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            names += [f"{key}.{k}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            names.append(key)
    return names


def split_group_result(result: GroupResult, mode: str, fingerprint: dict) -> dict:
    """The part of `result` that belongs to `mode`, as a cacheable dict."""
    return {
        "fingerprint": fingerprint,
        "key": result.key,
        "mode": mode,
        "seconds": result.seconds,
        "records": [r for r in result.records if r["mode"] == mode],
        "intersections": [r for r in result.intersections if r["mode"] == mode],
        "figures": [f for f in result.figures if f.get("mode") == mode],
        "rest": result.rest,
    }


def merge_group_parts(group: Group, parts: list[dict]) -> GroupResult:
    """One group's result from its per-mode parts (in mode order), records ordered as one
    run over all modes gives them: grasp, lift, mode."""
    order = {p["mode"]: n for n, p in enumerate(parts)}
    records = sorted(
        (r for p in parts for r in p["records"]),
        key=lambda r: (group.grasps.index(r["grasp"]), r["lift_mm"], order[r["mode"]]),
    )
    return GroupResult(
        group.key,
        records,
        [r for p in parts for r in p["intersections"]],
        [f for p in parts for f in p["figures"]],
        max(p["seconds"] for p in parts),
        parts[0]["rest"],
    )


def _plain(value, arrays: dict):
    """JSON-able copy of `value`; arrays move into `arrays` (named a0, a1, ...)."""
    if isinstance(value, np.ndarray):
        name = f"a{len(arrays)}"
        arrays[name] = value
        return {"__array__": name}
    if isinstance(value, dict):
        return {str(k): _plain(v, arrays) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v, arrays) for v in value]
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _unplain(value, arrays):
    if isinstance(value, dict):
        if set(value) == {"__array__"}:
            return arrays[value["__array__"]]
        return {k: _unplain(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_unplain(v, arrays) for v in value]
    return value


def encode_part(part: dict) -> tuple[str, dict]:
    arrays: dict = {}
    meta = json.dumps(_plain(part, arrays))
    return meta, arrays


def decode_part(meta: str, arrays: dict) -> dict:
    return _unplain(json.loads(meta), arrays)


def save_group_part(path: Path, part: dict) -> None:
    """One group's result in one mode as a pickle-free ``.npz`` (JSON `meta` + arrays),
    written atomically: a reader finds the complete file or none."""
    meta, arrays = encode_part(part)
    atomic_savez(path, meta=np.frombuffer(meta.encode(), dtype=np.uint8), **arrays)


def load_group_part(path: Path, fingerprint: dict) -> tuple[dict | None, str | None]:
    """The cached part at `path` if its fingerprint is `fingerprint`; else None and why
    (None when there is no file)."""
    if not path.is_file():
        return None, None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta = z["meta"].tobytes().decode()
        part = decode_part(meta, arrays)
        old = part["fingerprint"]
    except Exception as e:  # a file of an older layout or damaged: recompute it
        return None, f"cached file unreadable ({type(e).__name__}: {e})"
    if old != fingerprint:
        changed = ", ".join(_fingerprint_diff(old, fingerprint))
        return None, f"cached result has a different fingerprint ({changed})"
    return part, None
