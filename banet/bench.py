"""`banet bench`: median latency of one whole prediction (the paper reports 43.9 ms on a 2080 Ti).

One prediction = voxelization of a random tissue's rest surface and visible displacement,
host-to-device copy, the UNet, device-to-host copy, and the inverse map to the nodes
(`AttachmentPredictor.predict`). The split between voxelization, network and inverse map is
timed separately from the same inputs. ``region="tissue"`` times the predictor that decodes
only the cells around the tissue (`banet.region`; same per-node probabilities). Weights do not
change the latency; without shipped weights, ``--random-weights`` times an untrained network of
the default architecture.
"""

from __future__ import annotations

import contextlib
import statistics
import time

import numpy as np


def run_bench(
    weights: str | None = None,
    device: str = "cpu",
    repeats: int = 50,
    warmup: int = 5,
    seed: int = 0,
    random_weights: bool = False,
    threads: int | None = 2,
    precision: str = "auto",
    symmetric: bool = False,
    region: str = "grid",
) -> dict[str, float | str]:
    """Median seconds of: the whole prediction, voxelization, network (with copies), inverse."""
    import torch

    from banet.predict import AttachmentPredictor
    from banet.voxelize import grid_to_nodes, voxelize
    from dissect_env.tissue import VISIBLE_BOUNDS, generate_tissue, sample_region

    if threads:
        torch.set_num_threads(threads)
    with contextlib.ExitStack() as stack:
        if random_weights:
            from banet.model import random_weights_file

            weights = stack.enter_context(random_weights_file(seed))
        predictor = AttachmentPredictor.from_pretrained(
            weights, device=device, precision=precision, symmetric=symmetric, region=region
        )
    rng = np.random.default_rng(seed)
    mesh = generate_tissue(rng=rng)
    visible = sample_region(mesh, 0.4, rng, bounds=VISIBLE_BOUNDS)
    disp = np.zeros((mesh.num_nodes, 3), np.float32)
    disp[visible] = rng.normal(0, 0.01, (int(visible.sum()), 3))
    times: dict[str, list[float]] = {"total": [], "voxelize": [], "network": [], "inverse": []}
    for k in range(warmup + repeats):
        t0 = time.perf_counter()
        predictor.predict(mesh, visible, disp)
        t1 = time.perf_counter()
        grid = voxelize(mesh, disp, visible, predictor.grid)
        t2 = time.perf_counter()
        _, prob = predictor.probabilities(grid[None], [mesh])
        t3 = time.perf_counter()
        grid_to_nodes(prob[0], mesh, predictor.grid)
        t4 = time.perf_counter()
        if k >= warmup:
            for name, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                times[name].append(dt)
    return {name: statistics.median(v) for name, v in times.items()} | {
        "format": str(predictor.net.dtype).removeprefix("torch.")
        + (", 8 symmetric passes" if symmetric else "")
        + (", decoded on the tissue's cells" if region == "tissue" else ""),
        "nodes": float(mesh.num_nodes),
        "tets": float(mesh.num_tets),
    }


def format_bench(result: dict[str, float | str], device: str) -> str:
    return (
        f"banet bench on {device}: tissue of {result['nodes']:.0f} nodes / "
        f"{result['tets']:.0f} tets, network in {result['format']}, median of the timed runs\n"
        f"  whole prediction   {result['total'] * 1e3:7.1f} ms  (paper: 43.9 ms on a GeForce "
        f"2080 Ti)\n"
        f"  voxelization       {result['voxelize'] * 1e3:7.1f} ms\n"
        f"  network + copies   {result['network'] * 1e3:7.1f} ms\n"
        f"  grid -> nodes      {result['inverse'] * 1e3:7.1f} ms"
    )
