"""The sharded vector env (batched vector envs in worker processes) and its info merging."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import dissect_env  # noqa: F401
from agents.scripted import ScriptedConfig, ScriptedVectorPolicy
from dissect_env.envs.sharded import ShardedRetractionVectorEnv, concat_infos, shard_sizes
from dissect_env.envs.tissue_pool import TissuePool
from dissect_env.envs.vector import SB3VecEnv, TissueRetractionVectorEnv


@pytest.fixture(scope="module")
def pool():
    return TissuePool(4, seed=0)


def test_shard_sizes_cover_the_sub_envs_evenly():
    assert shard_sizes(10, 3) == [4, 3, 3]
    assert shard_sizes(8, 8) == [1] * 8
    for n, k in ((1024, 7), (5, 2), (33, 4)):
        sizes = shard_sizes(n, k)
        assert sum(sizes) == n and max(sizes) - min(sizes) <= 1


def test_concat_infos_places_values_and_masks_by_sub_env():
    a = {
        "x": np.array([1.0, 2.0]),
        "_x": np.array([True, True]),
        "final_obs": np.array([None, {"o": 1}], dtype=object),
        "_final_obs": np.array([False, True]),
        "terms": {"r": np.array([0.5, 0.0]), "_r": np.array([True, False])},
        "_terms": np.array([True, True]),
    }
    b = {"x": np.array([3.0]), "_x": np.array([True]), "only_b": np.array([[7, 8]])}
    out = concat_infos([a, b], [2, 1])
    np.testing.assert_array_equal(out["x"], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(out["_x"], [True, True, True])
    assert out["final_obs"][1] == {"o": 1} and out["final_obs"][2] is None
    np.testing.assert_array_equal(out["_final_obs"], [False, True, False])
    np.testing.assert_array_equal(out["terms"]["r"], [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(out["terms"]["_r"], [True, False, False])
    np.testing.assert_array_equal(out["_terms"], [True, True, False])
    np.testing.assert_array_equal(out["only_b"], [[0, 0], [0, 0], [7, 8]])
    np.testing.assert_array_equal(out["_only_b"], [False, False, True])


@pytest.mark.parametrize("central", [False, True], ids=["own-solves", "central-solve"])
def test_sharded_env_runs_the_episodes_of_the_unsharded_env(pool, central):
    """Four sub-envs in two worker processes step through the same grasps, solves,
    autoresets and rewards as the same four in one process (same pool, same seed), whether
    each shard solves its own sub-envs or the parent solves all of them in one batch."""
    kwargs = dict(max_episode_steps=12, tissue_pool=pool)
    one = TissueRetractionVectorEnv(4, **kwargs)
    sharded = gym.make_vec(
        "TissueRetraction-v0", num_envs=4, shards=2, central_solve=central, **kwargs
    )
    assert isinstance(sharded, ShardedRetractionVectorEnv) and sharded.sizes == [2, 2]
    try:
        (oa, ia), (ob, ib) = one.reset(seed=3), sharded.reset(seed=3)
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
        np.testing.assert_array_equal(ia["young"], ib["young"])
        policy = ScriptedVectorPolicy(4, ScriptedConfig(source="oracle"))
        policy.reset(oa, ia)
        grasped = ended = 0
        for _ in range(26):
            acts = policy.act(oa)
            oa, ra, ta, tra, ia = one.step(acts)
            ob, rb, tb, trb, ib = sharded.step(acts)
            np.testing.assert_array_equal(ta, tb)
            np.testing.assert_array_equal(tra, trb)
            np.testing.assert_allclose(ra, rb, rtol=1e-6, atol=1e-9)
            for k in oa:
                np.testing.assert_allclose(oa[k], ob[k], atol=1e-6)
            assert set(ia) == set(ib)
            for key in ("_final_obs", "is_grasping", "_attached"):
                if key in ia:
                    np.testing.assert_array_equal(ia[key], ib[key])
            for i in np.flatnonzero(ta | tra):
                for k in oa:
                    np.testing.assert_allclose(
                        ia["final_obs"][i][k], ib["final_obs"][i][k], atol=1e-6
                    )
            policy.observe(oa, ta, tra, ia)
            grasped += int(ia["is_grasping"].sum())
            ended += int((ta | tra).sum())
        assert grasped >= 8 and ended >= 2
        stats = sharded.stats()
        assert len(stats) == 2 and all(s["solve_seconds"] > 0 for s in stats)
        if central:  # the parent solved; it keeps only the meshes its slots hold now or
            # its solver was built with (4 + 4), one object per distinct mesh
            assert sharded.slots.builds >= 1 and sharded.slots.solve_seconds > 0
            assert all(s["solver_builds"] == 0 for s in stats)
            assert 1 <= len(sharded._meshes) <= 8
            assert len(sharded._meshes) == len(sharded.slots.meshes_in_use())
    finally:
        sharded.close()


def test_central_solve_builds_once_when_the_tissues_stay(pool):
    """With resample_tissue=False every sub-env keeps its flap across episodes, so the
    parent's batched solver is built once however many episodes end."""
    venv = ShardedRetractionVectorEnv(
        4, 2, central_solve=True, resample_tissue=False, max_episode_steps=10, tissue_pool=pool
    )
    try:
        obs, infos = venv.reset(seed=1)
        policy = ScriptedVectorPolicy(4, ScriptedConfig(source="oracle"))
        policy.reset(obs, infos)
        ended = grasped = 0
        for _ in range(24):
            obs, _, term, trunc, infos = venv.step(policy.act(obs))
            policy.observe(obs, term, trunc, infos)
            ended += int((term | trunc).sum())
            grasped += int(infos["is_grasping"].sum())
        assert ended >= 8 and grasped >= 4
        assert venv.slots.builds == 1
        assert sum(s["resets"] for s in venv.stats()) == 4 + ended
    finally:
        venv.close()


