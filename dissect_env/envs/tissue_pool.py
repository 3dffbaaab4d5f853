"""A pool of random tissues meshed once, drawn from at every reset: cheap resets.

Meshing a random flap (`generate_tissue`, paper III-A) and placing it in the scene is about
90 % of a `TissueRetraction-v0` reset (about 50 of 57 ms on the 2-core machine). A
`TissuePool` meshes K flaps once (optionally in spawned worker processes) and a
`PooledRetractionEnv` draws its tissue from them; everything else of an episode is drawn fresh
from the episode's generator as in `TissueRetractionEnv`: which flap and which of its two
placements (long axis towards or away from the camera), the attachments (Eq. 1 region, new
weights, centre jitter and Perlin field), the material and the tool's start. What depends on a
placed mesh alone (surface edges, underside rim, geodesic factorization, FEM topology) is then
computed once per flap and placement instead of once per episode.

Seeds. Flap j of a pool is the first success of ``generate_tissue(tissue_config,
default_rng(SeedSequence(seed, spawn_key=(j, attempt))))`` for attempt = 0, 1, ... (a draw the
mesher rejects, or one without an underside rim, is redrawn), so a pool depends on
(size, seed, tissue_config) only, never on the number of workers or the order they finish
in. An episode is a function of the pool and of the episode's seed: the same pool and the same
reset seed give the same episode; unseeded resets continue the env's generator as usual. A pool
of K flaps shows an agent K shapes (2K placements) but new attachments, materials and starts
every episode; the episodes of a pool differ from those of the pool-less env with the same seed.

    pool = TissuePool(256, seed=0, workers=8)
    env = PooledRetractionEnv(pool)                # a TissueRetractionEnv that draws from it
    venv = gym.make_vec("TissueRetraction-v0", num_envs=256, tissue_pool=256)  # the same, batched
"""

from __future__ import annotations

import numpy as np

from dissect_env.envs.layout import (
    Layout,
    long_axis,
    make_layout,
    mesh_geometry,
    place,
    sample_attachments,
)
from dissect_env.envs.retraction import (
    _LAYOUT_ATTEMPTS,
    TissueRetractionConfig,
    TissueRetractionEnv,
    default_config,
)
from dissect_env.tissue import TetMesh, TissueConfig, generate_tissue

_ENTRY_ATTEMPTS = 16


def _entry_rng(seed: int, index: int, attempt: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, attempt)))


def _usable(mesh: TetMesh | None) -> bool:
    """A flap the layout can attach: its underside has a rim (turning it about z keeps that)."""
    return mesh is not None and mesh_geometry(mesh).rim.size > 0


def _try_generate(config: TissueConfig, rng: np.random.Generator) -> TetMesh | None:
    try:
        return generate_tissue(config, rng)
    except ValueError:  # MeshError is a ValueError: the mesher rejected this shape
        return None


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")
    return int(value)


