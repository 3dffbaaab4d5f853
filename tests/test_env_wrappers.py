"""The BA-Net observation wrapper, with an untrained checkpoint (the network's output is noise
here; the tests check shapes, fusion and bookkeeping, not accuracy)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from agents.scripted import ScriptedConfig, ScriptedRetraction
from dissect_env.envs import TissueRetractionEnv
from dissect_env.wrappers import BANetObservation


@pytest.fixture(scope="module")
def predictor(tmp_path_factory):
    import torch

    from banet.model import UNet, UNetConfig, save_weights
    from banet.predict import AttachmentPredictor

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("banet") / "untrained.pt"
    save_weights(UNet(UNetConfig(widths=(4, 8), convs=(1, 1))), path)
    return AttachmentPredictor.from_pretrained(path)


class _Recorder:
    """Wraps a predictor and keeps each per-node prediction it returns."""

    def __init__(self, inner):
        self.inner, self.grid, self.calls = inner, inner.grid, []

    def predict(self, mesh, visible, displacement):
        pred = self.inner.predict(mesh, visible, displacement)
        self.calls.append((pred.probabilities.copy(), bool(visible.any())))
        return pred


def _run(env, steps: int):
    obs, info = env.reset(seed=0)
    policy = ScriptedRetraction(ScriptedConfig(source="oracle"))
    policy.reset(obs, info)
    infos = [info]
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(policy.act(obs, info))
        infos.append(info)
        assert env.observation_space.contains(obs)
        if term or trunc:
            break
    return infos


def test_observation_and_info_keys(predictor):
    env = BANetObservation(TissueRetractionEnv(num_points=16), predictor=predictor, map_size=8)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs["attachment_points"].shape == (16,) and obs["attachment_map"].shape == (64,)
    n = env.unwrapped.mesh.num_nodes
    p = info["banet_probabilities"]
    assert p.shape == (n,) and p.dtype == np.float32 and ((p >= 0) & (p <= 1)).all()
    np.testing.assert_array_equal(obs["attachment_points"], p[env.unwrapped._tracked])
    assert info["banet_seconds"] > 0 and info["banet_predicted"]
    assert "attached" in info  # the ground truth stays in info for evaluation


@pytest.mark.parametrize("fusion", ["last", "intersection", "mean"])
def test_fusion_over_deformed_views(predictor, fusion):
    rec = _Recorder(predictor)
    env = BANetObservation(TissueRetractionEnv(), predictor=rec, fusion=fusion)
    infos = _run(env, 22)
    fused = infos[-1]["banet_probabilities"]
    count = infos[-1]["banet_fused_count"]
    assert count >= 2  # the flap was held and deformed for a few predictions
    informative = [p for p, _ in rec.calls][-count:]
    stack = np.stack(informative)
    expected = {"last": stack[-1], "intersection": stack.min(axis=0), "mean": stack.mean(axis=0)}
    np.testing.assert_allclose(fused, expected[fusion], atol=1e-5)


def test_predict_every_skips_steps(predictor):
    rec = _Recorder(predictor)
    env = BANetObservation(TissueRetractionEnv(), predictor=rec, predict_every=3)
    infos = _run(env, 9)
    ran = [i["banet_predicted"] for i in infos[1:]]
    assert ran[:9] == [False, False, True] * 3
    assert len(rec.calls) == 1 + sum(ran)
    assert all(i["banet_seconds"] == 0.0 for i, r in zip(infos[1:], ran, strict=False) if not r)


def test_check_env_on_the_wrapper(predictor):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    import dissect_env  # noqa: F401

    env = BANetObservation(
        gym.make("TissueRetraction-v0"), predictor=predictor, report_time=False, map_size=8
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
        sb3_check_env(env, warn=True)
    # Gymnasium always notes that a wrapped env is checked through its wrapper.
    other = [str(w.message) for w in caught if "different from the unwrapped" not in str(w.message)]
    assert other == []


def test_bad_arguments(predictor):
    import copy

    tissue_only = copy.copy(predictor)
    tissue_only.region = "tissue"  # leaves the grid NaN away from the tissue: the map needs it
    with pytest.raises(ValueError, match="predictor"):
        BANetObservation(TissueRetractionEnv(), predictor=tissue_only)
    with pytest.raises(ValueError, match="fusion"):
        BANetObservation(TissueRetractionEnv(), predictor=predictor, fusion="union")
    with pytest.raises(ValueError, match="predict_every"):
        BANetObservation(TissueRetractionEnv(), predictor=predictor, predict_every=0)
