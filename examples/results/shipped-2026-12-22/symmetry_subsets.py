"""Median DSC / TPR on a dataset of the shipped weights averaged over subsets of the grid's 8
symmetries (threshold 0.5, CPU fp32): how much of `--symmetric`'s gain fewer passes keep.

    python examples/results/shipped-2026-12-22/symmetry_subsets.py <dataset made by banet generate>
"""

import sys

import numpy as np
import torch

from banet.metrics import confusion_counts, dice_from_counts, tpr_from_counts
from banet.model import load_weights, optimize_for_inference, strict_float32
from banet.predict import shipped_weights_path
from banet.score import load_split
from banet.symmetry import SYMMETRIES, invert_field, transform_input

SUBSETS = {"identity": [0], **{f"identity+{k}": [0, k] for k in range(1, 8)}}
SUBSETS["mirrors 0-3"] = [0, 1, 2, 3]
SUBSETS["turns 0,3,5,6"] = [0, 3, 5, 6]
SUBSETS["diagonal 0,3,4,7"] = [0, 3, 4, 7]
SUBSETS["all 8"] = list(range(8))


def main(data: str) -> None:
    inputs, labels = load_split(data, "all")
    net = optimize_for_inference(load_weights(shipped_weights_path())[0], "cpu", "fp32")
    counts = {k: [] for k in SUBSETS}
    with strict_float32(), torch.inference_mode():
        for i in range(0, len(inputs), 8):
            x, y = inputs[i : i + 8].float(), labels[i : i + 8].numpy()
            probs = [torch.sigmoid(invert_field(net(transform_input(x, g)), g)) for g in SYMMETRIES]
            for name, idx in SUBSETS.items():
                p = sum(probs[j] for j in idx) / len(idx)
                counts[name].append(confusion_counts((p >= 0.5).numpy(), y))
    for name, c in counts.items():
        tp, fp, fn = (np.concatenate(a) for a in zip(*c, strict=True))
        dsc, tpr = dice_from_counts(tp, fp, fn), tpr_from_counts(tp, fn)
        print(f"{name:18s} DSC {np.median(dsc):.4f} mean {dsc.mean():.4f} TPR {np.median(tpr):.4f}")


if __name__ == "__main__":
    main(sys.argv[1])
