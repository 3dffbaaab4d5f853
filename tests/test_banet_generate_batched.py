"""Batched generation (`banet generate --batch-size`): the phases of a sample and the batched
path give exactly the samples, shards and manifest of the per-sample path."""

import dataclasses

import numpy as np
import pytest
from test_banet_data import SMALL

import banet.generate as gen
from banet.cli import main
from banet.samples import (
    SampleFailed,
    finish_sample,
    grasp_result,
    make_sample,
    sample_rng,
    setup_grasp,
    solve_grasps,
)
from banet.shards import Manifest, ShardReader

# Attempt 0 of seed 11 fails in the setup (too few grasped nodes), attempt 6 in the nonlinear
# solve (Newton budget): both kinds of drop occur within the first window or two.
MIXED = dataclasses.replace(SMALL, min_grasped_nodes=8)
SEED, COUNT, SHARD = 11, 6, 4


def _run(out, **kwargs):
    return gen.generate(
        out, COUNT, seed=SEED, config=MIXED, shard_size=SHARD, progress=False, **kwargs
    )


@pytest.fixture(scope="module")
def per_sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("per_sample")
    _run(out, batch_size=1)
    return out


def _shard_rows(out):
    """(first, end, count, dropped, sha256) of every shard of the dataset in `out`."""
    m = Manifest.load(out)
    return [(s.first_attempt, s.end_attempt, s.count, s.dropped, s.sha256) for s in m.shards]


def _samples(out):
    """Every sample of the dataset in `out`, as dicts of arrays, in order."""
    found = []
    for info in Manifest.load(out).shards:
        reader = ShardReader(out / info.file)
        found += [reader.read(k) for k in range(reader.count)]
        reader.close()
    return found


def _assert_same_dataset(got, expected):
    assert _shard_rows(got) == _shard_rows(expected)
    a, b = _samples(got), _samples(expected)
    assert len(a) == len(b) == COUNT
    for x, y in zip(a, b, strict=True):
        assert sorted(x) == sorted(y)
        for key in x:
            assert x[key].dtype == y[key].dtype, key
            assert np.array_equal(x[key], y[key]), key


def test_phases_draw_the_stream_as_before():
    """Values of attempt 0 of seed 11 recorded before make_sample was split into phases: a
    change of the order of the draws changes them."""
    s = make_sample(SMALL, sample_rng(11, 0))
    assert s["nodes"].shape == (222, 3)
    assert float(s["young"]) == 25763.5546875
    assert int(s["grasp_center"]) == 149
    assert int(s["visible"].sum()) == 168
    assert np.allclose(s["grasp_force"], [3.97189, -1.19744, 0.69908], rtol=1e-4)
    with pytest.raises(SampleFailed, match="static solve did not converge"):
        make_sample(SMALL, sample_rng(11, 6))


def test_phases_in_a_batch_equal_make_sample():
    setups = [setup_grasp(SMALL, sample_rng(11, a)) for a in (0, 1, 2)]
    results = solve_grasps(SMALL, setups)
    for a, setup, res in zip((0, 1, 2), setups, results, strict=True):
        got = finish_sample(SMALL, grasp_result(setup, res), setup.rng)
        expected = make_sample(SMALL, sample_rng(11, a))
        for key in expected:
            assert np.array_equal(got[key], expected[key]), key


def test_failed_setup_is_dropped_before_the_solve():
    with pytest.raises(SampleFailed, match="nodes within the grasp radius"):
        setup_grasp(MIXED, sample_rng(SEED, 0))


def test_batched_equals_per_sample(per_sample, tmp_path):
    summary = _run(tmp_path, batch_size=4, workers=2)
    assert summary.count == COUNT and summary.dropped == 2  # attempts 0 and 6
    assert Manifest.load(tmp_path).dropped == Manifest.load(per_sample).dropped == 2
    _assert_same_dataset(tmp_path, per_sample)


def test_batched_in_process_equals_per_sample(per_sample, tmp_path):
    _run(tmp_path, batch_size=3, workers=1)
    _assert_same_dataset(tmp_path, per_sample)


