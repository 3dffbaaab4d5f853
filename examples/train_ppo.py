"""Train PPO on TissueRetraction-v0 with BA-Net observations; compare with scripted and random.

The env is wrapped by `BANetObservation` (BA-Net's predicted attachments in the observation),
SB3's PPO with `MultiInputPolicy` learns on a few copies of it (observations normalised by
`VecNormalize`), the policy and the normalisation statistics are saved, a learning curve is
drawn from the monitor files (PPO's losses go to `progress.csv`), and an evaluation on seeded
episodes prints the success rate of the trained policy, of the scripted retraction policy
(from the same BA-Net estimate, and from the ground truth as an oracle) and of random actions.

    python examples/train_ppo.py --timesteps 200000 --out runs/ppo       # needs shipped weights
    python examples/train_ppo.py --small --untrained --out /tmp/ppo       # CI smoke run

`--untrained` writes a freshly initialised BA-Net checkpoint and uses it (for runs where the
trained weights are not available; the estimate is then noise). `--small` trains for a few
hundred steps with predictions every 10 steps and evaluates 2 episodes per policy.
`--eval-only` skips training and evaluates the policy saved in `--out`.

PPO is evaluated with the `--predict-every` it was trained with; the scripted policy with a
prediction every step, which its probe and recheck need (they read the view they just made).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def make_predictor(args, out: Path):
    from banet.predict import AttachmentPredictor

    if args.untrained:
        from banet.model import UNet, UNetConfig, save_weights

        path = out / "banet_untrained.pt"
        save_weights(UNet(UNetConfig(widths=(4, 8), convs=(1, 1))), path)
        return AttachmentPredictor.from_pretrained(path, device=args.device)
    try:
        return AttachmentPredictor.from_pretrained(args.weights, device=args.device)
    except FileNotFoundError as exc:
        raise SystemExit(f"{exc}\n(pass --weights PATH, or --untrained for a smoke run)") from exc


def make_env(predictor, predict_every: int, max_steps: int, monitor: str | None = None):
    from stable_baselines3.common.monitor import Monitor

    from dissect_env.envs import TissueRetractionEnv
    from dissect_env.wrappers import BANetObservation

    env = BANetObservation(
        TissueRetractionEnv(max_episode_steps=max_steps),
        predictor=predictor,
        predict_every=predict_every,
    )
    return Monitor(env, filename=monitor, info_keywords=("success",)) if monitor else env


def read_monitors(out: Path) -> np.ndarray:
    """(E, 3) episode (return, length, wall time) from SB3 monitor CSVs, in time order."""
    rows = []
    for path in sorted(out.glob("*.monitor.csv")):
        lines = path.read_text().splitlines()[2:]  # a JSON comment line, then the header
        rows += [[float(v) for v in line.split(",")[:3]] for line in lines if line]
    data = np.array(rows, dtype=np.float64).reshape(-1, 3)
    return data[np.argsort(data[:, 2], kind="stable")]


def learning_curve(out: Path, png: Path) -> int:
    """Plot episode return against timesteps from the monitor files; returns the episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dissect_env.viz import save_figure

    data = read_monitors(out)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if len(data):
        steps = np.cumsum(data[:, 1])
        ret = data[:, 0]
        ax.plot(steps, ret, ".", ms=3, alpha=0.4, label="episode return")
        window = max(1, min(20, len(ret) // 5))
        smooth = np.convolve(ret, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1 :], smooth, "-", label=f"mean of {window}")
        ax.legend(fontsize=8)
    ax.set_xlabel("timesteps")
    ax.set_ylabel("return")
    ax.set_title("PPO on TissueRetraction-v0 + BA-Net observations", fontsize=9)
    fig.tight_layout()
    save_figure(fig, png)
    return len(data)


class NormalizedPolicy:
    """A trained SB3 model that sees observations through saved VecNormalize statistics."""

    def __init__(self, model, vecnorm):
        self.model, self.vecnorm = model, vecnorm

    def reset(self, obs, info):
        return None

    def act(self, obs, info=None):
        normed = self.vecnorm.normalize_obs({k: v[None] for k, v in obs.items()})
        action, _ = self.model.predict(normed, deterministic=True)
        return action[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="PPO on TissueRetraction-v0 with BA-Net.")
    parser.add_argument("--out", default="runs/ppo", help="output directory")
    parser.add_argument("--timesteps", type=int, default=100_000)
    parser.add_argument("--num-envs", type=int, default=4, help="env copies (DummyVecEnv)")
    parser.add_argument("--weights", default=None, help="BA-Net checkpoint (default: shipped)")
    parser.add_argument("--untrained", action="store_true", help="use an untrained BA-Net")
    parser.add_argument("--predict-every", type=int, default=1, help="BA-Net every N steps")
    parser.add_argument("--max-steps", type=int, default=100, help="episode length")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--device", default="cpu", help="device of the network")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--small", action="store_true", help="tiny settings for CI")
    parser.add_argument(
        "--eval-only", action="store_true", help="evaluate the policy saved in --out"
    )
    args = parser.parse_args(argv)
    if args.small:
        args.timesteps, args.num_envs, args.eval_episodes = 256, 2, 2
        args.predict_every, args.max_steps = 10, 40
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from agents.rollout import evaluate
    from agents.scripted import RandomPolicy, ScriptedConfig, ScriptedRetraction

    torch.set_num_threads(1)
    predictor = make_predictor(args, out)
    fns = [
        (lambda i=i: make_env(predictor, args.predict_every, args.max_steps, str(out / f"m{i}")))
        for i in range(args.num_envs)
    ]
    if args.eval_only:
        for name in ("ppo_policy.zip", "vecnormalize.pkl"):
            if not (out / name).is_file():
                raise SystemExit(f"--eval-only: no {name} in {out} (train first)")
        model = PPO.load(out / "ppo_policy.zip", device="cpu")
        # (no monitor: that would overwrite the training run's monitor files)
        plain = DummyVecEnv([lambda: make_env(predictor, args.predict_every, args.max_steps)])
        venv = VecNormalize.load(str(out / "vecnormalize.pkl"), plain)
    else:
        venv = VecNormalize(DummyVecEnv(fns), norm_obs=True, norm_reward=False)
        venv.seed(args.seed)
        n_steps = 64 if args.small else 256
        model = PPO(
            "MultiInputPolicy",
            venv,
            n_steps=n_steps,
            batch_size=64,
            n_epochs=4 if args.small else 10,
            learning_rate=3e-4,
            gamma=0.98,
            seed=args.seed,
            verbose=0,
            device="cpu",
        )
        # SB3's default logger would make an empty SB3-<date> folder in the system's temp dir;
        # this one writes the losses beside the policy.
        from stable_baselines3.common.logger import configure

        model.set_logger(configure(str(out), ["csv"]))
        start = time.perf_counter()
        model.learn(total_timesteps=args.timesteps)
        train_seconds = time.perf_counter() - start
        model.save(out / "ppo_policy.zip")
        venv.save(str(out / "vecnormalize.pkl"))
        episodes = learning_curve(out, out / "learning_curve.png")
        print(
            f"trained {args.timesteps} timesteps in {train_seconds:.0f} s ({episodes} episodes); "
            f"saved {out / 'ppo_policy.zip'}, {out / 'learning_curve.png'}"
        )

    venv.training = False
    env = make_env(predictor, args.predict_every, args.max_steps)
    every_step = env if args.predict_every == 1 else make_env(predictor, 1, args.max_steps)
    seeds = range(10_000 + args.seed, 10_000 + args.seed + args.eval_episodes)
    policies = {
        "ppo": (env, NormalizedPolicy(model, venv)),
        "scripted": (every_step, ScriptedRetraction(ScriptedConfig(source="banet"))),
        "prior": (env, ScriptedRetraction(ScriptedConfig(source="prior"))),
        "oracle": (env, ScriptedRetraction(ScriptedConfig(source="oracle"))),
        "random": (env, RandomPolicy(env.action_space, seed=args.seed)),
    }
    results = {}
    for name, (run_env, policy) in policies.items():
        summary = evaluate(run_env, policy, seeds)
        results[name] = summary.success_rate
        print(summary.line(name))
    (out / "evaluation.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
