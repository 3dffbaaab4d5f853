"""Atomic writes: complete content, plain-open permissions, nothing left behind on failure."""

import os
import stat

import pytest

from dissect_env.fileio import atomic_write_bytes, atomic_write_text


def test_write_creates_folders_and_gives_plain_permissions(tmp_path):
    path = tmp_path / "a" / "b" / "out.txt"
    atomic_write_text(path, "hello")
    assert path.read_text() == "hello"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in path.parent.iterdir()] == ["out.txt"]


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "out.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(path, "not bytes")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]
