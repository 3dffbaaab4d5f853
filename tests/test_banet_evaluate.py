"""`banet evaluate`: Table I metrics, baselines and report files on a tiny test set."""

import numpy as np
import pytest
import torch
from small_samples import SMALL

from banet.breakdown import breakdown_report, read_samples
from banet.compare import target_report
from banet.evaluate import CONFIGS, evaluate, markdown_report, table_rows, write_report
from banet.generate import generate
from banet.model import UNet, UNetConfig, save_weights


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    generate(root / "test", 3, seed=101, config=SMALL, shard_size=3, progress=False)
    torch.manual_seed(0)
    save_weights(UNet(UNetConfig(widths=(4, 8, 8, 8, 8))), root / "w.pt")
    scores = evaluate(root / "test", root / "w.pt", progress=False)
    return root, scores


def test_baselines_behave_as_defined(scored):
    _, scores = scored
    assert len(scores) == 3
    for s in scores:
        assert s.dsc["Same"] == 1.0 and s.tpr["Same"] == 1.0
        assert s.dsc["Zero"] == 0.0 and s.tpr["Zero"] == 0.0
        assert 0.0 <= s.dsc["Test"] <= 1.0 and 0.0 <= s.dsc["All"] <= 1.0
        # Fixing the true attachments and driving the grasp by its true displacement must
        # reproduce the force-driven truth far better than fixing nothing.
        assert np.isfinite(s.ave["Same"])
        assert not np.isfinite(s.ave["Zero"]) or s.ave["Same"] < s.ave["Zero"]
        assert s.ave["Same"] <= s.mve["Same"]
        assert s.grasp_displacement > 0


def test_report_layout(scored, tmp_path):
    _, scores = scored
    rows = table_rows(scores)
    failed_zero = sum(not np.isfinite(s.ave["Zero"]) for s in scores)
    assert rows["Zero"]["failed solves"] == str(failed_zero)
    assert list(rows) == [*CONFIGS, "TestV"]
    text = markdown_report(scores)
    for name in (*CONFIGS, "TestV"):
        assert f"| *{name}* |" in text
    assert "0.82 (0.70-0.88)" in text  # the paper's Test row beside ours
    table = write_report(scores, tmp_path)
    # The table, then the target figures with their intervals, from the CSV as written (what
    # `banet compare samples.csv` prints).
    written = read_samples(tmp_path / "samples.csv")
    assert table.read_text() == text + "\n" + target_report(written)
    csv = (tmp_path / "samples.csv").read_text().splitlines()
    assert len(csv) == 1 + len(scores) and csv[0].startswith("index,visible_fraction")
    first = scores[0]
    assert csv[1].split(",")[:4] == [
        str(first.index),
        f"{first.visible_fraction:.4f}",
        f"{first.grasp_displacement:.3f}",
        f"{first.dsc['Zero']:.5g}",
    ]
    # The Test row by difficulty; the attached share recovered from All's scores (exact, as
    # tests/test_banet_breakdown.py checks on grids) is a share of the lowest surface.
    breakdown = (tmp_path / "breakdown.md").read_text()
    assert f"### Test by sample difficulty ({len(scores)} samples)" in breakdown
    cols = read_samples(tmp_path / "samples.csv")
    assert np.all((cols["attached_share"] > 0) & (cols["attached_share"] <= 1))
    assert breakdown == breakdown_report(cols)  # what `banet breakdown samples.csv` prints


def test_cli_evaluate_writes_figure(scored, tmp_path):
    from banet.cli import main

    root, _ = scored
    code = main(
        [
            "evaluate",
            "--test",
            str(root / "test"),
            "--weights",
            str(root / "w.pt"),
            "--out",
            str(tmp_path),
            "--limit",
            "2",
            "--figure-samples",
            "2",
            "--no-progress",
        ]
    )
    assert code == 0
    assert (tmp_path / "table1.md").is_file() and (tmp_path / "fig4.png").stat().st_size > 10_000
    bad = ["evaluate", "--test", str(root / "test"), "--weights", str(root / "w.pt")]
    assert main([*bad, "--threshold", "1.5", "--out", str(tmp_path / "bad")]) == 2


def test_a_lower_threshold_predicts_a_superset(scored):
    root, _ = scored
    low, high = (
        evaluate(root / "test", root / "w.pt", limit=2, threshold=t, progress=False)
        for t in (0.01, 0.99)
    )
    for a, b in zip(low, high, strict=True):
        assert a.tpr["Test"] >= b.tpr["Test"]
        assert a.dsc["Same"] == b.dsc["Same"] == 1.0  # the baselines do not depend on it
    with pytest.raises(ValueError, match="threshold"):
        evaluate(root / "test", root / "w.pt", limit=1, threshold=1.0, progress=False)
