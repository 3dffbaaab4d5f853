"""Many retraction tasks at once: one batched FEM solve and one batched IK per step.

`TissueRetractionVectorEnv` is a Gymnasium `VectorEnv` (what ``gym.make_vec(
"TissueRetraction-v0", num_envs=N)`` returns): each step moves all arms with one IK call, solves
the static equilibrium of every grasped tissue in one `BatchSolver` call (on `config.device`,
the GPU when "cuda"), then computes each task's visibility, reward and observation exactly as
`TissueRetractionEnv` does (the same code, so one sub-env with the same seed gives the same
episode as the single env). Sub-envs reset on their own (autoreset "SameStep" by default, the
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

The batched solver covers one tissue per sub-env and is rebuilt (a few ms per tissue) only
when a sub-env that asks for a solve holds a tissue it does not know: a sub-env reset onto a
new tissue holds nothing until its tool grasps, so the rebuilds of all the sub-envs reset
meanwhile happen at once, instead of one in every step in which some sub-env was reset.
`reset_seconds`, `resets`, `build_seconds`, `solver_builds` and `solve_seconds` count where the
time goes.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array

from dissect_env.envs.retraction import TissueRetractionConfig, TissueRetractionEnv
from dissect_env.envs.tissue_pool import PooledRetractionEnv, TissuePool, check_pool
from dissect_env.sim import BatchSolver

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
        if tissue_pool is None:
            self.envs = [
                TissueRetractionEnv(config, render_mode=render_mode, **overrides)
                for _ in range(num_envs)
            ]
        else:
            self.envs = [
                PooledRetractionEnv(None, config, render_mode=render_mode, **overrides)
                for _ in range(num_envs)
            ]
        first = self.envs[0]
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
        self._solver: BatchSolver | None = None
        self._slot_rest: list = []
        self.solve_seconds = 0.0
        self.build_seconds = 0.0
        self.solver_builds = 0
        self.reset_seconds = 0.0
        self.resets = 0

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

    def _knows(self, i: int) -> bool:
        """Whether the batched solver holds sub-env `i`'s current tissue and material."""
        s, e = self._solver, self.envs[i]
        return s is not None and s.meshes[i] is e.mesh and s.materials[i] is e.material

    def _batch_solver(self, solving: list[int]) -> BatchSolver:
        """The batched solver, rebuilt for all current tissues if one of `solving` is new."""
        if self._solver is None or not all(self._knows(i) for i in solving):
            start = time.perf_counter()
            self._solver = BatchSolver(
                [e.mesh for e in self.envs],
                [e.material for e in self.envs],
                device=self.config.device,
                options=self.config.solver,
            )
            self._solver.engine  # noqa: B018 (build the device arrays now, to time them)
            # A slot whose sub-env moves on to a new tissue gets its old rest problem until
            # the next rebuild (its result is not used).
            self._slot_rest = [(e._rest_bcs(), e._u_rest) for e in self.envs]
            self.build_seconds += time.perf_counter() - start
            self.solver_builds += 1
        return self._solver

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Reset all sub-envs, or those of ``options["reset_mask"]`` ((num_envs,) bool)."""
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(self.num_envs, dtype=bool)
        else:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(
                    f"options['reset_mask']: expected a ({self.num_envs},) bool array with a "
                    f"True entry, got {mask!r}"
                )
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds, got {len(seeds)}")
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
        pending = self._begin(idx, actions)
        results = self._solve_all(idx, pending)
        for k, i in enumerate(idx):
            obs_i, r, te, tr, info_i = self.envs[i]._finish_step(pending[k], results[k])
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
            motion = e._set_joints(q_next[k], goal[k], targets[k][1], bool(ik.success[k]))
            e._frames, e._frames_q = frames[k], e.q.copy()  # the camera step reuses them
            event = e._apply_jaw(commands[k].close)
            pending.append(_Pending(snaps[k], commands[k], motion, event, e._solve_request()))
        return pending

    def _solve_all(self, idx: np.ndarray, pending: list) -> list:
        """One batched solve for all sub-envs (trivial problems for those without a grasp)."""
        if not any(p.request is not None for p in pending):
            return [None] * len(pending)
        by_env = {int(i): p for i, p in zip(idx, pending, strict=True)}
        solving = [i for i, p in by_env.items() if p.request is not None]
        try:
            solver = self._batch_solver(solving)
        except (RuntimeError, ArithmeticError, np.linalg.LinAlgError):
            return [None] * len(pending)
        bcs, x0 = [], []
        for i, env in enumerate(self.envs):
            p = by_env.get(i)
            if p is not None and p.request is not None:
                bcs.append(p.request[0])
                x0.append(p.request[1])
            elif self._knows(i):
                bcs.append(env._rest_bcs())
                x0.append(env.u)
            else:
                bcs.append(self._slot_rest[i][0])
                x0.append(self._slot_rest[i][1])
        start = time.perf_counter()
        try:
            solved = solver.solve(bcs, x0)
        except (RuntimeError, ArithmeticError, np.linalg.LinAlgError):
            solved = [None] * self.num_envs
        self.solve_seconds += time.perf_counter() - start
        return [solved[int(i)] if p.request is not None else None for i, p in by_env.items()]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return tuple(e.render() for e in self.envs)

    def close_extras(self, **kwargs) -> None:
        for e in self.envs:
            e.close()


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

        def get_attr(self, attr_name, indices=None):
            envs = getattr(self.venv, "envs", None)
            if envs is None:
                raise AttributeError(f"{type(self.venv).__name__} exposes no sub-envs")
            return [getattr(envs[i], attr_name) for i in self._get_indices(indices)]

        def set_attr(self, attr_name, value, indices=None):
            for i in self._get_indices(indices):
                setattr(self.venv.envs[i], attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [
                getattr(self.venv.envs[i], method_name)(*args, **kwargs)
                for i in self._get_indices(indices)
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
