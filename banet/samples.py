"""One BA-Net training sample, simulated end to end as in the paper's Section III-A.

A random tissue; an attachment region of 5-50 % of the lowest surface's nodes (Eq. 1, see
`SampleConfig.attachment_side`); a material with
E in 3-30 kPa and Poisson's ratio in 0.40-0.45; a grasp at a random surface point of the
free part (surface nodes within 4-10 mm) pulled by a force of random magnitude and direction; a
static solve; a visible part of 10-100 % of the deformed surface (Eq. 1 on the deformed
positions); the displacement of the visible surface nodes, zero elsewhere; and the voxel grids.

Force: its direction is uniform in a cone of `force_cone` half-angle around the outward normal
at the grasp centre (a grasper pulls tissue away from itself, never pushes it into the
anatomy). Its magnitude is random but scaled to the sample: a linear-elastic solve with a unit
force gives the grasp centre's compliance c (m/N), and the magnitude is ``d / c`` with the
target d drawn uniformly from `target_displacement`. The force thus does not reveal the
stiffness, the attachment layout or the tissue's size, and the displacement distribution is
controlled: nonlinear StVK stiffening makes the actual displacement somewhat smaller than d, and
the default range puts the median displacement of the grasp centre near the paper's 38.8 mm
(`banet generate` prints it).

Material law: the paper uses St Venant-Kirchhoff; our default is the compressible Neo-Hookean
with a log volume barrier ("neohookean_log"), and `model="stvk"` gives the paper's law.
Measured on 16-24 samples of seed 1 (see the README): force-driven StVK grasps saturate (StVK
stiffens with the cube of the stretch) at a median grasp displacement of 11-17 mm where
Neo-Hookean reaches 42 mm for the same forces, and pushing StVK further makes its hinge elements
collapse (StVK's stress vanishes under strong compression): 50-75 % of the solves then fail or
end with inverted tets. Neo-Hookean reaches the paper's displacements with valid elements (the
barrier variant solved 69 of 72 samples of seed 1 where the stable Neo-Hookean without the log
term solved 54), so training data uses it.

Phases: `make_sample` is `setup_grasp` (everything up to the force, incl. the compliance
probe), `solve_grasp` (the nonlinear solve) and `grasp_result` + `finish_sample` (view, voxels,
labels). `banet generate` runs them separately so that one `solve_grasps` (a BatchSolver) covers
many samples on a GPU; the sample's generator travels in `GraspSetup.rng`, so the draws and the
sample are the same either way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from banet.grid import GridSpec
from banet.voxelize import label_grid, voxelize
from dissect_env.sim import (
    BatchSolver,
    BoundaryConditions,
    Material,
    SolveResult,
    StaticSolver,
    force_grasp,
    select_grasp_nodes,
)
from dissect_env.tissue import (
    ATTACHMENT_BOUNDS,
    VISIBLE_BOUNDS,
    TetMesh,
    TissueConfig,
    generate_tissue,
    sample_region,
)

Range = tuple[float, float]


@dataclass(frozen=True)
class SampleConfig:
    """Ranges of one simulated sample (lengths in metres, moduli in pascals, angles radians)."""

    tissue: TissueConfig = field(default_factory=TissueConfig)
    attached_fraction: Range = (0.05, 0.50)
    attachment_side: str = "bottom"
    """Where the attachments lie. "bottom": a region of `attached_fraction` of the lowest
    surface's nodes (a flap lies on the anatomy beneath it); this is the reading of III-A that
    reproduces Table I's *All* baseline (fixing the lowest surface: TPR 93 %, DSC 0.42, i.e.
    attachments inside the lowest surface, covering about a quarter of it). "any": a region of
    that share of all surface nodes around any surface node (half of them on top)."""
    visible_fraction: Range = (0.10, 1.00)
    young: Range = (3e3, 30e3)
    poisson: Range = (0.40, 0.45)
    model: str = "neohookean_log"
    """Material law of the ground truth ("stvk" is the paper's; see the module docstring)."""
    max_newton_iterations: int = 80
    """Newton budget of a solve; a sample that needs more is dropped (fails fast)."""
    grasp_radius: Range = (0.004, 0.010)
    min_grasped_nodes: int = 3
    target_displacement: Range = (0.012, 0.100)
    """Linearized displacement of the grasp centre that sets the force magnitude, metres."""
    force_cone: float = np.pi / 3
    min_attached_distance: float = 0.006
    """The grasp centre keeps at least this straight-line distance from every attached node."""

    def __post_init__(self) -> None:
        for name in ("attached_fraction", "visible_fraction"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 1:
                raise ValueError(f"{name}: expected a range within (0, 1], got {(lo, hi)}")
        for name in ("young", "poisson", "grasp_radius", "target_displacement"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: expected a positive range, got {(lo, hi)}")
        if self.attachment_side not in ("bottom", "any"):
            raise ValueError(
                f"attachment_side: expected 'bottom' or 'any', got {self.attachment_side!r}"
            )
        if not 0 <= self.force_cone <= np.pi / 2:
            raise ValueError(f"force_cone: expected an angle in [0, pi/2], got {self.force_cone}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SampleConfig:
        """The config `to_dict` gave, also after a JSON round trip (lists back to tuples)."""

        def fields_of(d: dict) -> dict:
            return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

        kw = fields_of(data)
        kw["tissue"] = TissueConfig(**fields_of(data.get("tissue", {})))
        return cls(**kw)


class SampleFailed(RuntimeError):
    """The sample cannot be used (no free grasp point, solver did not converge); it is dropped."""


def _cone_direction(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """A unit vector uniform on the spherical cap of `half_angle` around `axis`."""
    cos_t = rng.uniform(np.cos(half_angle), 1.0)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    sin_t = np.sqrt(1.0 - cos_t**2)
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    return cos_t * a + sin_t * (np.cos(phi) * u + np.sin(phi) * v)


def sample_rng(seed: int, attempt: int) -> np.random.Generator:
    """The generator of attempt `attempt` of a dataset with base `seed` (disjoint streams)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(attempt)]))


@dataclass(frozen=True)
class GraspSetup:
    """A sample up to its nonlinear solve (phase a): what the solve needs and what comes after.

    `rng` is the sample's generator in the state the setup left it, so that the finish phase
    (`finish_sample`) draws what the one-call path draws, in whatever process it runs (None
    for a sample rebuilt from a pack, whose draws are all recorded; see `banet.packs`).
    """

    mesh: TetMesh
    attached: np.ndarray
    material: Material
    grasp_center: int
    grasped: np.ndarray
    force: np.ndarray
    """(3,) float64 total grasp force, newtons."""
    bcs: BoundaryConditions
    rng: np.random.Generator | None


@dataclass(frozen=True)
class SimulatedGrasp:
    """The simulated part of a sample, before the view is chosen: its setup solved."""

    setup: GraspSetup
    displacement: np.ndarray
    """(N, 3) float32 static displacement, metres."""
    stats: dict


def _pick_grasp(
    config: SampleConfig, mesh: TetMesh, attached: np.ndarray, rng: np.random.Generator
) -> tuple[int, np.ndarray]:
    """The grasp centre (a surface node far enough from the attachments) and grasped nodes."""
    x = mesh.nodes.astype(np.float64)
    d_att = np.linalg.norm(x[mesh.surface_nodes][:, None] - x[attached][None], axis=2).min(1)
    free = mesh.surface_nodes[d_att >= config.min_attached_distance]
    if free.size == 0:
        raise SampleFailed("no surface node far enough from the attachments to grasp")
    center = int(rng.choice(free))
    radius = float(rng.uniform(*config.grasp_radius))
    grasped = select_grasp_nodes(mesh, x[center], radius)
    grasped = grasped[~attached[grasped]]
    if grasped.size < config.min_grasped_nodes:
        raise SampleFailed(f"only {grasped.size} nodes within the grasp radius")
    return center, grasped


def _compliance(
    mesh: TetMesh,
    material: Material,
    fixed: np.ndarray,
    grasped: np.ndarray,
    center: int,
    direction: np.ndarray,
    device: str,
) -> float:
    """Grasp-centre displacement per newton along `direction` of the linear-elastic tissue."""
    linear = Material(material.young, material.poisson, model="linear")
    probe = 1e-6 * material.young * direction  # small enough for any mesh to stay valid
    unit = StaticSolver(mesh, linear, device=device).solve(force_grasp(mesh, fixed, grasped, probe))
    compliance = float(np.linalg.norm(unit.displacement[center])) / float(np.linalg.norm(probe))
    if not (unit.converged and compliance > 0):
        raise SampleFailed("linear compliance solve failed")
    return compliance


def setup_grasp(config: SampleConfig, rng: np.random.Generator, device: str = "cpu") -> GraspSetup:
    """Phase (a): tissue, attachments, material, grasp, direction, the linear compliance probe
    and the force magnitude drawn from it (raises SampleFailed to drop the sample)."""
    mesh = generate_tissue(config.tissue, rng)
    frac = float(rng.uniform(*config.attached_fraction))
    side = mesh.bottom_nodes() if config.attachment_side == "bottom" else None
    attached = sample_region(mesh, frac, rng, bounds=ATTACHMENT_BOUNDS, within=side)
    material = Material(
        young=float(rng.uniform(*config.young)),
        poisson=float(rng.uniform(*config.poisson)),
        model=config.model,
    )
    center, grasped = _pick_grasp(config, mesh, attached, rng)
    direction = _cone_direction(mesh.vertex_normals()[center], config.force_cone, rng)
    fixed = np.flatnonzero(attached)
    compliance = _compliance(mesh, material, fixed, grasped, center, direction, device)
    total = float(rng.uniform(*config.target_displacement)) / compliance * direction
    bcs = force_grasp(mesh, fixed, grasped, total)
    return GraspSetup(mesh, attached, material, center, grasped, total, bcs, rng)


def newton_overrides(config: SampleConfig) -> dict:
    """Solver option overrides of the nonlinear grasp solve (shared by the single and batched
    paths, so that both solve the same problem)."""
    return {"max_iterations": config.max_newton_iterations}


def solve_grasp(config: SampleConfig, setup: GraspSetup, device: str = "cpu") -> SolveResult:
    """Phase (b), one tissue: the nonlinear force-driven static solve."""
    solver = StaticSolver(setup.mesh, setup.material, device=device, **newton_overrides(config))
    return solver.solve(setup.bcs)


def solve_grasps(
    config: SampleConfig, setups: Sequence[GraspSetup], device: str = "cpu"
) -> list[SolveResult]:
    """Phase (b), many tissues in one `BatchSolver` call (on CPU each result equals
    `solve_grasp`'s); one SolveResult per setup, in order."""
    if not setups:
        return []
    solver = BatchSolver(
        [s.mesh for s in setups],
        [s.material for s in setups],
        device=device,
        **newton_overrides(config),
    )
    return solver.solve([s.bcs for s in setups])


def grasp_result(setup: GraspSetup, res: SolveResult) -> SimulatedGrasp:
    """The SimulatedGrasp of a solved setup (raises SampleFailed when the solve failed)."""
    stats = {
        "converged": bool(res.converged),
        "newton_iterations": int(res.newton_iterations),
        "linear_iterations": int(res.linear_iterations),
        "residual": float(res.residual),
    }
    if not res.converged:
        raise SampleFailed(f"static solve did not converge: {stats}")
    return SimulatedGrasp(setup, np.asarray(res.displacement, np.float32), stats)


def simulate_grasp(
    config: SampleConfig, rng: np.random.Generator, device: str = "cpu"
) -> SimulatedGrasp:
    """Tissue, attachments, material, grasp and the force-driven static solve."""
    setup = setup_grasp(config, rng, device)
    return grasp_result(setup, solve_grasp(config, setup, device))


def finish_sample(
    config: SampleConfig,
    sim: SimulatedGrasp,
    rng: np.random.Generator,
    grid: GridSpec | None = None,
) -> dict[str, np.ndarray]:
    """Phase (c): visible region, shown displacement, voxel grids and labels, as the arrays a
    shard stores; `rng` continues the stream `simulate_grasp` / `setup_grasp` used."""
    mesh = sim.setup.mesh
    deformed = mesh.nodes + sim.displacement
    vis_frac = float(rng.uniform(*config.visible_fraction))
    visible = sample_region(mesh, vis_frac, rng, bounds=VISIBLE_BOUNDS, positions=deformed)
    return sample_arrays(sim, visible, grid)


def sample_arrays(
    sim: SimulatedGrasp, visible: np.ndarray, grid: GridSpec | None = None
) -> dict[str, np.ndarray]:
    """The arrays a shard stores for a simulated grasp seen through the `visible` nodes: the
    simulation's record, the network input (`voxelize`) and the label grid."""
    grid = GridSpec() if grid is None else grid
    setup = sim.setup
    mesh = setup.mesh
    shown = np.where(visible[:, None], sim.displacement, 0.0).astype(np.float32)
    grid_input = voxelize(mesh, shown, visible, grid)
    if not np.isfinite(grid_input).all() or np.abs(grid_input).max() > 6e4:
        raise SampleFailed("voxel grid not representable in float16")
    return {
        "nodes": mesh.nodes,
        "tets": mesh.tets,
        "attached": setup.attached,
        "visible": visible,
        "displacement": sim.displacement,
        "young": np.float32(setup.material.young),
        "poisson": np.float32(setup.material.poisson),
        "material_model": np.array(setup.material.model),
        "grasp_center": np.int32(setup.grasp_center),
        "grasped": setup.grasped,
        "grasp_force": setup.force.astype(np.float32),
        "converged": np.bool_(sim.stats["converged"]),
        "newton_iterations": np.int32(sim.stats["newton_iterations"]),
        "linear_iterations": np.int32(sim.stats["linear_iterations"]),
        "residual": np.float32(sim.stats["residual"]),
        "input": grid_input.astype(np.float16),
        "label": label_grid(mesh, setup.attached, grid)[None],
    }


def make_sample(
    config: SampleConfig,
    rng: np.random.Generator,
    device: str = "cpu",
    grid: GridSpec | None = None,
) -> dict[str, np.ndarray]:
    """A full sample as the arrays a shard stores (raises SampleFailed to drop it)."""
    return finish_sample(config, simulate_grasp(config, rng, device), rng, grid)
