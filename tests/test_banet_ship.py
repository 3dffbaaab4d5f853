"""Shipping trained weights: the weights file, its model card and the checksum check."""

import json

import numpy as np
import pytest
import torch

from banet.model import UNet, UNetConfig, save_weights
from banet.predict import SHIPPED_CARD, SHIPPED_WEIGHTS, AttachmentPredictor, _verify_shipped
from banet.ship import ship


def _manifest(path, seed, count):
    shards = [{"file": "shard-00000.zip", "first_attempt": 0, "end_attempt": count + 1,
               "count": count, "dropped": 1, "sha256": "0" * 64}]  # fmt: skip
    m = {"seed": seed, "num_samples": count, "shard_size": 64, "config": {"model": "x"},
         "schema_version": 1, "shards": shards}  # fmt: skip
    path.write_text(json.dumps(m))
    return path


def test_ship_writes_verified_weights_and_card(tmp_path):
    torch.manual_seed(0)
    model = UNet(UNetConfig(widths=(4, 8, 8, 8, 8)))
    save_weights(model, tmp_path / "best.pt", extra={"epoch": 7, "val_dsc_median": 0.5})
    (tmp_path / "table1.md").write_text("| | DSC |\n")
    card_path = ship(
        tmp_path / "best.pt",
        _manifest(tmp_path / "train.json", 1, 9),
        _manifest(tmp_path / "test.json", 2, 3),
        tmp_path / "table1.md",
        tmp_path / "w",
        notes="test",
    )
    card = json.loads(card_path.read_text())
    weights = tmp_path / "w" / SHIPPED_WEIGHTS
    assert card_path.name == SHIPPED_CARD and _verify_shipped(weights)["sha256"] == card["sha256"]
    assert card["train_data"]["seed"] == 1 and card["test_data"]["samples"] == 3
    assert card["training"]["epoch"] == 7 and card["model"]["widths"] == [4, 8, 8, 8, 8]
    x = np.random.default_rng(0).standard_normal((1, 4, 16, 16, 16), dtype=np.float32)
    a = AttachmentPredictor.from_pretrained(tmp_path / "best.pt", precision="fp32")
    b = AttachmentPredictor.from_pretrained(weights, precision="fp32")
    np.testing.assert_array_equal(a._network(x), b._network(x))
    blob = bytearray(weights.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    weights.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="checksum"):
        _verify_shipped(weights)


def test_ship_names_missing_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="weights"):
        ship(tmp_path / "no.pt", tmp_path, tmp_path, tmp_path, tmp_path / "w")
