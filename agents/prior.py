"""The scene's prior on where a flap is attached, for plans made before any evidence.

A flap at rest shows nothing of its attachments (BA-Net reads them off a deformation), but the
scene does: the camera is set up facing the flap's free end, as a surgeon sets up the view of a
dissection (`dissect_env.envs.layout` turns every flap so), and the attached end lies on the
far side. The scripted policy probes there, and the test bench's BA-Net twins start from it.
"""

from __future__ import annotations

import numpy as np


def camera_prior(mesh, camera_position, share: float) -> np.ndarray:
    """(N,) bool the scene's prior on the attachments, for a plan made before any evidence.

    The camera is set up facing the flap's free end, as a surgeon sets up the view of a
    dissection (`dissect_env.envs.layout`), so the attached end lies on the far side: the prior
    is the underside nodes in the farthest `share` of the flap's extent along the camera's
    horizontal view direction (from `camera_position` to the flap's centre).
    """
    cam = np.asarray(camera_position, dtype=np.float64)
    if cam.shape != (3,) or not np.isfinite(cam).all():
        raise ValueError(f"camera_position: expected a finite (3,) point, got {camera_position!r}")
    x = mesh.nodes.astype(np.float64)
    view = 0.5 * (x.min(axis=0) + x.max(axis=0)) - cam
    view[2] = 0.0
    if np.linalg.norm(view) < 1e-9:
        raise ValueError(
            "camera_position: straight above the flap, the view has no horizontal direction "
            "to say which end is free"
        )
    along = x @ (view / np.linalg.norm(view))
    lo, hi = float(along.min()), float(along.max())
    return mesh.bottom_nodes() & (along >= hi - share * (hi - lo))


def camera_position(info: dict) -> np.ndarray:
    """The reset info's camera position (world m), or a clear error when it lacks one."""
    if "camera_position" not in info:
        raise ValueError("info: the scene's prior needs info['camera_position'] (reset info)")
    return np.asarray(info["camera_position"], dtype=np.float64)
