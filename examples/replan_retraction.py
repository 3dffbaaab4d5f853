"""Replanning test bench on TissueRetraction-v0 with BA-Net, Zero, All, prior and oracle twins.

For each boundary-condition source the bench plans on a digital twin, executes on the env and
replans when the twin drifts from the real tissue (agents/testbench.py); "none" executes the
first BA-Net-based plan with no twin. BA-Net twins start from the scene's prior (the far end
from the camera, `agents.prior`; `--first-estimate prediction`: from the undeformed flap's
prediction) and re-estimate two steps into the first grasp; the "prior" row keeps that prior
throughout, which shows what BA-Net's estimates add. Prints success rate, damage rate, mean
steps and the twin-vs-real AVE (mm, visible nodes, while grasping), and writes a PNG of one
episode with the twin and the real tissue side by side.

    python examples/replan_retraction.py --episodes 3 --seed 0
    python examples/replan_retraction.py --episodes 20 --weights best.pt --device cuda
    python examples/replan_retraction.py --episodes 20 --workers 2   # episodes in 2 processes

BA-Net is the shipped model unless --weights names another; --random-weights puts an untrained
network in its place, which shows the plumbing, not BA-Net's merit.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROWS = ("banet", "banet_weighted", "zero", "all", "prior", "oracle", "none")


def _predictor(args):
    from banet.predict import AttachmentPredictor

    if args.random_weights:
        from banet.model import UNetConfig, random_weights_file

        with random_weights_file(args.seed, UNetConfig(widths=(4, 8, 8, 8, 8))) as path:
            return AttachmentPredictor.from_pretrained(path, device=args.device, region="tissue")
    # The test bench reads the per-node probabilities alone: decode only the tissue's cells.
    return AttachmentPredictor.from_pretrained(args.weights, device=args.device, region="tissue")


_WORKER: dict = {}


def _needs_net(row: str) -> bool:
    """Whether a row plans from BA-Net's predictions (its twins, and the no-twin baseline)."""
    return row.startswith("banet") or row == "none"


def _init_worker(args) -> None:
    """Per process: one env, and the predictor if a row needs it."""
    import torch

    from dissect_env.envs import TissueRetractionEnv

    torch.set_num_threads(1)
    rows = [r for r in args.rows.split(",") if r]
    _WORKER["env"] = TissueRetractionEnv(device=args.device)
    _WORKER["first_estimate"] = args.first_estimate
    _WORKER["predictor"] = _predictor(args) if any(map(_needs_net, rows)) else None


def _run(task):
    """(row, episode, seconds, record or None, mesh or None) of one seeded episode of one
    row; the record and mesh only for the figure's episode."""
    from agents.testbench import BenchConfig, ReplanningTestBench
    from agents.twin import TwinConfig

    row, seed, want_record = task
    env, predictor = _WORKER["env"], _WORKER["predictor"]
    cfg = None if row == "none" else TwinConfig(source=row)
    bench = ReplanningTestBench(
        cfg,
        BenchConfig(first_estimate=_WORKER["first_estimate"]),
        predictor=predictor if _needs_net(row) else None,
    )
    record = [] if want_record else None
    start = time.perf_counter()
    episode = bench.run_episode(env, seed, record=record)
    seconds = time.perf_counter() - start
    return row, episode, seconds, record or None, env.mesh if record else None


