"""Median DSC / TPR of one weights file on a dataset for thresholds 0.15-0.5, one pass and
averaged over the grid's 8 symmetries (CPU fp32): the network runs once per symmetry and
every threshold reuses its probabilities, where `banet score --threshold T` runs it per T.

    python examples/results/shipped-2026-12-22b/thresholds.py <weights> <dataset>
"""

import sys

import numpy as np
import torch

from banet.metrics import confusion_counts, dice_from_counts, tpr_from_counts
from banet.model import load_weights, optimize_for_inference, strict_float32
from banet.score import load_split
from banet.symmetry import SYMMETRIES, invert_field, transform_input

THRESHOLDS = [0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]


def main(weights: str, data: str) -> None:
    inputs, labels = load_split(data, "all")
    net = optimize_for_inference(load_weights(weights)[0], "cpu", "fp32")
    counts = {(mode, t): [] for mode in ("single", "sym8") for t in THRESHOLDS}
    with strict_float32(), torch.inference_mode():
        for i in range(0, len(inputs), 8):
            x, y = inputs[i : i + 8].float(), labels[i : i + 8].numpy()
            probs = [torch.sigmoid(invert_field(net(transform_input(x, g)), g)) for g in SYMMETRIES]
            mean = sum(probs) / len(probs)
            for t in THRESHOLDS:
                counts["single", t].append(confusion_counts((probs[0] >= t).numpy(), y))
                counts["sym8", t].append(confusion_counts((mean >= t).numpy(), y))
    for (mode, t), c in counts.items():
        tp, fp, fn = (np.concatenate(a) for a in zip(*c, strict=True))
        dsc, tpr = dice_from_counts(tp, fp, fn), tpr_from_counts(tp, fn)
        med_dsc, med_tpr = np.median(dsc), np.median(tpr)
        print(f"{mode:7s} t={t:.2f} DSC {med_dsc:.4f} mean {dsc.mean():.4f} TPR {med_tpr:.4f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
