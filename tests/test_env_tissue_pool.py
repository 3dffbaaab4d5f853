"""The tissue pool: deterministic by seed whatever the workers, pooled episodes, bad arguments."""

from __future__ import annotations

import numpy as np
import pytest

from dissect_env.envs import TissueRetractionEnv
from dissect_env.envs.layout import mesh_geometry
from dissect_env.envs.tissue_pool import PooledRetractionEnv, TissuePool
from dissect_env.tissue import TissueConfig


@pytest.fixture(scope="module")
def pool():
    return TissuePool(3, seed=1)


def test_pool_depends_on_its_seed_not_on_the_workers(pool):
    again = TissuePool(3, seed=1, workers=2)
    other = TissuePool(1, seed=2)
    for a, b in zip(pool.meshes, again.meshes, strict=True):
        np.testing.assert_array_equal(a.nodes, b.nodes)
        np.testing.assert_array_equal(a.tets, b.tets)
    assert not np.array_equal(pool.meshes[0].nodes, other.meshes[0].nodes) or (
        pool.meshes[0].num_nodes != other.meshes[0].num_nodes
    )
    assert all(mesh_geometry(m).rim.size > 0 for m in pool.meshes)


def test_pooled_env_same_seed_same_episode_new_draws_each_reset(pool):
    env_a, env_b = PooledRetractionEnv(pool), PooledRetractionEnv(pool, num_points=16)
    seen = set()
    for seed in range(6):
        o_a, i_a = env_a.reset(seed=seed)
        o_b, i_b = env_b.reset(seed=seed)
        assert i_a["source"].startswith("pool:") and i_a["source"] == i_b["source"]
        assert any(
            i_a["mesh"] is env_a.pool.placed(j, t, env_a.config.camera_azimuth)
            for j in range(3)
            for t in (True, False)
        )
        np.testing.assert_array_equal(i_a["attached"], i_b["attached"])
        np.testing.assert_array_equal(o_a["tool_tip"], o_b["tool_tip"])
        assert i_a["young"] == i_b["young"]
        seen.add((i_a["source"], int(i_a["attached"].sum()), i_a["young"]))
    assert len(seen) == 6  # attachments and material are drawn fresh every episode
    _, i1 = env_a.reset()  # unseeded: continues the stream
    _, i2 = env_a.reset()
    assert i1["young"] != i2["young"]


def test_kept_mesh_caches_give_the_same_attachments():
    """The per-mesh caches change nothing: a fresh env gives what it gave before caching."""
    env = TissueRetractionEnv()
    _, first = env.reset(seed=4)
    _, again = TissueRetractionEnv().reset(seed=4)
    np.testing.assert_array_equal(first["attached"], again["attached"])
    np.testing.assert_array_equal(first["dissection_line"], again["dissection_line"])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"size": 0}, "size"),
        ({"size": 2.5}, "size"),
        ({"size": 2, "seed": -1}, "seed"),
        ({"size": 2, "workers": -1}, "workers"),
        ({"size": 2, "tissue_config": "thin"}, "tissue_config"),
    ],
)
def test_bad_pool_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        TissuePool(**kwargs)


def test_pool_must_match_the_env(pool):
    with pytest.raises(ValueError, match="tissue_pool"):
        PooledRetractionEnv(pool, tissue="phantom")
    other = TissueConfig(radius=(0.024, 0.028), thickness=(0.006, 0.008))
    with pytest.raises(ValueError, match="tissue_pool"):
        PooledRetractionEnv(pool, tissue_config=other)


def test_unprepared_pool_gives_the_same_episodes():
    """prepare_pool=False (what the shards use) places and caches a flap at its first draw:
    the same observations as a pool prepared up front, with only the drawn flaps placed."""
    from dissect_env.envs.vector import TissueRetractionVectorEnv

    runs = {}
    for prepare in (True, False):
        pool = TissuePool(4, seed=3)
        venv = TissueRetractionVectorEnv(2, tissue_pool=pool, prepare_pool=prepare, num_points=8)
        obs, info = venv.reset(seed=5)
        acts = np.zeros((2, *venv.single_action_space.shape), dtype=np.float32)
        acts[:, 2] = -1.0  # move down, jaws open: the tissues stay at rest
        step_obs = venv.step(acts)[0]
        runs[prepare] = (obs, info["young"], step_obs, len(pool._placed))
        venv.close()
    (a, ya, sa, placed_all), (b, yb, sb, placed_lazy) = runs[True], runs[False]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(sa[k], sb[k])
    np.testing.assert_array_equal(ya, yb)
    assert placed_all == 8 and placed_lazy <= 2