def _step_with_shard_1_killed(venv) -> None:
    """Reset, kill shard 1's process, and check that the next step names it."""
    venv.reset(seed=0)
    venv._procs[1].kill()
    venv._procs[1].join()
    with pytest.raises(RuntimeError, match="shard 1"):
        venv.step(np.zeros((venv.num_envs, 4), dtype=np.float32))


def test_central_solve_with_a_dead_shard_breaks_and_closes_the_waiting_one(pool):
    """A shard that dies mid-step breaks the env; the other, waiting for the parent's solve,
    still ends when the env closes."""
    venv = ShardedRetractionVectorEnv(2, 2, central_solve=True, num_points=8, tissue_pool=pool)
    try:
        _step_with_shard_1_killed(venv)
        with pytest.raises(RuntimeError, match="failed earlier"):
            venv.step(np.zeros((2, 4), dtype=np.float32))
    finally:
        venv.close()
    venv._procs[0].join(timeout=5)
    assert not venv._procs[0].is_alive() and venv._procs[0].exitcode == 0


def test_sharded_reset_by_mask_and_sb3_adapter(pool):
    venv = ShardedRetractionVectorEnv(3, 2, max_episode_steps=2, num_points=8, tissue_pool=pool)
    try:
        obs, _ = venv.reset(seed=0)
        mask = np.array([False, False, True])
        obs2, infos = venv.reset(seed=[None, None, 9], options={"reset_mask": mask})
        for k in obs:
            np.testing.assert_array_equal(obs2[k][:2], obs[k][:2])
        np.testing.assert_array_equal(infos["_young"], mask)
        with pytest.raises(ValueError, match="reset_mask"):
            venv.reset(options={"reset_mask": np.zeros(3, dtype=bool)})
        with pytest.raises(ValueError, match="actions"):
            venv.step(np.zeros((2, 4), dtype=np.float32))
        sb3 = SB3VecEnv(venv)
        sb3.reset()
        dones_seen = 0
        for _ in range(3):
            sb3.step_async(np.zeros((3, 4), dtype=np.float32))
            _, _, dones, out = sb3.step_wait()
            for i in np.flatnonzero(dones):
                assert "terminal_observation" in out[i] and out[i]["TimeLimit.truncated"]
                dones_seen += 1
        assert dones_seen == 3  # every sub-env truncated at its second step
    finally:
        venv.close()


def test_sharded_env_errors_name_the_argument_or_the_shard():
    with pytest.raises(ValueError, match="shards"):
        gym.make_vec("TissueRetraction-v0", num_envs=2, shards=0)
    with pytest.raises(ValueError, match="shards"):
        ShardedRetractionVectorEnv(2, 3)
    assert isinstance(
        gym.make_vec("TissueRetraction-v0", num_envs=2, shards=1), TissueRetractionVectorEnv
    )
    with pytest.raises(ValueError, match="max_episode_steps"):  # checked before spawning
        ShardedRetractionVectorEnv(2, 2, max_episode_steps=-1)


