"""The digital twin: oracle matches the env, Zero/All differ, BA-Net sources build and solve."""

from __future__ import annotations

import numpy as np
import pytest

from agents.scripted import ScriptedConfig, ScriptedRetraction
from agents.twin import DigitalTwin, TwinConfig, fixed_sets, twin_error_mm
from dissect_env.envs import TissueRetractionEnv


def _untrained_predictor(tmp_path):
    import torch

    from banet.model import UNet, UNetConfig, save_weights
    from banet.predict import AttachmentPredictor

    torch.manual_seed(0)
    path = tmp_path / "untrained.pt"
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), path)
    return AttachmentPredictor.from_pretrained(path)


def _grasped_run(seed: int, sources, steps: int = 16):
    """Scripted oracle episode; per grasped step, each twin's AVE and max node error (m)."""
    env = TissueRetractionEnv()
    obs, info = env.reset(seed=seed)
    policy = ScriptedRetraction(ScriptedConfig(source="oracle"))
    policy.reset(obs, info)
    twins = {s: DigitalTwin.from_env(env, TwinConfig(source=s)) for s in sources}
    errors = {s: [] for s in sources}
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(policy.act(obs, info))
        for s, twin in twins.items():
            twin.sync(env)
            assert twin.solve_tip(env.tip)
            if env.is_grasping:
                diff = np.linalg.norm(twin.displacement - env.u, axis=1).max()
                errors[s].append(
                    (twin_error_mm(twin, env), float(diff), float(np.abs(env.u).max()))
                )
        if terminated or truncated or len(errors[sources[0]]) >= steps:
            break
    return env, twins, errors


def test_oracle_twin_matches_env_to_solver_tolerance_and_zero_all_differ():
    _, twins, errors = _grasped_run(0, ("oracle", "zero", "all"))
    assert len(errors["oracle"]) >= 5
    for ave, diff, scale in errors["oracle"]:
        # The env's Newton stops at a 1e-3 relative residual; the same solve agrees far below it.
        assert diff <= 1e-3 * max(scale, 1e-3) + 1e-6, (diff, scale)
        assert ave < 1e-2
    zero = np.array([e[0] for e in errors["zero"]])
    alls = np.array([e[0] for e in errors["all"]])
    assert zero[-1] > 1.0 and alls[-1] > 1.0  # mm: both are visibly wrong once lifted
    assert np.abs(twins["zero"].displacement - twins["all"].displacement).max() > 1e-3
    # Zero fixes nothing: the flap follows the tool rigidly (no strain anywhere).
    u = twins["zero"].displacement
    assert np.ptp(u, axis=0).max() < 1e-4


def test_fixed_sets_sources(tmp_path):
    env = TissueRetractionEnv()
    _, info = env.reset(seed=3)
    mesh = info["mesh"]
    rng = np.random.default_rng(0)
    p = rng.uniform(size=mesh.num_nodes).astype(np.float32)
    sets, est = fixed_sets(TwinConfig(source="banet", threshold=0.6), mesh, p)
    np.testing.assert_array_equal(est, (p >= 0.6) & mesh.surface_mask())
    assert len(sets) == 1
    sets, est = fixed_sets(TwinConfig(source="banet_weighted", levels=(0.2, 0.8)), mesh, p)
    assert len(sets) == 2 and (sets[1] <= sets[0]).all() and sets[0].sum() > sets[1].sum()
    assert not fixed_sets(TwinConfig(source="zero"), mesh)[0][0].any()
    np.testing.assert_array_equal(
        fixed_sets(TwinConfig(source="all"), mesh)[0][0], mesh.bottom_nodes()
    )
    prior = fixed_sets(TwinConfig(source="prior"), mesh, camera_position=env.camera.position)[0]
    y = mesh.nodes[:, 1]  # the camera looks along +y: the prior holds the far end
    assert prior[0].any() and y[prior[0]].min() > 0.5 * (y.min() + y.max())
    with pytest.raises(ValueError, match="camera_position"):
        fixed_sets(TwinConfig(source="prior"), mesh)
    with pytest.raises(ValueError, match="prior_share"):
        TwinConfig(prior_share=0.0)
    oracle = fixed_sets(TwinConfig(source="oracle"), mesh, attached=info["attached"])[0][0]
    np.testing.assert_array_equal(oracle, info["attached"])
    with pytest.raises(ValueError, match="probabilities"):
        fixed_sets(TwinConfig(source="banet"), mesh)
    with pytest.raises(ValueError, match="attached"):
        fixed_sets(TwinConfig(source="oracle"), mesh)
    with pytest.raises(ValueError, match="probabilities"):
        fixed_sets(TwinConfig(source="banet"), mesh, p[:-1])
    with pytest.raises(ValueError, match="source"):
        TwinConfig(source="bogus")


def test_banet_twins_from_an_untrained_network_solve_and_reestimate(tmp_path):
    predictor = _untrained_predictor(tmp_path)
    env = TissueRetractionEnv()
    env.reset(seed=1)
    prob = predictor.predict(*env.observed_state()).probabilities
    twin = DigitalTwin.from_env(env, TwinConfig(source="banet_weighted", levels=(0.4, 0.6)), prob)
    assert len(twin.u) == 2
    node = int(np.flatnonzero((env.mesh.vertex_normals()[:, 2] > 0.5) & ~twin.estimated)[0])
    point = env.mesh.nodes[node].astype(np.float64) + np.array([0.0, 0.0, 0.001])
    assert twin.grasp(point)
    saved = twin.save()
    assert twin.solve_tip(point + np.array([0.0, 0.0, 0.004]))
    moved = twin.displacement.copy()
    assert np.isfinite(moved).all() and np.abs(moved).max() > 1e-3
    twin.restore(saved)
    assert np.abs(twin.displacement).max() == 0.0
    twin.estimate(np.zeros_like(prob))  # a new view: nothing attached at either level
    assert not any(f.any() for f in twin.fixed) and twin.is_grasping
