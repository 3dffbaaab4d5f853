"""Success rate of the scripted retraction policy (and of random actions) on seeded episodes.

The scripted policy grasps away from the attachments and peels the flap (agents/scripted.py).
Its attachment estimate is the ground truth ("oracle", the check that the task is solvable),
BA-Net's prediction through `BANetObservation` ("banet"; needs trained weights, the shipped ones
by default; it probes where the scene's prior puts the free end, `--probe-at`), or the scene's
prior alone ("prior": the camera faces the free end; the baseline that shows what BA-Net adds).

    python examples/eval_scripted.py --episodes 100                     # oracle + random
    python examples/eval_scripted.py --episodes 50 --seed 100 --source all --fusion last
    python examples/eval_scripted.py --episodes 50 --source banet --weights best.pt
    python examples/eval_scripted.py --episodes 20 --phantom            # the RAB phantoms
"""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Scripted retraction success rate.")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument(
        "--source",
        choices=("oracle", "banet", "prior", "both", "all"),
        default="oracle",
        help="both: banet + oracle; all: banet + prior + oracle",
    )
    parser.add_argument(
        "--probe-at",
        choices=("camera", "prediction"),
        default="camera",
        help="where the BA-Net policy probes (ScriptedConfig.probe_at)",
    )
    parser.add_argument("--weights", default=None, help="BA-Net checkpoint (default: shipped)")
    parser.add_argument("--fusion", default="intersection", help="BA-Net fusion over a run")
    parser.add_argument("--phantom", action="store_true", help="TissueRetractionPhantom-v0")
    parser.add_argument("--no-random", action="store_true", help="skip the random baseline")
    parser.add_argument("--progress", action="store_true", help="progress bar")
    args = parser.parse_args(argv)
    import torch

    from agents.rollout import evaluate
    from agents.scripted import RandomPolicy, ScriptedConfig, ScriptedRetraction
    from dissect_env.envs import TissueRetractionEnv

    torch.set_num_threads(1)
    tissue = "phantom" if args.phantom else "random"
    seeds = range(args.seed, args.seed + args.episodes)
    runs = []
    if args.source in ("oracle", "both", "all"):
        runs.append(("oracle", TissueRetractionEnv(tissue=tissue), "oracle"))
    if args.source in ("prior", "all"):
        runs.append(("prior", TissueRetractionEnv(tissue=tissue), "prior"))
    if args.source in ("banet", "both", "all"):
        from dissect_env.wrappers import BANetObservation

        env = BANetObservation(
            TissueRetractionEnv(tissue=tissue), weights=args.weights, fusion=args.fusion
        )
        runs.append(("banet", env, "banet"))
    print(f"TissueRetraction ({tissue} tissues), seeds {seeds.start}-{seeds.stop - 1}")
    for name, env, source in runs:
        start = time.perf_counter()
        config = ScriptedConfig(source=source, probe_at=args.probe_at)
        summary = evaluate(env, ScriptedRetraction(config), seeds, args.progress)
        steps = sum(e.steps for e in summary.episodes)
        print(
            summary.line(f"scripted/{name}")
            + f"  ({time.perf_counter() - start:.0f} s, {steps} steps)"
        )
        fails = [e.seed for e in summary.episodes if not e.success]
        print(f"  failed seeds: {fails}")
    if not args.no_random:
        env = runs[0][1]
        summary = evaluate(env, RandomPolicy(env.action_space, seed=args.seed), seeds)
        print(summary.line("random"))


if __name__ == "__main__":
    main()
