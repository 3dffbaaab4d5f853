"""The replanning test bench: plans on twins, executes on the env, replans on discrepancy."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from agents.testbench import BenchConfig, CandidatePlan, ReplanningTestBench
from agents.twin import TwinConfig
from dissect_env.envs import TissueRetractionEnv


@pytest.fixture(scope="module")
def env():
    return TissueRetractionEnv(max_episode_steps=30)


def _bench(source, **changes):
    cfg = BenchConfig(arc_angles=(np.radians(130.0),), top_grasps=1)
    cfg = dataclasses.replace(cfg, grasp=dataclasses.replace(cfg.grasp, num_candidates=2))
    return ReplanningTestBench(TwinConfig(source=source), dataclasses.replace(cfg, **changes))


def test_replanning_triggers_when_the_discrepancy_threshold_is_crossed(env):
    low = _bench("zero", ave_threshold=0.5, cooldown=1).run_episode(env, 0)
    assert "discrepancy" in low.replan_reasons
    assert max(low.ave_mm) > 0.5
    # The oracle twin never drifts, so the same threshold never fires for it.
    oracle = _bench("oracle", ave_threshold=0.5, cooldown=1).run_episode(env, 0)
    assert "discrepancy" not in oracle.replan_reasons
    assert max(oracle.ave_mm) < 0.5 < max(low.ave_mm)
    # A threshold above any error the zero twin makes never fires either.
    high = _bench("zero", ave_threshold=1e6, safety_strain=1e6, cooldown=1).run_episode(env, 0)
    assert "discrepancy" not in high.replan_reasons


def test_oracle_plans_succeed_where_the_all_twin_does_not(env):
    oracle = _bench("oracle").run_episode(env, 0)
    assert oracle.success and not oracle.damaged
    alls = _bench("all").run_episode(env, 0)
    assert not alls.success and alls.mean_ave > oracle.mean_ave


def test_candidates_are_scored_and_sorted(env):
    bench = _bench("oracle")
    env.reset(seed=2)
    twin = bench._make_twin(env)
    scored = bench.plan(env, twin)
    assert scored and all(a.score >= b.score for a, b in itertools.pairwise(scored))
    for s in scored:
        assert s.plan.close[0] == 0 and s.plan.close[-1]  # approach open, peel closed
        assert np.isfinite(s.score)
    # An impossible waypoint (far outside the workspace) is not reachable.
    far = np.array([[0.0, 0.0, 1.0]])
    assert not bench.reachable(env, far) and bench.reachable(env, scored[0].plan.waypoints[:1])


def test_no_twin_baseline_runs_with_a_predictor(env, tmp_path):
    predictor = _tiny_predictor(tmp_path)
    episode = ReplanningTestBench(None, predictor=predictor).run_episode(env, 1)
    assert episode.replans == 0 and episode.ave_mm == () and 1 <= episode.steps <= 30
    with pytest.raises(ValueError, match="predictor"):
        ReplanningTestBench(TwinConfig(source="banet"))


def _tiny_predictor(tmp_path):
    import torch

    from banet.model import UNet, UNetConfig, save_weights
    from banet.predict import AttachmentPredictor

    torch.manual_seed(0)
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), tmp_path / "w.pt")
    return AttachmentPredictor.from_pretrained(tmp_path / "w.pt")


def test_grasping_candidates_include_regrasps_that_release_where_the_grasp_began(env):
    bench = _bench("oracle")
    env.reset(seed=2)
    twin = bench._make_twin(env)
    best = bench.plan(env, twin)[0].plan
    base = env.unwrapped
    for target, close in zip(best.waypoints[:6], best.close[:6], strict=True):
        for _ in range(10):  # at least one step per waypoint (its jaw command), as the bench
            move = np.clip((target - base.tip) / base.config.max_step, -1, 1)
            env.step(np.array([*move, 1.0 if close else -1.0], dtype=np.float32))
            twin.sync(env)
            twin.solve_tip(base.tip)
            if np.linalg.norm(base.tip - target) <= 5e-4:
                break
    assert base.is_grasping and twin.is_grasping
    plans = bench.candidates(env, twin)
    regrasps = [p for p in plans if p.name.startswith("regrasp")]
    assert regrasps and any(p.name.startswith("continue") for p in plans)
    start = twin.tip_at_grasp
    for p in regrasps:
        opened = int(np.argmin(p.close))  # the first open waypoint: the release
        assert p.close[:opened].all() and np.allclose(p.waypoints[opened], start)
        assert p.restart == opened + 1 and not p.close[p.restart] and p.close[-1]
    # Without `regrasp`, only continuations.
    plain = _bench("oracle", regrasp=False).candidates(env, twin)
    assert not any(p.name.startswith("regrasp") for p in plain)


def test_banet_twin_re_estimates_after_the_first_grasp_steps(env, tmp_path):
    predictor = _tiny_predictor(tmp_path)
    cfg = BenchConfig(arc_angles=(np.radians(130.0),), top_grasps=1, estimate_after=2)
    cfg = dataclasses.replace(cfg, grasp=dataclasses.replace(cfg.grasp, num_candidates=2))
    bench = ReplanningTestBench(TwinConfig(source="banet"), cfg, predictor=predictor)
    episode = bench.run_episode(env, 1)
    assert episode.replan_reasons[:1] == ("estimate",)
    assert episode.replan_reasons.count("estimate") == 1
    zero = _bench("zero", estimate_after=2).run_episode(env, 1)  # not a BA-Net twin
    assert "estimate" not in zero.replan_reasons


def test_banet_twins_start_from_the_scene_prior_unless_told(env, tmp_path):
    from agents.prior import camera_prior

    predictor = _tiny_predictor(tmp_path)
    env.reset(seed=2)
    prior = camera_prior(env.mesh, env.camera.position, 0.25)
    for source in ("banet", "banet_weighted"):
        bench = ReplanningTestBench(TwinConfig(source=source), predictor=predictor)
        twin = bench._make_twin(env)
        np.testing.assert_array_equal(twin.estimated, prior & env.mesh.surface_mask())
        assert all((f == twin.estimated).all() for f in twin.fixed)
    cfg = BenchConfig(first_estimate="prediction")
    twin = ReplanningTestBench(TwinConfig(source="banet"), cfg, predictor=predictor)._make_twin(env)
    expected = predictor.predict(*env.observed_state()).probabilities >= 0.5
    np.testing.assert_array_equal(twin.estimated, expected & env.mesh.surface_mask())
    zero = ReplanningTestBench(TwinConfig(source="zero"))._make_twin(env)
    assert not zero.estimated.any()  # the other sources keep their own


def test_bad_plans_and_configs_are_rejected():
    with pytest.raises(ValueError, match="waypoints"):
        CandidatePlan("x", np.zeros((0, 3)), np.zeros(0, bool))
    with pytest.raises(ValueError, match="close"):
        CandidatePlan("x", np.zeros((2, 3)), np.zeros(3, bool))
    with pytest.raises(ValueError, match="ave_threshold"):
        BenchConfig(ave_threshold=0.0)
    with pytest.raises(ValueError, match="restart"):
        CandidatePlan("x", np.zeros((2, 3)), np.zeros(2, bool), restart=2)
    with pytest.raises(ValueError, match="estimate_after"):
        BenchConfig(estimate_after=-1)
    with pytest.raises(ValueError, match="first_estimate"):
        BenchConfig(first_estimate="reset")


def test_example_prints_the_table_and_draws_the_figure(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    png = tmp_path / "replan.png"
    args = ["--episodes", "1", "--seed", "3", "--rows", "zero,oracle", "--figure-row", "oracle"]
    args += ["--workers", "2"]
    out = subprocess.run(
        [sys.executable, "examples/replan_retraction.py", *args, "--out", str(png)],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    rows = {line.split()[0]: line.split()[1:] for line in out.stdout.splitlines() if line}
    assert {"zero", "oracle"} <= set(rows) and float(rows["oracle"][3]) < float(rows["zero"][3])
    assert png.stat().st_size > 20_000
