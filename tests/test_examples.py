"""Every example and benchmark entry point runs headless on small settings."""


def test_tissue_gallery(run, tmp_path):
    png = tmp_path / "gallery.png"
    run("examples/tissue_gallery.py", "--out", str(png), "--seed", "1")
    assert png.stat().st_size > 50_000


def test_bench_tissue_prints_figures(run):
    text = run("-m", "dissect_env.cli", "bench-tissue", "--count", "3")
    assert "tissues per second" in text and "min dihedral angle" in text


def test_demo_writes_picture_and_vtk(run, tmp_path):
    text = run("-m", "dissect_env.cli", "demo", "--out", str(tmp_path), "--lift", "0.03")
    assert "converged=True" in text
    assert (tmp_path / "demo.png").stat().st_size > 20_000
    assert (tmp_path / "demo.vtk").read_text().startswith("# vtk DataFile")


def test_banet_bench_prints_latency(run):
    text = run("-m", "banet.cli", "bench", "--random-weights", "--repeats", "2")
    assert "whole prediction" in text and "voxelization" in text


def test_cli_material_choices_match_the_simulator():
    from dissect_env.cli import MODELS
    from dissect_env.sim.material import MODELS as SIM_MODELS

    assert set(MODELS) == set(SIM_MODELS)


def test_bench_lifts_runs(run):
    text = run("examples/bench_lifts.py", "--seeds", "2", "--models", "neohookean_log")
    assert "2/2 lifts converged" in text


def test_phantom_solves_counts_the_lifts(run):
    text = run("examples/phantom_solves.py", "--phantoms", "drop", "--groups", "1")
    assert "drop: 0 of 18 lift solves failed" in text
