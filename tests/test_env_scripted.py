"""The scripted retraction policy solves the task (cheap check; the full figure over 100
seeded episodes comes from `python examples/eval_scripted.py --episodes 100`)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.prior import camera_prior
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


def test_camera_prior_marks_the_far_end_of_the_underside():
    env = TissueRetractionEnv()
    hits, near_hits = 0.0, 0.0
    for seed in range(4):
        _, info = env.reset(seed=seed)
        mesh, cam = info["mesh"], info["camera_position"]
        prior = camera_prior(mesh, cam, 0.25)
        under = mesh.bottom_nodes()
        assert prior.any() and not (prior & ~under).any()
        # The view runs along +y here (camera azimuth 90 degrees): the prior is the far quarter.
        y = mesh.nodes[:, 1].astype(np.float64)
        lo, hi = y.min(), y.max()
        np.testing.assert_array_equal(prior, under & (y >= hi - 0.25 * (hi - lo)))
        near = under & (y <= lo + 0.25 * (hi - lo))
        truth = np.asarray(info["attached"], bool)
        hits += truth[prior].mean()
        near_hits += truth[near].mean()
    assert hits > 0.2 and near_hits == 0.0  # the layout attaches the far end, never the near one
    assert camera_prior(mesh, cam, 0.5).sum() > prior.sum()
    above = 0.5 * (mesh.nodes.min(axis=0) + mesh.nodes.max(axis=0)) + np.array([0, 0, 0.4])
    with pytest.raises(ValueError, match="straight above"):
        camera_prior(mesh, above, 0.25)
    with pytest.raises(ValueError, match="camera_position"):
        camera_prior(mesh, [0.0, 1.0], 0.25)
    for bad in ({"probe_at": "tool"}, {"prior_share": 1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ScriptedConfig(**bad)


def test_banet_policy_probes_at_the_free_end_and_prior_source_never_probes():
    env = TissueRetractionEnv()
    obs, info = env.reset(seed=2)
    mesh = info["mesh"]
    info = dict(info, banet_probabilities=np.zeros(mesh.num_nodes, np.float32))
    expected = plan_retraction(
        mesh, camera_prior(mesh, info["camera_position"], 0.25), ScriptedConfig()
    )
    first = ScriptedRetraction(ScriptedConfig(source="banet")).reset(obs, info)
    assert first.grasp_node == expected.grasp_node
    y = mesh.nodes[:, 1]
    assert y[first.grasp_node] < 0.5 * (y.min() + y.max())  # the camera's (free) half
    policy = ScriptedRetraction(ScriptedConfig(source="prior"))
    assert policy.reset(obs, info).grasp_node == expected.grasp_node
    for _ in range(30):
        obs, _, term, trunc, info = env.step(policy.act(obs, info))
        assert not policy.phase.startswith("probe") and policy.phase != "retrace"
        if term or trunc:
            break
    _, info = env.reset(seed=2)
    del info["camera_position"]
    with pytest.raises(ValueError, match="camera_position"):
        ScriptedRetraction(ScriptedConfig(source="prior")).reset(obs, info)


def test_vector_policy_rejects_a_bad_num_envs():
    from agents.scripted import ScriptedVectorPolicy

    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="num_envs"):
            ScriptedVectorPolicy(bad)


class _StagedPrediction:
    """Env stand-in for BANetObservation: no evidence at reset (the undeformed view; the policy
    falls back to the most likely nodes, here arbitrary ones) and the true attachments after
    every step (a deformed one)."""

    def __init__(self, env):
        self.env = env

    def reset(self, seed):
        obs, info = self.env.reset(seed=seed)
        self.truth = np.asarray(info["attached"], np.float32)
        return obs, dict(info, banet_probabilities=np.zeros_like(self.truth))

    def step(self, action):
        obs, reward, term, trunc, info = self.env.step(action)
        return obs, reward, term, trunc, dict(info, banet_probabilities=self.truth)


def test_banet_policy_probes_then_plans_from_the_deformed_view():
    env = _StagedPrediction(TissueRetractionEnv())
    obs, info = env.reset(seed=1)  # (where the arbitrary probe grasp does no damage)
    cfg = ScriptedConfig(source="banet", probe_lift=0.008, probe_at="prediction")
    policy = ScriptedRetraction(cfg)
    first = policy.reset(obs, info)
    mesh = info["mesh"]
    truth_plan = plan_retraction(
        mesh, estimate_attachments(dict(info, banet_probabilities=env.truth), mesh, cfg), cfg
    )
    assert first.grasp_node != truth_plan.grasp_node  # the reset estimate was wrong
    phases, top, released = [], -np.inf, False
    for _ in range(80):
        action = policy.act(obs, info)
        if policy.phase == "approach" and phases and phases[-1] == "probe_lower":
            released = action[3] < 0
        phases.append(policy.phase)
        obs, _, term, trunc, info = env.step(action)
        if policy.phase == "probe_lift":
            top = max(top, float(obs["tool_tip"][2]))
        if policy.phase == "retract" or term or trunc:
            break
    assert "probe_lift" in phases and "probe_lower" in phases and released
    assert top >= first.grasp_point[2] + cfg.probe_lift - 2 * cfg.tolerance
    assert policy.phase == "retract" and policy.plan.grasp_node == truth_plan.grasp_node


def test_oracle_policy_and_zero_probe_lift_do_not_probe():
    env = TissueRetractionEnv()
    obs, info = env.reset(seed=0)
    info = dict(info, banet_probabilities=np.asarray(info["attached"], np.float32))
    zero = ScriptedConfig(source="banet", probe_lift=0.0, recheck_steps=0)
    for cfg in (ScriptedConfig(source="oracle"), zero):
        policy = ScriptedRetraction(cfg)
        policy.reset(obs, info)
        o, i = obs, info
        for _ in range(40):
            o, _, term, trunc, i = env.step(policy.act(o, i))
            assert not policy.phase.startswith("probe")
            if term or trunc:
                break
        obs, info = env.reset(seed=0)
        info = dict(info, banet_probabilities=np.asarray(info["attached"], np.float32))
    with pytest.raises(ValueError, match="probe_lift"):
        ScriptedConfig(probe_lift=-0.001)


class _LatePrediction(_StagedPrediction):
    """No evidence (arbitrary attachments) until `after` steps, the truth from then on: a view
    that becomes informative only once the retraction has deformed the flap."""

    after = 0

    def reset(self, seed):
        self.steps = 0
        return super().reset(seed)

    def step(self, action):
        self.steps += 1
        obs, reward, term, trunc, info = self.env.step(action)
        prob = self.truth if self.steps >= self.after else np.zeros_like(self.truth)
        return obs, reward, term, trunc, dict(info, banet_probabilities=prob)


def _run_phases(env, policy, obs, info, steps):
    """(phase, action, tool tip after the step) of each step until the episode ends."""
    out = []
    for _ in range(steps):
        action = policy.act(obs, info)
        phase = policy.phase
        obs, _, term, trunc, info = env.step(action)
        out.append((phase, action, np.asarray(obs["tool_tip"], float)))
        if term or trunc:
            break
    return out


def test_recheck_retraces_and_regrasps_where_the_new_view_points():
    env = _LatePrediction(TissueRetractionEnv())
    obs, info = env.reset(seed=1)
    cfg = ScriptedConfig(source="banet", probe_lift=0.0, recheck_steps=2)
    policy = ScriptedRetraction(cfg)
    first = policy.reset(obs, info)
    mesh = info["mesh"]
    truth_plan = plan_retraction(
        mesh, estimate_attachments(dict(info, banet_probabilities=env.truth), mesh, cfg), cfg
    )
    assert np.linalg.norm(first.grasp_point - truth_plan.grasp_point) > cfg.regrasp_distance
    env.after = 10**6
    trace = []
    for _ in range(60):  # until two steps of the first arc are done
        action = policy.act(obs, info)
        trace.append(policy.phase)
        obs, _, _, _, info = env.step(action)
        if trace.count("retract") == cfg.recheck_steps:
            break
    assert trace.count("retract") == cfg.recheck_steps and policy.plan is first
    env.after = 0  # the deformed view now shows the truth
    info = dict(info, banet_probabilities=env.truth)
    steps = _run_phases(env, policy, obs, info, 60)
    phases = [p for p, _, _ in steps]
    assert phases[0] == "retrace"
    end = max(i for i, p in enumerate(phases) if p == "retrace")
    # Back at the first grasp point, the jaw opens, and the new plan's approach begins.
    assert np.linalg.norm(steps[end][2] - first.grasp_point) <= 2 * cfg.tolerance
    assert phases[end + 1] == "approach" and steps[end + 1][1][3] < 0
    assert policy.plan.grasp_node == truth_plan.grasp_node
    assert "retract" in phases[end + 1 :]  # grasped anew, retracting along the new arc


def test_recheck_keeps_the_grasp_when_the_plan_stays_and_counts_are_checked():
    env = _LatePrediction(TissueRetractionEnv())
    obs, info = env.reset(seed=1)
    info = dict(info, banet_probabilities=env.truth)  # the truth from the start
    cfg = ScriptedConfig(source="banet", probe_lift=0.0, recheck_steps=2, rechecks=3)
    policy = ScriptedRetraction(cfg)
    first = policy.reset(obs, info)
    steps = _run_phases(env, policy, obs, info, 40)
    phases = [p for p, _, _ in steps]
    assert "retract" in phases and "retrace" not in phases
    assert policy.plan.grasp_node == first.grasp_node and policy.plan is not first
    for bad in ({"recheck_steps": -1}, {"rechecks": 1.5}, {"regrasps": True}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ScriptedConfig(**bad)
    with pytest.raises(ValueError, match="regrasp_distance"):
        ScriptedConfig(regrasp_distance=0.0)
