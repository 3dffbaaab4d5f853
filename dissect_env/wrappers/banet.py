"""BA-Net observation wrapper: the predicted attachments as observations (and in info).

Every `predict_every` steps (and at reset) the wrapper runs the predictor on what the camera
currently gives it, the rest mesh, the visible nodes and their displacement, and fuses the
predictions of the episode:

| fusion | per node and per voxel |
|---|---|
| "last" | the latest prediction |
| "intersection" | the minimum over the predictions (a fuzzy intersection) |
| "mean" | the running mean |

Thresholded at 0.5, "intersection" gives the intersection of the predicted sets, as in the
last row of the paper's Table II.

Only predictions made while the tissue is visibly deformed (a visible node moved by more than
`min_displacement`) are fused; before the first such one, the latest prediction stands in.
An undeformed view carries no evidence about the attachments, so fusing it would only dilute.

Added observation keys (fixed shapes, float32 in [0, 1]):

| key | shape | meaning |
|---|---|---|
| `attachment_points` | (K,) | fused probability at the env's K tracked surface nodes |
| `attachment_map` | (M * M,) | top-down map of the fused probability, row-major M x M |

`attachment_points` is aligned with `tissue_visible`. The map is the fused grid's maximum over
z, sampled on a `map_extent` square centred on the tissue, x along rows and y along columns.

Added info keys: `banet_probabilities` (N,) fused per-node probabilities (for planners),
`banet_seconds` the wall time of this step's prediction (0 when none ran; see `report_time`),
`banet_predicted`,
`banet_fused_count`.
"""

from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

FUSIONS = ("last", "intersection", "mean")


class BANetObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds BA-Net's attachment estimate to a TissueRetraction observation; see the module.

    Args:
        env: a `TissueRetractionEnv` (possibly wrapped).
        predictor: a `banet.predict.AttachmentPredictor`; when None, one is loaded from
            `weights` (None: the weights shipped with the package) on `device`.
        fusion: "last", "intersection" or "mean".
        predict_every: run the network every this many steps (1: every step).
        map_size: M, cells per side of the top-down map.
        map_extent: side of the map's square (m).
        min_displacement: a view counts as deformed above this displacement (m).
        report_time: put the prediction's wall time in ``info["banet_seconds"]``; switch it off
            where infos must be reproducible (Gymnasium's determinism check compares them).
    """

    def __init__(
        self,
        env: gym.Env,
        predictor=None,
        weights: str | os.PathLike | None = None,
        device: str = "cpu",
        fusion: str = "last",
        predict_every: int = 1,
        map_size: int = 32,
        map_extent: float = 0.12,
        min_displacement: float = 1e-3,
        report_time: bool = True,
    ):
        gym.utils.RecordConstructorArgs.__init__(
            self,
            predictor=predictor,
            weights=weights,
            device=device,
            fusion=fusion,
            predict_every=predict_every,
            map_size=map_size,
            map_extent=map_extent,
            min_displacement=min_displacement,
            report_time=report_time,
        )
        gym.Wrapper.__init__(self, env)
        if fusion not in FUSIONS:
            raise ValueError(f"fusion: expected one of {FUSIONS}, got {fusion!r}")
        if not (isinstance(predict_every, int) and predict_every >= 1):
            raise ValueError(f"predict_every: expected an int >= 1, got {predict_every!r}")
        if not (isinstance(map_size, int) and map_size >= 2):
            raise ValueError(f"map_size: expected an int >= 2, got {map_size!r}")
        if not map_extent > 0 or not min_displacement >= 0:
            raise ValueError("map_extent, min_displacement: expected > 0 and >= 0")
        if not hasattr(env.unwrapped, "observed_state"):
            raise ValueError("env: expected a TissueRetraction environment (observed_state())")
        if predictor is None:
            from banet.predict import AttachmentPredictor

            predictor = AttachmentPredictor.from_pretrained(weights, device=device)
        if getattr(predictor, "region", "grid") != "grid":
            # The attachment map is read from the whole grid, which region="tissue" leaves NaN.
            raise ValueError("predictor: expected region='grid' (the map reads every cell)")
        self.predictor = predictor
        self.fusion = fusion
        self.predict_every = predict_every
        self.map_size = map_size
        self.map_extent = float(map_extent)
        self.min_displacement = float(min_displacement)
        self.report_time = bool(report_time)
        k = env.observation_space["tissue_visible"].shape[0]
        extra = {
            "attachment_points": spaces.Box(0.0, 1.0, shape=(k,), dtype=np.float32),
            "attachment_map": spaces.Box(0.0, 1.0, shape=(map_size * map_size,), dtype=np.float32),
        }
        self.observation_space = spaces.Dict({**env.observation_space.spaces, **extra})
        self._steps = 0

    # ------------------------------------------------------------------ fusion
    def _clear(self) -> None:
        self._nodes = None
        self._grid = None
        self._count = 0
        self._steps = 0

    def _predict(self) -> tuple[float, bool]:
        mesh, visible, displacement = self.env.unwrapped.observed_state()
        start = time.perf_counter()
        pred = self.predictor.predict(mesh, visible, displacement)
        seconds = time.perf_counter() - start
        nodes = np.clip(np.nan_to_num(pred.probabilities, nan=0.0), 0.0, 1.0)
        grid = np.clip(np.nan_to_num(pred.grid, nan=0.0), 0.0, 1.0)
        moved = np.linalg.norm(displacement[visible], axis=1) if visible.any() else np.zeros(0)
        informative = bool(moved.size and moved.max() > self.min_displacement)
        if informative:
            if self._count == 0 or self.fusion == "last":
                self._nodes, self._grid = nodes, grid
            elif self.fusion == "intersection":
                self._nodes = np.minimum(self._nodes, nodes)
                self._grid = np.minimum(self._grid, grid)
            else:
                w = 1.0 / (self._count + 1)
                self._nodes = (1 - w) * self._nodes + w * nodes
                self._grid = (1 - w) * self._grid + w * grid
            self._count += 1
        elif self._count == 0:
            self._nodes, self._grid = nodes, grid
        self._mesh = mesh
        return seconds, informative

    def _top_down(self) -> np.ndarray:
        from scipy.ndimage import map_coordinates

        placement = self.predictor.grid.place(self._mesh.nodes)
        x = self._mesh.nodes.astype(np.float64)
        centre = 0.5 * (x.min(axis=0) + x.max(axis=0))
        m = self.map_size
        offs = (np.arange(m) + 0.5) / m * self.map_extent - 0.5 * self.map_extent
        gx, gy = np.meshgrid(centre[0] + offs, centre[1] + offs, indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, centre[2])], axis=1)
        idx = placement.continuous_index(pts)
        top = self._grid.max(axis=2)
        values = map_coordinates(top, [idx[:, 0], idx[:, 1]], order=1, mode="constant", cval=0.0)
        return np.clip(values, 0.0, 1.0).astype(np.float32)

    def _augment(self, obs: dict, info: dict, seconds: float, predicted: bool) -> tuple:
        tracked = self.env.unwrapped._tracked
        obs = dict(obs)
        obs["attachment_points"] = self._nodes[tracked].astype(np.float32)
        obs["attachment_map"] = self._top_down()
        info = dict(info)
        info["banet_probabilities"] = self._nodes.astype(np.float32)
        if self.report_time:
            info["banet_seconds"] = float(seconds)
        info["banet_predicted"] = bool(predicted)
        info["banet_fused_count"] = int(self._count)
        return obs, info

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._clear()
        seconds, _ = self._predict()
        return self._augment(obs, info, seconds, True)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        seconds, predicted = 0.0, False
        if self._steps % self.predict_every == 0:
            seconds, _ = self._predict()
            predicted = True
        obs, info = self._augment(obs, info, seconds, predicted)
        return obs, reward, terminated, truncated, info
