"""Training-time correspondence noise: the displacement channels rebuilt from a perturbed field.

BA-Net trains on the simulation's exact displacements, but at inference the displacement of the
visible surface comes from registering the rest surface to a point cloud, which is off by a few
millimetres (`banet phantoms --mode estimated`: median 1.9-2.5 mm, 5 mm at a 6 cm lift). An
attached node seen with 2 mm of spurious motion looks free to a network that never saw such
error. `CorrespondenceNoise` wraps a dataset with raw samples (`banet.data.ShardedDataset`) and,
for a share of the items, adds a smooth random error field to the visible nodes' displacement and
splats it again onto the grid (`banet.voxelize.displacement_channels`, the stored SDF reused, a
few milliseconds). Labels and the SDF channel are unchanged.

The error field is a sum of random Fourier features (a Gaussian-process-like field whose
correlation length is `length_scale`), scaled so that its mean norm over the visible nodes is a
draw from (0, `max_error`), plus independent per-node noise of `jitter` (RMS per axis). Draws
come from torch's global generator, which `banet.train.Trainer` reseeds every epoch, so a run
is reproducible and a resumed run draws what an uninterrupted one would (in the main process;
with DataLoader workers each worker's generator is seeded by PyTorch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from banet.grid import GridSpec
from banet.voxelize import displacement_channels, to_float16
from dissect_env.tissue.mesh import TetMesh


@dataclass(frozen=True)
class NoiseConfig:
    """Correspondence noise of training inputs (lengths in metres)."""

    max_error: float = 5e-3
    """Upper end of the mean error norm over the visible nodes (drawn uniformly from 0)."""
    share: float = 0.5
    """Share of the items that get noise (the rest are left exact)."""
    length_scale: float = 20e-3
    """Correlation length of the smooth error field."""
    jitter: float = 0.3e-3
    """RMS per axis of the independent per-node error added on top."""
    features: int = 16
    """Random Fourier features of the smooth field."""

    def __post_init__(self) -> None:
        checks = {
            "max_error": self.max_error > 0,
            "share": 0 < self.share <= 1,
            "length_scale": self.length_scale > 0,
            "jitter": self.jitter >= 0,
            "features": self.features >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"{name}: invalid value {getattr(self, name)!r}")


def smooth_error_field(
    positions: np.ndarray, mean_norm: float, config: NoiseConfig, rng: np.random.Generator
) -> np.ndarray:
    """(P, 3) float64 random smooth vector field at `positions`, scaled to mean norm
    `mean_norm`, plus independent per-node noise of `config.jitter` RMS per axis."""
    pts = np.asarray(positions, dtype=np.float64)
    k = config.features
    freq = rng.normal(0.0, 1.0 / config.length_scale, size=(k, 3))
    phase = rng.uniform(0.0, 2 * np.pi, size=k)
    field = np.cos(pts @ freq.T + phase) @ rng.normal(size=(k, 3))
    norm = np.linalg.norm(field, axis=1).mean() if len(field) else 0.0
    if norm > 0:
        field *= mean_norm / norm
    return field + rng.normal(0.0, config.jitter, size=field.shape)


def noisy_input(
    raw: dict, mean_norm: float, config: NoiseConfig, rng: np.random.Generator, grid: GridSpec
) -> np.ndarray:
    """The (4, R, R, R) float16 input of raw sample `raw` with its visible displacement off by a
    smooth error of mean norm `mean_norm` (the SDF channel copied from the stored input)."""
    mesh = TetMesh.from_arrays(raw["nodes"], raw["tets"])
    vis = np.asarray(raw["visible"], dtype=bool)
    u = np.where(vis[:, None], raw["displacement"].astype(np.float64), 0.0)
    u[vis] += smooth_error_field(mesh.nodes[vis], mean_norm, config, rng)
    out = np.asarray(raw["input"]).copy()
    sdf = out[0].astype(np.float32)
    out[1:] = to_float16(displacement_channels(mesh, u, vis, grid, sdf=sdf), "displacement")
    return out


class CorrespondenceNoise(Dataset):
    """`dataset` with correspondence noise in a share of its items (module docstring)."""

    def __init__(self, dataset: Dataset, config: NoiseConfig, grid: GridSpec = GridSpec()):
        if not hasattr(dataset, "raw"):
            raise ValueError(
                "dataset: correspondence noise needs raw samples (a banet.data.ShardedDataset "
                f"from `banet generate`), got {type(dataset).__name__}"
            )
        self.dataset, self.config, self.grid = dataset, config, grid

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: int) -> dict:
        draw = torch.rand(2).tolist()
        seed = int(torch.randint(0, 2**62, (1,)).item())
        if draw[0] >= self.config.share:
            return self.dataset[item]
        raw = self.dataset.raw(item)
        rng = np.random.default_rng(seed)
        x = noisy_input(raw, draw[1] * self.config.max_error, self.config, rng, self.grid)
        return {
            "input": torch.from_numpy(x),
            "label": torch.from_numpy(raw["label"]),
            "index": int(self.dataset.positions[item]),
        }
