"""Accuracy and speed of the estimated correspondence (`register_surface`) on lifted phantoms.

    python examples/bench_registration.py [--phantoms circle drop] [--lifts 20 40 60]

Each phantom (config 0, flat on the RAB) is lifted at its first grasp point by 20, 40 and
60 mm with the FEM (displacement-driven grasp, 4 mm radius, Neo-Hookean (log), gravity, board
contact), seen by the default workspace D435 (848 x 480) with the tool above the grasp. The
tissue pixels of the depth image, ideal (noise off: no noise, no dropout, but 1 mm quantisation)
or D435-like (noise on), are back-projected and the rest surface is registered to them from the
rest shape (no initial guess). Errors are |estimated - true displacement| over the nodes the
camera sees that the registration matched; "matched" is the fraction of the visible nodes
matched, "false" the matched nodes the camera does not see. Timings: one registration, wall
clock, median of --repeats, on whatever machine runs this (numbers on a shared machine are
noisy).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from dissect_env.sensing import (
    D435_BASELINE,
    NOISELESS,
    DepthNoise,
    Scene,
    board,
    depth_to_point_cloud,
    instrument_mesh,
    simulate_d435,
)
from dissect_env.sensing.registration import RegistrationConfig, register_surface
from dissect_env.sim import Material, Obstacle, StaticSolver, displacement_grasp, select_grasp_nodes
from dissect_env.tissue.phantoms import PHANTOMS, phantom
from robots.camera import default_workspace_camera


def lifts(name: str, heights_mm):
    """Yield (height_mm, mesh, true displacement, grasp point) for one phantom."""
    mesh, attached = phantom(name, 0)
    spec = PHANTOMS[name]
    x, surf = mesh.nodes, mesh.surface_nodes
    gp = np.asarray(spec.configs[0].grasp_points[0])
    near = surf[np.linalg.norm(x[surf, :2] - gp, axis=1) < 4e-3]
    point = x[near[np.argmax(x[near, 2])]]
    grasp = select_grasp_nodes(mesh, point, 0.004)
    solver = StaticSolver(mesh, Material(spec.young, 0.45, model="neohookean_log", density=1070.0))
    prev = None
    for h in heights_mm:
        bcs = displacement_grasp(
            mesh,
            np.flatnonzero(attached),
            grasp,
            (0.0, 0.0, h * 1e-3),
            (0.0, 0.0, -9.81),
            obstacle=Obstacle.board(),
        )
        res = solver.solve(bcs, x0=prev)
        if not res.converged:
            print(f"warning: {name} lift {h} mm did not converge ({res.message})")
        prev = res
        yield h, mesh, res.displacement.astype(np.float64), point + np.array([0.0, 0.0, h * 1e-3])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phantoms", nargs="+", default=sorted(PHANTOMS))
    parser.add_argument("--lifts", nargs="+", type=float, default=[20.0, 40.0, 60.0])
    parser.add_argument("--repeats", type=int, default=3, help="timed registrations per case")
    parser.add_argument("--seed", type=int, default=0, help="depth noise seed")
    args = parser.parse_args(argv)

    camera = default_workspace_camera()
    config = RegistrationConfig(viewpoint=tuple(camera.position))
    rng = np.random.default_rng(args.seed)
    rows = []
    for name in args.phantoms:
        for h, mesh, true, tip in lifts(name, args.lifts):
            deformed = mesh.nodes + true
            scene = Scene(device="cpu")
            scene.set("tissue", mesh, deformed.astype(np.float32))
            scene.set("board", board(top=0.0, thickness=0.004))
            off = np.array([[0.004, 0, 0.002], [-0.004, 0, 0.002], [0, -0.06, 0.12], [0, 0, 0.012]])
            tool = instrument_mesh(tip + off[2], tip + off[3], [tip + off[0], tip + off[1]])
            scene.set("tool", tool)
            vis = scene.visible_nodes(camera, "tissue").visible
            render = scene.render(camera, stereo_baseline=D435_BASELINE)
            for noise_name, noise in (("off", NOISELESS), ("on", DepthNoise())):
                counts = simulate_d435(render, camera, rng, noise)
                cloud = depth_to_point_cloud(camera, counts, mask=render.mask("tissue"))
                times = []
                for _ in range(args.repeats):
                    t = time.perf_counter()
                    reg = register_surface(mesh.nodes, mesh.faces, cloud, config=config)
                    times.append(time.perf_counter() - t)
                good = reg.matched & vis
                err = np.linalg.norm(reg.displacement - true, axis=1)[good] * 1e3
                base = np.linalg.norm(true, axis=1)[vis] * 1e3
                rows.append(
                    (
                        name,
                        f"{h:.0f}",
                        noise_name,
                        mesh.surface_nodes.size,
                        cloud.shape[0],
                        f"{vis.mean() / mesh.surface_mask().mean():.0%}",
                        f"{np.median(base):.1f}",
                        f"{np.median(err):.2f}" if err.size else "-",
                        f"{np.percentile(err, 90):.2f}" if err.size else "-",
                        f"{good.sum() / max(vis.sum(), 1):.0%}",
                        int((reg.matched & ~vis).sum()),
                        reg.iterations,
                        f"{1e3 * statistics.median(times):.0f}",
                    )
                )
                print(" | ".join(str(c) for c in rows[-1]), flush=True)
    head = (
        "phantom",
        "lift mm",
        "noise",
        "surf nodes",
        "cloud pts",
        "visible",
        "true |u| med mm",
        "err med mm",
        "err p90 mm",
        "matched",
        "false",
        "iters",
        "ms",
    )
    print()
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(str(c) for c in r) + " |")


if __name__ == "__main__":
    main()
