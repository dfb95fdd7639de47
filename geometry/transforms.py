"""Rigid transforms as 4x4 arrays, and the look-at camera pose.

A transform `T_a_b` [4, 4] maps points in frame b into frame a (`p_a = T_a_b @ p_b`), so
`compose(T_a_b, T_b_c)` is `T_a_c`. Camera frames are OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

__all__ = ["make_T", "invert", "compose", "transform", "look_at"]


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transform [4, 4] from a rotation [3, 3] and a translation [3]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform [4, 4]: T_b_a from T_a_b."""
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def compose(*Ts: np.ndarray) -> np.ndarray:
    """The product of rigid transforms [4, 4], left to right: compose(T_a_b, T_b_c) = T_a_c."""
    if not Ts:
        return np.eye(4)
    out = np.asarray(Ts[0], dtype=np.float64)
    for T in Ts[1:]:
        out = out @ T
    return out


def transform(T_a_b: np.ndarray, xyz_b: np.ndarray) -> np.ndarray:
    """Map points xyz_b [N, 3] in frame b to frame a."""
    return np.asarray(xyz_b, dtype=np.float64) @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam [4, 4] (OpenCV axes) of a camera at `eye` looking at `target`.

    `up` is the world direction that appears up in the image (it must not be parallel to
    the viewing direction; then another axis is chosen).
    """
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(z, up) / np.linalg.norm(up)) > 0.999:
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)  # image y points down (y = z x x), so "up" ends up along -y
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T
