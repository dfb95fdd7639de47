"""The pinhole projection and the one MuJoCo-to-OpenCV camera-axis convention.

Camera frames here are OpenCV: x right, y down, z forward, pixel (u, v) with the centre of
the top-left pixel at (0, 0). MuJoCo cameras look down their -z with y up. The two differ by
a half turn about the camera's x axis, a rotation that is its own inverse; these functions
are the only place that conversion is written.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "R_MJCAM_CVCAM",
    "mujoco_to_opencv",
    "opencv_to_mujoco",
    "T_world_cam_from_mujoco",
    "project",
]

# Rotation taking OpenCV camera axes to MuJoCo camera axes (and back: it is its own inverse).
R_MJCAM_CVCAM = np.diag([1.0, -1.0, -1.0])
R_MJCAM_CVCAM.setflags(write=False)


def mujoco_to_opencv(R_world_mjcam: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] of a MuJoCo camera (looks down -z, y up) to an OpenCV camera frame."""
    return np.asarray(R_world_mjcam, dtype=np.float64) @ R_MJCAM_CVCAM


def opencv_to_mujoco(R_world_cvcam: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] of an OpenCV camera frame to the MuJoCo camera looking the same way."""
    return np.asarray(R_world_cvcam, dtype=np.float64) @ R_MJCAM_CVCAM


def T_world_cam_from_mujoco(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """T_world_cam [4, 4] (OpenCV axes) from MuJoCo's `data.cam_xpos`, `data.cam_xmat` rows."""
    T = np.eye(4)
    T[:3, :3] = mujoco_to_opencv(np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3))
    T[:3, 3] = cam_xpos
    return T


def project(K: np.ndarray, T_cam_obj: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Project object-frame points xyz [N, 3] to pixels uv [N, 2] (OpenCV convention)."""
    p = np.asarray(xyz, dtype=np.float64) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]
