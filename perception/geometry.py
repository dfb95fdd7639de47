"""Pure rigid-body and pinhole geometry: transforms, look-at, projection.

OpenCV camera convention (x right, y down, z forward); 4x4 transforms `T_a_b` map frame-b
points into frame a. Nothing here knows about MuJoCo.
"""

from __future__ import annotations

import numpy as np

from perception.exceptions import InvalidInputError

__all__ = [
    "check_intrinsics",
    "look_at",
    "project",
    "transform",
    "invert",
    "make_T",
    "viewing_directions",
    "farthest_point_indices",
]


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """K as float64 [3, 3] pinhole intrinsics: finite, fx, fy > 0, last row [0, 0, 1] (a
    crop's intrinsics qualify). Raises InvalidInputError otherwise."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InvalidInputError(f"K must be finite [3, 3] intrinsics, got shape {K.shape}: {K}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-6:
        raise InvalidInputError(
            "K must be pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 "
            f"(pixels), got {K.tolist()}"
        )
    return K


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rigid transform [4, 4] from a rotation [3, 3] and a translation [3]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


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


def project(K: np.ndarray, T_cam_obj: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Project object-frame points xyz [N, 3] to pixels uv [N, 2] (OpenCV convention)."""
    p = np.asarray(xyz, dtype=np.float64) @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform [4, 4]."""
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def viewing_directions(T_cam_obj: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Unit directions [N, 3], in the object frame, from `center` [3] to the camera of each
    pose T_cam_obj [N, 4, 4] (or one [4, 4]: then [1, 3])."""
    T = np.asarray(T_cam_obj, dtype=np.float64).reshape(-1, 4, 4)
    eye = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])  # -R^T t
    d = eye - np.asarray(center, dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def farthest_point_indices(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices [min(n, N)] of points [N, D] by farthest-point sampling from `start`: each next
    one is the point farthest from those already taken (ties: the lowest index)."""
    pts = np.asarray(points, dtype=np.float64)
    picked = [int(start)]
    dist = np.linalg.norm(pts - pts[picked[0]], axis=1)
    for _ in range(min(n, len(pts)) - 1):
        i = int(dist.argmax())
        picked.append(i)
        dist = np.minimum(dist, np.linalg.norm(pts - pts[i], axis=1))
    return np.asarray(picked, dtype=np.int64)
