"""`banet generate`: simulate a dataset into shards, in parallel, resumable.

Attempt ``a`` of a dataset with seed ``s`` draws everything from `sample_rng(s, a)`, so results
do not depend on the number of workers or on interruptions: attempts are consumed in order,
failed ones are counted and dropped, and each shard holds the next `shard_size` good samples.
A shard is written (atomically) and then listed in the manifest; a restarted run skips the
listed shards and continues at the next attempt, so nothing is lost or duplicated.

Two paths compute the attempts. Per sample (`batch_size=1`, the CPU default): each worker runs
`make_sample`. Batched (`batch_size > 1`, the CUDA default 256): for a window of consecutive
attempts the workers run the setups (`setup_grasp`, its linear probe on CPU), this process runs
all their nonlinear solves in one `BatchSolver` call on `device` (one small tissue per process
cannot keep a GPU busy), and the workers finish the samples; the windows overlap. On CPU both
paths give the same bytes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from banet.samples import (
    GraspSetup,
    SampleConfig,
    SampleFailed,
    finish_sample,
    grasp_result,
    make_sample,
    sample_rng,
    setup_grasp,
    solve_grasps,
)
from banet.shards import Manifest, ShardInfo, ShardReader, check_shard, write_shard
from dissect_env.sim import SolveResult
from dissect_env.tissue.mesh import boundary_faces

CUDA_BATCH_SIZE = 256
"""Attempts per batched solve when `generate` runs on CUDA and no batch size is given."""

Outcome = tuple[int, "dict | None", str]
"""(attempt, sample or None when dropped, why it was dropped or "")."""


@dataclass(frozen=True)
class GenerateSummary:
    """What a run produced (over the whole dataset, resumed parts included)."""

    count: int
    dropped: int
    seconds: float
    new_samples: int
    grasp_displacement_mm: np.ndarray
    visible_fraction: np.ndarray

    @property
    def samples_per_second(self) -> float:
        return self.new_samples / self.seconds if self.seconds > 0 else float("nan")


def _attempt(args: tuple[SampleConfig, int, int, str]) -> tuple[int, dict | None, str]:
    config, seed, attempt, device = args
    try:
        return attempt, make_sample(config, sample_rng(seed, attempt), device), ""
    except SampleFailed as exc:
        return attempt, None, str(exc)


def _attempts(
    config: SampleConfig, seed: int, start: int, device: str, workers: int
) -> Iterator[tuple[int, dict | None, str]]:
    """Results of attempts start, start + 1, ... in order, computed by `workers` processes.

    At most 2 * workers attempts are in flight, so memory stays bounded however slow the
    consumer is.
    """
    if workers <= 1:
        a = start
        while True:
            yield _attempt((config, seed, a, device))
            a += 1
    with task_pool(workers) as pool:
        window: deque = deque()
        a = start
        while True:
            while len(window) < 2 * workers:
                window.append(pool.submit(_attempt, (config, seed, a, device)))
                a += 1
            yield window.popleft().result()


def default_batch_size(device: str) -> int:
    """Batch size `generate` uses when none is given: one BatchSolver of `CUDA_BATCH_SIZE`
    tissues keeps a GPU busy; on CPU the per-sample path (1) is as fast and simpler."""
    return CUDA_BATCH_SIZE if device == "cuda" else 1


def check_batch_size(batch_size) -> int:
    """`batch_size` as an int, or ValueError naming it when it is not an integer >= 1."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)):
        raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size}")
    return int(batch_size)


def _done(value) -> Future:
    """A Future that already holds `value` (inline runs, attempts dropped before their solve)."""
    future: Future = Future()
    future.set_result(value)
    return future


class _Inline:
    """Runs each task at once in this process, with the executor's `submit` (workers=1)."""

    def submit(self, fn, *args) -> Future:
        return _done(fn(*args))


@contextmanager
def task_pool(workers: int):
    """`workers` spawned processes (Warp and torch do not survive fork), or `_Inline` for one.

    A ProcessPoolExecutor rather than a multiprocessing Pool: a worker that dies (killed, out
    of memory) makes `result()` raise BrokenProcessPool, where a Pool would wait forever."""
    if workers <= 1:
        yield _Inline()
        return
    executor = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
    try:
        yield executor
    finally:
        executor.shutdown(wait=False, cancel_futures=True)


def _setup_attempt(args: tuple[SampleConfig, int, int]) -> tuple[int, GraspSetup | None, str]:
    """Phase (a) of one attempt, on CPU (the compliance probe is one cheap linear solve)."""
    config, seed, attempt = args
    try:
        return attempt, setup_grasp(config, sample_rng(seed, attempt), "cpu"), ""
    except SampleFailed as exc:
        return attempt, None, str(exc)


