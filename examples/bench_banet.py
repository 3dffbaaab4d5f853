"""Latency of one BA-Net prediction forward pass, per width configuration and inference path.

Prediction = float32 NumPy grid (as the voxelizer gives it) -> logits -> sigmoid -> float32 NumPy
probabilities; on CUDA the host->device and device->host copies are inside the timing. Weights
are random: the latency does not depend on their values. Prints a markdown table of the median
(and 10th/90th percentile) latency over ``--repeats`` runs after ``--warmup`` runs.

    python examples/bench_banet.py                          # CPU, 2 threads, 64^3, all presets
    python examples/bench_banet.py --device cuda --paths eager fp32 fp16 bf16
    python examples/bench_banet.py --mode train --device cuda --batch 32   # training throughput

Paths: "eager" is the plain model in eval mode (float32, NCDHW, PyTorch's default convolution
choice); "fp32", "bf16" and "fp16" use `banet.model.optimize_for_inference` (BatchNorm folded,
channels-last, oneDNN convolutions on CPU); "onnx" runs an ONNX export in ONNX Runtime (CPU, if
installed); "compile" is torch.compile of the "auto" path (includes no compile time).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from banet.losses import dice_bce_loss
from banet.model import (
    UNet,
    UNetConfig,
    cpu_has_fast_bf16,
    fuse_batchnorm,
    num_parameters,
    optimize_for_inference,
    weights_nbytes,
)

PRESETS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "w8-48x2": ((8, 16, 48, 96, 192), (2, 2, 2, 2, 2)),
    "w8x2": ((8, 16, 32, 64, 128), (2, 2, 2, 2, 2)),
    "w8": ((8, 16, 32, 64, 128), (1, 2, 2, 2, 2)),
    "w16": ((16, 32, 64, 128, 256), (1, 2, 2, 2, 2)),
    "w16x2": ((16, 32, 64, 128, 256), (2, 2, 2, 2, 2)),
    "w8-32": ((8, 32, 64, 128, 256), (1, 2, 2, 2, 2)),
}


def parse_config(spec: str) -> tuple[str, UNetConfig]:
    """A preset name or "W0-W1-...:C0-C1-..." (widths:convs per level)."""
    if spec in PRESETS:
        widths, convs = PRESETS[spec]
        return spec, UNetConfig(widths=widths, convs=convs)
    try:
        w, c = spec.split(":")
        widths = tuple(int(v) for v in w.split("-"))
        convs = tuple(int(v) for v in c.split("-"))
    except ValueError:
        raise SystemExit(
            f"--configs: {spec!r} is neither a preset {list(PRESETS)} nor 'W0-W1-..:C0-C1-..'"
        ) from None
    return spec, UNetConfig(widths=widths, convs=convs)


def cpu_contention() -> str:
    """Load average and CPU pressure (share of time runnable tasks waited), when readable."""
    try:
        load = open("/proc/loadavg").read().split()[0]
        some = open("/proc/pressure/cpu").readline().split()[1].split("=")[1]
        return f"load {load}, CPU pressure {some} %"
    except (OSError, IndexError):
        return "contention unknown"


def timed(fn, repeats: int, warmup: int, sync) -> list[float]:
    for _ in range(warmup):
        fn()
    sync()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def predictor(model: UNet, path: str, device: str, size: int, batch: int, cl: bool = True):
    """A function NumPy (B, 4, D, D, D) float32 -> NumPy probabilities, or None if unavailable."""
    if path == "onnx":
        if device != "cpu":
            return None
        try:
            import onnxruntime as ort
        except ImportError:
            return None
        import io

        fused = fuse_batchnorm(model)
        buf = io.BytesIO()
        x = torch.zeros(batch, model.config.in_channels, size, size, size)
        torch.onnx.export(fused, (x,), buf, dynamo=False, input_names=["x"], opset_version=17)
        so = ort.SessionOptions()
        so.intra_op_num_threads = torch.get_num_threads()
        so.inter_op_num_threads = 1
        sess = ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])

        def run_onnx(a: np.ndarray) -> np.ndarray:
            (logits,) = sess.run(None, {"x": a})
            return 1.0 / (1.0 + np.exp(-logits))

        return run_onnx
    if path == "eager":
        net = model.to(device).eval()
    elif path == "compile":
        net = torch.compile(optimize_for_inference(model, device, "auto", channels_last=cl))
    else:
        if device == "cpu" and path == "fp16":
            return None
        net = optimize_for_inference(model, device, path, channels_last=cl)

    def run(a: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.from_numpy(a).to(device)
            return torch.sigmoid(net(x)).float().cpu().numpy()

    return run


def bench_predict(args, name: str, cfg: UNetConfig, sync) -> list[dict]:
    torch.manual_seed(0)
    model = UNet(cfg).eval()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((args.batch, cfg.in_channels, *(args.size,) * 3), dtype=np.float32)
    rows = []
    for path in args.paths:
        fn = predictor(model, path, args.device, args.size, args.batch, args.channels_last)
        if fn is None:
            print(f"  {name}/{path}: not available here, skipped", file=sys.stderr)
            continue
        ms = timed(lambda fn=fn: fn(a), args.repeats, args.warmup, sync)
        rows.append(row(name, cfg, model, path, ms))
        print(f"  {name}/{path}: median {statistics.median(ms):.1f} ms", file=sys.stderr)
    return rows


def bench_train(args, name: str, cfg: UNetConfig, sync) -> list[dict]:
    """Time of one AdamW training step (forward, loss, backward, step) with mixed precision."""
    torch.manual_seed(0)
    model = UNet(cfg).to(args.device).train()
    fmt = torch.channels_last_3d if args.channels_last else torch.contiguous_format
    model = model.to(memory_format=fmt)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = torch.randn(args.batch, cfg.in_channels, *(args.size,) * 3, device=args.device)
    x = x.contiguous(memory_format=fmt)
    y = (torch.rand(args.batch, 1, *(args.size,) * 3, device=args.device) > 0.8).float()
    rows = []
    for path in args.paths:
        if path not in ("fp32", "bf16", "fp16") or (args.device == "cpu" and path == "fp16"):
            continue
        dtype = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[path]
        scaler = torch.amp.GradScaler(args.device, enabled=path == "fp16")

        def step(dtype=dtype, scaler=scaler):
            opt.zero_grad(set_to_none=True)
            with torch.autocast(args.device, dtype=dtype, enabled=dtype != torch.float32):
                loss = dice_bce_loss(model(x), y)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()

        ms = timed(step, args.repeats, args.warmup, sync)
        rows.append(row(name, cfg, model, f"train-{path}", ms))
        med = statistics.median(ms)
        print(f"  {name}/train-{path}: {med:.1f} ms/step, "
              f"{args.batch / med * 1e3:.1f} samples/s", file=sys.stderr)  # fmt: skip
    return rows


def row(name, cfg, model, path, ms) -> dict:
    return {
        "config": name,
        "widths": "-".join(map(str, cfg.widths)),
        "convs": "-".join(map(str, cfg.convs)),
        "params_M": num_parameters(model) / 1e6,
        "fp32_MiB": weights_nbytes(model, torch.float32) / 2**20,
        "fp16_MiB": weights_nbytes(model, torch.float16) / 2**20,
        "path": path,
        "median": statistics.median(ms),
        "p10": float(np.percentile(ms, 10)),
        "p90": float(np.percentile(ms, 90)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--threads", type=int, default=2, help="CPU threads (default 2)")
    p.add_argument("--size", type=int, default=64, help="grid side (default 64)")
    p.add_argument("--batch", type=int, default=1, help="samples per forward pass (default 1)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--mode", default="predict", choices=("predict", "train"))
    p.add_argument(
        "--channels-last",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="NDHWC tensors for the optimized paths (predict) and training (default: on)",
    )
    p.add_argument(
        "--configs",
        nargs="+",
        default=list(PRESETS),
        help=f"presets {list(PRESETS)} or 'W0-W1-..:C0-C1-..' (default: all presets)",
    )
    p.add_argument(
        "--paths",
        nargs="+",
        default=["eager", "fp32", "bf16", "fp16"],
        choices=("eager", "fp32", "bf16", "fp16", "auto", "onnx", "compile"),
    )
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available")
    torch.set_num_threads(args.threads)
    if args.device == "cuda":
        torch.backends.cudnn.benchmark = True
        sync = torch.cuda.synchronize
        where = torch.cuda.get_device_name()
    else:
        sync = lambda: None  # noqa: E731
        where = f"CPU, {args.threads} threads, native bf16: {cpu_has_fast_bf16()}"
    print(
        f"# BA-Net {args.mode} latency, {where}, torch {torch.__version__}, "
        f"channels-last {args.channels_last}, "
        f"{args.size}^3, batch {args.batch}, {args.repeats} repeats; before: {cpu_contention()}"
    )
    rows = []
    for spec in args.configs:
        name, cfg = parse_config(spec)
        fn = bench_train if args.mode == "train" else bench_predict
        rows += fn(args, name, cfg, sync)
    print(f"# after: {cpu_contention()}")
    print("| config | widths | convs/level | params (M) | MiB fp32 | MiB fp16 | path "
          "| median ms | p10 ms | p90 ms |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['config']} | {r['widths']} | {r['convs']} | {r['params_M']:.2f} "
            f"| {r['fp32_MiB']:.1f} | {r['fp16_MiB']:.1f} | {r['path']} | {r['median']:.1f} "
            f"| {r['p10']:.1f} | {r['p90']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
