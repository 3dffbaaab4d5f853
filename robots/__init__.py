"""Kinematic models of the dVRK Patient Side Manipulator and the scene camera.

- `PSM`: batched forward/inverse kinematics, Jacobian and speed limits of a dVRK PSM with a
  Large Needle Driver, from the URDF generated out of the dVRK modified-DH table.
- `Camera`: pinhole model of a RealSense D435 depth stream, depth image <-> world points.

This package imports nothing from the rest of the toolkit.
"""

from robots.camera import (
    Camera,
    CameraIntrinsics,
    D435_DEPTH_640x480,
    D435_DEPTH_848x480,
    default_workspace_camera,
)
from robots.dh import JAW_LIMITS, PSM_DH, TOOL_TIP_LENGTH, DHJoint, dh_forward_kinematics
from robots.ik import IKResult
from robots.psm import (
    JOINT_NAMES,
    NUM_JOINTS,
    PSM,
    VelocityLimits,
    base_pose_from_port,
    tool_points,
)
from robots.psm_urdf import psm_urdf_path, psm_urdf_string

__all__ = [
    "JAW_LIMITS",
    "JOINT_NAMES",
    "NUM_JOINTS",
    "PSM",
    "PSM_DH",
    "TOOL_TIP_LENGTH",
    "Camera",
    "CameraIntrinsics",
    "D435_DEPTH_640x480",
    "D435_DEPTH_848x480",
    "DHJoint",
    "IKResult",
    "VelocityLimits",
    "base_pose_from_port",
    "default_workspace_camera",
    "dh_forward_kinematics",
    "psm_urdf_path",
    "psm_urdf_string",
    "tool_points",
]
