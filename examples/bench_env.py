"""Benchmark: TissueRetraction-v0 steps per second, one env and the batched vector env.

The tool is driven by the scripted retraction policy with ground-truth attachments, so that
most steps hold the tissue and pay a warm-started FEM solve (random actions rarely grasp and
would only time the robot and the camera). One env prints steps/s (resets excluded and
included) and where a step's time goes; the vector env prints total steps/s over all sub-envs
(autoresets included: episodes end and restart during the run), the resets, the rebuilds of
the batched solver, the share of the batched solve, and the CPU time per sub-env step outside
the FEM (IK and jaws; the finish: batched sensing, rewards, observations), which sets the pace
once the solves run on the GPU. Timings on a shared machine are noisy.

    python examples/bench_env.py                                   # one env, CPU
    python examples/bench_env.py --vector --num-envs 8             # vector env, CPU
    python examples/bench_env.py --vector --num-envs 32 --tissue-pool 64   # pooled flaps
    python examples/bench_env.py --vector --num-envs 256 --device cuda --steps 50 \
        --tissue-pool 256 --pool-workers 15
    python examples/bench_env.py --vector --num-envs 1024 --shards 8 --device cuda \
        --tissue-pool 256 --pool-workers 15             # 8 worker processes
    python examples/bench_env.py --vector --num-envs 1024 --shards 14 --central \
        --device cuda --keep-tissues --tissue-pool 256 --pool-workers 15   # one GPU solve
"""

from __future__ import annotations

import argparse
import time

import numpy as np


