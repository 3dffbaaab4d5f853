"""BA-Net prediction: a tissue, its visible part and displacement in, attachment probabilities out.

`AttachmentPredictor.from_pretrained()` loads the weights shipped in the package (or any
checkpoint), and `predict` runs the whole chain the paper times: voxelization on the grid
placed by `GridSpec`'s rule, host-to-device copy, the UNet, and the inverse map from the grid
back to the rest nodes (trilinear). The per-node probabilities become boundary conditions with
`attached_nodes` (threshold) or as weights. ``symmetric=True`` averages the network over the
grid's 8 symmetries (`banet.symmetry`): more accurate, 8 times the network's time.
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
from banet.model import load_weights, optimize_for_inference
from banet.symmetry import symmetric_probabilities
from banet.voxelize import grid_to_nodes, voxelize
from dissect_env.tissue.mesh import TetMesh

SHIPPED_WEIGHTS = "banet_default.pt"
SHIPPED_CARD = "banet_default.json"
"""The model card beside the weights: sha256, model and grid config, data version, Table I."""


@dataclass(frozen=True)
class Prediction:
    """One prediction: per-node and per-voxel attachment probabilities, and its latency."""

    probabilities: np.ndarray
    """(N,) float32, at the rest nodes."""
    grid: np.ndarray
    """(R, R, R) float32 probabilities on the input grid."""
    seconds: float
    """Wall time of the whole prediction (voxelization, copies, network, inverse map)."""

    def attached_nodes(self, threshold: float = 0.5, mesh: TetMesh | None = None) -> np.ndarray:
        """(N,) bool: nodes predicted attached; restricted to surface nodes when `mesh` is given."""
        mask = self.probabilities >= threshold
        return mask & mesh.surface_mask() if mesh is not None else mask


def shipped_weights_path() -> Path:
    """Path of the weights shipped in the package (may not exist in a source checkout)."""
    return Path(str(resources.files("banet") / "weights" / SHIPPED_WEIGHTS))


def _verify_shipped(path: Path) -> dict:
    card_path = path.with_name(SHIPPED_CARD)
    if not card_path.is_file():
        raise FileNotFoundError(f"path: no model card {card_path} beside the shipped weights")
    card = json.loads(card_path.read_text())
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if digest != card.get("sha256"):
        raise ValueError(
            f"path: {path} does not match its model card's checksum (corrupt or replaced weights)"
        )
    return card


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
    ):
        self.device = torch.device(device)
        self.grid = grid
        self.card = card or {}
        self.symmetric = bool(symmetric)
        self.net = optimize_for_inference(model, self.device, precision=precision)

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike | None = None,
        device: str = "cpu",
        precision: str = "auto",
        symmetric: bool = False,
    ) -> AttachmentPredictor:
        """Load the shipped model (``path=None``) or a weights file / training checkpoint.

        precision: see `banet.model.resolve_precision`; symmetric: average over the grid's
        8 symmetries (8 network passes).
        """
        if device not in ("cpu", "cuda") and not str(device).startswith("cuda:"):
            raise ValueError(f"device: expected 'cpu' or 'cuda', got {device!r}")
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("device: CUDA requested but torch sees no GPU")
        card: dict = {}
        if path is None:
            path = shipped_weights_path()
            if not path.is_file():
                raise FileNotFoundError(
                    f"path: no shipped weights at {path}; pass a checkpoint "
                    f"path (banet train writes best.pt)"
                )
            card = _verify_shipped(path)
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"path: no weights file at {path}")
        model, extra = load_weights(path, device="cpu")
        grid = GridSpec.from_dict(card["grid"]) if "grid" in card else GridSpec()
        if grid.resolution % (2 ** (len(model.config.widths) - 1)):
            raise ValueError(f"path: grid resolution {grid.resolution} does not suit the model")
        return cls(model, grid, device, precision, card or extra, symmetric)

    def _network(self, grids: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(grids, dtype=np.float32))
        with torch.inference_mode():
            x = x.to(self.device, non_blocking=True)
            if self.symmetric:
                prob = symmetric_probabilities(self.net, x)
            else:
                prob = torch.sigmoid(self.net(x).float())
            return prob[:, 0].cpu().numpy()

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
        prob = self._network(grids)
        nodes = [
            grid_to_nodes(p, m, self.grid).astype(np.float32)
            for p, (m, _, _) in zip(prob, items, strict=True)
        ]
        seconds = (time.perf_counter() - start) / len(items)
        return [
            Prediction(np.clip(n, 0.0, 1.0), p, seconds) for n, p in zip(nodes, prob, strict=True)
        ]
