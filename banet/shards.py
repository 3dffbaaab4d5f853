"""Dataset files: compressed shards of samples and the manifest that lists them.

A shard is a ZIP archive of `.npy` members named ``<local index>/<field>.npy`` (NumPy can open
it as an `.npz`), written with fixed timestamps so that the same samples give the same bytes,
and read one member at a time so that a reader never holds more than one sample. The manifest
(`manifest.json`) records the schema version, the generation config and seed, each finished
shard with its attempt range, counts and SHA-256, and is rewritten atomically after each shard:
a killed run loses at most the shard in progress and resumes after the last one listed.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from dissect_env.fileio import atomic_write_bytes, atomic_write_text

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class ShardInfo:
    """One finished shard: its file, the attempts it covers and what they gave."""

    file: str
    first_attempt: int
    end_attempt: int
    """One past the last attempt index this shard consumed."""
    count: int
    dropped: int
    sha256: str


@dataclass
class Manifest:
    """The dataset's table of contents (mutable while a run appends shards)."""

    seed: int
    num_samples: int
    shard_size: int
    config: dict
    schema_version: int = SCHEMA_VERSION
    shards: list[ShardInfo] = field(default_factory=list)
    solver: str = "cpu"
    """Where the solves ran: "cpu" (any batch size: the same bytes), "cuda" or "cuda-batched"
    (their samples differ by rounding, so a dataset resumes only with the solver it began with).
    Manifests written before this field was recorded read as "cpu"."""

    @property
    def count(self) -> int:
        return sum(s.count for s in self.shards)

    @property
    def dropped(self) -> int:
        return sum(s.dropped for s in self.shards)

    @property
    def next_attempt(self) -> int:
        return self.shards[-1].end_attempt if self.shards else 0

    def save(self, directory: str | os.PathLike) -> None:
        atomic_write_text(Path(directory) / MANIFEST, json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, directory: str | os.PathLike) -> Manifest:
        path = Path(directory) / MANIFEST
        if not path.is_file():
            raise FileNotFoundError(f"path: no {MANIFEST} in {directory} (not a dataset?)")
        data = json.loads(path.read_text())
        if data.get("schema_version") != SCHEMA_VERSION:
            raise ValueError(
                f"path: dataset schema {data.get('schema_version')} is not the "
                f"supported version {SCHEMA_VERSION}"
            )
        data["shards"] = [ShardInfo(**s) for s in data["shards"]]
        return cls(**data)


def encode_shard(samples: list[dict[str, np.ndarray]]) -> bytes:
    """The bytes of a shard holding `samples` (deterministic for equal arrays)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for k, sample in enumerate(samples):
            for name in sorted(sample):
                member = io.BytesIO()
                np.lib.format.write_array(
                    member, np.asarray(sample[name], order="C"), allow_pickle=False
                )
                info = zipfile.ZipInfo(f"{k:05d}/{name}.npy", date_time=_ZIP_EPOCH)
                info.compress_type = zipfile.ZIP_DEFLATED
                zf.writestr(info, member.getvalue())
    return buf.getvalue()


def write_shard(path: str | os.PathLike, samples: list[dict[str, np.ndarray]]) -> str:
    """Write a shard atomically; returns its SHA-256."""
    data = encode_shard(samples)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def check_shard(directory: str | os.PathLike, info: ShardInfo, argument: str) -> None:
    """ValueError naming `argument` when the shard `info` lists is missing from `directory` or
    its bytes do not match the manifest's SHA-256."""
    path = Path(directory) / info.file
    if not path.is_file() or file_sha256(path) != info.sha256:
        raise ValueError(f"{argument}: shard {info.file} is missing or corrupt")


class ShardReader:
    """Random access to the samples of one shard, one member at a time."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._zip = zipfile.ZipFile(self.path)
        names = self._zip.namelist()
        self.count = len({n.split("/", 1)[0] for n in names})
        self.fields = sorted({n.split("/", 1)[1][:-4] for n in names})

    def read(self, index: int, fields: list[str] | tuple[str, ...] | None = None) -> dict:
        if not 0 <= index < self.count:
            raise IndexError(f"index: {index} out of range for a shard of {self.count}")
        out = {}
        for name in self.fields if fields is None else fields:
            with self._zip.open(f"{index:05d}/{name}.npy") as f:
                out[name] = np.lib.format.read_array(f, allow_pickle=False)
        return out

    def close(self) -> None:
        self._zip.close()
