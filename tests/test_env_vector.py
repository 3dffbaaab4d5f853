"""The vector env (batched FEM solves), partial resets, autoreset and the SB3 adapter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import dissect_env  # noqa: F401
from agents.scripted import ScriptedConfig, ScriptedRetraction, ScriptedVectorPolicy
from dissect_env.envs import TissueRetractionEnv
from dissect_env.envs.vector import SB3VecEnv, TissueRetractionVectorEnv


def _start_beside(venv, single):
    """Reset `venv` with seed 10 and `single` with seed 11 (the seed of sub-env 1) and plan a
    scripted (oracle) retraction for each: obs, infos, vector policy, o1, i1, single policy."""
    obs, infos = venv.reset(seed=10)
    o1, i1 = single.reset(seed=11)
    policy = ScriptedVectorPolicy(2, ScriptedConfig(source="oracle"))
    policy.reset(obs, infos)
    alone = ScriptedRetraction(ScriptedConfig(source="oracle"))
    alone.reset(o1, i1)
    return obs, infos, policy, o1, i1, alone


def test_make_vec_gives_the_batched_env():
    venv = gym.make_vec("TissueRetraction-v0", num_envs=2, num_points=8)
    assert isinstance(venv, TissueRetractionVectorEnv)
    obs, infos = venv.reset(seed=0)
    assert venv.observation_space.contains(obs)
    assert obs["tissue_visible"].shape == (2, 8)
    assert infos["attached"][0].shape == (infos["mesh"][0].num_nodes,)


def test_sub_env_reproduces_the_single_env_with_batched_solves():
    """Env 1 of a vector env reset with seed 10 runs the same episode as a single env reset
    with seed 11, although its solves go through the batch (with env 0's tissue)."""
    venv = TissueRetractionVectorEnv(2)
    single = TissueRetractionEnv()
    obs, infos, policy, o1, i1, alone = _start_beside(venv, single)
    solved = 0
    for _ in range(25):
        obs, rew, term, trunc, infos = venv.step(policy.act(obs))
        o1, r1, t1, _tr1, i1 = single.step(alone.act(o1, i1))
        policy.observe(obs, term, trunc, infos)
        if term[1] or trunc[1]:
            assert t1 == term[1] and infos["final_info"]["exposure"][1] == i1["exposure"]
            break
        solved += i1["is_grasping"]
        assert rew[1] == pytest.approx(r1, rel=1e-6, abs=1e-9)
        for k in o1:
            np.testing.assert_allclose(obs[k][1], o1[k], atol=1e-6)
    assert solved >= 3


def test_partial_reset_by_mask_and_disabled_autoreset():
    venv = TissueRetractionVectorEnv(3, autoreset_mode="Disabled", max_episode_steps=2)
    obs, _ = venv.reset(seed=0)
    before = {k: v.copy() for k, v in obs.items()}
    zero = np.zeros((3, 4), dtype=np.float32)
    venv.step(zero)
    _, _, term, trunc, _ = venv.step(zero)
    assert trunc.all() and not term.any()
    with pytest.raises(RuntimeError, match="reset_mask"):
        venv.step(zero)
    mask = np.array([False, True, False])
    obs, infos = venv.reset(seed=[None, 7, None], options={"reset_mask": mask})
    assert infos["_attached"].tolist() == [False, True, False]
    np.testing.assert_array_equal(obs["tissue_rest"][0], before["tissue_rest"][0])
    single = TissueRetractionEnv(max_episode_steps=2)
    o7, _ = single.reset(seed=7)
    np.testing.assert_array_equal(obs["tissue_rest"][1], o7["tissue_rest"])
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(3, dtype=bool)})


def test_same_step_autoreset_reports_the_final_observation():
    venv = TissueRetractionVectorEnv(2, max_episode_steps=3, resample_tissue=False)
    obs, infos = venv.reset(seed=0)
    mesh0 = infos["mesh"][0]
    for _ in range(3):
        obs, _, _term, trunc, infos = venv.step(np.zeros((2, 4), dtype=np.float32))
    assert trunc.all()
    assert infos["_final_obs"].all() and set(infos["final_obs"][0]) == set(obs)
    assert infos["mesh"][0] is mesh0  # kept: resample_tissue=False
    assert infos["step"][0] == 0  # the new episode's reset info