def _finish_attempt(args: tuple[SampleConfig, int, GraspSetup, SolveResult]) -> Outcome:
    """Phase (c) of one solved attempt: the sample, or None when its solve failed."""
    config, attempt, setup, result = args
    try:
        return attempt, finish_sample(config, grasp_result(setup, result), setup.rng), ""
    except SampleFailed as exc:
        return attempt, None, str(exc)


def _submit_setups(pool, config: SampleConfig, seed: int, first: int, size: int) -> list:
    """Start phase (a) of attempts first .. first + size - 1; their handles, in order."""
    return [pool.submit(_setup_attempt, (config, seed, a)) for a in range(first, first + size)]


def _solve_window(
    config: SampleConfig, window: list[tuple[int, GraspSetup | None, str]], device: str
) -> list[SolveResult | None]:
    """Phase (b) of a window: one batched solve of its set-up attempts (None for dropped)."""
    solved = iter(solve_grasps(config, [s for _, s, _ in window if s is not None], device))
    return [None if s is None else next(solved) for _, s, _ in window]


def _submit_finishes(
    pool,
    config: SampleConfig,
    window: list[tuple[int, GraspSetup | None, str]],
    results: list[SolveResult | None],
) -> list:
    """Start phase (c) of a solved window; handles of its outcomes, in attempt order."""
    return [
        _done((a, None, why))
        if setup is None
        else pool.submit(_finish_attempt, (config, a, setup, res))
        for (a, setup, why), res in zip(window, results, strict=True)
    ]


def _batched_attempts(
    config: SampleConfig, seed: int, start: int, device: str, workers: int, batch_size: int
) -> Iterator[Outcome]:
    """Results of attempts start, start + 1, ... in order, solved `batch_size` at a time.

    While this process solves window k (on the GPU), the pool sets up window k + 1 and
    finishes window k - 1 (views, voxels), which goes out after that solve: at most about
    three windows are in flight (memory stays bounded); a run that stops wastes at most the
    one solve ahead.
    """
    with task_pool(workers) as pool:
        first = start
        setups = _submit_setups(pool, config, seed, first, batch_size)
        finishing: list = []
        while True:
            window = [h.result() for h in setups]
            first += batch_size
            setups = _submit_setups(pool, config, seed, first, batch_size)
            results = _solve_window(config, window, device)
            for handle in finishing:
                yield handle.result()
            finishing = _submit_finishes(pool, config, window, results)


def _outcomes(
    config: SampleConfig,
    seed: int,
    start: int,
    device: str,
    workers: int,
    batch_size: int,
    remaining: int,
) -> Iterator[Outcome]:
    """The attempts from `start` on, in order: batched when `batch_size` > 1 (windows of at
    most `remaining` attempts, the samples still to make), else per sample.

    (`generate` iterates over it directly, so leaving the loop closes it and its pool.)"""
    if batch_size > 1:
        window = min(batch_size, remaining)
        return _batched_attempts(config, seed, start, device, workers, window)
    return _attempts(config, seed, start, device, workers)