class TissuePool:
    """K random flaps meshed once from `seed`; see the module docstring.

    Args:
        size: K, number of flaps (>= 1).
        seed: int >= 0; the pool is a function of (size, seed, tissue_config).
        tissue_config: ranges of the flaps (default: TissueRetraction-v0's).
        workers: 0 (default) meshes in this process; W > 0 in W spawned worker processes
            (the same pool, faster on a machine with idle cores: each worker imports the
            mesher, about 1 s).
    """

    def __init__(
        self,
        size: int,
        seed: int = 0,
        tissue_config: TissueConfig | None = None,
        workers: int = 0,
    ):
        self.size = _check_int("size", size, 1)
        self.seed = _check_int("seed", seed, 0)
        self.workers = _check_int("workers", workers, 0)
        if tissue_config is None:
            tissue_config = default_config().tissue_config
        if not isinstance(tissue_config, TissueConfig):
            raise ValueError(
                f"tissue_config: expected a TissueConfig, got {type(tissue_config).__name__}"
            )
        self.tissue_config = tissue_config
        self.meshes: tuple[TetMesh, ...] = tuple(self._generate())
        self._placed: dict[tuple[int, bool, float], TetMesh] = {}

    def __len__(self) -> int:
        return self.size

    def _generate(self) -> list[TetMesh]:
        out: list[TetMesh | None] = [None] * self.size
        pending = list(range(self.size))
        executor = None
        if self.workers > 0 and self.size > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            executor = ProcessPoolExecutor(
                min(self.workers, self.size),
                mp_context=multiprocessing.get_context("spawn"),
            )
        try:
            for attempt in range(_ENTRY_ATTEMPTS):
                meshes = self._draw(executor, pending, attempt)
                failed = []
                for j, mesh in zip(pending, meshes, strict=True):
                    if _usable(mesh):
                        out[j] = mesh
                    else:
                        failed.append(j)
                pending = failed
                if not pending:
                    return out
        finally:
            if executor is not None:
                executor.shutdown(cancel_futures=True)
        raise RuntimeError(
            f"tissue_config: no usable flap in {_ENTRY_ATTEMPTS} draws for pool entries "
            f"{pending[:5]}; check the config"
        )

    def _draw(self, executor, indices: list[int], attempt: int) -> list[TetMesh | None]:
        """Attempt `attempt` of the flaps `indices` (None where the mesher rejected it)."""
        rngs = [_entry_rng(self.seed, j, attempt) for j in indices]
        if executor is None:
            return [_try_generate(self.tissue_config, rng) for rng in rngs]
        # The workers run `generate_tissue` itself (not a function of this module), so that
        # they import the mesher only, not torch and Warp.
        futures = [executor.submit(generate_tissue, self.tissue_config, rng) for rng in rngs]
        out = []
        for f in futures:
            exc = f.exception()
            if exc is not None and not isinstance(exc, ValueError):
                raise exc
            out.append(None if exc is not None else f.result())
        return out

    def placed(self, index: int, towards: bool, azimuth: float) -> TetMesh:
        """Flap `index` turned so that its long axis (+ if `towards`, else -) points at
        `azimuth` and centred at the origin (kept: the same object every time)."""
        key = (int(index), bool(towards), float(azimuth))
        mesh = self._placed.get(key)
        if mesh is None:
            raw = self.meshes[key[0]]
            mesh = place(raw, long_axis(raw) * (1.0 if towards else -1.0), azimuth)
            self._placed[key] = mesh
        return mesh

    def prepare(self, azimuth: float) -> None:
        """Place every flap both ways for `azimuth` and fill the per-mesh caches (geometry,
        geodesics, FEM topology) now rather than at the first reset that draws it."""
        from dissect_env.sim.assembly import mesh_topology

        for index in range(self.size):
            for towards in (True, False):
                mesh = self.placed(index, towards, azimuth)
                mesh_geometry(mesh).geodesics  # noqa: B018
                mesh_topology(mesh)

    def layout(
        self,
        rng: np.random.Generator,
        fraction: tuple[float, float],
        azimuth: float,
        jitter: float,
    ) -> Layout:
        """A layout of a pool flap drawn from `rng`: flap, placement, then attachments as
        `layout.random_layout` draws them (redrawn, from the same stream, if the attachments
        come out without a dissection line)."""
        for _ in range(_LAYOUT_ATTEMPTS):
            index = int(rng.integers(self.size))
            mesh = self.placed(index, bool(rng.random() < 0.5), azimuth)
            try:
                attached = sample_attachments(mesh, rng, fraction, azimuth, jitter)
            except ValueError:
                continue
            layout = make_layout(mesh, attached, f"pool:{index}")
            if layout.line.any():
                return layout
        raise RuntimeError(f"reset: no usable layout in {_LAYOUT_ATTEMPTS} draws from the pool")


def check_pool(pool: TissuePool, config: TissueRetractionConfig) -> None:
    """ValueError unless `pool` can serve episodes of `config`."""
    if not isinstance(pool, TissuePool):
        raise ValueError(f"tissue_pool: expected a TissuePool, got {type(pool).__name__}")
    if config.tissue != "random":
        raise ValueError(f"tissue_pool: only for tissue='random', got tissue={config.tissue!r}")
    if pool.tissue_config != config.tissue_config:
        raise ValueError("tissue_pool: built for another tissue_config than the env's")


class PooledRetractionEnv(TissueRetractionEnv):
    """`TissueRetractionEnv` whose flaps come from a `TissuePool` (see the module docstring).

    Args:
        pool: the TissuePool (None: draw fresh flaps as `TissueRetractionEnv`; the vector env
            sets `pool` after building its sub-envs).
        config, render_mode, psm, overrides: as `TissueRetractionEnv`.
    """

    def __init__(
        self,
        pool: TissuePool | None,
        config: TissueRetractionConfig | None = None,
        render_mode: str | None = None,
        *,
        psm=None,
        **overrides,
    ):
        super().__init__(config, render_mode, psm=psm, **overrides)
        if pool is not None:
            check_pool(pool, self.config)
        self.pool = pool

    def _sample_layout(self, rng: np.random.Generator) -> Layout:
        if self.pool is None:
            return super()._sample_layout(rng)
        cfg = self.config
        return self.pool.layout(rng, cfg.attached_fraction, cfg.camera_azimuth, cfg.layout_jitter)
