"""Dataset generation (paper III-A): samples, shards, manifest, resume and the lazy Dataset."""

import dataclasses

import numpy as np
import pytest
import torch
from small_samples import SMALL

import banet.generate as gen
from banet.data import open_dataset, split_positions, stack_dataset
from banet.grid import GridSpec
from banet.samples import SampleConfig, SampleFailed, make_sample, sample_rng
from banet.shards import Manifest, ShardReader, encode_shard
from banet.synthetic import SyntheticBlobs
from dissect_env.tissue import TetMesh


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    summary = gen.generate(out, 5, seed=11, config=SMALL, shard_size=2, progress=False)
    return out, summary


def test_generate_summary_and_manifest(dataset):
    out, summary = dataset
    assert summary.count == 5
    m = Manifest.load(out)
    assert [s.count for s in m.shards] == [2, 2, 1]
    assert m.count == 5 and m.dropped == summary.dropped
    assert m.shards[0].first_attempt == 0
    assert all(
        a.end_attempt == b.first_attempt for a, b in zip(m.shards, m.shards[1:], strict=False)
    )
    assert summary.grasp_displacement_mm.shape == (5,)
    assert (summary.grasp_displacement_mm > 0).all()
    text = gen.format_summary(summary)
    assert "samples/s" in text and "grasp-point displacement" in text


def test_sample_arrays(dataset):
    out, _ = dataset
    ds = open_dataset(out)
    grid = GridSpec()
    for i in range(len(ds)):
        s = ds.raw(i)
        mesh = TetMesh.from_arrays(s["nodes"], s["tets"])
        assert s["input"].shape == (4, 64, 64, 64) and s["input"].dtype == np.float16
        assert s["label"].shape == (1, 64, 64, 64) and s["label"].dtype == np.uint8
        assert s["displacement"].shape == (mesh.num_nodes, 3)
        assert bool(s["converged"]) and np.isfinite(s["displacement"]).all()
        # Attachments: a region of the lowest surface within the configured share of it.
        bottom = mesh.bottom_nodes()
        frac = s["attached"][bottom].mean()
        assert 0.05 - 0.01 <= frac <= 0.5 + 0.01
        assert not s["attached"][~bottom].any()
        vis = s["visible"][mesh.surface_nodes].mean()
        assert 0.1 - 0.01 <= vis <= 1.0
        # Labels: exactly the cells that hold attached nodes.
        place = grid.place(mesh.nodes)
        cells = place.cell_index(mesh.nodes[s["attached"]])
        expect = np.zeros((64, 64, 64), dtype=np.uint8)
        expect[cells[:, 0], cells[:, 1], cells[:, 2]] = 1
        assert np.array_equal(s["label"][0], expect)
        # SDF sign: negative at the cells of interior nodes, positive at the grid corners.
        interior = ~mesh.surface_mask()
        if interior.any():
            ic = place.cell_index(mesh.nodes[interior])
            assert (s["input"][0][ic[:, 0], ic[:, 1], ic[:, 2]] < 0).mean() > 0.9
        assert s["input"][0, 0, 0, 0] > 0 and s["input"][0, -1, -1, -1] > 0
        # The grasped nodes moved; the attached ones did not.
        assert np.abs(s["displacement"][s["attached"]]).max() == 0
        assert np.linalg.norm(s["displacement"][s["grasped"]], axis=1).min() > 0
        # Displacement channels are zero far from the visible surface.
        far = s["input"][0] > 3 * grid.voxel_size
        assert np.abs(s["input"][1:4][:, far]).max() == 0


def test_hidden_nodes_give_no_displacement():
    rng = sample_rng(3, 0)
    s = make_sample(SMALL, rng)
    s2 = make_sample(SMALL, sample_rng(3, 0))
    assert np.array_equal(s["input"], s2["input"])  # the same stream gives the same sample
    # Re-voxelize with nothing visible: the displacement channels vanish.
    from banet.voxelize import voxelize

    mesh = TetMesh.from_arrays(s["nodes"], s["tets"])
    none = np.zeros(mesh.num_nodes, dtype=bool)
    grid_in = voxelize(mesh, np.zeros_like(s["displacement"]), none)
    assert np.abs(grid_in[1:]).max() == 0
    assert np.allclose(grid_in[0], s["input"][0].astype(np.float32), atol=1e-3)


def test_same_seed_same_bytes(dataset, tmp_path):
    out, _ = dataset
    gen.generate(tmp_path, 5, seed=11, config=SMALL, shard_size=2, progress=False)
    for info in Manifest.load(out).shards:
        assert (tmp_path / info.file).read_bytes() == (out / info.file).read_bytes()