def generate(
    out: str | os.PathLike,
    num_samples: int,
    seed: int = 0,
    config: SampleConfig | None = None,
    shard_size: int = 32,
    device: str = "cpu",
    workers: int = 1,
    progress: bool = True,
    batch_size: int | None = None,
) -> GenerateSummary:
    """Create (or resume) a dataset of `num_samples` samples under `out`.

    `batch_size`: attempts per batched nonlinear solve (fewer when fewer samples remain);
    1 is the per-sample path, None the device's default (`default_batch_size`). On CPU the
    samples are the same bytes whatever it is; on CUDA the batched path runs the compliance
    probe on CPU, so its samples may differ from the per-sample path's by rounding.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples: expected at least 1, got {num_samples}")
    if shard_size < 1:
        raise ValueError(f"shard_size: expected at least 1, got {shard_size}")
    if workers < 1:
        raise ValueError(f"workers: expected at least 1, got {workers}")
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device: expected 'cpu' or 'cuda', got {device!r}")
    batch_size = check_batch_size(default_batch_size(device) if batch_size is None else batch_size)
    config = SampleConfig() if config is None else config
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    solver = solver_name(device, batch_size)
    manifest = _open_or_create(out, num_samples, seed, shard_size, config, solver)
    start = time.perf_counter()
    new = 0
    pending: list[dict] = []
    dropped = 0
    first = manifest.next_attempt
    if manifest.count < num_samples:
        from tqdm import tqdm

        bar = tqdm(
            total=num_samples,
            initial=manifest.count,
            unit="sample",
            desc="generate",
            disable=not progress,
        )
        for attempt, sample, _ in _outcomes(
            config, seed, first, device, workers, batch_size, num_samples - manifest.count
        ):
            if sample is None:
                dropped += 1
                bar.set_postfix(dropped=manifest.dropped + dropped)
            else:
                pending.append(sample)
                new += 1
                bar.update(1)
            target = min(shard_size, num_samples - manifest.count)
            if len(pending) == target:
                name = f"shard-{len(manifest.shards):05d}.zip"
                digest = write_shard(out / name, pending)
                manifest.shards.append(
                    ShardInfo(name, first, attempt + 1, len(pending), dropped, digest)
                )
                manifest.save(out)
                first, pending, dropped = attempt + 1, [], 0
                if manifest.count >= num_samples:
                    break
        bar.close()
    seconds = time.perf_counter() - start
    disp, vis = dataset_statistics(out, manifest)
    return GenerateSummary(manifest.count, manifest.dropped, seconds, new, disp, vis)


def solver_name(device: str, batch_size: int) -> str:
    """The manifest's `solver`: what decides a sample's bytes besides its seed and config."""
    if device == "cpu":
        return "cpu"
    return f"{device}-batched" if batch_size > 1 else device


def _open_or_create(
    out: Path,
    num_samples: int,
    seed: int,
    shard_size: int,
    config: SampleConfig,
    solver: str = "cpu",
) -> Manifest:
    if (out / "manifest.json").exists():
        manifest = Manifest.load(out)
        if manifest.solver != solver and manifest.shards:
            raise ValueError(
                f"out: {out} holds samples solved with {manifest.solver!r}, this run would use "
                f"{solver!r} (their samples differ by rounding); resume with the same --device "
                f"and batch size, or use another directory"
            )
        if (
            manifest.seed != seed
            or manifest.shard_size != shard_size
            or (manifest.config != _jsonable(config.to_dict()))
        ):
            raise ValueError(
                f"out: {out} holds a dataset made with other settings (seed "
                f"{manifest.seed}, shard size {manifest.shard_size}); use another "
                f"directory"
            )
        for info in manifest.shards:
            check_shard(out, info, "out")
        manifest.num_samples = max(manifest.num_samples, num_samples)
        manifest.solver = solver  # (the same, or nothing solved yet)
        return manifest
    manifest = Manifest(
        seed=seed,
        num_samples=num_samples,
        shard_size=shard_size,
        config=_jsonable(config.to_dict()),
        solver=solver,
    )
    manifest.save(out)
    return manifest


def _jsonable(value):
    """Config dict with tuples as lists, the form it takes after a JSON round trip."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def dataset_statistics(
    out: str | os.PathLike, manifest: Manifest | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample grasp-centre displacement (mm) and visible fraction, read from the shards."""
    out = Path(out)
    manifest = Manifest.load(out) if manifest is None else manifest
    disp, vis = [], []
    for info in manifest.shards:
        reader = ShardReader(out / info.file)
        for k in range(reader.count):
            s = reader.read(k, ("displacement", "grasp_center", "visible", "nodes", "tets"))
            disp.append(1e3 * float(np.linalg.norm(s["displacement"][int(s["grasp_center"])])))
            surface = np.unique(boundary_faces(s["tets"]))
            vis.append(float(s["visible"][surface].mean()))
        reader.close()
    return np.asarray(disp), np.asarray(vis)


def format_summary(summary: GenerateSummary) -> str:
    """The text `banet generate` prints at the end."""
    lines = [
        f"samples: {summary.count} written, {summary.dropped} dropped (failed solves or no "
        f"free grasp point)",
        f"speed: {summary.samples_per_second:.2f} samples/s ({summary.new_samples} new in "
        f"{summary.seconds:.1f} s)",
    ]
    if summary.grasp_displacement_mm.size:
        q = np.percentile(summary.grasp_displacement_mm, [25, 50, 75])
        lines.append(
            f"grasp-point displacement: median {q[1]:.1f} mm (25-75%: {q[0]:.1f}-"
            f"{q[2]:.1f} mm; paper: 38.8 mm)"
        )
        hist, edges = np.histogram(summary.visible_fraction, bins=9, range=(0.1, 1.0))
        lines.append("visible fraction histogram:")
        width = max(hist.max(), 1)
        for h, lo, hi in zip(hist, edges[:-1], edges[1:], strict=True):
            lines.append(f"  {lo * 100:3.0f}-{hi * 100:3.0f}% {h:6d} {'#' * round(40 * h / width)}")
    return "\n".join(lines)
