"""Package trained weights as the shipped model: the weights file and its model card.

The card (`banet/weights/banet_default.json`) is what `AttachmentPredictor.from_pretrained()`
checks before it loads the shipped weights: their SHA-256, the model and grid config, the data
they came from (the datasets' manifests, summarized), how they were trained and the Table I they
scored on the test set.

    python -m banet.ship --weights best.pt --train-manifest train/manifest.json \
        --test-manifest test/manifest.json --table table1.md [--out banet/weights] \
        [--threshold T --symmetric-threshold T8 --threshold-source "..."]

The decision thresholds (`banet threshold` on held-out data, never the test set) become the
defaults of `AttachmentPredictor` for one pass and for the 8-symmetry average; without them
both are 0.5.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
from pathlib import Path

import torch

from banet.grid import GridSpec
from banet.metrics import check_threshold
from banet.model import load_weights, save_weights
from banet.predict import SHIPPED_CARD, SHIPPED_WEIGHTS
from dissect_env.fileio import atomic_write_text

MAX_BYTES = 16 * 2**20
"""The shipped weights must fit a 16 MiB file."""


def _data_summary(manifest_path: Path) -> dict:
    """The identity of a dataset: seed, counts, schema, generation config and a digest."""
    raw = manifest_path.read_bytes()
    m = json.loads(raw)
    return {
        "schema_version": m["schema_version"],
        "seed": m["seed"],
        "samples": sum(s["count"] for s in m["shards"]),
        "dropped": sum(s["dropped"] for s in m["shards"]),
        "config": m["config"],
        "solver": m.get("solver", "cpu"),
        "manifest_sha256": hashlib.sha256(raw).hexdigest(),
    }


def ship(
    weights: str | os.PathLike,
    train_manifest: str | os.PathLike,
    test_manifest: str | os.PathLike,
    table: str | os.PathLike,
    out_dir: str | os.PathLike,
    notes: str = "",
    threshold: float | None = None,
    symmetric_threshold: float | None = None,
    threshold_source: str = "",
) -> Path:
    """Write `SHIPPED_WEIGHTS` (float32) and its card into `out_dir`; returns the card's path.
    `threshold` and `symmetric_threshold` (None: 0.5) are the decision thresholds for one pass
    and the 8-symmetry average; `threshold_source` says what data chose them."""
    for name, value in (("threshold", threshold), ("symmetric_threshold", symmetric_threshold)):
        if value is not None:
            check_threshold(value, name)
    chosen = {"one_pass": threshold, "symmetric": symmetric_threshold}
    if any(v is not None for v in chosen.values()) and not threshold_source.strip():
        raise ValueError("threshold_source: name the held-out data the thresholds were chosen on")
    paths = {
        "weights": Path(weights),
        "train_manifest": Path(train_manifest),
        "test_manifest": Path(test_manifest),
        "table": Path(table),
    }
    for name, path in paths.items():
        if not path.is_file():
            raise FileNotFoundError(f"{name}: no file at {path}")
    model, extra = load_weights(paths["weights"])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / SHIPPED_WEIGHTS
    save_weights(model, target, torch.float32, extra=extra)
    size = target.stat().st_size
    if size > MAX_BYTES:
        target.unlink()
        raise ValueError(f"weights: {size} bytes is over the {MAX_BYTES}-byte limit of the package")
    card = {
        "file": SHIPPED_WEIGHTS,
        "sha256": hashlib.sha256(target.read_bytes()).hexdigest(),
        "bytes": size,
        "model": model.config.to_dict(),
        "grid": GridSpec().to_dict(),
        "training": extra,
        "train_data": _data_summary(paths["train_manifest"]),
        "test_data": _data_summary(paths["test_manifest"]),
        "table1": paths["table"].read_text(),
        "notes": notes,
    }
    if any(v is not None for v in chosen.values()):
        card["decision_threshold"] = {k: v for k, v in chosen.items() if v is not None} | {
            "chosen_on": threshold_source
        }
    card_path = out / SHIPPED_CARD
    atomic_write_text(card_path, json.dumps(card, indent=1) + "\n")
    return card_path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--weights", required=True, help="best.pt of banet train")
    p.add_argument("--train-manifest", required=True, help="manifest.json of the training set")
    p.add_argument("--test-manifest", required=True, help="manifest.json of the test set")
    p.add_argument("--table", required=True, help="table1.md written by banet evaluate")
    p.add_argument("--out", default=str(Path(__file__).parent / "weights"), help="output folder")
    p.add_argument("--notes", default="", help="free text kept in the card (where it was trained)")
    p.add_argument("--threshold", type=float, help="one-pass decision threshold (default 0.5)")
    p.add_argument(
        "--symmetric-threshold", type=float, help="8-symmetry decision threshold (default 0.5)"
    )
    p.add_argument("--threshold-source", default="", help="the held-out data that chose them")
    args = p.parse_args(argv)
    card = ship(
        args.weights,
        args.train_manifest,
        args.test_manifest,
        args.table,
        args.out,
        args.notes,
        args.threshold,
        args.symmetric_threshold,
        args.threshold_source,
    )
    print(f"wrote {card} and {card.with_name(SHIPPED_WEIGHTS)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
