"""BA-Net prediction: a tissue, its visible part and displacement in, attachment probabilities out.

`AttachmentPredictor.from_pretrained()` loads the weights shipped in the package (or any
checkpoint), and `predict` runs the whole chain the paper times: voxelization on the grid
placed by `GridSpec`'s rule, host-to-device copy, the UNet, and the inverse map from the grid
back to the rest nodes (trilinear). The per-node probabilities become boundary conditions with
`attached_nodes` (at the model's decision threshold: its card's, chosen on held-out data by
`banet threshold`, else 0.5) or as weights. ``symmetric=True`` averages the network over the
grid's 8 symmetries (`banet.symmetry`): more accurate, 8 times the network's time.
``region="tissue"`` decodes only the cells around the tissue (`banet.region`): the same
per-node probabilities in about half the CPU time, the grid NaN elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from banet.grid import GridSpec
from banet.metrics import check_threshold
from banet.model import load_weights, optimize_for_inference
from banet.region import Box, box_logits
from banet.symmetry import symmetric_probabilities
from banet.voxelize import grid_to_nodes, voxelize
from dissect_env.tissue.mesh import TetMesh

REGIONS = ("grid", "tissue")
"""Where `AttachmentPredictor` computes the network's output (its ``region``)."""
SHIPPED_WEIGHTS = "banet_default.pt"
SHIPPED_CARD = "banet_default.json"
"""The model card beside the weights: sha256, model and grid config, data version, Table I."""

DEFAULT_THRESHOLD = 0.5
"""The decision threshold of weights whose card names none (any file but the shipped one)."""


@dataclass(frozen=True)
class Prediction:
    """One prediction: per-node and per-voxel attachment probabilities, and its latency."""

    probabilities: np.ndarray
    """(N,) float32, at the rest nodes."""
    grid: np.ndarray
    """(R, R, R) float32 probabilities on the input grid (NaN outside the tissue's cells when
    the predictor's ``region`` is "tissue")."""
    seconds: float
    """Wall time of the whole prediction (voxelization, copies, network, inverse map)."""
    threshold: float = DEFAULT_THRESHOLD
    """The predictor's decision threshold: the default of `attached_nodes` and `attached_grid`."""

    def attached_nodes(
        self, threshold: float | None = None, mesh: TetMesh | None = None
    ) -> np.ndarray:
        """(N,) bool: nodes predicted attached (probability >= `threshold`, default the
        predictor's); restricted to surface nodes when `mesh` is given."""
        mask = self.probabilities >= self._cut(threshold)
        return mask & mesh.surface_mask() if mesh is not None else mask

    def attached_grid(self, threshold: float | None = None) -> np.ndarray:
        """(R, R, R) bool: cells predicted attached (as `attached_nodes`)."""
        return self.grid >= self._cut(threshold)

    def _cut(self, threshold: float | None) -> float:
        if threshold is None:
            return self.threshold
        if not 0.0 <= threshold <= 1.0:  # 0 and 1 allowed here: every node, or certain ones
            raise ValueError(f"threshold: expected a probability in [0, 1], got {threshold}")
        return threshold


def card_threshold(card: dict, symmetric: bool) -> float:
    """The decision threshold a model card names for one pass or the 8-symmetry average
    (`decision_threshold`, written by `python -m banet.ship --threshold`), else 0.5."""
    key = "symmetric" if symmetric else "one_pass"
    value = (card.get("decision_threshold") or {}).get(key)
    if value is None:
        return DEFAULT_THRESHOLD
    return check_threshold(float(value), f"path: the model card's decision_threshold.{key}")


def shipped_weights_path() -> Path:
    """Path of the weights shipped in the package (may not exist in a source checkout)."""
    return Path(str(resources.files("banet") / "weights" / SHIPPED_WEIGHTS))


def _read_card(card_path: Path) -> dict:
    try:
        card = json.loads(card_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"path: the model card {card_path} is not valid: {e}") from e
    if not isinstance(card, dict):
        raise ValueError(f"path: the model card {card_path} is not valid: not a JSON object")
    return card


