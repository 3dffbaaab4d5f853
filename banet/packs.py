"""`banet pack` / `banet unpack`: a dataset as its draws and its solutions, a few KB a sample.

A sample is a function of its seed, attempt number and config, but its nonlinear solve costs
most of the half second it takes to make, and its view is drawn on the deformed tissue. A pack
keeps, per sample, what the tissue generator cannot give back: the attempt (which replays the
rest mesh from `sample_rng(seed, attempt)`), the attached and visible masks, the material, the
grasp and its force, the solver's statistics and the static displacement, quantized to int16
with a per-sample scale (at most 1.6 um off at 100 mm). `unpack` regenerates each tissue,
checks it against the pack's digest and rebuilds the shards (voxel grids and labels) with no
solve: a 5000-sample training set is about 32 MB instead of 2 GB, and comes back about four
times faster than it was generated.

Rebuilt samples equal the originals but for the displacement's rounding (and, through it, the
input grid's displacement channels, stored as float16 anyway). A tissue that does not replay on
the unpacking machine (another NumPy or SciPy meshing it differently) is simulated again from
its attempt, or dropped when that fails; both are counted. The rebuilt manifest's solver reads
``<solver>+pack``, so `banet generate` will not append its own samples to it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import time
import zipfile
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from banet.generate import task_pool
from banet.samples import (
    GraspSetup,
    SampleConfig,
    SampleFailed,
    SimulatedGrasp,
    make_sample,
    sample_arrays,
    sample_rng,
)
from banet.shards import SCHEMA_VERSION, Manifest, ShardInfo, ShardReader, check_shard, write_shard
from dissect_env.fileio import atomic_savez
from dissect_env.sim import Material, force_grasp
from dissect_env.tissue import MeshError, TetMesh, TissueConfig, generate_tissue

PACK_VERSION = 2
"""Version 2 adds the shard range of a part; version 1 packs (whole datasets) still read."""
NODE_TOLERANCE = 1e-6
"""Metres: a replayed tissue with the packed one's connectivity whose node centroid, spread and
`NODE_PROJECTIONS` random unit projections of all coordinates differ from the packed ones by
less than this counts as the same tissue, rounded differently (by another machine's NumPy)."""
NODE_PROJECTIONS = 16

KEPT = (
    "attached",
    "visible",
    "grasped",
    "grasp_center",
    "grasp_force",
    "young",
    "poisson",
    "material_model",
    "converged",
    "newton_iterations",
    "linear_iterations",
    "residual",
)
"""Shard fields a pack stores as they are; nodes, tets, displacement, input and label are
rebuilt."""

_RAGGED = ("attached", "visible", "displacement_q", "grasped")
"""Record fields of varying length (per node, or per grasped node), stored concatenated."""
_OUTCOMES = ("identical", "close", "resimulated", "dropped")
"""How a packed sample comes back (`UnpackSummary`'s counts)."""
_INT16_MAX = 32767


@dataclass(frozen=True)
class PackSummary:
    """What `pack_dataset` wrote."""

    samples: int
    shards: int
    bytes: int
    seconds: float


@dataclass(frozen=True)
class UnpackSummary:
    """What `unpack_dataset` rebuilt: how each sample came back (resumed shards not counted)."""

    count: int
    identical: int
    """Tissue replayed bit for bit."""
    close: int
    """Tissue replayed within `NODE_TOLERANCE` (rounding on another machine)."""
    resimulated: int
    """Tissue did not replay; the attempt was simulated again."""
    dropped: int
    """Tissue did not replay and simulating it again failed."""
    seconds: float
    shards: int = 0
    """Shards in the output folder now."""
    total_shards: int = 0
    """Shards of the whole dataset the pack came from (more than `shards` while parts are
    missing)."""


@dataclass(frozen=True)
class Pack:
    """What a pack file holds: its dataset's manifest up to the part's last shard, and the
    sample records of shards `first_shard` on (all of them for a whole dataset)."""

    manifest: Manifest
    first_shard: int
    shards: list[list[dict[str, np.ndarray]]]
    total_shards: int
    """Shards of the whole dataset when it was packed (parts after this one hold the rest)."""


def parse_shard_range(text: str) -> tuple[int, int | None]:
    """`START:STOP` (either may be empty) as (start, stop or None); Python's slice rules."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0] else 0
        stop = int(parts[1]) if parts[1] else None
    except ValueError:
        raise ValueError(f"shards: expected START:STOP (shard indices), got {text!r}") from None
    if start < 0 or (stop is not None and stop <= start):
        raise ValueError(f"shards: expected 0 <= START < STOP, got {text!r}")
    return start, stop


# ----------------------------------------------------------------------------- the record
def quantize(displacement: np.ndarray) -> tuple[np.ndarray, float]:
    """(N, 3) int16 and the scale (m per unit) that maps it back: max |u| spans the range."""
    u = np.asarray(displacement, dtype=np.float64)
    peak = float(np.abs(u).max()) if u.size else 0.0
    scale = peak / _INT16_MAX if peak > 0 else 1.0
    return np.rint(u / scale).astype(np.int16), scale


def dequantize(q: np.ndarray, scale: float) -> np.ndarray:
    """(N, 3) float32 metres from `quantize`'s output."""
    return (q.astype(np.float64) * float(scale)).astype(np.float32)


def _digest(array: np.ndarray, dtype) -> np.ndarray:
    """(16,) uint8: the first half of the SHA-256 of the array's bytes as `dtype`."""
    raw = hashlib.sha256(np.ascontiguousarray(array, dtype)).digest()
    return np.frombuffer(raw[:16], np.uint8)


def _tets_digest(tets: np.ndarray) -> np.ndarray:
    return _digest(tets, np.int32)


def _nodes_digest(nodes: np.ndarray) -> np.ndarray:
    return _digest(nodes, np.float32)


def _moments(nodes: np.ndarray) -> np.ndarray:
    """(6 + NODE_PROJECTIONS,) float64, metres: the nodes' centroid, per-axis spread and
    projections of all their coordinates on fixed random unit vectors (so that a change of
    the whole mesh or of a few nodes both show; an exact comparison is the digest's job)."""
    x = np.asarray(nodes, dtype=np.float64)
    w = np.random.default_rng(x.shape[0]).normal(size=(NODE_PROJECTIONS, x.size))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    return np.concatenate([x.mean(axis=0), x.std(axis=0), w @ x.reshape(-1)])


def _fingerprint(nodes: np.ndarray, tets: np.ndarray) -> dict[str, np.ndarray]:
    """The record fields `_replay_quality` compares a replayed tissue with."""
    return {
        "num_nodes": np.int32(nodes.shape[0]),
        "tets_digest": _tets_digest(tets),
        "nodes_digest": _nodes_digest(nodes),
        "node_moments": _moments(nodes),
    }


def _record(sample: dict, attempt: int) -> dict[str, np.ndarray]:
    q, scale = quantize(sample["displacement"])
    rec = {name: np.asarray(sample[name]) for name in KEPT}
    rec.update(_fingerprint(sample["nodes"], sample["tets"]))
    rec.update(attempt=np.int64(attempt), displacement_q=q, displacement_scale=np.float64(scale))
    return rec


def _replay_quality(mesh: TetMesh | None, rec: dict) -> str | None:
    """ "identical", "close" or None: how the replayed tissue compares with the packed one."""
    if mesh is None or mesh.num_nodes != int(rec["num_nodes"]):
        return None
    if not np.array_equal(_tets_digest(mesh.tets), rec["tets_digest"]):
        return None
    if np.array_equal(_nodes_digest(mesh.nodes), rec["nodes_digest"]):
        return "identical"
    if np.abs(_moments(mesh.nodes) - rec["node_moments"]).max() < NODE_TOLERANCE:
        return "close"
    return None


def _replay_tissue(tissue: TissueConfig, seed: int, attempt: int) -> TetMesh | None:
    """The rest mesh of attempt `attempt` (its first draw), or None when that attempt's
    tissue failed."""
    try:
        return generate_tissue(tissue, sample_rng(seed, attempt))
    except MeshError:
        return None


def rebuild_sample(
    config: SampleConfig, seed: int, rec: dict[str, np.ndarray]
) -> tuple[dict[str, np.ndarray] | None, str]:
    """The shard arrays of one packed sample and how they came back (`UnpackSummary`'s
    field names); (None, "dropped") when neither replay nor a new simulation gives it."""
    attempt = int(rec["attempt"])
    mesh = _replay_tissue(config.tissue, seed, attempt)
    how = _replay_quality(mesh, rec)
    try:
        if how is None:
            return make_sample(config, sample_rng(seed, attempt)), "resimulated"
        attached = rec["attached"].astype(bool)
        grasped = rec["grasped"].astype(np.int32)
        force = rec["grasp_force"].astype(np.float64)
        material = Material(
            float(rec["young"]), float(rec["poisson"]), model=str(rec["material_model"])
        )
        bcs = force_grasp(mesh, np.flatnonzero(attached), grasped, force)
        center = int(rec["grasp_center"])
        setup = GraspSetup(mesh, attached, material, center, grasped, force, bcs, None)
        stats = {
            "converged": bool(rec["converged"]),
            "newton_iterations": int(rec["newton_iterations"]),
            "linear_iterations": int(rec["linear_iterations"]),
            "residual": float(rec["residual"]),
        }
        u = dequantize(rec["displacement_q"], float(rec["displacement_scale"]))
        sim = SimulatedGrasp(setup, u, stats)
        return sample_arrays(sim, rec["visible"].astype(bool)), how
    except (SampleFailed, MeshError):
        return None, "dropped"


# --------------------------------------------------------------------------------- pack
def _shard_attempts(
    samples: list[dict], info: ShardInfo, seed: int, tissue: TissueConfig
) -> list[int]:
    """The attempt of each sample of a shard: consecutive when it dropped none, else found by
    replaying tissues from its first attempt on (the samples are in attempt order)."""
    span = info.end_attempt - info.first_attempt
    if len(samples) != info.count or info.count + info.dropped != span:
        raise ValueError(
            f"data: shard {info.file} holds {len(samples)} samples, its manifest entry "
            f"{info.count} samples and {info.dropped} dropped over {span} attempts"
        )
    if info.dropped == 0:
        return list(range(info.first_attempt, info.end_attempt))
    attempts, cursor = [], info.first_attempt
    for k, sample in enumerate(samples):
        rec = _fingerprint(sample["nodes"], sample["tets"])
        while _replay_quality(_replay_tissue(tissue, seed, cursor), rec) is None:
            cursor += 1
            if cursor >= info.end_attempt:
                raise ValueError(
                    f"data: sample {k} of shard {info.file} matches none of its attempts "
                    f"(made with another config or seed, or on a machine that meshes "
                    f"differently)"
                )
        attempts.append(cursor)
        cursor += 1
    return attempts


_READ = ("nodes", "tets", "displacement", *KEPT)


def _pack_shard(args: tuple[Path, ShardInfo, int, TissueConfig]) -> list[dict[str, np.ndarray]]:
    data, info, seed, tissue = args
    check_shard(data, info, "data")
    reader = ShardReader(Path(data) / info.file)
    try:
        samples = [reader.read(k, _READ) for k in range(reader.count)]
    finally:
        reader.close()
    attempts = _shard_attempts(samples, info, seed, tissue)
    return [_record(s, a) for s, a in zip(samples, attempts, strict=True)]


def _encode(records: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Columns of the pack file: per-sample fields stacked, ragged ones concatenated."""
    out = {}
    for name in records[0]:
        column = [r[name] for r in records]
        if name in _RAGGED:
            out[name] = np.concatenate(column)
            out[f"{name}.lengths"] = np.array([len(c) for c in column], np.int64)
        else:
            out[name] = np.stack(column)
    return out


def _decode(columns: dict[str, np.ndarray], count: int) -> list[dict[str, np.ndarray]]:
    parts = {}
    for name in _RAGGED:
        lengths = columns[f"{name}.lengths"]
        if lengths.shape != (count,) or lengths.sum() != len(columns[name]):
            raise ValueError(f"pack: column {name} does not match its lengths")
        parts[name] = np.split(columns[name], np.cumsum(lengths)[:-1])
    plain = [n for n in columns if n not in parts and not n.endswith(".lengths")]
    for name in plain:
        if len(columns[name]) != count:
            raise ValueError(f"pack: column {name} has {len(columns[name])} rows, expected {count}")
    return [
        {**{n: columns[n][i] for n in plain}, **{n: parts[n][i] for n in parts}}
        for i in range(count)
    ]


def pack_dataset(
    data: str | os.PathLike,
    out: str | os.PathLike,
    workers: int = 1,
    progress: bool = True,
    shards: tuple[int, int | None] = (0, None),
) -> PackSummary:
    """Write the pack of the dataset in `data` to the file `out` (atomically); `shards`
    (start, stop or None for the end) packs that range of its shards only, as a part."""
    from tqdm import tqdm

    if workers < 1:
        raise ValueError(f"workers: expected at least 1, got {workers}")
    data = Path(data)
    if not (data / "manifest.json").is_file():
        raise FileNotFoundError(f"data: no manifest.json in {data} (not a dataset?)")
    manifest = Manifest.load(data)
    if manifest.count == 0:
        raise ValueError(f"data: {data} has no finished sample to pack")
    total = len(manifest.shards)
    first, stop = shards
    stop = total if stop is None else stop
    if not 0 <= first < stop <= total:
        raise ValueError(
            f"shards: expected a range within the dataset's {total} shards, got {first}:{stop}"
        )
    manifest.shards = manifest.shards[:stop]
    part = manifest.shards[first:]
    if sum(s.count for s in part) == 0:
        raise ValueError(f"shards: {first}:{stop} of {data} hold no sample to pack")
    tissue = SampleConfig.from_dict(manifest.config).tissue
    start = time.perf_counter()
    records: list[dict[str, np.ndarray]] = []
    bar = tqdm(total=sum(s.count for s in part), unit="sample", desc="pack", disable=not progress)
    with task_pool(workers) as pool:
        futures = [pool.submit(_pack_shard, (data, s, manifest.seed, tissue)) for s in part]
        for future in futures:
            shard = future.result()
            records.extend(shard)
            bar.update(len(shard))
    bar.close()
    header = {
        "pack_version": PACK_VERSION,
        "manifest": asdict(manifest),
        "first_shard": first,
        "total_shards": total,
    }
    text = json.dumps(header)
    atomic_savez(out, header=np.frombuffer(text.encode(), np.uint8), **_encode(records))
    return PackSummary(
        len(records), len(part), Path(out).stat().st_size, time.perf_counter() - start
    )


# ------------------------------------------------------------------------------- unpack
_RECORD_COLUMNS = (
    *KEPT,
    "attempt",
    "num_nodes",
    "tets_digest",
    "nodes_digest",
    "node_moments",
    "displacement_q",
    "displacement_scale",
)


def read_pack(path: str | os.PathLike) -> Pack:
    """The pack in file `path`: its dataset's manifest and, per packed shard, its records."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pack: no file {path}")
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("one array, not an archive of columns")
        with z:
            columns = {name: z[name] for name in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise ValueError(f"pack: {path} is not a readable pack ({exc})") from None
    try:
        head = json.loads(columns.pop("header").tobytes())
        version, raw = head["pack_version"], head["manifest"]
        if version not in (1, PACK_VERSION):
            raise ValueError(f"pack version {version}, expected 1 to {PACK_VERSION}")
        if raw.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"dataset schema {raw.get('schema_version')}, expected {SCHEMA_VERSION}"
            )
        raw["shards"] = [ShardInfo(**s) for s in raw["shards"]]
        manifest = Manifest(**raw)
        SampleConfig.from_dict(manifest.config)
        first = int(head.get("first_shard", 0))
        total = int(head.get("total_shards", len(manifest.shards)))
        if not 0 <= first < len(manifest.shards) <= total:
            raise ValueError(f"shards {first} to {len(manifest.shards) - 1} of {total}")
        missing = [
            n for n in (*_RECORD_COLUMNS, *(f"{r}.lengths" for r in _RAGGED)) if n not in columns
        ]
        if missing:
            raise ValueError(f"no column {', '.join(missing)}")
        if any(np.ndim(columns[n]) < 1 for n in columns):
            raise ValueError("a column is not an array of rows")
        part = manifest.shards[first:]
        records = _decode(columns, sum(s.count for s in part))
    except (KeyError, TypeError, AttributeError, ValueError) as exc:
        raise ValueError(f"pack: {path} is not a valid pack ({exc})") from None
    bounds = np.cumsum([0] + [s.count for s in part])
    return Pack(manifest, first, [records[a:b] for a, b in itertools.pairwise(bounds)], total)


def _unpack_shard(args: tuple[str, dict, int, list[dict]]) -> tuple[str, int, dict[str, int]]:
    """Rebuild and write one shard; (its SHA-256, samples written, how they came back)."""
    path, config_dict, seed, records = args
    config = SampleConfig.from_dict(config_dict)
    samples, how = [], dict.fromkeys(_OUTCOMES, 0)
    for rec in records:
        sample, kind = rebuild_sample(config, seed, rec)
        how[kind] += 1
        if sample is not None:
            samples.append(sample)
    return write_shard(path, samples), len(samples), how


def _resumable(out: Path, source: Manifest) -> Manifest:
    """The manifest to append to: the one already in `out` when it is this pack's, else new."""
    solver = f"{source.solver.removesuffix('+pack')}+pack"
    if not (out / "manifest.json").exists():
        return Manifest(
            seed=source.seed,
            num_samples=source.num_samples,
            shard_size=source.shard_size,
            config=source.config,
            solver=solver,
        )
    done = Manifest.load(out)
    same = (done.seed, done.shard_size, done.config, done.solver) == (
        source.seed,
        source.shard_size,
        source.config,
        solver,
    )
    # Shards beyond the pack's are allowed: a pack of the first part, unpacked again after
    # the later parts, has nothing left to do.
    if not same or any(
        (d.file, d.first_attempt) != (s.file, s.first_attempt)
        for d, s in zip(done.shards, source.shards, strict=False)
    ):
        raise ValueError(f"out: {out} holds another dataset; use another directory")
    for info in done.shards:
        check_shard(out, info, "out")
    done.num_samples = max(done.num_samples, source.num_samples)
    return done


def _in_order(pool, tasks: list, window: int) -> Iterator:
    """Results of `tasks` (function, argument) in order, at most `window` pending at a time
    (memory stays bounded however many shards there are)."""
    pending: deque = deque()
    for fn, arg in tasks:
        pending.append(pool.submit(fn, arg))
        if len(pending) >= window:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def unpack_dataset(
    pack: str | os.PathLike, out: str | os.PathLike, workers: int = 1, progress: bool = True
) -> UnpackSummary:
    """Rebuild the dataset of `pack` under `out` (resuming shards already rebuilt there); a
    part goes after the shards before it, which `out` must hold already."""
    from tqdm import tqdm

    if workers < 1:
        raise ValueError(f"workers: expected at least 1, got {workers}")
    source = read_pack(pack)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = _resumable(out, source.manifest)
    have, first = len(manifest.shards), source.first_shard
    if have < first:
        raise ValueError(
            f"pack: {pack} holds shards {first} to {len(source.manifest.shards) - 1} of its "
            f"dataset, {out} only {have} before them: unpack the parts before it first"
        )
    manifest.save(out)
    start = time.perf_counter()
    todo = list(zip(source.manifest.shards[first:], source.shards, strict=True))[have - first :]
    total = dict.fromkeys(_OUTCOMES, 0)
    part = sum(s.count for s in source.manifest.shards[first:])
    done = part - sum(info.count for info, _ in todo)
    bar = tqdm(total=part, initial=done, unit="sample", desc="unpack", disable=not progress)
    tasks = [
        (_unpack_shard, (str(out / info.file), source.manifest.config, source.manifest.seed, recs))
        for info, recs in todo
    ]
    with task_pool(workers) as pool:
        results = _in_order(pool, tasks, 2 * workers)
        for (info, _), (digest, count, how) in zip(todo, results, strict=True):
            lost = info.count - count
            manifest.shards.append(
                dataclasses.replace(info, count=count, dropped=info.dropped + lost, sha256=digest)
            )
            manifest.save(out)
            for key, value in how.items():
                total[key] += value
            bar.update(info.count)
    bar.close()
    return UnpackSummary(
        manifest.count,
        seconds=time.perf_counter() - start,
        shards=len(manifest.shards),
        total_shards=source.total_shards,
        **total,
    )


def format_unpack(summary: UnpackSummary) -> str:
    """The line `banet unpack` prints."""
    return (
        f"samples: {summary.count} in the dataset; this run: {summary.identical} replayed "
        f"identically, {summary.close} with rounding differences (below "
        f"{NODE_TOLERANCE * 1e6:.0f} um), {summary.resimulated} simulated again, "
        f"{summary.dropped} dropped; {summary.seconds:.1f} s"
    )
