"""`banet phantoms`: the simulated phantom experiment (paper IV-B, Table II) on its quick subset."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from banet.cli import main
from banet.phantom_experiment import (
    PHANTOM_NAMES,
    ExperimentConfig,
    Group,
    Sensor,
    enumerate_cases,
    experiment_grid,
    make_setup,
    oracle_correspondence,
    quick_config,
    reality_bcs,
)
from banet.phantom_report import ROWS, csv_text, rest_summary, table_rows
from dissect_env.sim import StaticSolver
from dissect_env.tissue.phantoms import PHANTOMS

TOL = 1e-4  # Obstacle.tolerance: 0.1 mm


def test_full_grid_enumerates_the_papers_experiment():
    cfg = ExperimentConfig()
    assert cfg.phantoms == PHANTOM_NAMES and len(cfg.phantoms) == 4
    assert cfg.lifts == (0.01, 0.02, 0.03, 0.04, 0.05, 0.06)  # 10 mm steps up to 6 cm
    groups = experiment_grid(cfg)
    assert len(groups) == 4 * 3 * 2  # phantoms x attachment configurations x starts
    assert {g.start for g in groups} == {"flat", "predeformed"}
    for g in groups:
        assert len(g.grasps) in (3, 4)
        assert len(g.grasps) == len(PHANTOMS[g.phantom].configs[g.config].grasp_points)
    cases = enumerate_cases(cfg)
    grasps = sum(len(c.grasp_points) for s in PHANTOMS.values() for c in s.configs)
    assert grasps == 37
    assert len(cases) == grasps * 2 * 6 == 444
    assert len(set(cases)) == len(cases)
    quick = enumerate_cases(quick_config())
    assert len(quick) == 8 and {c[4] for c in quick} == {0.02, 0.04}
    assert {c[2] for c in quick} == {"flat", "predeformed"}


@pytest.fixture(scope="module")
def predeformed():
    cfg = quick_config()
    return cfg, make_setup(Group("circle", 0, "predeformed", (0, 1)), cfg)


def test_no_node_below_board_or_capsule_after_contact_solve(predeformed):
    _cfg, setup = predeformed
    solver = StaticSolver(setup.mesh, setup.reality)
    bcs = reality_bcs(setup, 0, 0.02)
    res = solver.solve(bcs)
    assert res.converged, res.message
    x = setup.mesh.nodes + res.displacement
    assert setup.obstacle.gap(x).min() >= -TOL
    assert np.abs(res.contact_force).sum() > 0  # the phantom does press on its support
    # Without the obstacle the same lift sinks nodes well below it: the test can fail.
    free = solver.solve(dataclasses.replace(bcs, obstacle=None))
    assert free.converged
    assert setup.obstacle.gap(setup.mesh.nodes + free.displacement).min() < -1e-3


def test_oracle_correspondence_is_the_true_displacement_on_visible_nodes(predeformed):
    cfg, setup = predeformed
    res = StaticSolver(setup.mesh, setup.reality).solve(reality_bcs(setup, 0, 0.02))
    u = np.asarray(res.displacement)
    obs = Sensor(setup, cfg.replace(noise=False)).observe(u, 0, np.random.default_rng(0))
    corr = oracle_correspondence(setup.mesh, u, obs)
    vis = corr.visible
    assert 0.2 < vis[setup.mesh.surface_nodes].mean() < 0.9
    np.testing.assert_array_equal(corr.displacement[vis], u[vis])
    assert not corr.displacement[~vis].any()
    # Noise-free, each cloud point is its ray's hit on the deformed surface (board frame).
    idx, w = corr.point_weights
    hit = np.einsum("pk,pkc->pc", w, (setup.mesh.nodes + u).astype(np.float64)[idx])
    assert np.abs(hit - obs.cloud).max() < 2e-3  # depth is quantised to 1 mm


def test_psm_shaft_occludes_some_visible_nodes(predeformed):
    cfg, setup = predeformed
    sensor = Sensor(setup, cfg.replace(noise=False))
    u = np.zeros_like(setup.mesh.nodes)
    with_tool = sensor.observe(u, 0, np.random.default_rng(0))
    without = sensor.observe(u, 0, np.random.default_rng(0), tool=False)
    assert with_tool.ik_ok
    np.testing.assert_array_equal(with_tool.visible_without_tool, without.visible)
    hidden = without.visible & ~with_tool.visible
    assert hidden.sum() >= 3
    assert not (with_tool.visible & ~without.visible).any()  # the tool only hides
    assert with_tool.cloud.shape[0] < without.cloud.shape[0]


def test_cli_quick_writes_table_csv_and_png(tmp_path, capsys):
    out = tmp_path / "phq"
    rc = main(["phantoms", "--quick", "--random-weights", "--mode", "oracle", "--out", str(out),
               "--no-progress", "--figure-cases", "2"])  # fmt: skip
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    text = (out / "table2.md").read_text()
    assert "RANDOM (UNTRAINED) WEIGHTS" in text and "meaningless" in text
    assert "#### Correspondence: oracle" in text and "estimated" not in text.split("####")[-1]
    for row in (*ROWS, "Grasp"):
        assert f"| {row} |" in text
    assert "68.7 (33.3-93.3)" in text  # the paper's circle TPR beside ours
    assert "| Circle | n/a" not in text and "| Clover | n/a" in text  # only the circle ran
    csv = (out / "cases.csv").read_text().splitlines()
    header = csv[0].split(",")
    rows = [dict(zip(header, line.split(","), strict=True)) for line in csv[1:]]
    assert len(rows) == len(enumerate_cases(quick_config()))
    assert {r["mode"] for r in rows} == {"oracle"}
    assert {r["lift_mm"] for r in rows} == {"20", "40"}
    assert all(r["status"] for r in rows)
    ok = [r for r in rows if r["status"] == "ok"]
    assert ok and all(float(r["penetration_mm"]) <= 0.1 for r in ok)
    for png in ("fig5.png", "fig6.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "quick subset of 8 acquisitions" in captured.out


def test_estimated_mode_reports_a_correspondence_error(predeformed):
    pytest.importorskip("dissect_env.sensing.registration")
    from banet.phantom_experiment import estimated_correspondence

    cfg, setup = predeformed
    res = StaticSolver(setup.mesh, setup.reality).solve(reality_bcs(setup, 0, 0.02))
    u = np.asarray(res.displacement)
    sensor = Sensor(setup, cfg)
    obs = sensor.observe(u, 0, np.random.default_rng(1))
    corr = estimated_correspondence(setup.mesh, obs, sensor.camera.position)
    m = corr.visible
    assert m.sum() > 50
    err = np.linalg.norm(corr.displacement[m] - u[m], axis=1).mean()
    assert err < 0.01  # under 10 mm on a 20 mm lift: the registration follows the lift
    assert not corr.displacement[~m].any()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--quick", "--random-weights", "--workers", "0"], "--workers must be >= 1"),
        (["--quick", "--random-weights", "--seed", "-1"], "--seed must be >= 0"),
        (["--quick", "--weights", "/nonexistent/w.pt"], "no weights file"),
    ],
)
def test_bad_arguments_give_clear_errors(argv, message, capsys):
    assert main(["phantoms", *argv]) == 2
    assert message in capsys.readouterr().err


def test_argparse_rejects_bad_choices_and_conflicts(capsys):
    for argv in (["--mode", "magic"], ["--weights", "w.pt", "--random-weights"]):
        with pytest.raises(SystemExit):
            main(["phantoms", *argv])
    assert "not allowed with" in capsys.readouterr().err


def test_missing_shipped_weights_is_a_clear_error(capsys, monkeypatch, tmp_path):
    import banet.predict

    monkeypatch.setattr(banet.predict, "shipped_weights_path", lambda: tmp_path / "none.pt")
    assert main(["phantoms", "--quick"]) == 2
    err = capsys.readouterr().err
    assert "no shipped BA-Net weights" in err and "--random-weights" in err


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="phantoms"):
        ExperimentConfig(phantoms=("square",))
    with pytest.raises(ValueError, match="max_lift"):
        ExperimentConfig(max_lift=0.001)
    with pytest.raises(ValueError, match="twin_model"):
        ExperimentConfig(twin_model="rubber")
    with pytest.raises(ValueError, match="starts"):
        ExperimentConfig(starts=("upside-down",))
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="threshold"):
            ExperimentConfig(threshold=bad)


class _BottomPredictor:
    """A stand-in BA-Net that predicts the underside attached (board contact included) except
    near the grasp point, as the paper saw BA-Net do on the RAB."""

    def __init__(self):
        from banet.grid import GridSpec

        self.grid = GridSpec()

    def predict(self, mesh, visible, displacement):
        from banet.predict import Prediction
        from banet.voxelize import label_grid

        grasp = np.asarray(PHANTOMS["circle"].configs[0].grasp_points[0])
        far = np.linalg.norm(mesh.nodes[:, :2] - grasp, axis=1) > 0.03
        bottom = mesh.bottom_nodes() & far
        return Prediction(
            bottom.astype(np.float32), label_grid(mesh, bottom, self.grid).astype(np.float32), 0.0
        )


def test_board_contact_predicted_attached_shows_in_the_metrics():
    from banet.phantom_experiment import run_group

    cfg = quick_config().replace(max_lift=0.02, report_lifts=(0.02,))
    result = run_group(Group("circle", 0, "flat", (0,)), cfg, _BottomPredictor(), ("oracle",))
    (rec,) = result.records
    assert rec["status"] == "ok", rec
    assert rec["contact_nodes"] > 0
    assert rec["contact_as_attached"] > 0.5  # most pressed bottom nodes are predicted fixed
    assert rec["tpr"] == 1.0 and 0.0 < rec["dsc"] < 1.0  # over-predicted: TPR 1, DSC below
    assert np.isfinite(rec["ave_mm"]) and np.isfinite(rec["ave_same_mm"])


def _tiny():
    # 2 groups (flat, pre-deformed) x 2 grasps x one 20 mm lift, intersection there too.
    return quick_config().replace(max_lift=0.02, report_lifts=(0.02,), intersection_lift=0.02)


def test_interrupted_run_resumes_to_the_same_table(tmp_path, monkeypatch):
    import banet.phantom_experiment as pe

    temp = tmp_path / "temp"  # where the random network's file goes, and from where it must go
    temp.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(temp))
    cfg = _tiny()
    kw = {"random_weights": True, "mode": "oracle", "progress": False}
    whole = pe.run_experiment(cfg, out=tmp_path / "a", **kw)
    calls = []
    real = pe.run_group

    def dies_after_one(group, *args, **kwargs):
        if calls:
            raise KeyboardInterrupt  # the run is stopped during the second group
        calls.append(group.key)
        return real(group, *args, **kwargs)

    monkeypatch.setattr(pe, "run_group", dies_after_one)
    with pytest.raises(KeyboardInterrupt):
        pe.run_experiment(cfg, out=tmp_path / "b", **kw)
    assert [p.name for p in (tmp_path / "b" / "groups").iterdir()] == ["circle-c0-flat-oracle.npz"]
    monkeypatch.setattr(
        pe, "run_group", lambda g, *a, **k: (calls.append(g.key), real(g, *a, **k))[1]
    )
    logs = []
    resumed = pe.run_experiment(cfg, out=tmp_path / "b", log=logs.append, **kw)
    assert calls == ["circle-c0-flat", "circle-c0-predeformed"]  # only the missing group
    assert resumed.reused == 1 and any("reusing 1 of 2" in t for t in logs)
    assert csv_text(resumed) == csv_text(whole)
    assert table_rows(resumed, "oracle") == table_rows(whole, "oracle")
    assert rest_summary(resumed) == rest_summary(whole)
    # A changed setting invalidates the cache (and says which); unchanged ones are reused.
    calls.clear()
    logs.clear()
    pe.run_experiment(cfg.replace(seed=1), out=tmp_path / "b", log=logs.append, **kw)
    assert calls == ["circle-c0-flat", "circle-c0-predeformed"]
    assert sum("different fingerprint (config.seed, weights)" in t for t in logs) == 2
    calls.clear()
    again = pe.run_experiment(cfg.replace(seed=1), out=tmp_path / "b", **kw)
    assert calls == [] and again.reused == 2
    pe.run_experiment(cfg.replace(seed=1), out=tmp_path / "b", fresh=True, **kw)
    assert calls == ["circle-c0-flat", "circle-c0-predeformed"]
    assert list(temp.iterdir()) == []  # no random network left behind, the interrupted run's too


def test_fingerprint_covers_what_a_group_depends_on():
    from banet.phantom_experiment import group_fingerprint

    cfg, g = _tiny(), Group("circle", 0, "flat", (0, 1))
    fp = group_fingerprint(cfg, g, "oracle", "random-weights:seed=0")
    assert fp == group_fingerprint(cfg.replace(phantoms=PHANTOM_NAMES), g, "oracle", fp["weights"])
    for other in (
        group_fingerprint(cfg.replace(edge_length=0.005), g, "oracle", fp["weights"]),
        group_fingerprint(cfg.replace(twin_model="stvk"), g, "oracle", fp["weights"]),
        group_fingerprint(cfg, g, "estimated", fp["weights"]),
        group_fingerprint(cfg, Group("circle", 0, "flat", (0,)), "oracle", fp["weights"]),
        group_fingerprint(cfg, g, "oracle", "sha256:00"),
    ):
        assert other != fp


@pytest.mark.parametrize("start", ["flat", "predeformed"])
def test_rest_equilibrium_converges_and_is_the_ave_reference(start):
    # Before the contact gaps were measured from rest, every pre-deformed rest solve (and
    # some flat ones: rectangle c1) failed and the AVE used the undeformed mesh.
    from banet.phantom_experiment import rest_equilibrium

    name, c = ("circle", 0) if start == "predeformed" else ("rectangle", 1)
    cfg = quick_config()
    setup = make_setup(Group(name, c, start, (0, 1)), cfg)
    for slot in (0, 1):
        rest = rest_equilibrium(setup, slot)
        assert rest.converged, rest.info["rest_message"]
        assert 0 < rest.info["rest_max_mm"] < 0.1  # gravity presses it on by microns
        assert not rest.displacement[setup.grasped[slot]].any()  # the grasp holds its nodes
        assert setup.obstacle.gap(setup.mesh.nodes + rest.displacement).min() >= -TOL
