"""Table I's Test row by sample difficulty (`banet.breakdown`, `banet breakdown`)."""

from __future__ import annotations

import numpy as np
import pytest

from banet.breakdown import attached_share, breakdown_report, read_samples
from banet.cli import main
from banet.metrics import dice_score, true_positive_rate


@pytest.mark.parametrize("inside", [True, False])
def test_attached_share_is_exact_from_the_all_baseline(inside):
    rng = np.random.default_rng(0)
    lowest = rng.random((6, 8, 8, 8)) < 0.3
    attached = lowest & (rng.random(lowest.shape) < rng.random((6, 1, 1, 1)))
    if not inside:  # some attached cells off the lowest surface: TPR of All below 1
        attached |= rng.random(lowest.shape) < 0.02
    dsc, tpr = dice_score(lowest, attached), true_positive_rate(lowest, attached)
    assert np.all(tpr == 1.0) == inside
    truth = attached.sum((1, 2, 3)) / lowest.sum((1, 2, 3))
    np.testing.assert_allclose(attached_share(dsc, tpr), truth, rtol=1e-6)  # float32 scores
    assert np.isnan(attached_share(np.array([0.0]), np.array([0.0])))[0]


def _columns(n: int = 8) -> dict[str, np.ndarray]:
    vis = np.array([0.1, 0.2, 0.3, 0.6, 0.7, 0.8, 0.9, 1.0])[:n]
    cols = {
        "visible_fraction": vis,
        "grasp_displacement_mm": np.linspace(5, 120, n),
        "attached_share": np.linspace(0.05, 0.5, n),
        "dsc_Test": vis,  # DSC rises with the visible part, so each bin's median is known
        "tpr_Test": np.full(n, 0.5),
        "ave_Test": np.array([1.0, np.nan, 2, 3, 4, 5, 6, 7])[:n],
    }
    return cols


def test_report_bins_count_every_sample_once_with_its_medians():
    text = breakdown_report(_columns())
    assert "### Test by sample difficulty (8 samples)" in text
    rows = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith("| ")}
    # Visible bins 0-25, 25-50, 50-75, 75-100 (1.0 falls in the last).
    assert rows["| 0-25"].startswith("| 0-25 | 2 | 0.15 (")
    assert rows["| 0-25"].endswith("| 50 (50-50) | 1.0 (1.0-1.0) |")  # the NaN AVE left out
    assert rows["| 25-50"].startswith("| 25-50 | 1 | 0.30")
    assert rows["| 75-100"].startswith("| 75-100 | 3 | 0.90")
    assert "| 80+ |" in text
    for table in text.split("\n\n")[2:]:
        counts = [int(line.split(" | ")[1]) for line in table.splitlines()[2:]]
        assert sum(counts) == 8
    empty = breakdown_report({k: v[:0] for k, v in _columns().items()})
    assert "| 0-25 | 0 | n/a | n/a | n/a |" in empty


def test_cli_reads_an_evaluate_csv_and_refuses_others(tmp_path, capsys):
    header = "index,visible_fraction,grasp_displacement_mm"
    configs = ("Zero", "All", "Same", "Test")
    header += "".join(f",{m}_{c}" for m in ("dsc", "tpr", "ave", "mve") for c in configs)
    rows = [header]
    for i, (vis, d_all) in enumerate([(0.2, 2 / 3), (0.9, 0.4)]):
        vals = [0, d_all, 1, 0.7, 0, 1, 1, 0.8, 9, 5, 0, 1.5, 20, 9, 0, 4]
        rows.append(f"{i},{vis},30," + ",".join(map(str, vals)))
    path = tmp_path / "samples.csv"
    path.write_text("\n".join(rows) + "\n")
    cols = read_samples(path)
    np.testing.assert_allclose(cols["attached_share"], [0.5, 0.25])
    out = tmp_path / "b.md"
    assert main(["breakdown", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed == out.read_text() and "| 40-100 | 1 | 0.70" in printed
    partial = tmp_path / "partial.csv"  # Table I's columns but not the Same row's AVE
    partial.write_text(path.read_text().replace("ave_Same", "other"))
    assert main(["breakdown", str(partial), "--config", "Same"]) == 2
    assert "config 'Same': the samples lack the columns ['ave_Same']" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["breakdown", str(bad)]) == 2
    assert "expected a samples.csv" in capsys.readouterr().err
    assert main(["breakdown", str(tmp_path / "none.csv")]) == 2