def test_sb3_adapter_trains_ppo(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    venv = SB3VecEnv(TissueRetractionVectorEnv(2, max_episode_steps=8, num_points=8))
    obs = venv.reset()
    assert obs["joints"].shape == (2, 6)
    venv.step_async(np.zeros((2, 4), dtype=np.float32))
    obs, rewards, dones, infos = venv.step_wait()
    assert rewards.shape == (2,) and len(infos) == 2 and "exposure" in infos[0]
    model = PPO("MultiInputPolicy", venv, n_steps=16, batch_size=16, n_epochs=1, seed=0)
    model.set_logger(configure(str(tmp_path), []))  # not SB3's folder in the system temp dir
    model.learn(total_timesteps=32)
    assert model.num_timesteps >= 32
    ended = []
    for _ in range(8):
        venv.step_async(np.zeros((2, 4), dtype=np.float32))
        _, _, dones, infos = venv.step_wait()
        ended += [i for i in range(2) if dones[i]]
        for i in np.flatnonzero(dones):
            assert "terminal_observation" in infos[i] and infos[i]["TimeLimit.truncated"]
            assert infos[i]["step"] == 8  # the ending step's info
    assert ended


def test_batched_sensing_matches_the_per_env_path(pool):
    """The batched visibility, strain and surface distance (one ray-cast launch and one pass
    over all sub-envs) give the per-env path's observations, rewards and infos, across grasps,
    releases and autoresets onto new tissues."""
    kwargs = dict(max_episode_steps=12, tissue_pool=pool)  # some episodes end on their own
    venvs = [TissueRetractionVectorEnv(3, batch_sensing=b, **kwargs) for b in (True, False)]
    outs = [v.reset(seed=3) for v in venvs]
    policies = [ScriptedVectorPolicy(3, ScriptedConfig(source="oracle")) for _ in "ab"]
    for p, (obs, infos) in zip(policies, outs, strict=True):
        p.reset(obs, infos)
    rng = np.random.default_rng(0)
    grasped = resets = 0
    for step in range(30):
        acts = policies[0].act(outs[0][0])
        if step % 7 == 6:  # some random moves and jaw toggles too
            acts[0] = rng.uniform(-1, 1, 4)
        results = [v.step(acts) for v in venvs]
        (oa, ra, ta, tra, ia), (ob, rb, tb, trb, ib) = results
        np.testing.assert_allclose(ra, rb, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(tra, trb)
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
        for a, b in ((ia, ib), (ia.get("final_info", {}), ib.get("final_info", {}))):
            assert set(a) == set(b)
            for key in ("exposure", "max_strain", "surface_distance", "visible_fraction"):
                if key in a:
                    np.testing.assert_array_equal(a[key], b[key])
        for ea, eb in zip(venvs[0].envs, venvs[1].envs, strict=True):
            np.testing.assert_array_equal(ea.visibility.code, eb.visibility.code)
        grasped += int(ia["is_grasping"].sum())
        resets += int((ta | tra).sum())
        for j, (o, _r, te, tr, inf) in enumerate(results):
            outs[j] = (o, inf)
            policies[j].observe(o, te, tr, inf)
    assert grasped >= 5 and resets >= 2


def test_batched_strain_and_distance_equal_the_per_env_functions(pool):
    """The pruned, batched max strain and tip-surface distance are bit for bit those of
    `GreenStrain.max` and `point_surface_distance`, deformed or at rest."""
    from dissect_env.envs.geometry import point_surface_distance
    from dissect_env.envs.vector import _BatchStrain, _BatchSurfaceDistance

    venv = TissueRetractionVectorEnv(4, tissue_pool=pool)
    venv.reset(seed=1)
    envs = venv.envs
    strain, dist = _BatchStrain(), _BatchSurfaceDistance()
    rng = np.random.default_rng(2)
    for rnd in range(4):
        for k, e in enumerate(envs):
            if (rnd + k) % 3:  # some stay at rest (the cached path)
                e.u = (rng.normal(size=e.u.shape) * 0.002 * rnd).astype(np.float32)
            else:
                e.u = e._u_rest.copy()
        tips = rng.uniform(-0.04, 0.04, size=(len(envs), 3))
        positions = [e.positions for e in envs]
        got = strain.max(envs, positions)
        want = [e._strain.max(x) for e, x in zip(envs, positions, strict=True)]
        np.testing.assert_array_equal(got, want)
        got = dist(envs, positions, tips)
        want = [
            point_surface_distance(e.mesh, x, t)
            for e, x, t in zip(envs, positions, tips, strict=True)
        ]
        np.testing.assert_array_equal(got, want)


@pytest.fixture(scope="module")
def pool():
    from dissect_env.envs.tissue_pool import TissuePool

    return TissuePool(4, seed=0)


def test_pooled_vector_env_same_seed_same_episodes_and_autoreset(pool):
    def run():
        venv = TissueRetractionVectorEnv(2, max_episode_steps=3, num_points=8, tissue_pool=pool)
        obs, infos = venv.reset(seed=5)
        frames = [(obs, infos["attached"], infos["young"])]
        for _ in range(7):
            obs, _, _, trunc, infos = venv.step(np.zeros((2, 4), dtype=np.float32))
            if "attached" in infos:
                frames.append((obs, infos["attached"], infos["young"]))
                assert infos["_final_obs"].all() and trunc.all()
                assert all(s.startswith("pool:") for s in infos["source"])
        return venv, frames

    venv_a, a = run()
    _, b = run()
    assert len(a) == 3 and venv_a.resets == 6 and venv_a.solver_builds == 0  # nothing grasped
    for (obs_a, att_a, y_a), (obs_b, att_b, y_b) in zip(a, b, strict=True):
        for k in obs_a:
            np.testing.assert_array_equal(obs_a[k], obs_b[k])
        np.testing.assert_array_equal(y_a, y_b)
        for i in range(2):
            np.testing.assert_array_equal(att_a[i], att_b[i])
    youngs = [f[2][0] for f in a]
    assert len(set(youngs)) == 3  # each episode draws anew


def test_pooled_sub_env_matches_the_single_pooled_env_across_autoresets(pool):
    """Sub-env 1 (seed 10 + 1) runs the episodes of a single env on the same pool, its solves
    batched with a solver rebuilt only when a sub-env grasps a tissue it does not know."""
    from dissect_env.envs.tissue_pool import PooledRetractionEnv

    venv = TissueRetractionVectorEnv(2, max_episode_steps=10, tissue_pool=pool)
    single = PooledRetractionEnv(pool, max_episode_steps=10)
    obs, infos, policy, o1, i1, alone = _start_beside(venv, single)
    solved = ends = 0
    for _ in range(24):
        obs, rew, term, trunc, infos = venv.step(policy.act(obs))
        o1, r1, t1, tr1, i1 = single.step(alone.act(o1, i1))
        assert rew[1] == pytest.approx(r1, rel=1e-6, abs=1e-9)
        assert (term[1], trunc[1]) == (t1, tr1)
        solved += i1["is_grasping"]
        policy.observe(obs, term, trunc, infos)
        if t1 or tr1:
            ends += 1
            o1, i1 = single.reset()
            alone.reset(o1, i1)
            assert infos["source"][1] == i1["source"]
        for k in o1:
            np.testing.assert_allclose(obs[k][1], o1[k], atol=1e-6)
    assert solved >= 3 and ends >= 1
    assert 1 <= venv.solver_builds <= venv.resets


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"tissue_pool": 0}, "tissue_pool"),
        ({"tissue_pool": 2.5}, "tissue_pool"),
        ({"tissue_pool": True}, "tissue_pool"),
        ({"tissue_pool": 2, "tissue_pool_seed": -1}, "tissue_pool_seed"),
        ({"tissue_pool": 2, "tissue_pool_workers": -1}, "tissue_pool_workers"),
        ({"tissue_pool": 2, "tissue": "phantom"}, "tissue_pool"),
    ],
)
def test_bad_pool_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        TissueRetractionVectorEnv(2, **kwargs)


def test_sub_envs_share_one_arm_model_and_a_foreign_one_is_refused():
    """The vector env builds the PSM model once for all its sub-envs (read-only), and an env
    given a model for another port refuses it."""
    venv = TissueRetractionVectorEnv(3)
    assert all(e.psm is venv.envs[0].psm for e in venv.envs)
    other = TissueRetractionEnv(port=(0.08, 0.0, 0.10))
    with pytest.raises(ValueError, match="psm"):
        TissueRetractionEnv(psm=other.psm)
    assert TissueRetractionEnv(psm=venv.envs[0].psm).psm is venv.envs[0].psm