def _verify_shipped(path: Path, card: dict | None = None) -> dict:
    """The model card beside `path` (`card` if already read), once the weights' SHA-256
    matches it."""
    if card is None:
        card_path = path.with_name(SHIPPED_CARD)
        if not card_path.is_file():
            raise FileNotFoundError(f"path: no model card {card_path} beside the shipped weights")
        card = _read_card(card_path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if digest != card.get("sha256"):
        raise ValueError(
            f"path: {path} does not match its model card's checksum (corrupt or replaced weights)"
        )
    return card


def _card_beside(path: Path) -> dict:
    """The verified card `banet.ship` wrote beside this very file, or {} if there is none."""
    card_path = path.with_name(SHIPPED_CARD)
    if path.name != SHIPPED_WEIGHTS or not card_path.is_file():
        return {}
    card = _read_card(card_path)
    return _verify_shipped(path, card) if card.get("file") == path.name else {}


def resolve_weights(path: str | os.PathLike | None = None) -> tuple[Path, dict]:
    """The weights file to load (the shipped one for None) and its verified model card: the
    shipped card, or one `banet.ship` wrote beside this very file; {} for any other file."""
    if path is None:
        path = shipped_weights_path()
        if not path.is_file():
            raise FileNotFoundError(
                f"path: no shipped weights at {path}; pass a checkpoint "
                f"path (banet train writes best.pt)"
            )
        return path, _verify_shipped(path)
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: no weights file at {path}")
    return path, _card_beside(path)


def model_threshold(path: str | os.PathLike | None = None, symmetric: bool = False) -> float:
    """The decision threshold `AttachmentPredictor.from_pretrained(path)` would use, read from
    the card alone (no network loaded)."""
    return card_threshold(resolve_weights(path)[1], symmetric)


class AttachmentPredictor:
    """A loaded BA-Net with its grid, ready to predict on one device."""

    def __init__(
        self,
        model: torch.nn.Module,
        grid: GridSpec,
        device: str = "cpu",
        precision: str = "auto",
        card: dict | None = None,
        symmetric: bool = False,
        threshold: float | None = None,
        region: str = "grid",
    ):
        if region not in REGIONS:
            raise ValueError(f"region: expected one of {REGIONS}, got {region!r}")
        if region == "tissue" and symmetric:
            raise ValueError("region: 'tissue' is for one pass; symmetric=True needs 'grid'")
        self.region = region
        """Where the network's output is computed: "grid", every cell; "tissue", the box of
        cells the rest nodes read (`banet.region`): the same per-node probabilities, faster."""
        self.device = torch.device(device)
        self.grid = grid
        self.card = card or {}
        self.symmetric = bool(symmetric)
        self.threshold = (
            card_threshold(self.card, self.symmetric)
            if threshold is None
            else check_threshold(threshold)
        )
        """Decision threshold of its predictions: `threshold`, else the card's, else 0.5."""
        self.net = optimize_for_inference(model, self.device, precision=precision)

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike | None = None,
        device: str = "cpu",
        precision: str = "auto",
        symmetric: bool = False,
        threshold: float | None = None,
        region: str = "grid",
    ) -> AttachmentPredictor:
        """Load the shipped model (``path=None``) or a weights file / training checkpoint.

        precision: see `banet.model.resolve_precision`; symmetric: average over the grid's
        8 symmetries (8 network passes); threshold: decision threshold of the predictions
        (default: the shipped card's for that mode, 0.5 for other files); region: "grid"
        (every cell of `Prediction.grid`) or "tissue" (only the cells around the tissue, NaN
        elsewhere: the same per-node probabilities, about twice as fast on a CPU).
        """
        if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
            raise ValueError(f"device: expected 'cpu' or 'cuda', got {device!r}")
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("device: CUDA requested but torch sees no GPU")
        path, card = resolve_weights(path)
        model, extra = load_weights(path, device="cpu")
        grid = GridSpec.from_dict(card["grid"]) if "grid" in card else GridSpec()
        if grid.resolution % (2 ** (len(model.config.widths) - 1)):
            raise ValueError(f"path: grid resolution {grid.resolution} does not suit the model")
        return cls(model, grid, device, precision, card or extra, symmetric, threshold, region)

    def _network(self, grids: np.ndarray, box: Box | None = None) -> np.ndarray:
        """(B, R, R, R) probabilities of the whole grid, or of `box` alone ((B, *box size))."""
        x = torch.from_numpy(np.ascontiguousarray(grids, dtype=np.float32))
        with torch.inference_mode():
            x = x.to(self.device, non_blocking=True)
            if self.symmetric:
                prob = symmetric_probabilities(self.net, x)
            elif box is not None:
                prob = torch.sigmoid(box_logits(self.net, x, box))
            else:
                prob = torch.sigmoid(self.net(x).float())
            return prob[:, 0].cpu().numpy()

    def _tissue_box(self, meshes: list[TetMesh]) -> Box:
        """The cells that the inverse map reads for every mesh's rest nodes."""
        boxes = [self.grid.place(m.nodes).sampled_cells(m.nodes) for m in meshes]
        lo = tuple(min(b[0][a] for b in boxes) for a in range(3))
        hi = tuple(max(b[1][a] for b in boxes) for a in range(3))
        return Box(lo, hi)

    def probabilities(
        self, grids: np.ndarray, meshes: list[TetMesh]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(B, R, R, R) probabilities of voxelized `grids` of these meshes, twice: as
        `Prediction.grid` holds them (NaN outside the tissue's box for ``region="tissue"``),
        and with 0 there instead, for the inverse map, which reads only the box."""
        if self.region == "grid":
            prob = self._network(grids)
            return prob, prob
        box = self._tissue_box(meshes)
        inside = self._network(grids, box)
        where = (slice(None), *box.within(Box((0, 0, 0), grids.shape[2:])))
        shape = grids.shape[:1] + grids.shape[2:]
        shown, read = np.full(shape, np.nan, np.float32), np.zeros(shape, np.float32)
        shown[where] = read[where] = inside  # a NaN inside the box stays, and is caught
        return shown, read

    def predict(
        self, mesh: TetMesh, visible_mask: np.ndarray, displacement: np.ndarray
    ) -> Prediction:
        """Attachment probabilities for one tissue seen in one deformed state."""
        return self.predict_batch([(mesh, visible_mask, displacement)])[0]

    def predict_batch(
        self,
        items: list[tuple[TetMesh, np.ndarray, np.ndarray]],
    ) -> list[Prediction]:
        """Predictions for several (mesh, visible_mask, displacement) in one network call."""
        if not items:
            raise ValueError("items: expected at least one (mesh, visible_mask, displacement)")
        start = time.perf_counter()
        grids = np.stack(
            [
                voxelize(m, np.asarray(d, np.float32) * np.asarray(v)[:, None], v, self.grid)
                for m, v, d in items
            ]
        )
        prob, read = self.probabilities(grids, [m for m, _, _ in items])
        nodes = [
            grid_to_nodes(p, m, self.grid).astype(np.float32)
            for p, (m, _, _) in zip(read, items, strict=True)
        ]
        seconds = (time.perf_counter() - start) / len(items)
        return [
            Prediction(np.clip(n, 0.0, 1.0), p, seconds, self.threshold)
            for n, p in zip(nodes, prob, strict=True)
        ]
