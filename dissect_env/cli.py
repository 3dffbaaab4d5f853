"""`dissect`: command-line entry point for the simulation side (benchmarks and the demo)."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

MODELS = ("stvk", "neohookean", "neohookean_log", "linear")  # dissect_env.sim.material.MODELS


def _bench_tissue(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dissect_env.tissue import generate_tissue, mesh_quality

    times, tets, dihedral, ratio, edge = [], [], [], [], []
    for seed in tqdm(range(args.seed, args.seed + args.count), desc="tissues", unit="tissue"):
        start = time.perf_counter()
        mesh = generate_tissue(rng=seed)
        times.append(time.perf_counter() - start)
        q = mesh_quality(mesh)
        tets.append(q.num_tets)
        dihedral.append(q.min_dihedral_deg)
        ratio.append(q.min_radius_ratio)
        edge.append(q.mean_edge)
    t = np.asarray(times)
    print(
        f"random tissues: {args.count} (seeds {args.seed}..{args.seed + args.count - 1}), "
        f"generated and meshed on one core"
    )
    print(
        f"  tissues per second     {1.0 / t.mean():.1f}  (mean {t.mean() * 1e3:.0f} ms, "
        f"median {np.median(t) * 1e3:.0f} ms, max {t.max() * 1e3:.0f} ms per tissue)"
    )
    print(
        f"  tets                   median {np.median(tets):.0f}, min {min(tets)}, max {max(tets)}"
    )
    print(
        f"  min dihedral angle     {min(dihedral):.1f} deg (median over tissues "
        f"{np.median(dihedral):.1f} deg)"
    )
    print(f"  min radius ratio       {min(ratio):.3f}")
    print(
        f"  mean edge length       {np.mean(edge) * 1e3:.2f} mm (range "
        f"{min(edge) * 1e3:.2f}-{max(edge) * 1e3:.2f} mm; grid voxel 4.69 mm)"
    )
    return 0


def _demo(args: argparse.Namespace) -> int:
    """Random tissue, attachments (Eq. 1), a 40 mm grasp-and-lift solved by the FEM, pictures."""
    from pathlib import Path

    from dissect_env.sim import Material, StaticSolver, displacement_grasp, select_grasp_nodes
    from dissect_env.tissue import generate_tissue, mesh_quality, sample_region
    from dissect_env.viz import draw_surface, figure, save_figure

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    mesh = generate_tissue(rng=rng)
    q = mesh_quality(mesh)
    attached = sample_region(mesh, 0.3, rng)
    # Grasp the surface point farthest from the attachments, on the top, and lift it.
    x = mesh.nodes.astype(np.float64)
    top = mesh.surface_nodes[mesh.vertex_normals()[mesh.surface_nodes, 2] > 0.5]
    far = top[np.argmax(np.linalg.norm(x[top][:, None] - x[attached][None], axis=2).min(1))]
    grasped = select_grasp_nodes(mesh, x[far], 0.007)
    material = Material(young=10e3, poisson=0.45, model=args.model)
    solver = StaticSolver(mesh, material)
    start = time.perf_counter()
    res = solver.solve(
        displacement_grasp(mesh, np.flatnonzero(attached), grasped, [0.0, 0.0, args.lift])
    )
    seconds = time.perf_counter() - start
    print(
        f"tissue: {mesh.num_nodes} nodes, {mesh.num_tets} tets, mean edge "
        f"{q.mean_edge * 1e3:.2f} mm, min dihedral {q.min_dihedral_deg:.1f} deg"
    )
    print(
        f"attached: {attached.sum()} of {mesh.surface_nodes.size} surface nodes; grasped "
        f"{grasped.size} nodes, lifted {args.lift * 1e3:.0f} mm"
    )
    print(
        f"solve ({args.model}): converged={res.converged} in {seconds * 1e3:.0f} ms, "
        f"{res.newton_iterations} Newton iterations, residual {res.residual:.1e}; "
        f"max displacement {np.linalg.norm(res.displacement, axis=1).max() * 1e3:.1f} mm"
    )
    fig, axes = figure(1, 2, size=4.5)
    draw_surface(axes[0], mesh, highlight=attached, wireframe=True)
    axes[0].view_init(elev=-45, azim=-60)  # from below: attachments face the anatomy
    axes[0].set_title("rest seen from below, attachments in red", fontsize=9)
    draw_surface(axes[1], mesh, mesh.nodes + res.displacement, highlight=attached, wireframe=True)
    axes[1].set_title(f"{args.lift * 1e3:.0f} mm lift ({args.model})", fontsize=9)
    fig.tight_layout()
    save_figure(fig, out / "demo.png", dpi=110)
    mesh.export_vtk(
        out / "demo.vtk",
        {"displacement": res.displacement, "attached": attached.astype(np.float32)},
    )
    print(f"wrote {out / 'demo.png'} and {out / 'demo.vtk'} (ParaView)")
    return 0 if res.converged else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dissect", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("bench-tissue", help="time the random tissue generator and mesher")
    p.add_argument("--count", type=int, default=100, help="number of tissues (default 100)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.set_defaults(func=_bench_tissue)
    p = sub.add_parser("demo", help="random tissue, attachments, FEM grasp-and-lift, PNG + VTK")
    p.add_argument("--out", default="out", help="output directory (default out/)")
    p.add_argument("--seed", type=int, default=0, help="tissue seed (default 0)")
    p.add_argument("--lift", type=float, default=0.04, help="lift in metres (default 0.04)")
    p.add_argument(
        "--model",
        default="neohookean_log",
        choices=MODELS,
        help="material law (default neohookean_log)",
    )
    p.set_defaults(func=_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "count", 1) < 1:
        print("dissect: --count must be at least 1", file=sys.stderr)
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
