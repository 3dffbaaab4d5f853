"""Many retraction tasks over several worker processes, each a batched vector env.

One process runs the Python of its sub-envs (IK, jaws, sensing, rewards) one after the other,
about 1 ms per sub-env step on a CPU core, so one `TissueRetractionVectorEnv` tops out near
1000 env steps/s however fast its batched FEM is. `ShardedRetractionVectorEnv` splits
`num_envs` sub-envs into `shards` contiguous groups, runs one `TissueRetractionVectorEnv` per
group in a spawned process (each with its own batched FEM, all on the same GPU when
``device="cuda"``) and steps the groups in parallel: the batched solves of one group overlap
with the Python of the others.

    envs = gym.make_vec("TissueRetraction-v0", num_envs=1024, shards=8, device="cuda",
                        tissue_pool=256)

Sub-env i gets the same episodes as sub-env i of the unsharded env with the same arguments and
seed: ``reset(seed=s)`` seeds sub-env i with s + i in both, and a ``tissue_pool=K`` is meshed
once here and sent to every shard (so all shards draw from the same K flaps). Observations,
rewards and infos are those of the shards, concatenated in sub-env order (infos keep
Gymnasium's ``_key`` masks; "final_obs" and "final_info" too). The sub-env objects live in the
workers: ``envs`` is not available here; `stats()` returns each shard's timing counters.

Every shard with its own batched FEM on one GPU means one CUDA context per process, and
without MPS a GPU runs the kernels of several processes one after the other: 14 shards then
step no faster than one process. ``central_solve=True`` keeps the GPU in this process: the
shards run IK, ray casting and rewards on the CPU and send the problems of their grasped
tissues here (with each tissue once, when it changes), where one `SlotSolver` solves the
sub-envs of all shards in one batch on the config's device:

    envs = gym.make_vec("TissueRetraction-v0", num_envs=1024, shards=14, central_solve=True,
                        device="cuda", tissue_pool=256, resample_tissue=False)

With ``resample_tissue=False`` each sub-env keeps its flap (new attachments, tool start and
episode each reset) and the batched solver is built once; with new flaps at reset it is
rebuilt, for all sub-envs at once, whenever a grasping sub-env holds a flap it does not know.
On CPU the episodes are those of the unsharded env (tested); on CUDA the ray casting runs on
the shards' CPUs instead of the GPU.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import multiprocessing
import os
import signal
import time
import traceback
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dissect_env.envs.retraction import make_config
from dissect_env.envs.slot_solver import SlotSolver, SlotTissue
from dissect_env.envs.tissue_pool import TissuePool
from dissect_env.envs.vector import (
    TissueRetractionVectorEnv,
    _check_pool_args,
    _copy,
    parse_reset,
)

# Counters of `TissueRetractionVectorEnv` that `stats()` reports per shard.
_STATS = (
    "solve_seconds",
    "build_seconds",
    "solver_builds",
    "reset_seconds",
    "resets",
    "sense_seconds",
    "pool_seconds",
)
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
# How long `close` waits for the workers (all together) before it terminates them.
_CLOSE_SECONDS = 20.0


def make_vector_env(num_envs: int = 1, shards: int = 1, **kwargs) -> VectorEnv:
    """The vector entry point of TissueRetraction-v0: one batched vector env (``shards=1``)
    or `shards` of them in worker processes."""
    if isinstance(shards, bool) or not isinstance(shards, int | np.integer) or shards < 1:
        raise ValueError(f"shards: expected an int >= 1, got {shards!r}")
    if shards == 1:
        kwargs.pop("central_solve", None)  # one process solves all its sub-envs anyway
        return TissueRetractionVectorEnv(num_envs, **kwargs)
    return ShardedRetractionVectorEnv(num_envs, shards, **kwargs)


def shard_sizes(num_envs: int, shards: int) -> list[int]:
    """Sizes of `shards` contiguous groups of `num_envs` sub-envs, as equal as possible."""
    base, extra = divmod(num_envs, shards)
    return [base + (k < extra) for k in range(shards)]


class _Closing(Exception):
    """The parent closed the env while this shard waited for its solves."""


def mesh_key(mesh) -> str:
    """A digest of a mesh's nodes and tets: the parent keeps one object per distinct mesh, so
    the same flap sent by several shards (a shared tissue pool) is prepared once."""
    h = hashlib.blake2b(digest_size=16)
    for a in (np.ascontiguousarray(mesh.nodes), np.ascontiguousarray(mesh.tets)):
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class _RemoteSlots(SlotSolver):
    """A shard's `SlotSolver` whose solves happen in the parent (``central_solve=True``): each
    step it sends the problems of its grasping sub-envs and the tissues that changed since its
    last message, and waits for the results. `solve_seconds` counts that wait."""

    def __init__(self, conn, num_slots: int):
        super().__init__(num_slots, "cpu", None)
        self.conn = conn
        self._changed: dict[int, SlotTissue] = {}

    def set_tissue(self, i: int, tissue: SlotTissue) -> None:
        super().set_tissue(i, tissue)
        self._changed[i] = tissue

    def prepare(self) -> bool:
        raise RuntimeError("a shard's solves are built and run by the parent")

    def _rebuild(self):
        raise RuntimeError("a shard's solves are built and run by the parent")

    def solve(self, problems: list) -> list:
        asked = [(i, p) for i, p in enumerate(problems) if p is not None]
        if not asked and not self._changed:
            return [None] * self.num_slots
        tissues = {i: (mesh_key(t.mesh), t.mesh, t.material) for i, t in self._changed.items()}
        start = time.perf_counter()
        self.conn.send(("solve", (tissues, asked)))
        self._changed = {}
        cmd, results = self.conn.recv()
        self.solve_seconds += time.perf_counter() - start
        if cmd != "results":
            raise _Closing(cmd)
        out: list = [None] * self.num_slots
        for (i, _), r in zip(asked, results, strict=True):
            out[i] = r
        return out


def _worker(conn, num_envs: int, kwargs: dict, central: bool, spawned: float) -> None:
    """A shard: builds its vector env, then answers commands until "close" (`spawned`: the
    parent's wall clock when it started this process)."""
    # Ctrl-C reaches the whole process group: the parent decides what happens to the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    entered = time.time()
    try:
        import torch

        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1") or 1))
        from dissect_env.envs.vector import TissueRetractionVectorEnv

        start = time.perf_counter()
        venv = TissueRetractionVectorEnv(num_envs, **kwargs)
        if central:
            venv._slots = _RemoteSlots(conn, num_envs)
        # Where a shard's start-up time goes (the pool's share is in venv.pool_seconds).
        timing = {
            # The interpreter's start, the imports (torch, Warp, the env) and the arguments
            # (two wall-clock readings of one machine: fine for a start-up figure).
            "spawn": entered - spawned,
            "build": time.perf_counter() - start,
        }
        spaces = (venv.single_observation_space, venv.single_action_space, venv.metadata)
        conn.send(("ok", (*spaces, timing)))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        conn.close()
        return
    while True:
        try:
            cmd, data = conn.recv()
        except EOFError:  # the parent is gone
            break
        try:
            if cmd == "reset":
                out = venv.reset(seed=data[0], options=data[1])
            elif cmd == "step":
                out = venv.step(data)
            elif cmd == "stats":
                out = {name: getattr(venv, name) for name in _STATS}
            elif cmd == "render":
                out = venv.render()
            elif cmd == "close":
                raise _Closing(cmd)
            else:
                raise ValueError(f"unknown command {cmd!r}")
            conn.send(("ok", out))
        except _Closing:
            venv.close()
            conn.send(("closed", None))
            break
        except BaseException:
            conn.send(("error", traceback.format_exc()))
    conn.close()


@contextlib.contextmanager
def _single_threaded_children():
    """Spawned workers start with one BLAS/OpenMP thread each unless the caller chose a number
    (they inherit the environment at start; many shards with a thread per core each would
    oversubscribe the CPU)."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k, v in saved.items() if v is None})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class ShardedRetractionVectorEnv(VectorEnv):
    """`num_envs` retraction tasks in `shards` worker processes; see the module docstring.

    Args:
        num_envs: number of sub-envs (>= shards).
        shards: number of worker processes (>= 2; `make_vector_env` gives one in-process env
            for 1).
        tissue_pool: as for `TissueRetractionVectorEnv` (an int K is meshed here, once, with
            ``tissue_pool_seed`` and ``tissue_pool_workers``, and shared by all shards).
        central_solve: solve the FEM of all shards' sub-envs here, in one batched solve per
            step on the config's device (`SlotSolver`; its counters in `slots`), while the
            shards run everything else on the CPU (IK, ray casting, rewards): one process, one
            GPU context, and a batch as large as the whole env. Default False: every shard
            solves its own sub-envs on the device.
        **kwargs: everything else `TissueRetractionVectorEnv` takes (config, autoreset_mode,
            device, ...), the same for every shard.
    """

    def __init__(
        self, num_envs: int, shards: int, tissue_pool=None, central_solve: bool = False, **kwargs
    ):
        if not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
            raise ValueError(f"num_envs: expected an int >= 1, got {num_envs!r}")
        if (
            isinstance(shards, bool)
            or not isinstance(shards, int | np.integer)
            or not 2 <= shards <= num_envs
        ):
            raise ValueError(f"shards: expected an int in [2, num_envs={num_envs}], got {shards!r}")
        num_envs, shards = int(num_envs), int(shards)
        self._closed_workers = True
        self._broken: str | None = None
        self.pool_mesh_seconds = 0.0  # meshing the pool here, when given as an int
        own = set(inspect.signature(TissueRetractionVectorEnv.__init__).parameters)
        overrides = {k: v for k, v in kwargs.items() if k not in own}
        config = make_config(kwargs.get("config"), **overrides)  # checked here, before spawning
        if isinstance(tissue_pool, int | np.integer) and not isinstance(tissue_pool, bool):
            seed = kwargs.pop("tissue_pool_seed", 0)
            workers = kwargs.pop("tissue_pool_workers", 0)
            _check_pool_args(tissue_pool, seed, workers)
            if config.tissue != "random":
                raise ValueError(
                    f"tissue_pool: only for tissue='random', got tissue={config.tissue!r}"
                )
            start = time.perf_counter()
            tissue_pool = TissuePool(int(tissue_pool), seed, config.tissue_config, workers)
            self.pool_mesh_seconds = time.perf_counter() - start
        if tissue_pool is not None:
            kwargs["tissue_pool"] = tissue_pool
            # Each shard draws few of the pool's flaps: it prepares them as it draws them
            # (a 74-sub-env shard of a 256-flap pool: 9.9 s of its 10.0 s build otherwise).
            kwargs.setdefault("prepare_pool", False)
        self.slots: SlotSolver | None = None
        if central_solve:
            # The shards sense on the CPU; the FEM of all of them runs here on config.device.
            kwargs = {k: v for k, v in kwargs.items() if k in own}
            kwargs["config"] = config.replace(device="cpu")
            self.slots = SlotSolver(num_envs, config.device, config.solver)
            self._meshes: dict[str, Any] = {}
        self.num_envs = num_envs
        self.sizes = shard_sizes(num_envs, shards)
        self._bounds = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        ctx = multiprocessing.get_context("spawn")
        self._conns, self._procs = [], []
        with _single_threaded_children():
            for size in self.sizes:
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker,
                    args=(child, size, kwargs, central_solve, time.time()),
                    daemon=True,
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
        self._closed_workers = False
        try:
            ready = self._receive(range(shards))
        except BaseException:
            self._stop_workers()
            raise
        single_obs, single_act, metadata, _ = ready[0]
        # Per shard: seconds to start the process and to build its vector env.
        self.start_seconds = [r[3] for r in ready]
        self.single_observation_space = single_obs
        self.single_action_space = single_act
        self.observation_space = batch_space(single_obs, num_envs)
        self.action_space = batch_space(single_act, num_envs)
        self.metadata = dict(metadata)
        self.render_mode = kwargs.get("render_mode")
        self._obs: dict | None = None
        self._ended = np.zeros(num_envs, dtype=bool)

    # ------------------------------------------------------------------ plumbing
    def _exchange(self, commands: dict[int, tuple]) -> dict[int, Any]:
        """Send `commands` ({shard: (command, data)}) and collect their answers.

        Any failure part-way (a worker error, a dead worker, an interrupt) leaves the shards
        out of step with each other and with the answers still in the pipes, so the env is
        marked broken: later calls raise, and `close` still ends the workers.
        """
        if self._broken is not None:
            raise RuntimeError(f"a shard failed earlier ({self._broken}); close this env")
        if self._closed_workers:
            raise RuntimeError("the env is closed")
        try:
            for k, command in commands.items():
                self._send(k, command)
            keys = list(commands)
            solves: dict | None = {} if self.slots is not None else None
            answers = dict(zip(keys, self._receive(keys, solves), strict=True))
            if solves:
                results = self._central_solve(solves)
                for k in solves:
                    self._send(k, ("results", results[k]))
                answers.update(zip(solves, self._receive(list(solves)), strict=True))
            return answers
        except BaseException as exc:
            self._broken = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            raise

    def _send(self, k: int, message: tuple) -> None:
        try:
            self._conns[k].send(message)
        except OSError as exc:  # a worker that died (killed, out of memory)
            raise RuntimeError(f"{self._name(k)}: the worker process ended ({exc})") from exc

    def _central_solve(self, solves: dict[int, tuple]) -> dict[int, list]:
        """The batched solve of the shards' requests ({shard: (changed tissues, [(sub-env,
        problem)])}, sub-envs numbered within the shard): their results, per shard."""
        problems: list = [None] * self.num_envs
        for k, (tissues, asked) in solves.items():
            base = int(self._bounds[k])
            for i, (key, mesh, material) in tissues.items():
                mesh = self._meshes.setdefault(key, mesh)
                self.slots.set_tissue(base + i, SlotTissue(mesh, material))
            for i, problem in asked:
                problems[base + i] = problem
        solved = self.slots.solve(problems)
        used = self.slots.meshes_in_use()
        self._meshes = {key: m for key, m in self._meshes.items() if id(m) in used}
        return {
            k: [solved[int(self._bounds[k]) + i] for i, _ in asked]
            for k, (_, asked) in solves.items()
        }

    def _recv(self, k: int) -> tuple[str, Any]:
        try:
            return self._conns[k].recv()
        except EOFError:
            return "error", "the worker process ended"

    def _receive(self, shards, solves: dict | None = None) -> list:
        """The answers of `shards`, raising the first worker error (all are read first).

        With central solving, a shard may first ask for its solves ("solve"): its request
        goes to `solves` and the batched solve of all of them is answered before its answer
        is read."""
        answers, error = [], None
        for k in shards:
            status, value = self._recv(k)
            if status == "solve" and solves is not None:
                solves[k] = value
                answers.append(None)
                continue
            if status != "ok" and error is None:
                error = f"{self._name(k)}: {value}"
            answers.append(value)
        if error is not None:
            raise RuntimeError(error)
        return answers

    def _name(self, k: int) -> str:
        return f"shard {k} (sub-envs {self._bounds[k]}-{self._bounds[k + 1] - 1})"

    def _slice(self, k: int) -> slice:
        return slice(self._bounds[k], self._bounds[k + 1])

    def _all(self, command: str, data=None) -> list:
        return list(self._exchange({k: (command, data) for k in range(len(self._conns))}).values())

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Reset all sub-envs, or those of ``options["reset_mask"]`` ((num_envs,) bool)."""
        options = dict(options or {})
        mask, seeds = parse_reset(self.num_envs, seed, options.pop("reset_mask", None))
        if self._obs is None and mask is not None and not mask.all():
            raise ValueError("options['reset_mask']: the first reset must reset every sub-env")
        commands = {}
        for k in range(len(self._conns)):
            s = self._slice(k)
            opts = dict(options)
            if mask is not None:
                if not mask[s].any():
                    continue
                opts["reset_mask"] = mask[s]
            commands[k] = ("reset", (seeds[s], opts))
        answers = self._exchange(commands)
        obs_parts, info_parts = [], []
        for k in range(len(self._conns)):
            if k in answers:
                obs_k, info_k = answers[k]
            else:  # not reset: the observation of its last step or reset
                obs_k = {key: v[self._slice(k)] for key, v in self._obs.items()}
                info_k = {}
            obs_parts.append(obs_k)
            info_parts.append(info_k)
        self._obs = _concat_obs(obs_parts)
        self._ended[slice(None) if mask is None else mask] = False
        return _copy(self._obs), concat_infos(info_parts, self.sizes)

    def step(self, actions):
        if self._obs is None:
            raise RuntimeError("step: call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, *self.single_action_space.shape):
            raise ValueError(
                f"actions: expected shape ({self.num_envs}, "
                f"{', '.join(map(str, self.single_action_space.shape))}), got {actions.shape}"
            )
        disabled = AutoresetMode(self.metadata["autoreset_mode"]) == AutoresetMode.DISABLED
        if disabled and self._ended.any():
            raise RuntimeError(
                "step: some sub-envs ended; reset them with options={'reset_mask': ...}"
            )
        answers = self._exchange(
            {k: ("step", actions[self._slice(k)]) for k in range(len(self._conns))}
        )
        parts = [answers[k] for k in range(len(self._conns))]
        self._obs = _concat_obs([p[0] for p in parts])
        rewards = np.concatenate([p[1] for p in parts])
        terms = np.concatenate([p[2] for p in parts])
        truncs = np.concatenate([p[3] for p in parts])
        infos = concat_infos([p[4] for p in parts], self.sizes)
        self._ended = terms | truncs
        return _copy(self._obs), rewards, terms, truncs, infos

    def stats(self) -> list[dict]:
        """Each shard's timing counters (those of `TissueRetractionVectorEnv`)."""
        return self._all("stats")

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return tuple(frame for part in self._all("render") for frame in part)

    def _stop_workers(self) -> None:
        """Ask every worker to close (all at once), skip answers still owed, end stragglers."""
        if self._closed_workers:
            return
        self._closed_workers = True
        for conn in self._conns:
            with contextlib.suppress(OSError):
                conn.send(("close", None))
        deadline = time.monotonic() + _CLOSE_SECONDS
        for conn in self._conns:
            with contextlib.suppress(OSError, EOFError):
                while conn.poll(max(0.0, deadline - time.monotonic())):
                    if conn.recv()[0] == "closed":
                        break
            conn.close()
        for proc in self._procs:
            proc.join(timeout=max(0.1, deadline - time.monotonic()))
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=1.0)

    def close_extras(self, **kwargs) -> None:
        self._stop_workers()


