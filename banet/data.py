"""Reading datasets made by `banet generate`: a lazy PyTorch Dataset and the raw samples.

Splits are fixed by sample position: every tenth sample (positions 9, 19, ...) is validation,
the rest training (the paper's 90/10); ``"all"`` is every sample (a test set is a separate
dataset generated from another seed). Items are read from their shard one at a time, so memory
stays bounded whatever the dataset's size; each DataLoader worker keeps its own open shard.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from banet.shards import Manifest, ShardReader

SPLITS = ("train", "val", "all")
VAL_EVERY = 10


def split_positions(count: int, split: str) -> np.ndarray:
    """Sample positions (0..count-1) that belong to `split`."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    pos = np.arange(count)
    if split == "all":
        return pos
    val = (pos % VAL_EVERY) == VAL_EVERY - 1
    return pos[val] if split == "val" else pos[~val]


class ShardedDataset(Dataset):
    """The samples of one split; `raw(i)` gives every stored field of item i."""

    def __init__(self, path: str | os.PathLike, split: str = "all"):
        self.path = Path(path)
        self.manifest = Manifest.load(self.path)
        starts = np.cumsum([0] + [s.count for s in self.manifest.shards])
        self._starts = starts
        self.positions = split_positions(int(starts[-1]), split)
        self.split = split
        self._reader: ShardReader | None = None
        self._reader_shard = -1
        self._reader_pid = -1

    def __len__(self) -> int:
        return int(self.positions.size)

    def _locate(self, item: int) -> tuple[int, int]:
        if not -len(self) <= item < len(self):
            raise IndexError(f"item: {item} out of range for {len(self)} samples")
        pos = int(self.positions[item])
        shard = int(np.searchsorted(self._starts, pos, side="right") - 1)
        return shard, pos - int(self._starts[shard])

    def _read(self, item: int, fields) -> dict:
        shard, local = self._locate(item)
        if self._reader_pid != os.getpid():
            # A forked DataLoader worker inherits the parent's open shard, whose file offset
            # the processes would share: every process opens its own.
            self._reader, self._reader_shard, self._reader_pid = None, -1, os.getpid()
        if shard != self._reader_shard:
            if self._reader is not None:
                self._reader.close()
            self._reader = ShardReader(self.path / self.manifest.shards[shard].file)
            self._reader_shard = shard
        return self._reader.read(local, fields)

    def raw(self, item: int) -> dict:
        """Every stored array of item `item` (mesh, attachments, solve, grids)."""
        return self._read(item, None)

    def __getitem__(self, item: int) -> dict:
        s = self._read(item, ("input", "label"))
        return {
            "input": torch.from_numpy(s["input"]),
            "label": torch.from_numpy(s["label"]),
            "index": int(self.positions[item]),
        }

    def __getstate__(self):  # open zip files do not pickle into DataLoader workers
        state = self.__dict__.copy()
        state["_reader"], state["_reader_shard"], state["_reader_pid"] = None, -1, -1
        return state


def material_of(raw: dict):
    """The ground-truth `Material` of a raw sample (as simulated, law included)."""
    from dissect_env.sim import Material

    return Material(float(raw["young"]), float(raw["poisson"]), model=str(raw["material_model"]))


def open_dataset(path: str | os.PathLike, split: str = "all") -> ShardedDataset:
    """The `split` of the dataset under `path`."""
    return ShardedDataset(path, split)


def stack_dataset(
    dataset: Dataset,
    count: int | None = None,
    *,
    device: str | torch.device = "cpu",
    num_workers: int = 0,
    progress=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The inputs (float16) and labels (uint8) of the first `count` items of `dataset` (all by
    default), each stacked into one tensor on `device`: about 2.4 MB an item at 64^3, read once
    where a run would otherwise decode every item on every pass. `progress` wraps the batch
    iterator (say a tqdm) if given."""
    n = len(dataset) if count is None else min(count, len(dataset))
    if n < 1:
        raise ValueError("dataset: holds no items to stack")
    dev = torch.device(device)
    first = dataset[0]
    x = torch.empty((n, *first["input"].shape), dtype=torch.float16, device=dev)
    y = torch.empty((n, *first["label"].shape), dtype=torch.uint8, device=dev)
    part = dataset if n == len(dataset) else Subset(dataset, range(n))
    loader = DataLoader(part, batch_size=64, num_workers=num_workers, pin_memory=dev.type == "cuda")
    i = 0
    for batch in loader if progress is None else progress(loader):
        b = len(batch["input"])
        x[i : i + b] = batch["input"].to(dev, torch.float16)
        y[i : i + b] = batch["label"].to(dev, torch.uint8)
        i += b
    return x, y