def _interrupt_once(monkeypatch, name: str, call: int):
    """Replace `banet.generate.<name>` by a copy whose `call`-th call raises
    KeyboardInterrupt (a killed run); returns the original."""
    real = getattr(gen, name)
    calls = {"n": 0}

    def dies(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(gen, name, dies)
    return real


def test_batched_resume_after_interruption(per_sample, tmp_path, monkeypatch):
    real = _interrupt_once(monkeypatch, "write_shard", 2)  # killed writing the second shard
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, batch_size=4, workers=2)
    assert Manifest.load(tmp_path).count == SHARD
    monkeypatch.setattr(gen, "write_shard", real)
    summary = _run(tmp_path, batch_size=4, workers=2)  # resumes at attempt 5, mid-window
    assert summary.count == COUNT and summary.new_samples == COUNT - SHARD
    _assert_same_dataset(tmp_path, per_sample)


def test_interrupted_solve_resumes(per_sample, tmp_path, monkeypatch):
    # windows 0-2 are out: window k goes out after the solve of window k + 1
    real = _interrupt_once(monkeypatch, "solve_grasps", 5)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, batch_size=2, workers=1)
    assert Manifest.load(tmp_path).count == SHARD
    monkeypatch.setattr(gen, "solve_grasps", real)
    _run(tmp_path, batch_size=2, workers=1)
    _assert_same_dataset(tmp_path, per_sample)


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "4"])
def test_bad_batch_size(tmp_path, bad):
    with pytest.raises(ValueError, match="batch_size: expected an integer >= 1"):
        gen.generate(tmp_path, 1, config=SMALL, batch_size=bad, progress=False)
    assert not (tmp_path / "manifest.json").exists()


def test_default_batch_size():
    assert gen.default_batch_size("cuda") == 256
    assert gen.default_batch_size("cpu") == 1


def test_cli_rejects_bad_batch_size(tmp_path, capsys):
    argv = ["generate", "--num-samples", "1", "--out", str(tmp_path / "d"), "--batch-size", "0"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--batch-size must be an integer >= 1, got 0" in err
    assert not (tmp_path / "d").exists()


def test_solver_is_recorded_and_a_resume_with_another_refused(tmp_path):
    import json

    assert gen.solver_name("cpu", 1) == gen.solver_name("cpu", 256) == "cpu"
    assert gen.solver_name("cuda", 1) == "cuda"
    assert gen.solver_name("cuda", 256) == "cuda-batched"
    gen.generate(tmp_path, 1, seed=SEED, config=SMALL, shard_size=1, progress=False)
    path = tmp_path / "manifest.json"
    data = json.loads(path.read_text())
    assert data["solver"] == "cpu"
    data["solver"] = "cuda-batched"  # as if begun on a GPU machine
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="solved with 'cuda-batched'"):
        gen.generate(tmp_path, 2, seed=SEED, config=SMALL, shard_size=1, progress=False)
    del data["solver"]  # a manifest from before the field: read as "cpu", resumes on CPU
    path.write_text(json.dumps(data))
    summary = gen.generate(tmp_path, 2, seed=SEED, config=SMALL, shard_size=1, progress=False)
    assert summary.count == 2 and Manifest.load(tmp_path).solver == "cpu"


class _KillsItsWorker:
    """A task argument whose unpickling ends the worker process (as the OOM killer would)."""

    def __reduce__(self):
        import os

        return (os._exit, (3,))


@pytest.mark.parametrize("batched", [False, True])
def test_a_killed_worker_fails_the_run_instead_of_hanging(batched):
    from concurrent.futures.process import BrokenProcessPool

    if batched:
        with gen.task_pool(2) as pool:
            with pytest.raises(BrokenProcessPool):
                pool.submit(print, _KillsItsWorker()).result()
    else:
        with pytest.raises(BrokenProcessPool):
            next(gen._attempts(_KillsItsWorker(), 0, 0, "cpu", 2))
