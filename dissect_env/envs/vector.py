"""Many retraction tasks at once: one batched FEM solve and one batched IK per step.

`TissueRetractionVectorEnv` is a Gymnasium `VectorEnv` (what ``gym.make_vec(
"TissueRetraction-v0", num_envs=N)`` returns): each step moves all arms with one IK call, solves
the static equilibrium of every grasped tissue in one `BatchSolver` call (on `config.device`,
the GPU when "cuda"), then senses all tasks together: one ray-cast launch for the
visibilities of all sub-envs (`sensing.scene.BatchVisibility`, on `config.device`), one
pass over their concatenated tets for the strains and one over their faces for the tool-tip
distances; rewards and observations then come from `TissueRetractionEnv`'s own code. The
batched sensing does the single env's arithmetic element by element, so one sub-env with the
same seed gives the same episode as the single env (``batch_sensing=False`` senses one sub-env
at a time, for comparison). Sub-envs reset on their own (autoreset "SameStep" by default, the
final observation in ``info["final_obs"]``) or by mask: ``reset(options={"reset_mask": m})``.

`SB3VecEnv` adapts any Gymnasium vector env with "SameStep" autoreset to Stable-Baselines3's
`VecEnv` interface (which does not accept Gymnasium's `VectorEnv`).

Resets. A reset with a new random flap costs about 57 ms of CPU (2-core machine), 90 % of it
meshing and placing the flap; with hundreds of sub-envs and episodes of a few dozen steps the
resets, not the batched solves, would set the pace. Two options make them cheap:

- ``tissue_pool=K`` (an int, or a prebuilt `dissect_env.envs.tissue_pool.TissuePool`): K flaps
  are meshed once at construction (``tissue_pool_seed``, default 0; in
  ``tissue_pool_workers`` spawned processes, default 0 = in this one), and every reset draws a
  flap and its placement from them, with new attachments, material and tool start (about
  10 ms). Episodes are then a function of (K, tissue_pool_seed, the reset seed): the same
  arguments and seed give the same episodes; they differ from those of the pool-less env.
- ``resample_tissue=False``: every sub-env keeps its first mesh and material for all its
  episodes (new attachments and tool start each episode).

The batched solves go through a `dissect_env.envs.slot_solver.SlotSolver` (one slot per
sub-env), rebuilt only when a sub-env that must solve holds a tissue it was not built with.
`reset_seconds`, `resets`, `build_seconds`, `solver_builds` and `solve_seconds` count where the
time goes.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array

from dissect_env.envs.base import _TOOL, tool_points_batch
from dissect_env.envs.geometry import closest_points_on_triangles
from dissect_env.envs.retraction import TissueRetractionConfig, TissueRetractionEnv
from dissect_env.envs.slot_solver import SlotSolver, SlotTissue
from dissect_env.envs.tissue_pool import PooledRetractionEnv, TissuePool, check_pool
from dissect_env.sensing.scene import BatchVisibility

# Reset-info entries whose shape differs between tissues: kept as object arrays.
_PER_TISSUE = ("mesh", "attached", "dissection_line", "source")


class TissueRetractionVectorEnv(VectorEnv):
    """`num_envs` retraction tasks stepped together; see the module docstring.

    Args:
        num_envs: number of sub-envs.
        config: their `TissueRetractionConfig` (default `default_config()`); keyword overrides
            replace fields (e.g. ``device="cuda"``).
        autoreset_mode: "SameStep" (default), "NextStep" or "Disabled" (reset by mask).
        resample_tissue: draw a new tissue at every reset (True) or keep each sub-env's first.
        tissue_pool: None (default: every reset meshes a new flap), K >= 1 (draw the flaps from
            a pool of K meshed once) or a `TissuePool` (shared, e.g. between vector envs).
        tissue_pool_seed: seed of the pool of K flaps (int >= 0, default 0).
        tissue_pool_workers: processes that mesh the pool (0, default: this one).
        render_mode: None or "rgb_array" (a tuple of frames, one per sub-env).
        batch_sensing: compute the visibility, strain and surface distance of all sub-envs
            together (default; the same results as one sub-env at a time, which False does).
        prepare_pool: place every pool flap and fill its caches (geodesics, FEM topology) now
            (True, default: the resets then cost the same all along) or when a reset first
            draws it (False: a faster start where few of the flaps will be drawn, as in a
            shard of the sharded env; the episodes are the same).
    """

    def __init__(
        self,
        num_envs: int = 1,
        config: TissueRetractionConfig | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.SAME_STEP,
        resample_tissue: bool = True,
        tissue_pool: int | TissuePool | None = None,
        tissue_pool_seed: int = 0,
        tissue_pool_workers: int = 0,
        render_mode: str | None = None,
        batch_sensing: bool = True,
        prepare_pool: bool = True,
        **overrides,
    ):
        if not (isinstance(num_envs, int) and num_envs >= 1):
            raise ValueError(f"num_envs: expected an int >= 1, got {num_envs!r}")
        _check_pool_args(tissue_pool, tissue_pool_seed, tissue_pool_workers)
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError as exc:
            raise ValueError(
                f"autoreset_mode: expected one of {[m.value for m in AutoresetMode]}, "
                f"got {autoreset_mode!r}"
            ) from exc
        make = TissueRetractionEnv if tissue_pool is None else _pooled
        first = make(config, render_mode=render_mode, **overrides)
        # The sub-envs share the first one's arm model (read-only; 50 ms each to build).
        self.envs = [first] + [
            make(config, render_mode=render_mode, psm=first.psm, **overrides)
            for _ in range(num_envs - 1)
        ]
        if tissue_pool is not None and first.config.tissue != "random":
            raise ValueError(
                f"tissue_pool: only for tissue='random', got tissue={first.config.tissue!r}"
            )
        self.pool_seconds = 0.0
        if tissue_pool is not None:
            start = time.perf_counter()
            if isinstance(tissue_pool, TissuePool):
                check_pool(tissue_pool, first.config)
            else:
                tissue_pool = TissuePool(
                    tissue_pool, tissue_pool_seed, first.config.tissue_config, tissue_pool_workers
                )
            if prepare_pool:
                tissue_pool.prepare(first.config.camera_azimuth)
            self.pool_seconds = time.perf_counter() - start
        self.tissue_pool: TissuePool | None = tissue_pool
        for env in self.envs:
            env._own_solver = False
            if tissue_pool is not None:
                env.pool = tissue_pool
        self.config = first.config
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.resample_tissue = bool(resample_tissue)
        self.metadata = {**first.metadata, "autoreset_mode": mode}
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._obs = create_empty_array(self.single_observation_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._ready = np.zeros(num_envs, dtype=bool)
        # Where the batched solves happen: here, or in the parent of a sharded env's shards.
        self._slots: SlotSolver | Any = SlotSolver(num_envs, self.config.device, self.config.solver)
        self.reset_seconds = 0.0
        self.resets = 0
        self.sense_seconds = 0.0
        self.batch_sensing = bool(batch_sensing)
        self._visibility = BatchVisibility(self.config.device)
        self._strains = _BatchStrain()
        self._distances = _BatchSurfaceDistance()

    # ------------------------------------------------------------------ helpers
    def _merge(self, infos: dict, info: dict, i: int) -> dict:
        for key in _PER_TISSUE:
            if key in info and key not in infos:
                infos[key] = np.full(self.num_envs, None, dtype=object)
        return self._add_info(infos, info, i)

    def _reset_one(self, i: int, seed: int | None, options: dict | None):
        env = self.envs[i]
        opts = dict(options or {})
        if not self.resample_tissue and env.layout is not None:
            opts["keep_mesh"] = True
        start = time.perf_counter()
        obs, info = env.reset(seed=seed, options=opts)
        self.reset_seconds += time.perf_counter() - start
        self.resets += 1
        self._ready[i] = True
        return obs, info

    def _update_slots(self) -> None:
        """Give the slot solver the tissue of every sub-env that changed tissue."""
        for i, e in enumerate(self.envs):
            if not self._slots.holds(i, e.mesh, e.material):
                self._slots.set_tissue(i, SlotTissue(e.mesh, e.material))

    # The slot solver's counters, under the names the benchmarks read (and zero).
    solve_seconds = property(
        lambda self: self._slots.solve_seconds,
        lambda self, v: setattr(self._slots, "solve_seconds", v),
    )
    build_seconds = property(
        lambda self: self._slots.build_seconds,
        lambda self, v: setattr(self._slots, "build_seconds", v),
    )
    solver_builds = property(
        lambda self: self._slots.builds, lambda self, v: setattr(self._slots, "builds", v)
    )

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Reset all sub-envs, or those of ``options["reset_mask"]`` ((num_envs,) bool)."""
        options = dict(options or {})
        mask, seeds = parse_reset(self.num_envs, seed, options.pop("reset_mask", None))
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        infos: dict[str, Any] = {}
        obs_list = []
        for i in range(self.num_envs):
            if mask[i]:
                obs_i, info_i = self._reset_one(i, seeds[i], options)
                infos = self._merge(infos, info_i, i)
            else:
                obs_i = self.envs[i]._observation()
            obs_list.append(obs_i)
        self._autoreset[mask] = False
        self._obs = concatenate(self.single_observation_space, obs_list, self._obs)
        return _copy(self._obs), infos

    def step(self, actions):
        if not self._ready.all():
            raise RuntimeError("step: call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, 4):
            raise ValueError(f"actions: expected shape ({self.num_envs}, 4), got {actions.shape}")
        mode = self.metadata["autoreset_mode"]
        n = self.num_envs
        rewards = np.zeros(n, dtype=np.float64)
        terms = np.zeros(n, dtype=bool)
        truncs = np.zeros(n, dtype=bool)
        infos: dict[str, Any] = {}
        obs_list: list = [None] * n
        stepping = np.ones(n, dtype=bool)
        if mode == AutoresetMode.NEXT_STEP and self._autoreset.any():
            for i in np.flatnonzero(self._autoreset):
                obs_list[i], info_i = self._reset_one(i, None, None)
                infos = self._merge(infos, info_i, i)
            stepping = ~self._autoreset
        elif mode == AutoresetMode.DISABLED and self._autoreset.any():
            raise RuntimeError(
                "step: some sub-envs ended; reset them with options={'reset_mask': ...}"
            )
        idx = np.flatnonzero(stepping)
        finished = []
        if idx.size:  # (NextStep: every sub-env may be resetting in this step)
            pending = self._begin(idx, actions)
            results = self._solve_all(idx, pending)
            finished = self._finish_all(idx, pending, results)
        for k, i in enumerate(idx):
            obs_i, r, te, tr, info_i = finished[k]
            rewards[i], terms[i], truncs[i] = r, te, tr
            if mode == AutoresetMode.SAME_STEP and (te or tr):
                infos = self._merge(infos, {"final_obs": obs_i, "final_info": info_i}, i)
                obs_i, info_i = self._reset_one(i, None, None)
            obs_list[i] = obs_i
            infos = self._merge(infos, info_i, i)
        self._autoreset = terms | truncs
        self._obs = concatenate(self.single_observation_space, obs_list, self._obs)
        return _copy(self._obs), rewards, terms, truncs, infos

    def _begin(self, idx: np.ndarray, actions: np.ndarray) -> list:
        """Sanitize, move every arm with one IK call, apply the jaws: the pending steps."""
        from dissect_env.envs.retraction import _Pending

        envs = [self.envs[i] for i in idx]
        snaps = [e._snapshot() for e in envs]
        commands = [e._command(actions[i]) for e, i in zip(envs, idx, strict=True)]
        targets = [e._tool_target(c.delta) for e, c in zip(envs, commands, strict=True)]
        psm = envs[0].psm
        q = np.stack([e.q for e in envs])
        goal = np.stack([t for t, _ in targets])
        ik = psm.inverse_kinematics(goal, q0=q, restarts=0)
        q_next = psm.limit_joint_step(q, ik.q, self.config.dt)
        frames = np.asarray(psm.link_poses(q_next), dtype=np.float64)
        pending = []
        for k, e in enumerate(envs):
            ok = bool(ik.success[k])
            motion = e._set_joints(q_next[k], goal[k], targets[k][1], ok, frames[k])
            event = e._apply_jaw(commands[k].close)
            pending.append(_Pending(snaps[k], commands[k], motion, event, e._solve_request()))
        return pending

    def _finish_all(self, idx: np.ndarray, pending: list, results: list) -> list:
        """`_finish_step` of the stepped sub-envs, with their sensing batched: one ray-cast
        launch for all visibilities, one vectorised pass for the strains near the attachments
        and one for the tip-to-surface distances (the same arithmetic as the single env's)."""
        envs = [self.envs[i] for i in idx]
        if not self.batch_sensing:
            return [e._finish_step(p, r) for e, p, r in zip(envs, pending, results, strict=True)]
        if not envs:
            return []
        start = time.perf_counter()
        converged = [e._after_solve(p, r) for e, p, r in zip(envs, pending, results, strict=True)]
        positions = [e.positions for e in envs]
        self._observe_all(envs, positions)
        strains = self._strains.max(envs, positions)
        free = [k for k, e in enumerate(envs) if not e.is_grasping]
        distance = np.zeros(len(envs))
        if free:
            distance[free] = self._distances(
                [envs[k] for k in free],
                [positions[k] for k in free],
                np.stack([envs[k].tip for k in free]),
            )
        self.sense_seconds += time.perf_counter() - start
        return [
            e._conclude(p, r, c, s, d)
            for e, p, r, c, s, d in zip(
                envs, pending, results, converged, strains, distance, strict=True
            )
        ]

    def _observe_all(self, envs: list, positions: list) -> None:
        """`_observe` of `envs`: tool meshes built together, one batched visibility query."""
        frames = [e._current_frames() for e in envs]
        stale = [k for k, f in enumerate(frames) if f is None]
        if stale:
            q = np.stack([envs[k].q for k in stale])
            fresh = np.asarray(envs[0].psm.link_poses(q), dtype=np.float64)
            for j, k in enumerate(stale):
                frames[k] = fresh[j]
        pts = tool_points_batch(np.stack(frames), [e.jaw_angle for e in envs])
        verts = _TOOL.vertices_batch(*pts)
        for k, e in enumerate(envs):
            e._update_scene(positions[k], verts[k])
        vis = self._visibility([e._scene for e in envs], [e.camera for e in envs], "tissue")
        for e, v in zip(envs, vis, strict=True):
            e._visibility = v

    def _solve_all(self, idx: np.ndarray, pending: list) -> list:
        """One batched solve for the sub-envs that hold a grasp (`SlotSolver`)."""
        problems: list = [None] * self.num_envs
        for i, p in zip(idx, pending, strict=True):
            problems[int(i)] = p.request
        self._update_slots()
        solved = self._slots.solve(problems)
        return [solved[int(i)] for i in idx]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return tuple(e.render() for e in self.envs)

    def close_extras(self, **kwargs) -> None:
        for e in self.envs:
            e.close()


# Relative slack (of the strain's C, of a distance in m) on the bounds that decide which tets or
# faces can hold the maximum or minimum: far above the float64 rounding of the bounds, far
# below any difference that the max or min could resolve.
_BOUND_SLACK = 1e-9


def _pooled(config, **kwargs) -> PooledRetractionEnv:
    """A sub-env that draws from the pool the vector env gives it after construction."""
    return PooledRetractionEnv(None, config, **kwargs)


def _same(items: list, key: list) -> bool:
    return len(items) == len(key) and all(a is b for a, b in zip(items, key, strict=True))


class _BatchStrain:
    """`GreenStrain.max` of many sub-envs (their `_strain`), with the same result.

    A sub-env whose displacement is its rest displacement (nothing grasped) gets the value
    computed the first time (kept per strain set, i.e. per loaded tissue). The others are
    evaluated over their concatenated tets, with the eigenvalue problem (most of the cost)
    solved only for the tets that can hold their sub-env's maximum: the largest eigenvalue of
    C = F^T F lies between the largest diagonal entry of C and the largest absolute row sum
    (Gershgorin), so a tet whose row-sum bound is below its sub-env's largest diagonal entry
    cannot hold the maximum. The candidates go through `GreenStrain.max_principal`'s own
    operations, so the maximum is bit for bit the same.
    """

    def __init__(self) -> None:
        self._key: list = []
        self._packed: tuple | None = None
        self._rest: dict[int, tuple] = {}

    def _pack(self, strains: list, sizes: list[int]) -> tuple:
        if _same(strains, self._key):
            return self._packed
        counts = np.array([len(g) for g in strains], dtype=np.int64)
        node_base = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        tets = np.concatenate(
            [g.tets + b for g, b in zip(strains, node_base, strict=True)]
        ).reshape(-1, 4)
        dm_inv = np.concatenate([g._dm_inv for g in strains]).reshape(-1, 3, 3)
        owner = np.repeat(np.arange(len(strains)), counts)
        self._packed = (counts, tets, dm_inv, owner)
        self._key = list(strains)
        return self._packed

    def max(self, envs: list, positions: list) -> np.ndarray:
        out = np.zeros(len(envs))
        at_rest = [np.array_equal(e.u, e._u_rest) for e in envs]
        todo = []
        for k, e in enumerate(envs):
            hit = self._rest.get(id(e._strain)) if at_rest[k] else None
            if hit is not None and hit[0] is e._strain:
                out[k] = hit[1]
            else:
                todo.append(k)
        if todo:
            out[todo] = self._compute([envs[k]._strain for k in todo], [positions[k] for k in todo])
        live = {id(e._strain) for e in envs}
        self._rest = {i: v for i, v in self._rest.items() if i in live}
        for k in todo:
            if at_rest[k]:
                self._rest[id(envs[k]._strain)] = (envs[k]._strain, float(out[k]))
        return out

    def _compute(self, strains: list, positions: list) -> np.ndarray:
        counts, tets, dm_inv, owner = self._pack(strains, [len(p) for p in positions])
        out = np.zeros(len(strains))
        if not tets.shape[0]:
            return out
        x = np.concatenate(positions).astype(np.float64)[tets]
        ds = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
        f = ds @ dm_inv
        # Bounds on the largest eigenvalue of each tet's C, from a faster product than the
        # einsum below (its rounding differs; the slack covers it).
        approx = np.matmul(f.transpose(0, 2, 1), f)
        diag = np.diagonal(approx, axis1=1, axis2=2).max(axis=1)
        some = counts > 0
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[some]
        low = np.full(len(strains), np.inf)
        low[some] = np.maximum.reduceat(diag, starts)
        upper = np.abs(approx).sum(axis=2).max(axis=1)
        bound = low[owner]
        cand = np.flatnonzero(upper >= bound - _BOUND_SLACK * (1.0 + np.abs(bound)))
        # GreenStrain.max_principal on the candidates, tet by tet the same operations.
        fc = f[cand]
        c = np.einsum("tji,tjk->tik", fc, fc)
        s = 0.5 * (np.linalg.eigvalsh(c)[:, -1] - 1.0)
        best = np.full(len(strains), -np.inf)
        np.maximum.at(best, owner[cand], s)
        out[some] = best[some]
        return out


class _BatchSurfaceDistance:
    """`geometry.point_surface_distance` of one point per tissue, with the same result.

    Only the faces that can be the closest are evaluated (with `point_surface_distance`'s own
    operations, so the minimum is bit for bit the same): every point of a triangle lies within
    its longest edge of each of its vertices, so a face whose farthest vertex is farther from
    the point than the nearest surface vertex plus that edge cannot hold the minimum. The
    longest edges are kept per tissue while its displacement does not change (a free tissue
    rests).
    """

    def __init__(self) -> None:
        self._key: list = []
        self._packed: tuple | None = None
        self._edges: dict[int, tuple] = {}

    def _pack(self, meshes: list) -> tuple:
        if _same(meshes, self._key):
            return self._packed
        counts = np.array([m.faces.shape[0] for m in meshes], dtype=np.int64)
        sizes = np.array([m.num_nodes for m in meshes], dtype=np.int64)
        base = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        faces = np.concatenate([m.faces + b for m, b in zip(meshes, base, strict=True)])
        owner = np.repeat(np.arange(len(meshes)), counts)
        node_owner = np.repeat(np.arange(len(meshes)), sizes)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self._packed = (faces.astype(np.int64), owner, node_owner, starts)
        self._key = list(meshes)
        return self._packed

    def _longest_edges(self, env, x: np.ndarray) -> np.ndarray:
        hit = self._edges.get(id(env))
        if hit is not None and hit[0] is env.mesh and np.array_equal(hit[1], env.u):
            return hit[2]
        tri = x.astype(np.float64)[env.mesh.faces]
        edges = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]])
        longest = np.sqrt((edges * edges).sum(axis=2)).max(axis=0)
        self._edges[id(env)] = (env.mesh, env.u.copy(), longest)
        return longest

    def __call__(self, envs: list, positions: list, points: np.ndarray) -> np.ndarray:
        faces, owner, node_owner, starts = self._pack([e.mesh for e in envs])
        longest = np.concatenate(
            [self._longest_edges(e, x) for e, x in zip(envs, positions, strict=True)]
        )
        x = np.concatenate(positions).astype(np.float64)
        p_all = np.asarray(points, dtype=np.float64)
        rel = x - p_all[node_owner]
        near = np.sqrt((rel * rel).sum(axis=1))[faces]  # (F, 3) vertex distances
        upper = np.minimum.reduceat(near.min(axis=1), starts)[owner]
        low = near.max(axis=1) - longest
        cand = np.flatnonzero(low <= upper + _BOUND_SLACK * (1.0 + upper))
        tri = x[faces[cand]]
        p = p_all[owner[cand]]
        closest = closest_points_on_triangles(tri[:, 0], tri[:, 1], tri[:, 2], p)
        out = np.full(len(envs), np.inf)
        np.minimum.at(out, owner[cand], np.linalg.norm(closest - p, axis=1))
        live = {id(e) for e in envs}
        if len(self._edges) > 2 * len(live):
            self._edges = {i: v for i, v in self._edges.items() if i in live}
        return out


