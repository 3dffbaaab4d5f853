"""Draw random tissues and the four RAB phantoms with their attachments to a PNG.

Top row: random tissues (paper III-A) with a sampled attachment region in red. Below: each
phantom's three attachment configurations seen from above, like the paper's Fig. 3: stitched
nodes red, RAB holes as rings, grasp points green, the snap-fit capsule's footprint grey.

    python examples/tissue_gallery.py --out tissue_gallery.png --seed 0
"""

from __future__ import annotations

import argparse

import numpy as np

from dissect_env.tissue import PHANTOMS, RAB, generate_tissue, phantom, sample_region
from dissect_env.viz import draw_surface, save_figure


def _draw_phantom_config(ax, name: str, k: int) -> None:
    mesh, attached = phantom(name, k)
    cfg = PHANTOMS[name].configs[k]
    mm = 1e3
    x = mesh.nodes[:, :2] * mm
    ax.triplot(
        x[:, 0],
        x[:, 1],
        mesh.faces[(mesh.nodes[mesh.faces, 2] > 0).all(1)],
        color=(0.55, 0.7, 0.9),
        lw=0.3,
    )
    pre, _ = phantom(name, k, predeformed=True)
    lifted = (pre.nodes[:, 2] - mesh.nodes[:, 2]) > 1e-3
    ax.scatter(x[lifted, 0], x[lifted, 1], s=2, color=(0.5, 0.5, 0.5), label="capsule")
    holes = RAB.all_holes() * mm
    ax.scatter(holes[:, 0], holes[:, 1], s=14, facecolors="none", edgecolors="k", lw=0.5)
    ax.scatter(x[attached, 0], x[attached, 1], s=6, color="red", label="attached")
    g = np.asarray(cfg.grasp_points) * mm
    ax.scatter(g[:, 0], g[:, 1], s=30, color="green", marker="*", label="grasp")
    half = RAB.size / 2 * mm
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    ax.set_title(f"{name} ({PHANTOMS[name].thickness * mm:.0f} mm), config {k}", fontsize=8)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tissue_gallery.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(args.seed)
    cols = len(PHANTOMS)
    fig = plt.figure(figsize=(3.3 * cols, 3.3 * 4))
    for c, seed in enumerate(rng.integers(0, 2**31, cols)):
        ax = fig.add_subplot(4, cols, c + 1, projection="3d")
        mesh = generate_tissue(rng=int(seed))
        attached = sample_region(mesh, float(rng.uniform(0.05, 0.5)), rng)
        draw_surface(ax, mesh, highlight=attached, wireframe=True)
        ax.set_title(
            f"random tissue {seed}\n{mesh.num_tets} tets, {attached.sum()} attached nodes",
            fontsize=8,
        )
    for c, name in enumerate(PHANTOMS):
        for k in range(len(PHANTOMS[name].configs)):
            _draw_phantom_config(fig.add_subplot(4, cols, (k + 1) * cols + c + 1), name, k)
    fig.axes[-1].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    save_figure(fig, args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