def test_next_step_autoreset_when_every_sub_env_ends_together():
    """NextStep: a step in which all sub-envs reset steps none (it used to index an empty list)."""
    venv = TissueRetractionVectorEnv(2, autoreset_mode="NextStep", max_episode_steps=1)
    venv.reset(seed=0)
    zeros = np.zeros((2, 4), dtype=np.float32)
    _, _, _, trunc, _ = venv.step(zeros)
    assert trunc.all()
    _, rewards, _, trunc, infos = venv.step(zeros)  # every sub-env resets here
    assert not trunc.any() and (rewards == 0).all() and infos["_young"].all()
    _, _, _, trunc, _ = venv.step(zeros)
    assert trunc.all()


def test_disabled_autoreset_is_checked_before_any_shard_steps(pool):
    venv = ShardedRetractionVectorEnv(
        4, 2, autoreset_mode="Disabled", max_episode_steps=2, num_points=8, tissue_pool=pool
    )
    try:
        venv.reset(seed=0)
        zeros = np.zeros((4, 4), dtype=np.float32)
        venv.step(zeros)
        _, _, _, trunc, infos = venv.step(zeros)
        assert trunc.all() and infos["step"].tolist() == [2] * 4
        with pytest.raises(RuntimeError, match="reset_mask"):
            venv.step(zeros)
        venv.reset(options={"reset_mask": np.array([True, True, False, False])})
        with pytest.raises(RuntimeError, match="reset_mask"):
            venv.step(zeros)  # sub-envs 2-3 still ended: nothing stepped
        venv.reset(options={"reset_mask": np.array([False, False, True, True])})
        _, _, _, trunc, infos = venv.step(zeros)
        assert not trunc.any() and infos["step"].tolist() == [1] * 4  # all in step
    finally:
        venv.close()


def test_a_failed_exchange_marks_the_env_broken_and_close_still_ends_it(pool, monkeypatch):
    venv = ShardedRetractionVectorEnv(2, 2, num_points=8, tissue_pool=pool)
    venv.reset(seed=0)
    real = venv._receive

    def interrupted(shards, solves=None):
        raise KeyboardInterrupt  # e.g. Ctrl-C while the answers are on their way

    monkeypatch.setattr(venv, "_receive", interrupted)
    with pytest.raises(KeyboardInterrupt):
        venv.step(np.zeros((2, 4), dtype=np.float32))
    monkeypatch.setattr(venv, "_receive", real)
    with pytest.raises(RuntimeError, match="failed earlier"):
        venv.stats()  # would otherwise read the step's answers
    venv.close()  # skips the unread answers
    assert not any(p.is_alive() for p in venv._procs)
    other = ShardedRetractionVectorEnv(2, 2, num_points=8, tissue_pool=pool)
    try:
        _step_with_shard_1_killed(other)
    finally:
        other.close()


def test_pool_meshed_from_the_overridden_tissue_config(pool):
    import dataclasses

    from dissect_env.envs import default_config

    tc = dataclasses.replace(default_config().tissue_config, radius=(0.03, 0.035))
    venv = ShardedRetractionVectorEnv(2, 2, tissue_pool=1, tissue_config=tc, num_points=8)
    try:
        venv.reset(seed=0)
        # The start-up figures: meshing here, and each shard's process start and build.
        assert venv.pool_mesh_seconds > 0
        assert len(venv.start_seconds) == 2
        assert all(t["spawn"] > 0 and t["build"] > 0 for t in venv.start_seconds)
    finally:
        venv.close()
    with pytest.raises(ValueError, match="tissue_pool"):
        ShardedRetractionVectorEnv(2, 2, tissue_pool=1, tissue="phantom")
    with pytest.raises(ValueError, match="unknown config fields"):
        ShardedRetractionVectorEnv(2, 2, not_a_field=1)


def test_sb3_adapter_keeps_the_render_mode_of_an_env_without_local_sub_envs():
    from types import SimpleNamespace

    from gymnasium.vector import AutoresetMode

    single = gym.make("TissueRetraction-v0", num_points=8).unwrapped
    venv = SimpleNamespace(  # what the adapter reads of a sharded env
        num_envs=2,
        single_observation_space=single.observation_space,
        single_action_space=single.action_space,
        metadata={"autoreset_mode": AutoresetMode.SAME_STEP},
        render_mode="rgb_array",
    )
    sb3 = SB3VecEnv(venv)
    assert sb3.render_mode == "rgb_array"
    with pytest.raises(AttributeError, match="exposes no sub-envs"):
        sb3.env_method("reset")