def _figure(record, mesh, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dissect_env.viz import save_figure

    real, twin, visible = record
    fig = plt.figure(figsize=(10, 4.5))
    x = mesh.nodes.astype(np.float64)
    both = 1e3 * np.concatenate([x + real, x + twin])
    lo, hi = both.min(axis=0), both.max(axis=0)
    for k, (name, u) in enumerate((("real (env)", real), ("twin", twin))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        p = 1e3 * (x + u)
        ax.plot_trisurf(
            p[:, 0], p[:, 1], p[:, 2], triangles=mesh.faces, color="tab:pink", alpha=0.6, lw=0.1
        )
        if k == 1:
            err = 1e3 * np.linalg.norm(twin[visible] - real[visible], axis=1)
            pts = ax.scatter(*p[visible].T, c=err, s=4, cmap="viridis")
            fig.colorbar(pts, ax=ax, shrink=0.6, label="twin - real (mm), visible nodes")
        ax.set_title(name)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(hi - lo + 1e-3)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.view_init(elev=30, azim=-60)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Replanning test bench on digital twins.")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--weights", default=None, help="BA-Net checkpoint (default: shipped)")
    parser.add_argument("--random-weights", action="store_true", help="untrained BA-Net")
    parser.add_argument("--rows", default=",".join(ROWS), help=f"comma list of {ROWS}")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (FEM, ray casts, BA-Net)")
    parser.add_argument("--out", default="replan_retraction.png", help="PNG of one episode")
    parser.add_argument("--figure-row", default="banet", help="row whose first episode is drawn")
    parser.add_argument("--workers", type=int, default=1, help="processes running episodes")
    parser.add_argument(
        "--first-estimate",
        choices=("camera", "prediction"),
        default="camera",
        help="BA-Net twins' first boundary conditions (BenchConfig.first_estimate)",
    )
    args = parser.parse_args(argv)
    rows = list(dict.fromkeys(r for r in args.rows.split(",") if r))
    bad = [r for r in rows if r not in ROWS]
    if bad or args.episodes < 1:
        raise SystemExit(f"--rows: expected names from {ROWS}; --episodes >= 1 (got {bad})")
    if args.workers < 1:
        raise SystemExit(f"--workers: expected an int >= 1, got {args.workers}")
    seeds = range(args.seed, args.seed + args.episodes)
    figure_row = args.figure_row if args.figure_row in rows else rows[0]
    tasks = [(r, s, r == figure_row and s == seeds.start) for r in rows for s in seeds]
    print(
        f"TissueRetraction-v0, seeds {seeds.start}-{seeds.stop - 1}, device {args.device}, "
        f"{args.workers} worker(s)"
    )
    start = time.perf_counter()
    if args.workers == 1:
        _init_worker(args)
        _report(args, rows, seeds, map(_run, tasks))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if any(map(_needs_net, rows)):
            _predictor(args)  # a bad --weights fails here once, not in every worker

        # A worker whose set-up raises breaks the executor (BrokenProcessPool, the worker's
        # traceback on stderr) rather than being respawned forever.
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(args.workers, ctx, _init_worker, (args,)) as pool:
            _report(args, rows, seeds, pool.map(_run, tasks))
    print(f"figure: {args.out} ({time.perf_counter() - start:.0f} s in all)")


def _report(args, rows, seeds, results) -> None:
    """Print each row's line once its episodes are in, and draw the figure episode."""
    by_row: dict[str, list] = {r: [] for r in rows}
    print(
        f"{'twin':16s} {'success':>8s} {'damage':>8s} {'steps':>7s} {'AVE mm':>8s} "
        f"{'replans':>8s} {'s/ep':>6s}"
    )
    for row, episode, seconds, record, mesh in results:
        by_row[row].append((episode, seconds))
        if record:
            grasped = [r for r in record if np.abs(r[0]).max() > 0] or record
            _figure(grasped[-1], mesh, Path(args.out), f"{row} twin, seed {seeds.start}")
        if len(by_row[row]) == len(seeds):
            episodes = [e for e, _ in by_row[row]]
            aves = [a for e in episodes for a in e.ave_mm]
            ave = f"{np.mean(aves):8.2f}" if aves else f"{'-':>8s}"
            print(
                f"{row:16s} {np.mean([e.success for e in episodes]):8.2f} "
                f"{np.mean([e.damaged for e in episodes]):8.2f} "
                f"{np.mean([e.steps for e in episodes]):7.1f} {ave} "
                f"{np.mean([e.replans for e in episodes]):8.1f} "
                f"{np.mean([t for _, t in by_row[row]]):6.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
