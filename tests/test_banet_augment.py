"""Correspondence noise of training inputs (`banet.augment`) on a tiny generated dataset."""

import dataclasses

import numpy as np
import pytest
import torch
from small_samples import SMALL

from banet.augment import CorrespondenceNoise, NoiseConfig, noisy_input, smooth_error_field
from banet.data import open_dataset
from banet.generate import generate
from banet.grid import GridSpec
from banet.model import UNetConfig
from banet.synthetic import SyntheticBlobs
from banet.train import TrainConfig, Trainer


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("aug")
    generate(root / "d", 4, seed=303, config=SMALL, shard_size=4, progress=False)
    return open_dataset(root / "d", "all")


def test_zero_noise_rebuilds_the_stored_input_exactly(data):
    for i in range(len(data)):
        raw = data.raw(i)
        cfg = NoiseConfig(jitter=0.0)
        x = noisy_input(raw, 0.0, cfg, np.random.default_rng(0), GridSpec())
        assert x.dtype == np.float16 and np.array_equal(x, raw["input"])


def test_noise_has_the_drawn_size_and_touches_only_the_displacement(data):
    raw = data.raw(0)
    vis = raw["visible"]
    x = noisy_input(raw, 3e-3, NoiseConfig(jitter=0.0), np.random.default_rng(1), GridSpec())
    stored = raw["input"].astype(np.float32)
    assert np.array_equal(x[0], raw["input"][0])  # the SDF channel
    change = np.linalg.norm(x[1:].astype(np.float32) - stored[1:], axis=0)
    assert 1e-3 < change[change > 0].mean() < 6e-3
    # nothing moves far from the visible nodes: the splat's support is unchanged or smaller
    support = np.abs(x[1:].astype(np.float32)).sum(0) > 0
    band = np.abs(stored[0]) <= 3 * GridSpec().voxel_size
    assert not (support & ~band).any()
    assert vis.any()


def test_smooth_field_is_scaled_and_smooth():
    cfg = NoiseConfig(jitter=0.0, length_scale=0.02)
    pts = np.random.default_rng(0).uniform(-0.03, 0.03, size=(400, 3))
    f = smooth_error_field(pts, 2e-3, cfg, np.random.default_rng(5))
    assert np.linalg.norm(f, axis=1).mean() == pytest.approx(2e-3)
    near = smooth_error_field(pts + 1e-4, 2e-3, cfg, np.random.default_rng(5))
    assert np.abs(near - f).max() < 0.1 * np.abs(f).max()  # 0.1 mm apart: nearly equal


def test_dataset_draws_follow_torchs_seed_and_share(data):
    ds = CorrespondenceNoise(data, NoiseConfig(share=1.0))
    torch.manual_seed(3)
    a = ds[1]["input"]
    torch.manual_seed(3)
    b = ds[1]["input"]
    assert torch.equal(a, b) and not torch.equal(a, data[1]["input"])
    assert torch.equal(ds[1]["label"], data[1]["label"]) and ds[1]["index"] == data[1]["index"]
    exact = CorrespondenceNoise(data, NoiseConfig(share=1e-9))
    assert torch.equal(exact[2]["input"], data[2]["input"])


def test_trainer_trains_with_noise_and_rejects_datasets_without_raw(data, tmp_path):
    cfg = TrainConfig(
        model=UNetConfig(widths=(4, 8, 8, 8, 8), convs=(1, 1, 1, 1, 1), dropout=0.1),
        epochs=1,
        batch_size=2,
        correspondence_noise=4e-3,
        preload=True,
    )
    trainer = Trainer(cfg, data, data, tmp_path / "run", progress=False)
    assert isinstance(trainer.train_set, CorrespondenceNoise)
    (row,) = trainer.fit()
    assert np.isfinite(row["train_loss"]) and np.isfinite(row["val_loss"])
    with pytest.raises(ValueError, match="raw samples"):
        blobs = SyntheticBlobs(4, 16)
        small = dataclasses.replace(cfg, model=UNetConfig(widths=(4, 8, 16), convs=(1, 1, 1)))
        Trainer(small, blobs, blobs, tmp_path)
    with pytest.raises(ValueError, match="correspondence_noise"):
        TrainConfig(correspondence_noise=-1.0)
