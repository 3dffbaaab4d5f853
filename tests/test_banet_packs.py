"""Dataset packs: a dataset as its draws and solutions, rebuilt by `banet unpack`."""

import dataclasses
import json

import numpy as np
import pytest
from small_samples import SMALL

import banet.generate as gen
from banet.cli import main
from banet.data import open_dataset
from banet.packs import (
    KEPT,
    _record,
    _replay_quality,
    dequantize,
    pack_dataset,
    parse_shard_range,
    quantize,
    read_pack,
    unpack_dataset,
)
from banet.samples import SampleConfig, sample_rng
from banet.shards import Manifest
from dissect_env.tissue import TetMesh, generate_tissue

# Small tissues solve fast; a wide keep-out around the attachments makes some attempts fail
# (seed 11: attempts 0, 1, 4 and 6), so that both shards hold dropped attempts and the pack has
# to find each sample's attempt.
DROPPY = dataclasses.replace(SMALL, min_attached_distance=0.02)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    gen.generate(out, 4, seed=11, config=DROPPY, shard_size=2, progress=False)
    return out


@pytest.fixture(scope="module")
def packed(dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("pack") / "train.npz"
    summary = pack_dataset(dataset, path, progress=False)
    return path, summary


def _all_samples(path):
    ds = open_dataset(path)
    return [ds.raw(i) for i in range(len(ds))]


def test_the_fixture_has_dropped_attempts(dataset):
    manifest = Manifest.load(dataset)
    assert [s.dropped for s in manifest.shards] == [2, 2]


def test_quantize_round_trip():
    rng = np.random.default_rng(0)
    u = rng.normal(scale=0.03, size=(500, 3)).astype(np.float32)
    q, scale = quantize(u)
    assert q.dtype == np.int16 and np.abs(q).max() == 32767
    assert np.abs(dequantize(q, scale) - u).max() <= 0.5 * scale + 1e-9
    q0, s0 = quantize(np.zeros((4, 3), np.float32))
    assert s0 == 1.0 and not dequantize(q0, s0).any()


def test_sample_config_survives_json():
    config = dataclasses.replace(DROPPY, young=(4e3, 5e3))
    again = SampleConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config


def test_pack_finds_attempts_and_is_small(dataset, packed):
    path, summary = packed
    assert (summary.samples, summary.shards) == (4, 2)
    pack = read_pack(path)
    assert pack.manifest == Manifest.load(dataset) and pack.first_shard == 0
    assert [[int(r["attempt"]) for r in shard] for shard in pack.shards] == [[2, 3], [5, 7]]
    dataset_bytes = sum(f.stat().st_size for f in dataset.glob("shard-*.zip"))
    assert summary.bytes < dataset_bytes / 20


def test_unpack_rebuilds_the_dataset(dataset, packed, tmp_path):
    summary = unpack_dataset(packed[0], tmp_path, progress=False)
    assert (summary.count, summary.identical, summary.resimulated, summary.dropped) == (4, 4, 0, 0)
    src, out = Manifest.load(dataset), Manifest.load(tmp_path)
    assert out.solver == "cpu+pack"
    strip = [dataclasses.replace(s, sha256="") for s in src.shards]
    assert [dataclasses.replace(s, sha256="") for s in out.shards] == strip
    for a, b in zip(_all_samples(dataset), _all_samples(tmp_path), strict=True):
        assert a.keys() == b.keys()
        for name in a:
            assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
            if name == "displacement":
                step = np.abs(a[name]).max() / 32767
                assert np.abs(a[name] - b[name]).max() <= 0.5 * step + 1e-9
            elif name == "input":
                diff = np.abs(a[name].astype(np.float32) - b[name].astype(np.float32))
                assert np.array_equal(a[name][0], b[name][0])  # the SDF channel is exact
                assert diff.max() <= 1e-4 and (diff == 0).mean() > 0.99
            else:
                assert np.array_equal(a[name], b[name]), name


def test_unpack_resumes_where_it_stopped(packed, tmp_path):
    clean, resumed = tmp_path / "clean", tmp_path / "resumed"
    unpack_dataset(packed[0], clean, progress=False)
    unpack_dataset(packed[0], resumed, progress=False)
    manifest = Manifest.load(resumed)
    manifest.shards = manifest.shards[:1]  # as if stopped after the first shard
    manifest.save(resumed)
    (resumed / "shard-00001.zip").unlink()
    summary = unpack_dataset(packed[0], resumed, progress=False)
    assert summary.count == 4 and summary.identical == 2
    assert Manifest.load(resumed) == Manifest.load(clean)


def test_a_tissue_that_does_not_replay_is_simulated_again(dataset, packed, tmp_path):
    with np.load(packed[0]) as z:
        columns = {name: z[name] for name in z.files}
    columns["tets_digest"][1] ^= 1  # as if this machine meshed sample 1 differently
    bad = tmp_path / "bad.npz"
    np.savez_compressed(bad, **columns)
    summary = unpack_dataset(bad, tmp_path / "out", progress=False)
    assert (summary.identical, summary.resimulated, summary.dropped) == (3, 1, 0)
    # simulated again on the machine that made it: every byte of the original sample
    original, rebuilt = _all_samples(dataset)[1], _all_samples(tmp_path / "out")[1]
    for name in original:
        assert np.array_equal(original[name], rebuilt[name]), name


def test_parts_unpack_in_order_into_the_whole_dataset(dataset, packed, tmp_path):
    one, two = tmp_path / "one.npz", tmp_path / "two.npz"
    assert pack_dataset(dataset, one, progress=False, shards=(0, 1)).samples == 2
    assert pack_dataset(dataset, two, progress=False, shards=(1, None)).samples == 2
    assert read_pack(two).first_shard == 1 and len(read_pack(two).shards) == 1
    assert read_pack(one).total_shards == read_pack(two).total_shards == 2
    with pytest.raises(ValueError, match=r"holds shards 1 to 1 .* only 0 before them"):
        unpack_dataset(two, tmp_path / "wrong", progress=False)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    unpack_dataset(packed[0], whole, progress=False)
    assert unpack_dataset(one, parts, progress=False).count == 2
    summary = unpack_dataset(two, parts, progress=False)
    assert (summary.count, summary.identical) == (4, 2)
    assert Manifest.load(parts) == Manifest.load(whole)
    for a, b in zip(_all_samples(whole), _all_samples(parts), strict=True):
        for name in a:
            assert np.array_equal(a[name], b[name]), name
    # the first part again: nothing left to do; the dataset stays whole
    assert unpack_dataset(one, parts, progress=False).identical == 0
    assert Manifest.load(parts) == Manifest.load(whole)


def test_replay_check_tells_rounding_from_a_different_tissue():
    mesh = generate_tissue(DROPPY.tissue, sample_rng(11, 2))
    sample = {"nodes": mesh.nodes, "tets": mesh.tets, "displacement": np.zeros_like(mesh.nodes)}
    sample.update({k: np.zeros(1) for k in ("attached", "visible", "grasped")})
    rec = _record({**{k: np.float32(0) for k in KEPT}, **sample}, 2)
    assert _replay_quality(mesh, rec) == "identical"
    rounded = np.nextafter(mesh.nodes, np.float32(1))  # one float32 step on every coordinate
    assert _replay_quality(TetMesh.from_arrays(rounded, mesh.tets), rec) == "close"
    for shift in (1e-3, 5e-5):  # one node moved: another tissue
        moved = mesh.nodes.copy()
        moved[len(moved) // 2, 0] += shift
        assert _replay_quality(TetMesh.from_arrays(moved, mesh.tets), rec) is None
    assert _replay_quality(None, rec) is None


def test_bad_input_is_refused(dataset, packed, tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match=r"pack: .* not a readable pack"):
        unpack_dataset(junk, tmp_path / "a", progress=False)
    one = tmp_path / "one.npy"
    np.save(one, np.zeros(3))
    with pytest.raises(ValueError, match=r"pack: .* not a readable pack"):
        unpack_dataset(one, tmp_path / "a", progress=False)
    with np.load(packed[0]) as z:
        columns = {name: z[name] for name in z.files if name != "displacement_q"}
    np.savez(tmp_path / "short.npz", **columns)
    with pytest.raises(ValueError, match=r"not a valid pack \(no column displacement_q"):
        unpack_dataset(tmp_path / "short.npz", tmp_path / "a", progress=False)
    with pytest.raises(FileNotFoundError, match=r"data: no manifest\.json"):
        pack_dataset(tmp_path / "nothing", tmp_path / "p.npz")
    with pytest.raises(FileNotFoundError, match="pack: no file"):
        unpack_dataset(tmp_path / "missing.npz", tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match=r"out: .* holds another dataset"):
        unpack_dataset(packed[0], dataset, progress=False)
    with pytest.raises(ValueError, match="workers"):
        pack_dataset(dataset, tmp_path / "p.npz", workers=0)
    rebuilt = tmp_path / "rebuilt"
    unpack_dataset(packed[0], rebuilt, progress=False)
    with pytest.raises(ValueError, match="solved with 'cpu\\+pack'"):
        gen.generate(rebuilt, 6, seed=11, config=DROPPY, shard_size=2, progress=False)
    # a pack of the first shard only adds nothing to the two-shard rebuild, and leaves it whole
    first = tmp_path / "first"
    first.mkdir()
    manifest = Manifest.load(dataset)
    manifest.shards = manifest.shards[:1]
    manifest.save(first)
    (first / "shard-00000.zip").write_bytes((dataset / "shard-00000.zip").read_bytes())
    pack_dataset(first, tmp_path / "first.npz", progress=False)
    before = Manifest.load(rebuilt)
    summary = unpack_dataset(tmp_path / "first.npz", rebuilt, progress=False)
    assert summary.count == 4 and summary.identical == 0
    assert Manifest.load(rebuilt) == before
    for bad in ((1, 1), (0, 3), (2, None)):
        with pytest.raises(ValueError, match=r"shards: expected a range within the dataset's 2"):
            pack_dataset(dataset, tmp_path / "p.npz", shards=bad)
    for text in ("1", "a:2", "2:1", "-1:"):
        with pytest.raises(ValueError, match=r"shards: expected"):
            parse_shard_range(text)
    (first / "shard-00000.zip").write_bytes(b"changed")
    with pytest.raises(ValueError, match=r"data: shard shard-00000\.zip is missing or corrupt"):
        pack_dataset(first, tmp_path / "again.npz", progress=False)


def test_cli_pack_and_unpack(dataset, tmp_path, capsys):
    pack = tmp_path / "p.npz"
    assert main(["pack", str(dataset), "--out", str(pack), "--no-progress"]) == 0
    assert "packed 4 samples of 2 shards" in capsys.readouterr().out
    assert main(["unpack", str(pack), "--out", str(tmp_path / "d"), "--no-progress"]) == 0
    assert "4 replayed identically" in capsys.readouterr().out
    assert main(["unpack", str(tmp_path / "none.npz"), "--out", str(tmp_path / "e")]) == 2
    capsys.readouterr()
    parts = [str(tmp_path / "p1.npz"), str(tmp_path / "p2.npz")]
    for part, shards in zip(parts, (":1", "1:"), strict=True):
        assert main(["pack", str(dataset), "--out", part, "--shards", shards, "--no-progress"]) == 0
    assert "packed 2 samples of 1 shards" in capsys.readouterr().out
    assert main(["unpack", parts[0], "--out", str(tmp_path / "f"), "--no-progress"]) == 0
    assert "holds 1 of the dataset's 2 shards: the parts after shard 0" in capsys.readouterr().err
    assert main(["unpack", *parts, "--out", str(tmp_path / "f"), "--no-progress"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert main(["unpack", *parts, "--out", str(tmp_path / "g"), "--no-progress"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{parts[0]}: samples: 2 in the dataset")
    assert out[1].startswith(f"{parts[1]}: samples: 4 in the dataset")
    assert main(["pack", str(dataset), "--out", parts[0], "--shards", "x"]) == 2
