"""Shared test helpers: running the repository's scripts, and torch's thread count."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def run():
    """`run(*args)`: stdout of `python *args` in the repository root; fails on a non-zero exit."""

    def _run(*args: str) -> str:
        out = subprocess.run(
            [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=600
        )
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout

    return _run


@pytest.fixture
def two_torch_threads():
    """torch on 2 CPU threads for the test (CI's core count), restored afterwards."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def three_sample_dataset(tmp_path_factory):
    """A 3-sample dataset of small tissues (seed 5, shards of 2) for scoring weights."""
    from small_samples import SMALL

    import banet.generate as gen

    out = tmp_path_factory.mktemp("three_samples")
    gen.generate(out, 3, seed=5, config=SMALL, shard_size=2, progress=False)
    return out
