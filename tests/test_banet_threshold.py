"""Decision thresholds: `banet threshold`'s scan and choice, the model card's threshold, and the
predictor, `banet evaluate` and the phantom experiment using it by default (tiny UNets, CPU)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from banet.cli import main
from banet.evaluate import SampleScores, markdown_report
from banet.model import UNet, UNetConfig, save_weights
from banet.predict import (
    SHIPPED_WEIGHTS,
    AttachmentPredictor,
    Prediction,
    card_threshold,
    model_threshold,
)
from banet.score import load_split, score_weights
from banet.ship import ship
from banet.threshold import ThresholdScan, check_thresholds, choose_threshold, scan_thresholds
from dissect_env.tissue import generate_tissue, sample_region

pytestmark = pytest.mark.usefixtures("two_torch_threads")
TINY = UNetConfig(widths=(4, 8), convs=(1, 1))


@pytest.fixture
def dataset(three_sample_dataset):
    return three_sample_dataset


def _weights(path, seed: int = 0, config: UNetConfig = TINY):
    torch.manual_seed(seed)
    save_weights(UNet(config), path)
    return path


def test_choice_needs_a_sure_win_over_one_half_then_takes_the_highest_median():
    t = np.array([0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    d = np.array([0.1, 0.5, 0.2, 0.3, 0.3, 0.4])
    sure = np.array([1.0, 0.96, 0.99, 0.0, 0.2, 0.94])
    assert choose_threshold(t, d, sure) == 0.3  # 0.7 scores high but is not sure
    assert choose_threshold(t, d, np.full(6, 0.5)) == 0.5  # nothing sure: the untuned cut
    ties = np.array([0.5, 0.2, 0.5, 0.3, 0.5, 0.5])
    assert choose_threshold(t, ties, np.array([1, 1, 1, 0, 1, 0.0])) == 0.4
    with pytest.raises(ValueError, match="thresholds, median_dsc, win_rate"):
        choose_threshold(t, d, sure[:5])
    with pytest.raises(ValueError, match="increasing"):
        check_thresholds([0.3, 0.2])
    with pytest.raises(ValueError, match="threshold"):
        check_thresholds([0.0, 0.5])


def test_win_rate_counts_resamples_where_a_threshold_beats_one_half():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 0.9, size=300).astype(np.float32)
    dsc = np.stack([base + 0.02, base, base, base + rng.normal(0, 0.05, 300).astype(np.float32)])
    scan = ThresholdScan(np.array([0.3, 0.5, 0.6, 0.7]), dsc, np.ones_like(dsc))
    wins = scan.win_rate(resamples=500)
    assert wins[0] == 1.0 and wins[1] == 0.0 and wins[2] == 0.0  # equal is not a win
    assert 0.0 < wins[3] < 0.95  # noise alone is not a sure win
    assert scan.best == 0.3
    np.testing.assert_array_equal(wins, scan.win_rate(resamples=500))  # seeded
    noisy = ThresholdScan(scan.thresholds, dsc[[1, 1, 1, 3]], np.ones_like(dsc))
    assert noisy.best == 0.5
    with pytest.raises(ValueError, match=r"reference 0\.5"):
        ThresholdScan(np.array([0.3]), dsc[:1], dsc[:1]).win_rate()


def test_scan_equals_banet_score_at_every_threshold(dataset, tmp_path):
    """One set of network passes, rethresholded, gives what `score_weights` gives per
    threshold; merging two scans concatenates their samples."""
    x, y = load_split(dataset, "all")
    w = _weights(tmp_path / "w.pt", seed=3)
    grid = [0.3, 0.45, 0.5, 0.55, 0.7]
    scan = scan_thresholds(w, x, y, grid, batch_size=2)
    assert scan.dsc.shape == scan.tpr.shape == (5, len(x))
    for k, t in enumerate(grid):
        ref = score_weights(w, x, y, threshold=t)
        np.testing.assert_array_equal(scan.dsc[k], ref.dsc)
        np.testing.assert_array_equal(scan.tpr[k], ref.tpr)
    assert scan.best == choose_threshold(
        scan.thresholds, np.median(scan.dsc, axis=1), scan.win_rate()
    )
    both = scan.merged(scan_thresholds(w, x[:1], y[:1], grid))
    np.testing.assert_array_equal(both.dsc[:, -1], scan.dsc[:, 0])
    with pytest.raises(ValueError, match="other thresholds"):
        scan.merged(ThresholdScan(np.array([0.5]), scan.dsc[:1], scan.tpr[:1]))


def test_cli_pools_datasets_marks_the_choice_and_writes_the_table(dataset, tmp_path, capsys):
    w = str(_weights(tmp_path / "w.pt"))
    out = tmp_path / "thr.md"
    args = ["threshold", w, "--data", str(dataset), "--data", str(dataset), "--split", "all"]
    assert main([*args, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text == out.read_text()
    assert f"on 3 all samples of {dataset}; 3 all samples of {dataset}" in text
    rows = [r for r in text.splitlines() if r.startswith("| 0.")]
    assert len(rows) == 19 and sum("(chosen)" in r for r in rows) == 1
    assert all(r.endswith("% |") for r in rows)
    assert next(r for r in rows if r.startswith("| 0.50")).endswith(
        "| 0.0% |"
    )  # never beats itself
    chosen = next(r for r in rows if "(chosen)" in r).split()[1]
    assert f"\nchosen: {chosen} (the highest median DSC among the thresholds" in text
    two_splits = [*args[:-2], "--split", "all", "--split", "val", "--split", "all"]
    assert main(two_splits) == 2
    assert "split: expected one --split or one per --data (2), got 3" in capsys.readouterr().err
    assert main(["threshold", str(tmp_path / "no.pt"), "--data", str(dataset)]) == 2


def test_predictions_cut_at_the_predictors_threshold():
    p = Prediction(np.array([0.2, 0.4, 0.6], np.float32), np.full((2, 2, 2), 0.4), 0.0, 0.3)
    np.testing.assert_array_equal(p.attached_nodes(), [False, True, True])
    np.testing.assert_array_equal(p.attached_nodes(0.5), [False, False, True])
    assert p.attached_grid().all() and not p.attached_grid(0.5).any()
    with pytest.raises(ValueError, match="threshold"):
        p.attached_nodes(1.5)
    assert card_threshold({}, symmetric=False) == 0.5
    card = {"decision_threshold": {"one_pass": 0.35, "chosen_on": "x"}}
    assert card_threshold(card, False) == 0.35 and card_threshold(card, True) == 0.5
    with pytest.raises(ValueError, match=r"path: the model card's decision_threshold\.symmetric"):
        card_threshold({"decision_threshold": {"symmetric": 2.0}}, True)


def _manifest(path, seed, count):
    shards = [{"file": "s.zip", "count": count, "dropped": 0, "sha256": "0" * 64}]
    path.write_text(json.dumps({"seed": seed, "config": {}, "schema_version": 1, "shards": shards}))
    return path


def _ship_tiny(tmp_path, **thresholds):
    """(plain weights file, the same shipped by `banet.ship` with `thresholds` in its card)."""
    w = _weights(tmp_path / "best.pt", config=UNetConfig(widths=(4, 8, 8, 8, 8)))
    (tmp_path / "table1.md").write_text("| | DSC |\n")
    inputs = (w, _manifest(tmp_path / "a.json", 1, 4), _manifest(tmp_path / "b.json", 2, 3))
    card = ship(*inputs, tmp_path / "table1.md", tmp_path / "w", **thresholds)
    return w, card.with_name(SHIPPED_WEIGHTS)


def test_shipped_card_thresholds_are_the_predictors_default(tmp_path):
    w = _weights(tmp_path / "best.pt", config=UNetConfig(widths=(4, 8, 8, 8, 8)))
    (tmp_path / "table1.md").write_text("| | DSC |\n")
    inputs = (w, _manifest(tmp_path / "a.json", 1, 4), _manifest(tmp_path / "b.json", 2, 3))
    inputs = (*inputs, tmp_path / "table1.md")
    with pytest.raises(ValueError, match="threshold_source"):
        ship(*inputs, tmp_path / "w", threshold=0.35)
    with pytest.raises(ValueError, match="symmetric_threshold: expected a probability"):
        ship(*inputs, tmp_path / "w", symmetric_threshold=1.0, threshold_source="held-out")
    card_path = ship(
        *inputs, tmp_path / "w", threshold=0.35, symmetric_threshold=0.45, threshold_source="h"
    )
    card = json.loads(card_path.read_text())
    assert card["decision_threshold"] == {"one_pass": 0.35, "symmetric": 0.45, "chosen_on": "h"}
    shipped = tmp_path / "w" / SHIPPED_WEIGHTS
    assert AttachmentPredictor.from_pretrained(shipped).threshold == 0.35
    assert AttachmentPredictor.from_pretrained(shipped, symmetric=True).threshold == 0.45
    assert AttachmentPredictor.from_pretrained(shipped, threshold=0.6).threshold == 0.6
    assert AttachmentPredictor.from_pretrained(w).threshold == 0.5  # no card of its own
    assert model_threshold(shipped) == 0.35 and model_threshold(shipped, symmetric=True) == 0.45
    assert model_threshold(w) == 0.5
    mesh = generate_tissue(rng=5)
    visible = sample_region(mesh, 0.5, rng=1)
    disp = np.where(visible[:, None], 0.01, 0.0) * np.ones((1, 3), np.float32)
    pred = AttachmentPredictor.from_pretrained(shipped).predict(mesh, visible, disp)
    assert pred.threshold == 0.35
    np.testing.assert_array_equal(pred.attached_nodes(), pred.probabilities >= 0.35)
    card_path.write_text(json.dumps(card | {"sha256": "0" * 64}))
    with pytest.raises(ValueError, match="checksum"):
        AttachmentPredictor.from_pretrained(shipped)
    card_path.write_text("{not json")
    with pytest.raises(ValueError, match=r"path: the model card .* is not valid"):
        AttachmentPredictor.from_pretrained(shipped)


def test_table1_names_the_threshold_it_was_cut_at():
    per = {c: 0.5 for c in ("Zero", "All", "Same", "Test")}
    scores = [SampleScores(0, 0.3, 30.0, per, per, per, per)]
    assert "Attached: probability >= 0.35." in markdown_report(scores, threshold=0.35)
    assert "Attached:" not in markdown_report(scores)


def test_phantom_experiment_fingerprints_the_models_threshold(tmp_path, monkeypatch):
    """With no threshold of its own the experiment cuts at the model's, resolved before the
    resume cache fingerprints the config: a card with a new threshold cannot reuse old groups."""
    import banet.phantom_experiment as pe

    monkeypatch.setattr(pe, "experiment_grid", lambda cfg: [])
    cfg = pe.ExperimentConfig(phantoms=("circle",))
    assert cfg.threshold is None
    assert pe.run_experiment(cfg, random_weights=True, mode="oracle").config.threshold == 0.5
    w = _weights(tmp_path / "w.pt", config=UNetConfig(widths=(4, 8, 8, 8, 8)))
    assert pe.run_experiment(cfg, weights=w, mode="oracle").config.threshold == 0.5
    given = cfg.replace(threshold=0.4)
    assert pe.run_experiment(given, weights=w, mode="oracle").config.threshold == 0.4


def test_evaluate_cuts_at_the_cards_threshold_and_says_so(three_sample_dataset, tmp_path):
    w, shipped = _ship_tiny(tmp_path, threshold=0.35, threshold_source="h")
    args = ["evaluate", "--test", str(three_sample_dataset), "--weights", str(shipped)]
    args += ["--limit", "1", "--figure-samples", "0", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "card")]) == 0
    assert "Attached: probability >= 0.35." in (tmp_path / "card" / "table1.md").read_text()
    assert main([*args, "--out", str(tmp_path / "given"), "--threshold", "0.6"]) == 0
    assert "Attached: probability >= 0.6." in (tmp_path / "given" / "table1.md").read_text()
    from banet.evaluate import evaluate

    by_card = evaluate(three_sample_dataset, shipped, limit=1, progress=False)
    by_hand = evaluate(three_sample_dataset, w, limit=1, threshold=0.35, progress=False)
    for a, b in zip(by_card, by_hand, strict=True):  # the same weights cut at the same place
        assert a.dsc == b.dsc and a.tpr == b.tpr
        np.testing.assert_equal([a.ave, a.mve], [b.ave, b.mve])  # NaN (a failed solve) alike
    by_default = evaluate(three_sample_dataset, w, limit=1, progress=False)
    assert by_default[0].dsc["Test"] != by_card[0].dsc["Test"]  # 0.5 cuts elsewhere


def test_phantom_experiment_uses_the_cards_threshold(tmp_path, monkeypatch):
    import banet.phantom_experiment as pe

    monkeypatch.setattr(pe, "experiment_grid", lambda cfg: [])
    _, shipped = _ship_tiny(tmp_path, threshold=0.35, threshold_source="h")
    cfg = pe.ExperimentConfig(phantoms=("circle",))
    assert pe.run_experiment(cfg, weights=shipped, mode="oracle").config.threshold == 0.35
    card = shipped.with_name("banet_default.json")
    card.write_text(card.read_text().replace('"one_pass": 0.35', '"one_pass": 1.5'))
    with pytest.raises(ValueError, match=r"weights: the model card's decision_threshold\.one_pass"):
        pe.run_experiment(cfg, weights=shipped, mode="oracle")