def _concat_obs(parts: list[dict]) -> dict:
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def _full_like(value: np.ndarray, n: int) -> np.ndarray:
    if value.dtype == object:
        return np.full((n, *value.shape[1:]), None, dtype=object)
    return np.zeros((n, *value.shape[1:]), dtype=value.dtype)


def concat_infos(parts: list[dict], sizes: list[int]) -> dict[str, Any]:
    """Gymnasium vector infos of consecutive groups of sub-envs -> the infos of all of them.

    Each part is a dict of arrays over its group (with ``_key`` masks, nested dicts for
    "final_info" or "reward_terms"); a key that a group lacks is masked out for it.
    """
    n = int(sum(sizes))
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    keys: list[str] = []
    for part in parts:
        keys.extend(k for k in part if not k.startswith("_") and k not in keys)
    out: dict[str, Any] = {}
    for key in keys:
        present = [(k, p[key]) for k, p in enumerate(parts) if key in p]
        if isinstance(present[0][1], dict):
            nested = [p.get(key, {}) for p in parts]
            out[key] = concat_infos(nested, sizes)
        else:
            full = _full_like(np.asarray(present[0][1]), n)
            for k, value in present:
                full[bounds[k] : bounds[k + 1]] = value
            out[key] = full
        mask = np.zeros(n, dtype=bool)
        for k, p in enumerate(parts):
            if key in p:
                m = p.get(f"_{key}")
                mask[bounds[k] : bounds[k + 1]] = True if m is None else m
        out[f"_{key}"] = mask
    return out


__all__ = [
    "ShardedRetractionVectorEnv",
    "concat_infos",
    "make_vector_env",
    "shard_sizes",
]
