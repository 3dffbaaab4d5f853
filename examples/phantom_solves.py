"""The phantom experiment's reality solves alone: how many lifts converge, per phantom, with a
chosen device and solver settings (no sensing, no BA-Net).

`banet phantoms` lifts every grasp of its grid through 10-60 mm; a lift that fails ends that
grasp's series. This replays those solves, so that solver settings can be compared on the
phantoms' contact-heavy lifts, on CPU or CUDA:

    python examples/phantom_solves.py --phantoms circle                       # direct (CPU)
    python examples/phantom_solves.py --phantoms drop --groups 1              # a quick look
    python examples/phantom_solves.py --phantoms circle --linear-solver cg    # what CUDA uses
    python examples/phantom_solves.py --device cuda --option cg_forcing=False
"""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> None:
    from banet.phantom_experiment import (
        ExperimentConfig,
        experiment_grid,
        make_setup,
        reality_bcs,
        rest_equilibrium,
    )
    from dissect_env.sim import StaticSolver
    from dissect_env.sim.newton import parse_solver_options
    from dissect_env.tissue.phantoms import PHANTOMS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--phantoms", default=",".join(PHANTOMS), help="comma-separated")
    parser.add_argument("--groups", type=int, default=None, help="at most this many per phantom")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--linear-solver", default="auto", help="auto, direct, superlu or cg")
    parser.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="a SolverOptions field"
    )
    args = parser.parse_args(argv)
    try:
        options = {"linear_solver": args.linear_solver, **parse_solver_options(args.option)}
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    names = [p for p in args.phantoms.split(",") if p]
    unknown = sorted(set(names) - set(PHANTOMS))
    if unknown:
        raise SystemExit(f"--phantoms: unknown {unknown}; expected some of {list(PHANTOMS)}")
    cfg = ExperimentConfig()
    print(f"device {args.device}, solver options {options}, lifts {cfg.lifts} m")
    for name in names:
        start = time.perf_counter()
        solves = failed = newton = 0
        groups = [g for g in experiment_grid(cfg) if g.phantom == name][: args.groups]
        for group in groups:
            setup = make_setup(group, cfg)
            solver = StaticSolver(setup.mesh, setup.reality, device=args.device, **options)
            for slot, grasp in enumerate(group.grasps):
                rest_equilibrium(setup, slot, solver)
                prev = None
                for lift in cfg.lifts:  # as in run_group: from the last lift, then from rest
                    res = solver.solve(reality_bcs(setup, slot, lift), prev)
                    if not res.converged and prev is not None:
                        res = solver.solve(reality_bcs(setup, slot, lift))
                    solves += 1
                    newton += res.newton_iterations
                    if not res.converged:
                        failed += 1
                        print(f"  {group.key} grasp {grasp}, {lift * 1e3:.0f} mm: {res.message}")
                        break
                    prev = res
        print(
            f"{name}: {failed} of {solves} lift solves failed, {newton} Newton iterations, "
            f"{time.perf_counter() - start:.0f} s"
        )


if __name__ == "__main__":
    main()