def test_resume_after_interruption_equals_clean_run(dataset, tmp_path, monkeypatch):
    out, _ = dataset
    real = gen.make_sample
    made = {"n": 0}

    def dies_on_fourth(*args, **kwargs):
        sample = real(*args, **kwargs)
        made["n"] += 1
        if made["n"] == 4:
            raise KeyboardInterrupt  # like Ctrl-C or a kill in the middle of shard 2
        return sample

    monkeypatch.setattr(gen, "make_sample", dies_on_fourth)
    with pytest.raises(KeyboardInterrupt):
        gen.generate(tmp_path, 5, seed=11, config=SMALL, shard_size=2, progress=False)
    assert Manifest.load(tmp_path).count == 2  # only the finished shard is listed
    assert not (tmp_path / "shard-00001.zip").exists()
    monkeypatch.setattr(gen, "make_sample", real)
    summary = gen.generate(tmp_path, 5, seed=11, config=SMALL, shard_size=2, progress=False)
    assert summary.count == 5 and summary.new_samples == 3
    clean = Manifest.load(out)
    resumed = Manifest.load(tmp_path)
    assert [s.sha256 for s in resumed.shards] == [s.sha256 for s in clean.shards]
    assert not list(tmp_path.glob(".*.tmp"))


def test_resume_refuses_other_settings_and_corrupt_shards(tmp_path):
    gen.generate(tmp_path, 2, seed=11, config=SMALL, shard_size=2, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        gen.generate(tmp_path, 4, seed=12, config=SMALL, shard_size=2, progress=False)
    (tmp_path / "shard-00000.zip").write_bytes(b"broken")
    with pytest.raises(ValueError, match="corrupt"):
        gen.generate(tmp_path, 4, seed=11, config=SMALL, shard_size=2, progress=False)


def test_failed_samples_are_dropped(tmp_path):
    # A grasp radius too small to hold the required nodes fails every attempt cleanly.
    bad = dataclasses.replace(SMALL, grasp_radius=(1e-4, 1e-4))
    with pytest.raises(SampleFailed):
        make_sample(bad, sample_rng(0, 0))


def test_dataset_splits_and_items(dataset):
    out, _ = dataset
    assert split_positions(25, "val").tolist() == [9, 19]
    assert len(split_positions(25, "train")) == 23
    with pytest.raises(ValueError, match="split"):
        split_positions(5, "test")
    ds = open_dataset(out, "train")
    item = ds[3]
    assert item["input"].shape == (4, 64, 64, 64) and item["label"].shape == (1, 64, 64, 64)
    assert item["index"] == 3
    with pytest.raises(IndexError):
        ds[len(ds)]
    import pickle

    clone = pickle.loads(pickle.dumps(ds))  # DataLoader workers get a copy without open files
    assert np.array_equal(clone[0]["input"].numpy(), ds[0]["input"].numpy())


def test_forked_loader_workers_read_their_own_shards(dataset):
    """Workers forked after the parent opened a shard must not share its file offset."""
    import torch

    out, _ = dataset
    ds = open_dataset(out)
    expected = [ds[i]["input"] for i in (1, 0)]  # the parent now holds shard 0 open
    picks = torch.utils.data.Subset(ds, [0, 1] * 24)  # every worker reads shard 0 at once
    ctx = torch.multiprocessing.get_context("fork")
    loader = torch.utils.data.DataLoader(
        picks, batch_size=2, num_workers=3, multiprocessing_context=ctx
    )
    for batch in loader:
        assert torch.equal(batch["input"][0], expected[1])
        assert torch.equal(batch["input"][1], expected[0])


def test_shard_reader_round_trip(tmp_path):
    samples = [{"a": np.arange(5, dtype=np.int32), "b": np.ones((2, 3), np.float16)}] * 3
    data = encode_shard(samples)
    assert data == encode_shard(samples)
    (tmp_path / "s.zip").write_bytes(data)
    r = ShardReader(tmp_path / "s.zip")
    assert r.count == 3 and r.fields == ["a", "b"]
    assert np.array_equal(r.read(2)["a"], samples[2]["a"])
    assert np.load(tmp_path / "s.zip")["00001/b"].dtype == np.float16  # opens as .npz too
    with pytest.raises(IndexError):
        r.read(3)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_samples"):
        gen.generate(tmp_path, 0)
    with pytest.raises(ValueError, match="device"):
        gen.generate(tmp_path, 1, device="tpu")
    with pytest.raises(ValueError, match="visible_fraction"):
        SampleConfig(visible_fraction=(0.0, 1.0))
    with pytest.raises(ValueError, match="attachment_side"):
        SampleConfig(attachment_side="top")
    with pytest.raises(FileNotFoundError, match="manifest"):
        open_dataset(tmp_path / "nothing")


def test_stack_dataset_holds_the_first_items_in_order_as_float16_and_uint8():
    ds = SyntheticBlobs(5, size=16, seed=3)
    x, y = stack_dataset(ds, 3)
    assert (x.dtype, y.dtype, x.shape[0], y.shape[0]) == (torch.float16, torch.uint8, 3, 3)
    for i in range(3):
        assert torch.equal(x[i], ds[i]["input"].to(torch.float16))
        assert torch.equal(y[i], ds[i]["label"].to(torch.uint8))
    assert stack_dataset(ds)[0].shape[0] == 5  # all by default, count capped at the length
    assert stack_dataset(ds, 99)[0].shape[0] == 5
    with pytest.raises(ValueError, match="no items"):
        stack_dataset(SyntheticBlobs(5, size=16), 0)
