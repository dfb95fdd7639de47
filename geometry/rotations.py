"""Rotations: quaternions in MuJoCo's order, axis-angle, and the geodesic angle.

Quaternions are (w, x, y, z), MuJoCo's order, wherever they touch MuJoCo (scipy's is
(x, y, z, w)); the conversions call MuJoCo's own routines, so a quaternion written into a
model is exactly the one MuJoCo would compute. Rotations are [..., 3, 3] matrices.
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = [
    "quat_from_matrix",
    "matrix_from_quat",
    "rodrigues",
    "rotation_angle",
    "rotation_angle_deg",
]


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [4] (w, x, y, z) of a rotation matrix R [3, 3]."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return quat


def matrix_from_quat(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix [3, 3] of a quaternion [4] (w, x, y, z); MuJoCo normalises it."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.ascontiguousarray(quat, dtype=np.float64).reshape(4))
    return R.reshape(3, 3)


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices [H, 3, 3] of axis-angle vectors w [H, 3] (radians)."""
    theta = np.linalg.norm(w, axis=1)
    k = w / np.maximum(theta, 1e-12)[:, None]
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], (1.0 - np.cos(theta))[:, None, None]
    return np.eye(3) + s * Kx + c * (Kx @ Kx)


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angles [...] (radians, in [0, pi]) between rotations Ra and Rb [..., 3, 3]:
    the angle of Ra^T Rb, from its trace, trace(Ra^T Rb) = 1 + 2 cos(angle) (Huynh, "Metrics
    for 3D rotations", J. Math. Imaging Vis. 2009, metric Phi_6)."""
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """`rotation_angle` in degrees."""
    return np.degrees(rotation_angle(Ra, Rb))