class _Timer:
    """Wraps a method of an object and accumulates its wall time."""

    def __init__(self, obj, name: str):
        self.seconds = 0.0
        inner = getattr(obj, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start

        setattr(obj, name, timed)


def bench_single(args) -> None:
    from agents.scripted import ScriptedConfig, ScriptedRetraction
    from dissect_env.envs import TissueRetractionEnv

    env = TissueRetractionEnv(device=args.device, **_solver_override(args))
    timers = {name: _Timer(env, name) for name in ("_solve", "_move_tool", "_observe")}
    policy = ScriptedRetraction(ScriptedConfig(source="oracle"))
    obs, info = env.reset(seed=args.seed)  # warm-up: kernels load, caches fill
    policy.reset(obs, info)
    for _ in range(5):
        obs, *_ = env.step(policy.act(obs, info))
    for t in timers.values():
        t.seconds = 0.0
    steps = grasped = episodes = 0
    reset_seconds = step_seconds = 0.0
    start = time.perf_counter()
    while steps < args.steps:
        t0 = time.perf_counter()
        obs, info = env.reset(seed=args.seed + 1 + episodes)
        reset_seconds += time.perf_counter() - t0
        policy.reset(obs, info)
        episodes += 1
        done = False
        while not done and steps < args.steps:
            action = policy.act(obs, info)
            t0 = time.perf_counter()
            obs, _, term, trunc, info = env.step(action)
            step_seconds += time.perf_counter() - t0
            steps += 1
            grasped += info["is_grasping"]
            done = term or trunc
    total = time.perf_counter() - start
    print(f"one env on {args.device}: {steps} steps in {episodes} episodes, {grasped} grasping")
    print(f"  steps/s (step calls only):     {steps / step_seconds:8.1f}")
    print(f"  steps/s (with resets, policy): {steps / total:8.1f}")
    print(f"  reset: {1e3 * reset_seconds / episodes:7.1f} ms per episode")
    per = {k: 1e3 * t.seconds / steps for k, t in timers.items()}
    other = 1e3 * step_seconds / steps - sum(per.values())
    print(
        f"  per step: FEM solve {per['_solve']:.1f} ms, IK {per['_move_tool']:.1f} ms, "
        f"visibility {per['_observe']:.1f} ms, rest {other:.1f} ms"
    )


def _drive(venv, n: int, steps: int, seed: int, warm: int = 3, on_warm=None) -> dict:
    """Steps `venv` with one scripted (oracle) policy per sub-env for `warm` + `steps` vector
    steps; times the step calls and the whole loop after the first `warm`."""
    from agents.scripted import ScriptedConfig, ScriptedVectorPolicy

    policy = ScriptedVectorPolicy(n, ScriptedConfig(source="oracle"))
    t0 = time.perf_counter()
    obs, infos = venv.reset(seed=seed)
    reset_seconds = time.perf_counter() - t0
    policy.reset(obs, infos)
    done_steps = grasped = 0
    newton = _NewtonStats()
    start = None
    step_seconds = 0.0
    for k in range(steps + warm):
        if k == warm:
            if on_warm is not None:
                on_warm()
            start = time.perf_counter()
            step_seconds = 0.0
        actions = policy.act(obs)
        t0 = time.perf_counter()
        obs, _, term, trunc, infos = venv.step(actions)
        step_seconds += time.perf_counter() - t0
        policy.observe(obs, term, trunc, infos)
        if k >= warm:
            grasped += int(np.sum(infos.get("is_grasping", 0)))
            done_steps += n
            newton.add(infos)
    return {
        "steps": done_steps,
        "grasped": grasped,
        "newton": newton,
        "step_seconds": step_seconds,
        "total": time.perf_counter() - start,
        "first_reset": reset_seconds,
    }


class _NewtonStats:
    """Newton iterations of the solves in a run's steps: per solve, and the largest in each
    vector step, which sets a batched solve's length (its tissues wait for the slowest)."""

    def __init__(self) -> None:
        self.converged: list[int] = []
        self.failed: list[int] = []
        self.step_max: list[int] = []
        # With CG a tissue's count is the batch's CG iterations over its Newton iterations, so
        # the largest per step is the batched solve's CG length (what a GPU step waits for).
        self.linear_max: list[int] = []

    def add(self, infos: dict) -> None:
        its = np.asarray(infos.get("newton_iterations", []), dtype=np.int64)
        if its.size == 0:
            return
        ok = np.asarray(infos["solver_converged"], dtype=bool)
        solved = (its > 0) | ~ok  # a solve that raised reports 0 iterations, not converged
        self.converged += its[solved & ok].tolist()
        self.failed += its[solved & ~ok].tolist()
        if solved.any():
            self.step_max.append(int(its.max()))
            lin = np.asarray(infos.get("linear_iterations", [0]), dtype=np.int64)
            self.linear_max.append(int(lin.max()))

    def line(self) -> str:
        if not self.step_max:
            return "  Newton iterations: no solves"
        conv = np.asarray(self.converged or [0])
        p50, p99 = np.percentile(conv, [50, 99])
        return (
            f"  Newton iterations: {len(self.converged)} converged solves (median {p50:.0f}, "
            f"99th percentile {p99:.1f}, max {conv.max()}), {len(self.failed)} failed "
            f"(median {np.median(self.failed) if self.failed else 0:.0f}); the largest per vector "
            f"step: mean {np.mean(self.step_max):.1f}; linear iterations (CG: of the batch), "
            f"the largest per vector step: mean {np.mean(self.linear_max):.0f}"
        )


def _print_totals(label: str, run: dict, vector_steps: int) -> None:
    steps, total = run["steps"], run["total"]
    print(
        f"{label}: {steps} env steps, {run['grasped']} grasping "
        f"(first reset {run['first_reset']:.1f} s)"
    )
    print(f"  total env steps/s: {steps / total:8.1f}  ({vector_steps / total:.2f} vector steps/s)")
    print(
        f"  env steps/s in step calls: {steps / run['step_seconds']:8.1f}  (the rest of the loop "
        f"is the {steps // vector_steps} scripted policies, "
        f"{1e3 * (total - run['step_seconds']) / steps:.3f} ms per sub-env step)"
    )
    print(run["newton"].line())


def _solver_override(args) -> dict:
    """The env's solver options with `--solver-before` (the settings before 2026-12-19),
    `--max-newton` as their iteration cap and each `--solver-option`, where given."""
    changes = {}
    if args.solver_before:
        changes.update(max_iterations=60, cg_skip_idle=False, cg_forcing=False)
    if args.max_newton is not None:
        changes["max_iterations"] = args.max_newton
    from dissect_env.sim.newton import parse_solver_options

    try:
        changes.update(parse_solver_options(args.solver_option, "--solver-option"))
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    if not changes:
        return {}
    from dataclasses import replace

    from dissect_env.envs.retraction import TissueRetractionConfig

    return {"solver": replace(TissueRetractionConfig().solver, **changes)}


def bench_vector(args) -> None:
    from dissect_env.envs.vector import TissueRetractionVectorEnv

    if args.shards > 1:
        bench_sharded(args)
        return
    n = args.num_envs
    venv = TissueRetractionVectorEnv(
        n,
        device=args.device,
        resample_tissue=not args.keep_tissues,
        tissue_pool=args.tissue_pool,
        tissue_pool_seed=args.pool_seed,
        tissue_pool_workers=args.pool_workers,
        **_solver_override(args),
    )
    if venv.tissue_pool is not None:
        print(
            f"tissue pool: {len(venv.tissue_pool)} flaps meshed in {venv.pool_seconds:.1f} s "
            f"({args.pool_workers} workers)"
        )
    timers = {name: _Timer(venv, name) for name in ("_begin", "_solve_all")}

    def zero():
        venv.solve_seconds = venv.build_seconds = venv.reset_seconds = 0.0
        venv.sense_seconds = 0.0
        venv.resets = venv.solver_builds = 0
        for t in timers.values():
            t.seconds = 0.0

    run = _drive(venv, n, args.steps, args.seed, on_warm=zero)
    steps, total, step_seconds = run["steps"], run["total"], run["step_seconds"]
    _print_totals(f"vector env, {n} envs on {args.device}", run, args.steps)
    resets = max(venv.resets, 1)
    print(
        f"  autoresets: {venv.resets} ({1e3 * venv.reset_seconds / resets:.1f} ms each, "
        f"{100 * venv.reset_seconds / total:4.1f} % of the time)"
    )
    builds = max(venv.solver_builds, 1)
    print(
        f"  solver rebuilds: {venv.solver_builds} ({1e3 * venv.build_seconds / builds:.1f} ms "
        f"each, {100 * venv.build_seconds / total:4.1f} % of the time)"
    )
    print(f"  batched FEM solve: {100 * venv.solve_seconds / total:5.1f} % of the time")
    # The CPU work of a vector step outside the FEM (and the rebuilds and resets), per sub-env
    # step: what sets the pace once the solves are on the GPU.
    begin = timers["_begin"].seconds
    fem = timers["_solve_all"].seconds  # batched solve + rebuilds + request packing
    rest = step_seconds - begin - fem - venv.reset_seconds
    per = 1e3 / steps
    print(
        f"  per sub-env step outside the FEM: {per * (step_seconds - fem - venv.reset_seconds):.3f}"
        f" ms (IK + jaws {per * begin:.3f}, finish {per * rest:.3f}, of which batched sensing "
        f"{per * venv.sense_seconds:.3f}); solve calls {per * fem:.3f} ms; policy and bench "
        f"{per * (total - step_seconds):.3f} ms"
    )


def _span(values) -> str:
    """'low-high' of `values` with one decimal."""
    return f"{min(values):.1f}-{max(values):.1f}"


def bench_sharded(args) -> None:
    """The sharded vector env: `args.shards` worker processes of batched vector envs."""
    from dissect_env.envs.sharded import ShardedRetractionVectorEnv

    n = args.num_envs
    t0 = time.perf_counter()
    venv = ShardedRetractionVectorEnv(
        n,
        args.shards,
        device=args.device,
        resample_tissue=not args.keep_tissues,
        tissue_pool=args.tissue_pool,
        tissue_pool_seed=args.pool_seed,
        tissue_pool_workers=args.pool_workers,
        central_solve=args.central,
        **_solver_override(args),
    )
    print(
        f"{args.shards} shards of {venv.sizes[0]} sub-envs"
        f"{' (the FEM solved here, the rest on CPU in the shards)' if args.central else ''}"
        f" started in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    pooled = [shard["pool_seconds"] for shard in venv.stats()]
    print(
        f"  start-up: pool meshed here in {venv.pool_mesh_seconds:.1f} s; per shard, process start "
        f"{_span([t['spawn'] for t in venv.start_seconds])} s, vector env "
        f"{_span([t['build'] for t in venv.start_seconds])} s (of which pool prepared "
        f"{_span(pooled)} s)"
    )
    before: list[dict] = []
    slots = venv.slots

    prepared = {}

    def on_warm():
        before.extend(venv.stats())
        if slots is not None:
            # The one-time build of the central solver (flaps kept) before the timed steps.
            start = time.perf_counter()
            if all(t is not None for t in slots.tissues) and slots.prepare():
                prepared["seconds"] = time.perf_counter() - start
            slots.solve_seconds = slots.build_seconds = 0.0
            slots.builds = 0

    try:
        run = _drive(venv, n, args.steps, args.seed, on_warm=on_warm)
        after = venv.stats()
    finally:
        venv.close()
    _print_totals(
        f"sharded vector env, {n} envs in {args.shards} shards on {args.device}", run, args.steps
    )
    total = run["total"]
    delta = [{k: a[k] - b[k] for k in a} for a, b in zip(after, before, strict=True)]
    resets = sum(d["resets"] for d in delta)
    solve = [d["solve_seconds"] / total for d in delta]
    if slots is None:
        print(
            f"  autoresets: {resets}; solver rebuilds: {sum(d['solver_builds'] for d in delta)}; "
            f"batched FEM solve per shard: {100 * min(solve):.1f}-{100 * max(solve):.1f} % of "
            "the time"
        )
        return
    if prepared:
        seconds = prepared["seconds"]
        print(f"  the parent's solver was built before the timed steps ({seconds:.1f} s)")
    builds = max(slots.builds, 1)
    print(
        f"  autoresets: {resets}; the parent's batched FEM solve of all {n} sub-envs: "
        f"{100 * slots.solve_seconds / total:.1f} % of the time "
        f"({1e3 * slots.solve_seconds / args.steps:.1f} ms a vector step), rebuilds: "
        f"{slots.builds} ({1e3 * slots.build_seconds / builds:.1f} ms each, "
        f"{100 * slots.build_seconds / total:.1f} % of the time); the shards waited for it "
        f"{100 * min(solve):.1f}-{100 * max(solve):.1f} % of the time"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="TissueRetraction-v0 steps per second.")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (FEM and ray casting)")
    parser.add_argument("--steps", type=int, default=300, help="steps (vector: vector steps)")
    parser.add_argument("--vector", action="store_true", help="benchmark the vector env")
    parser.add_argument("--num-envs", type=int, default=8, help="sub-envs of the vector env")
    parser.add_argument(
        "--keep-tissues",
        action="store_true",
        help="vector env: keep each sub-env's mesh between episodes (no solver rebuilds)",
    )
    parser.add_argument(
        "--tissue-pool",
        type=int,
        default=None,
        metavar="K",
        help="vector env: draw the flaps from a pool of K meshed once (default: mesh at reset)",
    )
    parser.add_argument("--pool-seed", type=int, default=0, help="seed of the tissue pool")
    parser.add_argument(
        "--pool-workers", type=int, default=0, help="processes that mesh the pool (0: this one)"
    )
    parser.add_argument(
        "--shards",
        type=int,
        default=1,
        help="vector env: worker processes, each a batched vector env (1: in this process)",
    )
    parser.add_argument(
        "--central",
        action="store_true",
        help="with --shards: solve the FEM of all shards in this process, one batch on "
        "--device, the shards running the rest on the CPU",
    )
    parser.add_argument(
        "--max-newton",
        type=int,
        default=None,
        metavar="N",
        help="Newton iteration cap of the env's solves (default: the env's)",
    )
    parser.add_argument(
        "--solver-before",
        action="store_true",
        help="the solver as before 2026-12-19: a 60-iteration Newton cap, a fixed CG tolerance "
        "and CG products over every tissue, idle ones too",
    )
    parser.add_argument(
        "--solver-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a SolverOptions field for the env's solves, e.g. cg_forcing=False (repeatable)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(max(1, args.threads))
    if args.central and args.shards < 2:
        raise SystemExit("--central: expected --shards 2 or more")
    if args.vector:
        bench_vector(args)
    else:
        bench_single(args)


if __name__ == "__main__":
    main()