def parse_reset(num_envs: int, seed, mask) -> tuple[np.ndarray | None, list]:
    """A vector reset's ``options["reset_mask"]`` (checked; None = all) and its per-sub-env
    seeds (an int s seeds sub-env i with s + i; a list gives one per sub-env)."""
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(
                f"options['reset_mask']: expected a ({num_envs},) bool array with a "
                f"True entry, got {mask!r}"
            )
    if seed is None:
        seeds = [None] * num_envs
    elif isinstance(seed, int | np.integer):
        seeds = [int(seed) + i for i in range(num_envs)]
    else:
        seeds = list(seed)
        if len(seeds) != num_envs:
            raise ValueError(f"seed: expected {num_envs} seeds, got {len(seeds)}")
    return mask, seeds


def _check_pool_args(pool, seed, workers) -> None:
    if not (pool is None or isinstance(pool, TissuePool)):
        if isinstance(pool, bool) or not isinstance(pool, int | np.integer) or pool < 1:
            raise ValueError(
                f"tissue_pool: expected None, an int >= 1 or a TissuePool, got {pool!r}"
            )
    for name, value in (("tissue_pool_seed", seed), ("tissue_pool_workers", workers)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
            raise ValueError(f"{name}: expected an int >= 0, got {value!r}")


def _copy(obs: dict) -> dict:
    return {k: np.array(v, copy=True) for k, v in obs.items()}


class SB3VecEnv:
    """Stable-Baselines3 `VecEnv` view of a Gymnasium vector env with "SameStep" autoreset.

    SB3 expects done = terminated or truncated, the next episode's first observation in place
    of the last one, and that last one in ``infos[i]["terminal_observation"]`` (with
    ``infos[i]["TimeLimit.truncated"]``); this adapter converts. Built lazily as a subclass of
    `stable_baselines3.common.vec_env.VecEnv` so that SB3 is only imported when used.
    """

    def __new__(cls, venv: VectorEnv):
        return _make_sb3_adapter(venv)


def _make_sb3_adapter(venv: VectorEnv):
    from stable_baselines3.common.vec_env import VecEnv

    class _Adapter(VecEnv):
        def __init__(self, venv: VectorEnv):
            mode = venv.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
            if AutoresetMode(mode) != AutoresetMode.SAME_STEP:
                raise ValueError(
                    f"venv: expected autoreset_mode SameStep (SB3's convention), got {mode}"
                )
            self.venv = venv
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
            self._actions = None
            self._seeds: list | None = None

        def reset(self):
            seeds = self._seeds
            self._seeds = None
            obs, infos = self.venv.reset(seed=seeds)
            self.reset_infos = _split_infos(infos, self.num_envs)
            return obs

        def step_async(self, actions):
            self._actions = np.asarray(actions)

        def step_wait(self):
            obs, rewards, terms, truncs, infos = self.venv.step(self._actions)
            dones = terms | truncs
            out = _split_infos(infos, self.num_envs)
            final = _split_infos(infos.get("final_info", {}), self.num_envs)
            for i in np.flatnonzero(dones):
                out[i].update(final[i])  # the ending step's info, not the next episode's
                out[i]["terminal_observation"] = infos["final_obs"][i]
                out[i]["TimeLimit.truncated"] = bool(truncs[i] and not terms[i])
            return obs, rewards.astype(np.float32), dones, out

        def seed(self, seed=None):
            if seed is None:
                self._seeds = None
                return [None] * self.num_envs
            self._seeds = [int(seed) + i for i in range(self.num_envs)]
            return self._seeds

        def close(self):
            self.venv.close()

        def _sub_envs(self) -> list:
            envs = getattr(self.venv, "envs", None)
            if envs is None:  # e.g. the sharded env: its sub-envs live in worker processes
                raise AttributeError(f"{type(self.venv).__name__} exposes no sub-envs")
            return envs

        def get_attr(self, attr_name, indices=None):
            indices = self._get_indices(indices)
            if attr_name == "render_mode":  # what SB3's VecEnv asks at construction
                return [self.venv.render_mode for _ in indices]
            envs = self._sub_envs()
            return [getattr(envs[i], attr_name) for i in indices]

        def set_attr(self, attr_name, value, indices=None):
            envs = self._sub_envs()
            for i in self._get_indices(indices):
                setattr(envs[i], attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            envs = self._sub_envs()
            return [
                getattr(envs[i], method_name)(*args, **kwargs) for i in self._get_indices(indices)
            ]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False for _ in self._get_indices(indices)]

        def get_images(self):
            frames = self.venv.render()
            return list(frames) if frames is not None else [None] * self.num_envs

    return _Adapter(venv)


def _split_infos(infos: dict, n: int) -> list[dict]:
    """Gymnasium's dict-of-arrays vector info -> SB3's list of per-env dicts."""
    out: list[dict] = [{} for _ in range(n)]
    for key, value in infos.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        mask = infos.get(f"_{key}", np.ones(n, dtype=bool))
        parts = _split_infos(value, n) if isinstance(value, dict) else value
        for i in range(n):
            if mask[i]:
                out[i][key] = parts[i]
    return out
