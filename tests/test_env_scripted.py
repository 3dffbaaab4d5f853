"""The scripted retraction policy solves the task (cheap check; the full figure over 100
seeded episodes comes from `python examples/eval_scripted.py --episodes 100`)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.rollout import evaluate
from agents.scripted import (
    RandomPolicy,
    ScriptedConfig,
    ScriptedRetraction,
    estimate_attachments,
    plan_retraction,
)
from dissect_env.envs import TissueRetractionEnv


def test_scripted_policy_succeeds_on_most_seeded_episodes():
    env = TissueRetractionEnv()
    summary = evaluate(env, ScriptedRetraction(ScriptedConfig(source="oracle")), range(100, 106))
    assert summary.success_rate >= 4 / 6, [(e.seed, e.best_exposure) for e in summary.episodes]
    random = evaluate(env, RandomPolicy(env.action_space, seed=0), range(100, 102))
    assert summary.success_rate > random.success_rate


def test_plan_grasps_away_from_the_attachments():
    env = TissueRetractionEnv()
    _, info = env.reset(seed=7)
    mesh = info["mesh"]
    cfg = ScriptedConfig(source="oracle")
    est = estimate_attachments(info, mesh, cfg)
    np.testing.assert_array_equal(est, info["attached"])
    plan = plan_retraction(mesh, est, cfg)
    x = mesh.nodes
    d_grasp = np.linalg.norm(x[est] - x[plan.grasp_node], axis=1).min()
    top = np.flatnonzero((mesh.vertex_normals()[:, 2] > 0.5) & ~est)
    d_others = np.linalg.norm(x[top][:, None] - x[est][None], axis=2).min(axis=1)
    assert plan.grasp_node in top and d_grasp >= d_others.max() - 1e-9  # the farthest top node
    # The arc keeps the grasp point's distance to the hinge, lifts it, and ends folded back
    # over the attached side (behind the hinge, seen from the grasp point).
    rel = plan.grasp_point - plan.hinge
    r = np.linalg.norm(plan.waypoints - plan.hinge, axis=1)
    np.testing.assert_allclose(r, np.linalg.norm(rel), rtol=1e-9)
    assert plan.waypoints[:, 2].max() > plan.grasp_point[2] + 0.5 * np.linalg.norm(rel[:2])
    away = np.array([rel[0], rel[1], 0.0]) / np.linalg.norm(rel[:2])
    assert (plan.waypoints[-1] - plan.hinge) @ away < 0
    steps = np.linalg.norm(np.diff(plan.waypoints, axis=0), axis=1)
    assert steps.max() <= cfg.arc_step + 1e-9


def test_banet_source_needs_the_wrapper_info():
    env = TissueRetractionEnv()
    obs, info = env.reset(seed=0)
    with pytest.raises(ValueError, match="banet_probabilities"):
        ScriptedRetraction(ScriptedConfig(source="banet")).reset(obs, info)
    info = dict(info, banet_probabilities=np.zeros(env.mesh.num_nodes, np.float32))
    plan = ScriptedRetraction(ScriptedConfig(source="auto")).reset(obs, info)
    assert plan.estimated.any()  # falls back to the most likely nodes


def test_vector_policy_rejects_a_bad_num_envs():
    from agents.scripted import ScriptedVectorPolicy

    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="num_envs"):
            ScriptedVectorPolicy(bad)
