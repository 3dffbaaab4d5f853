"""The ``banet`` command line: ``banet train`` (other subcommands register the same way).

``banet generate --batch-size N`` solves N samples together (default 256 on CUDA, where one
small tissue per solve leaves the GPU idle; 1 on CPU).

Each subcommand is a pair of functions in `SUBCOMMANDS`: one adds its arguments to a subparser,
the other runs it with the parsed arguments and returns the exit status.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from dataclasses import MISSING, fields

from banet.compare import RESAMPLES
from banet.data import SPLITS
from banet.model import PRECISIONS, UNetConfig
from banet.train import HELP, TrainConfig

__all__ = ["SUBCOMMANDS", "build_parser", "main"]

_MODEL_HELP = {
    "in_channels": "input channels (4: SDF + 3 displacement components)",
    "widths": "feature channels per level, finest first (one max-pool between levels)",
    "convs": "3^3 convolutions per level, finest first (encoder and decoder)",
    "norm": "normalization after each convolution: batch or none",
    "dropout": "dropout probability after every max-pool and interpolation (paper: 0.5)",
    "dropout_mode": "element (nn.Dropout) or channel (nn.Dropout3d)",
}


_CHOICES = {
    "norm": ("batch", "none"),
    "dropout_mode": ("element", "channel"),
    "amp": ("auto", "bf16", "fp16", "off"),
    "device": ("cpu", "cuda"),
}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _default(f) -> object:
    return f.default_factory() if f.default is MISSING else f.default


def _add_field(group, f, default, help_text: str) -> None:
    """One ``--flag`` for dataclass field ``f``, typed from its default value."""
    if isinstance(default, bool):
        group.add_argument(
            _flag(f.name), action=argparse.BooleanOptionalAction, default=default, help=help_text
        )
    elif isinstance(default, tuple):
        group.add_argument(
            _flag(f.name),
            nargs="+",
            type=type(default[0]),
            default=default,
            metavar="N",
            help=f"{help_text} (default: {' '.join(map(str, default))})",
        )
    else:
        group.add_argument(
            _flag(f.name),
            type=type(default),
            default=default,
            choices=_CHOICES.get(f.name),
            help=f"{help_text} (default: {default})",
        )


def _add_train(p: argparse.ArgumentParser) -> None:
    data = p.add_argument_group("data")
    src = data.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="DIR", help="dataset made by `banet generate`")
    src.add_argument(
        "--synthetic",
        type=int,
        metavar="N",
        help="train on N synthetic blob samples instead (90/10 split; for smoke runs)",
    )
    data.add_argument(
        "--synthetic-size", type=int, default=16, help="grid side of --synthetic (default: 16)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="checkpoints and logs go here")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--max-minutes",
        type=float,
        metavar="M",
        help="stop after the last epoch that ends within M minutes of the start (checkpointed; "
        "continue later with --resume), e.g. to fit a time-limited job",
    )
    p.add_argument("--threads", type=int, help="CPU threads for torch (default: torch's)")
    net = p.add_argument_group("network (banet.model.UNetConfig)")
    for f in fields(UNetConfig):
        _add_field(net, f, _default(f), _MODEL_HELP[f.name])
    opt = p.add_argument_group("training (banet.train.TrainConfig)")
    for f in fields(TrainConfig):
        if f.name != "model":
            _add_field(opt, f, _default(f), HELP[f.name])


def _config_from_args(args: argparse.Namespace) -> TrainConfig:
    model = UNetConfig(**{f.name: getattr(args, f.name) for f in fields(UNetConfig)})
    kw = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if f.name != "model"}
    return TrainConfig(model=model, **kw)


def _run_train(args: argparse.Namespace) -> int:
    import torch

    from banet.train import Trainer

    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    config = _config_from_args(args)
    if args.synthetic is not None:
        from banet.synthetic import SyntheticBlobs

        if args.synthetic < 2:
            raise ValueError(f"--synthetic must be >= 2 samples, got {args.synthetic}")
        n_val = max(1, args.synthetic // 10)
        train_set = SyntheticBlobs(args.synthetic - n_val, args.synthetic_size, seed=config.seed)
        val_set = SyntheticBlobs(n_val, args.synthetic_size, seed=config.seed + 1_000_003)
    else:
        from banet.data import open_dataset

        train_set = open_dataset(args.data, "train")
        val_set = open_dataset(args.data, "val")
    print(
        f"banet train: {len(train_set)} training / {len(val_set)} validation samples, "
        f"{config.epochs} epochs on {config.device}, out {args.out}",
        file=sys.stderr,
    )
    if args.max_minutes is not None and args.max_minutes <= 0:
        raise ValueError(f"--max-minutes must be > 0, got {args.max_minutes}")
    trainer = Trainer(
        config,
        train_set,
        val_set,
        args.out,
        resume=args.resume,
        progress=not args.no_progress,
        log_epochs=True,
    )
    if trainer.epoch >= config.epochs:
        print(f"banet train: {args.out} already finished {trainer.epoch} epochs", file=sys.stderr)
        return 0
    budget = None if args.max_minutes is None else args.max_minutes * 60.0
    try:
        history = trainer.fit(max_seconds=budget)
    except KeyboardInterrupt:
        print(
            f"\nbanet train: interrupted after {trainer.epoch} complete epochs; "
            f"continue with --resume --out {args.out}",
            file=sys.stderr,
        )
        return 130
    best = max(history, key=lambda r: r["val_dsc_median"])
    status = (
        "done"
        if trainer.epoch >= config.epochs
        else f"paused after {trainer.epoch}/{config.epochs} epochs (continue with --resume)"
    )
    print(
        f"banet train: {status}; best epoch {best['epoch']}: median DSC "
        f"{best['val_dsc_median']:.3f} [{best['val_dsc_q25']:.3f}, {best['val_dsc_q75']:.3f}], "
        f"median TPR {best['val_tpr_median']:.3f}; weights {trainer.out_dir / 'best.pt'}",
        file=sys.stderr,
    )
    return 0


def _add_calibrate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", required=True, help="weights or checkpoint to recalibrate")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset made by `banet generate`")
    p.add_argument(
        "--split",
        choices=SPLITS,
        default="train",
        help="which of its samples to read (default: train, the split the weights learned on)",
    )
    p.add_argument("--samples", type=int, default=512, help="items to average (default: 512)")
    p.add_argument("--batch-size", type=int, default=32, help="items a batch (default: 32)")
    p.add_argument(
        "--dropout",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="dropout on while averaging, as in training (default; off lowered the validation "
        "DSC of the 2026-12-20 checkpoints by 0.02)",
    )
    p.add_argument("--seed", type=int, default=0, help="items and dropout draws (default: 0)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to run")
    p.add_argument("--out", required=True, metavar="FILE", help="recalibrated weights file")


def _run_calibrate(args: argparse.Namespace) -> int:
    import torch

    from banet.calibrate import calibration_batches, recalibrate_batchnorm
    from banet.data import open_dataset
    from banet.model import load_weights, save_weights

    for name in ("samples", "batch_size"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: CUDA is not available")
    ds = open_dataset(args.data, args.split)
    net, extra = load_weights(args.weights, device=args.device)
    channels = ds[0]["input"].shape[0]
    if net.config.in_channels != channels:
        raise ValueError(
            f"--data holds {channels}-channel inputs, the weights expect {net.config.in_channels}"
        )
    batches = (
        torch.stack([ds[i]["input"] for i in idx]).float()
        for idx in calibration_batches(len(ds), args.samples, args.batch_size, args.seed)
    )
    seen = recalibrate_batchnorm(net, batches, dropout=args.dropout, seed=args.seed)
    extra["calibration"] = {
        "weights": str(args.weights),
        "data": str(args.data),
        "split": args.split,
        "samples": seen,
        "batch_size": args.batch_size,
        "dropout": args.dropout,
        "seed": args.seed,
    }
    save_weights(net, args.out, extra=extra)
    print(f"banet calibrate: BatchNorm statistics of {seen} {args.split} items; wrote {args.out}")
    return 0


def _add_generate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--num-samples", type=int, required=True, help="samples to write")
    p.add_argument("--out", required=True, help="dataset directory (resumes if it exists)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="base seed; use different seeds for training and test sets",
    )
    p.add_argument(
        "--device", choices=("cpu", "cuda"), default="cpu", help="where the FEM solves run"
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--shard-size", type=int, default=32, help="samples per shard file")
    p.add_argument(
        "--batch-size",
        type=int,
        default=None,
        metavar="N",
        help="attempts whose nonlinear solves run together in one batched solve on --device "
        "(workers set up and finish the samples); 1: every sample in its own worker. On cpu "
        "the samples do not depend on it (default: 256 with --device cuda, 1 on cpu)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _run_generate(args: argparse.Namespace) -> int:
    from banet.generate import format_summary, generate

    if args.batch_size is not None and args.batch_size < 1:
        raise ValueError(f"--batch-size must be an integer >= 1, got {args.batch_size}")
    summary = generate(
        args.out,
        args.num_samples,
        seed=args.seed,
        shard_size=args.shard_size,
        device=args.device,
        workers=args.workers,
        progress=not args.no_progress,
        batch_size=args.batch_size,
    )
    print(format_summary(summary))
    return 0


def _add_workers_and_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _add_pack(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", help="dataset directory made by `banet generate`")
    p.add_argument("--out", required=True, help="pack file to write (.npz)")
    _add_workers_and_progress(p)
    p.add_argument(
        "--shards",
        metavar="START:STOP",
        default=":",
        help="pack only shards START to STOP - 1 (either may be left out: from the first, to "
        "the last), as a part that `banet unpack` appends after the parts before it; for "
        "transfers with a size limit (default: all)",
    )


def _run_pack(args: argparse.Namespace) -> int:
    from banet.packs import pack_dataset, parse_shard_range

    s = pack_dataset(
        args.data,
        args.out,
        workers=args.workers,
        progress=not args.no_progress,
        shards=parse_shard_range(args.shards),
    )
    print(
        f"packed {s.samples} samples of {s.shards} shards into {args.out}: "
        f"{s.bytes / 2**20:.1f} MiB ({s.bytes / max(s.samples, 1) / 1024:.1f} KiB a sample), "
        f"{s.seconds:.1f} s"
    )
    return 0


def _add_unpack(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "pack",
        nargs="+",
        help="pack file made by `banet pack`, or its parts in order (`--shards`)",
    )
    p.add_argument("--out", required=True, help="dataset directory (resumes if it exists)")
    _add_workers_and_progress(p)


def _run_unpack(args: argparse.Namespace) -> int:
    from banet.packs import format_unpack, unpack_dataset

    summary = None
    for pack in args.pack:
        summary = unpack_dataset(
            pack, args.out, workers=args.workers, progress=not args.no_progress
        )
        print(f"{pack}: {format_unpack(summary)}")
        if summary.resimulated or summary.dropped:
            print(
                f"banet unpack: warning: {summary.resimulated + summary.dropped} tissues of "
                f"{pack} did not replay on this machine ({summary.resimulated} simulated again, "
                f"{summary.dropped} dropped; a dropped sample shifts the position-based "
                f"train/validation split)",
                file=sys.stderr,
            )
    if summary is not None and summary.shards < summary.total_shards:
        print(
            f"banet unpack: warning: {args.out} holds {summary.shards} of the dataset's "
            f"{summary.total_shards} shards: the parts after shard {summary.shards - 1} are "
            f"missing",
            file=sys.stderr,
        )
    return 0


def _add_inspect(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="dataset directory")
    p.add_argument(
        "--png", default=None, help="picture of a few samples (default PATH/inspect.png)"
    )
    p.add_argument("--count", type=int, default=3, help="samples in the picture")


def _run_inspect(args: argparse.Namespace) -> int:
    from pathlib import Path

    from banet.inspect_data import dataset_report, draw_samples

    print(dataset_report(args.path))
    png = draw_samples(args.path, args.png or Path(args.path) / "inspect.png", args.count)
    print(f"wrote {png}")
    return 0


_PRECISION_HELP = "network precision: auto (fp32 on CPU, fp16 on CUDA), fp32, bf16 or fp16 (CUDA)"
_SYMMETRIC_HELP = "average the network over the grid's 8 mirror/swap symmetries (8x its time)"
_THRESHOLD_HELP = (
    "probability counted attached (default: the shipped model card's for one pass or "
    "--symmetric, 0.5 for other weights)"
)


def _add_evaluate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--test", required=True, help="test dataset (from another seed than training)")
    p.add_argument("--weights", default=None, help="weights or checkpoint (default: shipped)")
    p.add_argument("--out", default="eval", help="directory for table1.md, samples.csv, fig4.png")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="network device")
    p.add_argument("--precision", choices=PRECISIONS, default="auto", help=_PRECISION_HELP)
    p.add_argument("--symmetric", action="store_true", help=_SYMMETRIC_HELP)
    p.add_argument("--threshold", type=float, default=None, help=_THRESHOLD_HELP)
    p.add_argument("--workers", type=int, default=1, help="processes for the re-simulations")
    p.add_argument("--limit", type=int, default=None, help="evaluate only the first N samples")
    p.add_argument("--figure-samples", type=int, default=3, help="columns of fig4.png (0: none)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _run_evaluate(args: argparse.Namespace) -> int:
    from banet.evaluate import evaluate, write_report
    from banet.predict import model_threshold

    threshold = args.threshold
    if threshold is None:
        threshold = model_threshold(args.weights, args.symmetric)
    scores = evaluate(
        args.test,
        args.weights,
        device=args.device,
        precision=args.precision,
        symmetric=args.symmetric,
        threshold=threshold,
        workers=args.workers,
        limit=args.limit,
        progress=not args.no_progress,
    )
    print(write_report(scores, args.out, threshold=threshold).read_text(), end="")
    if args.figure_samples > 0:
        from pathlib import Path

        from banet.figures import draw_fig4
        from banet.predict import AttachmentPredictor

        predictor = AttachmentPredictor.from_pretrained(
            args.weights,
            device=args.device,
            precision=args.precision,
            symmetric=args.symmetric,
            threshold=threshold,
        )
        picks = list(range(min(args.figure_samples, len(scores))))
        print(f"wrote {draw_fig4(args.test, predictor, picks, Path(args.out) / 'fig4.png')}")
    return 0


def _add_breakdown(p: argparse.ArgumentParser) -> None:
    p.add_argument("samples", metavar="SAMPLES_CSV", help="samples.csv of `banet evaluate`")
    p.add_argument(
        "--config",
        choices=("Test", "All", "Zero", "Same"),
        default="Test",
        help="which row of Table I to split (default: Test, the network)",
    )
    p.add_argument("--out", metavar="FILE", help="also write the tables to this markdown file")


def _run_breakdown(args: argparse.Namespace) -> int:
    from pathlib import Path

    from banet.breakdown import breakdown_report, read_samples
    from dissect_env.fileio import atomic_write_text

    if not Path(args.samples).is_file():
        raise ValueError(f"SAMPLES_CSV: {args.samples} is not a file")
    text = breakdown_report(read_samples(args.samples), args.config)
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)
    return 0


def _add_compare(p: argparse.ArgumentParser) -> None:
    p.add_argument("samples", metavar="SAMPLES_CSV", help="samples.csv of `banet evaluate`")
    p.add_argument(
        "against",
        metavar="OTHER_CSV",
        nargs="?",
        help="samples.csv of another evaluation of the same test set, for paired differences",
    )
    p.add_argument("--names", nargs=2, default=("A", "B"), help="names of the two evaluations")
    p.add_argument(
        "--resamples", type=int, default=RESAMPLES, help=f"bootstrap resamples (1-{_MAX_RESAMPLES})"
    )
    p.add_argument("--out", metavar="FILE", help="also write the tables to this markdown file")


# Each resample is a row of indices into the samples: 20000 x 380 is 61 MB.
_MAX_RESAMPLES = 20000


def _run_compare(args: argparse.Namespace) -> int:
    from pathlib import Path

    from banet.breakdown import read_samples
    from banet.compare import paired_report, target_report
    from dissect_env.fileio import atomic_write_text

    if not 1 <= args.resamples <= _MAX_RESAMPLES:
        raise ValueError(
            f"--resamples must be between 1 and {_MAX_RESAMPLES}, got {args.resamples}"
        )
    if any("|" in n or not n.strip() for n in args.names):
        raise ValueError(f"--names: expected two non-empty names without '|', got {args.names}")
    for name, path in (("SAMPLES_CSV", args.samples), ("OTHER_CSV", args.against)):
        if path is not None and not Path(path).is_file():
            raise ValueError(f"{name}: {path} is not a file")
    cols = read_samples(args.samples)
    text = target_report(cols, resamples=args.resamples)
    if args.against is not None:
        other = read_samples(args.against)
        text += "\n" + paired_report(cols, other, tuple(args.names), resamples=args.resamples)
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)
    return 0


def _add_score(p: argparse.ArgumentParser) -> None:
    p.add_argument("weights", nargs="+", help="weights files or training checkpoints to score")
    p.add_argument("--data", required=True, help="dataset made by `banet generate`")
    p.add_argument(
        "--split", choices=SPLITS, default="val", help="which of its samples (default: val)"
    )
    p.add_argument("--limit", type=int, default=None, help="score only the first N samples")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="network device")
    p.add_argument("--precision", choices=PRECISIONS, default="auto", help=_PRECISION_HELP)
    p.add_argument("--symmetric", action="store_true", help=_SYMMETRIC_HELP)
    p.add_argument("--batch-size", type=int, default=8, help="items per network call")
    p.add_argument(
        "--threshold",
        type=float,
        default=0.5,
        help="probability counted attached (0.5 for every file, the model card's is not read)",
    )


def _network_options(args: argparse.Namespace) -> dict:
    """How `banet score` and `banet threshold` run the network, from their shared flags."""
    return {
        "device": args.device,
        "precision": args.precision,
        "symmetric": args.symmetric,
        "batch_size": args.batch_size,
    }


def _run_score(args: argparse.Namespace) -> int:
    from banet.score import format_paired, format_scores, load_split, score_weights

    for w in args.weights:
        if not os.path.isfile(w):
            raise FileNotFoundError(f"weights: no file {w}")
    inputs, labels = load_split(args.data, args.split, args.limit)
    print(f"banet score: {len(inputs)} {args.split} samples of {args.data}")
    first = None
    for w in args.weights:
        s = score_weights(w, inputs, labels, threshold=args.threshold, **_network_options(args))
        print(format_scores(s), flush=True)
        if first is None:
            first = s
        else:
            print(format_paired(s, first), flush=True)
    return 0


def _add_threshold(p: argparse.ArgumentParser) -> None:
    p.add_argument("weights", help="weights file or training checkpoint")
    p.add_argument(
        "--data",
        action="append",
        required=True,
        help="dataset made by `banet generate` (repeat to pool several; never the test set)",
    )
    p.add_argument(
        "--split",
        action="append",
        choices=SPLITS,
        help="which of its samples: once for every --data, or once per --data (default: val)",
    )
    p.add_argument("--limit", type=int, default=None, help="only the first N samples of each")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="network device")
    p.add_argument("--precision", choices=PRECISIONS, default="auto", help=_PRECISION_HELP)
    p.add_argument("--symmetric", action="store_true", help=_SYMMETRIC_HELP)
    p.add_argument("--batch-size", type=int, default=8, help="items per network call")
    p.add_argument("--out", metavar="FILE", help="also write the table to this markdown file")


def _run_threshold(args: argparse.Namespace) -> int:
    from banet.score import load_split
    from banet.threshold import format_scan, scan_thresholds
    from dissect_env.fileio import atomic_write_text

    if not os.path.isfile(args.weights):
        raise FileNotFoundError(f"weights: no file {args.weights}")
    splits = args.split or ["val"]
    if len(splits) == 1:
        splits = splits * len(args.data)
    if len(splits) != len(args.data):
        raise ValueError(
            f"split: expected one --split or one per --data ({len(args.data)}), got {len(splits)}"
        )
    scan, parts = None, []
    for data, split in zip(args.data, splits, strict=True):
        inputs, labels = load_split(data, split, args.limit)
        part = scan_thresholds(args.weights, inputs, labels, **_network_options(args))
        del inputs, labels
        parts.append(f"{part.dsc.shape[1]} {split} samples of {data}")
        scan = part if scan is None else scan.merged(part)
    mode = "8-symmetry average" if args.symmetric else "one pass"
    text = f"banet threshold: {args.weights}, {mode}, on {'; '.join(parts)}\n\n{format_scan(scan)}"
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)
    return 0


def _add_bench(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", default=None, help="weights or checkpoint (default: shipped)")
    p.add_argument(
        "--random-weights",
        action="store_true",
        help="time an untrained default network (when no weights are shipped)",
    )
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--precision", choices=PRECISIONS, default="auto", help=_PRECISION_HELP)
    p.add_argument("--symmetric", action="store_true", help=_SYMMETRIC_HELP)
    p.add_argument(
        "--region",
        choices=("grid", "tissue"),
        default="grid",
        help="network output on every cell (default) or only around the tissue (same per-node "
        "probabilities, faster)",
    )
    p.add_argument("--repeats", type=int, default=50, help="timed predictions (default 50)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for torch (default 2)")


def _run_bench(args: argparse.Namespace) -> int:
    from banet.bench import format_bench, run_bench

    result = run_bench(
        args.weights,
        args.device,
        args.repeats,
        random_weights=args.random_weights,
        threads=args.threads,
        precision=args.precision,
        symmetric=args.symmetric,
        region=args.region,
    )
    print(format_bench(result, args.device))
    return 0


def _add_phantoms(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small subset (circle, 1 configuration, 2 grasps, 20/40 mm lifts; < 1 min)",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--weights", default=None, help="weights or checkpoint (default: shipped)")
    src.add_argument(
        "--random-weights",
        action="store_true",
        help="an untrained default network (tests/CI: every number is then meaningless)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="write table2.md, cases.csv and PNGs here; each finished group is kept in "
        "OUT/groups and a rerun with the same OUT reuses those whose settings match",
    )
    p.add_argument(
        "--fresh", action="store_true", help="recompute every group, ignoring OUT/groups"
    )
    p.add_argument(
        "--mode",
        choices=("oracle", "estimated", "both"),
        default="both",
        help="correspondence: the simulation's own, non-rigid registration, or both",
    )
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="network and FEM")
    p.add_argument("--workers", type=int, default=1, help="worker processes (spawn; default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the depth noise (default 0)")
    p.add_argument("--figure-cases", type=int, default=3, help="columns of fig5/fig6 (0: none)")
    p.add_argument(
        "--twin-model",
        choices=("stvk", "neohookean", "neohookean_log", "linear"),
        default="neohookean",
        help="law of the digital twin that re-simulates with predicted/true attachments "
        "(default neohookean; stvk, the paper's, fails beyond 30-50 mm lifts)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _run_phantoms(args: argparse.Namespace) -> int:
    from banet.phantom_experiment import ExperimentConfig, quick_config, run_experiment
    from banet.phantom_report import markdown_report, runtime_summary, write_outputs

    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.figure_cases < 0:
        raise ValueError(f"--figure-cases must be >= 0, got {args.figure_cases}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.weights is None and not args.random_weights:
        from banet.predict import shipped_weights_path

        if not shipped_weights_path().is_file():
            raise FileNotFoundError(
                f"no shipped BA-Net weights at {shipped_weights_path()}; pass --weights PATH "
                "(e.g. best.pt of `banet train`) or --random-weights (untrained, numbers "
                "meaningless)"
            )
    if args.random_weights:
        print(
            "banet phantoms: WARNING: random (untrained) weights, every metric is meaningless",
            file=sys.stderr,
        )
    cfg = quick_config(args.seed) if args.quick else ExperimentConfig(seed=args.seed)
    cfg = cfg.replace(twin_model=args.twin_model)
    result = run_experiment(
        cfg,
        args.weights,
        random_weights=args.random_weights,
        mode=args.mode,
        device=args.device,
        workers=args.workers,
        progress=not args.no_progress,
        quick=args.quick,
        out=args.out,
        fresh=args.fresh,
        log=lambda text: print(f"banet phantoms: {text}", flush=True),
    )
    print(markdown_report(result))
    if args.out is not None:
        for path in write_outputs(result, args.out, args.figure_cases):
            print(f"wrote {path}")
    print(runtime_summary(result))
    return 0


def _add_widen(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", required=True, help="trained weights or checkpoint to widen")
    p.add_argument(
        "--widths",
        required=True,
        nargs="+",
        type=int,
        help="feature channels per level, finest first, each at least the trained width",
    )
    p.add_argument("--seed", type=int, default=0, help="draws the added channels (default: 0)")
    p.add_argument("--out", required=True, metavar="FILE", help="widened weights file")


def _run_widen(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from banet.model import load_weights, num_parameters, save_weights
    from banet.shards import file_sha256
    from banet.widen import widen

    if not Path(args.weights).is_file():
        raise ValueError(f"--weights: {args.weights} is not a file")
    net, extra = load_weights(args.weights)
    wide = widen(net, tuple(args.widths), seed=args.seed)
    # The check a user would make: the same logits on a random batch (a small grid: the
    # mapping of channels does not depend on the grid's size).
    side = max(16, wide.config.min_size)
    x = torch.randn(2, net.config.in_channels, side, side, side, generator=torch.Generator())
    with torch.no_grad():
        ref, out = net(x), wide(x)
    rel = float((out - ref).abs().max() / ref.abs().max().clamp_min(1e-12))
    if rel > 1e-4:
        raise ValueError(f"the widened network's logits differ by {rel:.1e}; nothing written")
    # The source's metadata (its training config, epoch, scores) describes the narrow network:
    # kept under "widened", not as the wide file's own.
    widened = {
        "from": str(args.weights),
        "from_sha256": file_sha256(args.weights),
        "from_widths": list(net.config.widths),
        "from_extra": extra,
        "seed": args.seed,
        "max_relative_logit_change": rel,
    }
    save_weights(wide, args.out, extra={"widened": widened})
    print(
        f"banet widen: widths {net.config.widths} -> {wide.config.widths}, parameters "
        f"{num_parameters(net)} -> {num_parameters(wide)}; logits on a random {side}^3 batch "
        f"change by at most {rel:.1e} of their largest; wrote {args.out}"
    )
    return 0


SUBCOMMANDS: dict[
    str,
    tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]],
] = {
    "generate": (
        "simulate a training or test dataset (paper III-A) into shards",
        _add_generate,
        _run_generate,
    ),
    "bench": (
        "median latency of one whole prediction (voxelize, copy, UNet, inverse map)",
        _add_bench,
        _run_bench,
    ),
    "breakdown": (
        "Table I's Test row split by visible part, attached share and grasp displacement",
        _add_breakdown,
        _run_breakdown,
    ),
    "compare": (
        "Table I's figures with bootstrap intervals: against the paper, or two evaluations paired",
        _add_compare,
        _run_compare,
    ),
    "calibrate": (
        "average the BatchNorm statistics of trained weights over many training batches",
        _add_calibrate,
        _run_calibrate,
    ),
    "evaluate": (
        "Table I on a test set: DSC, TPR, AVE, MVE with Zero/All/Same baselines",
        _add_evaluate,
        _run_evaluate,
    ),
    "inspect": ("dataset statistics and a PNG of a few samples", _add_inspect, _run_inspect),
    "pack": (
        "a dataset as its draws and solutions (a few KB a sample; `banet unpack` rebuilds it)",
        _add_pack,
        _run_pack,
    ),
    "score": (
        "median grid DSC and TPR of weight files on a dataset split, to choose among checkpoints",
        _add_score,
        _run_score,
    ),
    "phantoms": (
        "Table II: the paper's phantom experiment in simulation (DSC, TPR, AVE, AVE Same)",
        _add_phantoms,
        _run_phantoms,
    ),
    "threshold": (
        "the decision threshold of a weights file, chosen on held-out data (for the model card)",
        _add_threshold,
        _run_threshold,
    ),
    "train": ("train the BA-Net UNet (checkpoints, --resume, CSV log)", _add_train, _run_train),
    "widen": (
        "trained weights as a wider network computing the same, to warm-start a larger model",
        _add_widen,
        _run_widen,
    ),
    "unpack": (
        "rebuild the dataset of a `banet pack` file (voxel grids and labels, no solves)",
        _add_unpack,
        _run_unpack,
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="banet", description="BA-Net: attachment prediction for tissue dissection"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_text, add, run) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args._run(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"banet {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
