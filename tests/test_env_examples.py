"""The environment examples run headless on small settings and print their figures."""

from __future__ import annotations

import json


def test_bench_env_prints_steps_per_second(run):
    text = run("examples/bench_env.py", "--steps", "30")
    assert "steps/s (step calls only)" in text and "FEM solve" in text
    text = run("examples/bench_env.py", "--vector", "--num-envs", "2", "--steps", "5")
    assert "total env steps/s" in text


def test_eval_scripted_prints_success_rates(run):
    text = run("examples/eval_scripted.py", "--episodes", "2")
    assert "scripted/oracle" in text and "random" in text and "success" in text


def test_train_ppo_small_saves_policy_curve_and_evaluation(run, tmp_path):
    text = run("examples/train_ppo.py", "--small", "--untrained", "--out", str(tmp_path))
    for name in (
        "ppo_policy.zip",
        "vecnormalize.pkl",
        "learning_curve.png",
        "evaluation.json",
        "progress.csv",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    rates = json.loads((tmp_path / "evaluation.json").read_text())
    assert set(rates) == {"ppo", "scripted", "prior", "oracle", "random"}
    assert all(0.0 <= v <= 1.0 for v in rates.values())
    assert "ppo" in text and "random" in text
    # Evaluating the saved policy again leaves the training run's monitor files as they were.
    monitors = {p: p.read_bytes() for p in tmp_path.glob("*.monitor.csv")}
    assert monitors
    (tmp_path / "evaluation.json").unlink()
    text = run(
        "examples/train_ppo.py", "--small", "--untrained", "--eval-only", "--out", str(tmp_path)
    )
    assert "trained" not in text and "ppo" in text
    assert json.loads((tmp_path / "evaluation.json").read_text()).keys() == rates.keys()
    assert {p: p.read_bytes() for p in tmp_path.glob("*.monitor.csv")} == monitors
