"""`banet compare`: bootstrap intervals of Table I's medians, against the paper and paired."""

import numpy as np
import pytest

from banet.cli import main
from banet.compare import (
    FIGURES,
    MIN_SAMPLES,
    median_interval,
    paired_difference,
    paired_report,
    target_report,
)
from banet.evaluate import PAPER_TABLE_I


def _columns(n=200, dsc=0.83, tpr=0.9, ave=1.0, seed=0):
    """samples.csv columns spread like the Test row's around exactly the given medians, in an
    order set by `seed`; every other sample is in TestV."""
    rng = np.random.default_rng(seed)

    def spread(median, width):
        return median + width * rng.permutation(np.linspace(-1.0, 1.0, n))

    return {
        "index": np.arange(n),
        "visible_fraction": np.tile([0.3, 0.7], n // 2),
        "grasp_displacement_mm": np.linspace(10, 60, n),
        "dsc_Test": spread(dsc, 0.15),
        "tpr_Test": spread(tpr, 0.05),
        "ave_Test": spread(ave, 0.5),
    }


def _row(text, name):
    return next(line for line in text.splitlines() if line.startswith(f"| {name} |"))


def test_figures_are_the_papers_table_i():
    rows = {"Test DSC": ("Test", 0), "Test TPR [%]": ("Test", 1), "Test AVE [mm]": ("Test", 2)}
    rows["TestV DSC"] = ("TestV", 0)
    for f in FIGURES:
        row, col = rows[f.name]
        median = PAPER_TABLE_I[row][col].split(" ")[0]
        assert float(median) == f.paper and len(median.partition(".")[2]) == f.paper_decimals


def test_median_interval_width_matches_the_normal_theory():
    # For normal data the median's standard error is sqrt(pi / 2) sigma / sqrt(n).
    v = np.random.default_rng(1).standard_normal(380)
    iv = median_interval(v)
    assert iv.low < iv.value < iv.high and iv.n == 380
    expected = 2 * 1.96 * np.sqrt(np.pi / 2) / np.sqrt(380)
    assert 0.7 * expected < iv.high - iv.low < 1.3 * expected


def test_median_interval_leaves_out_failed_solves():
    iv = median_interval([1.0, 2.0, 3.0, np.nan, np.inf])
    assert iv.value == 2.0 and iv.n == 3
    with pytest.raises(ValueError, match="values"):
        median_interval([np.nan])
    with pytest.raises(ValueError, match="level"):
        median_interval([1.0, 2.0], level=1.5)
    with pytest.raises(ValueError, match="resamples"):
        median_interval([1.0, 2.0], resamples=0)


def test_paired_difference_cancels_the_shared_noise():
    a = np.random.default_rng(2).standard_normal(300)
    d = paired_difference(a + 0.1, a)
    # Every paired resample shifts both medians alike: the interval is the shift itself,
    # where resampling the two independently would give one about 0.3 wide.
    assert d.value == pytest.approx(0.1) and d.low == pytest.approx(0.1)
    assert d.high == pytest.approx(0.1)
    b = a.copy()
    b[:10] = np.nan
    assert paired_difference(a, b).n == 290
    with pytest.raises(ValueError, match="a, b"):
        paired_difference(a, a[:-1])
    with pytest.raises(ValueError, match="a, b"):
        paired_difference(a, np.full_like(a, np.nan))


def test_target_report_higher_is_better():
    met = _row(target_report(_columns(dsc=0.86), resamples=200), "Test DSC")
    assert "| met (the paper's value outside the interval) |" in met
    short = _row(target_report(_columns(dsc=0.78), resamples=200), "Test DSC")
    assert "| 0.7800 |" in short
    assert "misses by 0.04 (the paper's value outside the interval; rounded" in short
    assert "0.78 reads as not the paper's" in short
    # Close below: the paper's value inside the interval, and our median rounds to it.
    near = _row(target_report(_columns(dsc=0.818), resamples=200), "Test DSC")
    assert "inside the interval" in near and "0.82 reads as the paper's" in near


def test_target_report_scales_tpr_and_turns_ave_around():
    text = target_report(_columns(tpr=0.93, ave=1.3), resamples=200)
    tpr = _row(text, "Test TPR [%]")
    assert "| 93.00 |" in tpr and "| met" in tpr
    # AVE: lower is better, so 1.3 mm against the paper's 1.1 misses.
    ave = _row(text, "Test AVE [mm]")
    assert "misses by" in ave and "1.3 reads as not the paper's" in ave
    assert "| met" in _row(target_report(_columns(ave=0.8), resamples=200), "Test AVE [mm]")


def test_target_report_testv_and_too_few_samples():
    text = target_report(_columns(), resamples=200)
    assert "| 100 | 0.76 |" in _row(text, "TestV DSC")  # the low-visibility half
    no_testv = _columns()
    no_testv["visible_fraction"] = np.ones(200)
    assert "| n/a | n/a | 0 | 0.76 | no sample |" in _row(target_report(no_testv), "TestV DSC")
    failed = _columns()
    failed["ave_Test"][:] = np.nan
    assert "no converged solve" in _row(target_report(failed), "Test AVE [mm]")
    few = _columns(n=2 * (MIN_SAMPLES - 1))
    assert "too few for an interval" in _row(target_report(few), "TestV DSC")
    assert "n/a" not in _row(target_report(few), "Test DSC")


def test_paired_report_counts():
    a, b = _columns(seed=3), _columns(seed=3)
    b["ave_Test"] = b["ave_Test"] + 0.05  # b's AVE is worse on every sample
    b["dsc_Test"][:40] -= 0.01  # and its DSC on 40 (a is better there, tied elsewhere)
    text = paired_report(a, b, ("new", "old"), resamples=200)
    assert "| -0.050 | -0.050 to -0.050 | 200 / 0 / 0 | 0 / 0 |" in _row(text, "Test AVE [mm]")
    assert "| 40 / 160 / 0 | 0 / 0 |" in _row(text, "Test DSC")


def test_paired_report_failed_solves():
    a, b = _columns(seed=3), _columns(seed=3)
    a["ave_Test"][:50] = np.nan  # failed in a only
    b["ave_Test"][50:55] = np.nan  # and in b only
    ave = _row(paired_report(a, b, resamples=200), "Test AVE [mm]")
    # Both medians and the difference over the 145 samples solved in both.
    assert ave.startswith("| Test AVE [mm] | 145 |")
    assert "| +0.000 | +0.000 to +0.000 | 0 / 145 / 0 | 50 / 5 |" in ave


def test_paired_report_checks_the_samples():
    a = _columns(seed=3)
    for column in ("index", "visible_fraction", "grasp_displacement_mm"):
        other = _columns(seed=3)
        other[column] = other[column][::-1].copy()
        with pytest.raises(ValueError, match=f"same test samples.*{column}"):
            paired_report(a, other)


def _write_csv(path, cols):
    keys = list(cols)
    rows = [",".join(keys)]
    rows += [",".join(f"{cols[k][i]:.6g}" for k in keys) for i in range(len(cols["index"]))]
    path.write_text("\n".join(rows) + "\n")


def test_cli_compare(tmp_path, capsys):
    for name, seed in (("a.csv", 4), ("b.csv", 5)):
        cols = _columns(seed=seed)
        # read_samples needs the All baseline's columns too (for the attached share).
        cols |= {"dsc_All": np.full(200, 0.4), "tpr_All": np.ones(200)}
        _write_csv(tmp_path / name, cols)
    out = tmp_path / "cmp.md"
    a, b = str(tmp_path / "a.csv"), str(tmp_path / "b.csv")
    code = main(["compare", a, b, "--names", "x", "y", "--resamples", "100", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert printed == out.read_text()
    assert "### Against the paper's Table I" in printed and "### x against y" in printed
    assert all(f"| {f.name} |" in printed for f in FIGURES)
    for argv, named in (
        ([str(tmp_path / "missing.csv")], "SAMPLES_CSV"),
        ([a, str(tmp_path / "missing.csv")], "OTHER_CSV"),
        ([a, "--resamples", "0"], "--resamples"),
        ([a, b, "--names", "x|1", "y"], "--names"),
    ):
        assert main(["compare", *argv]) == 2
        assert named in capsys.readouterr().err
