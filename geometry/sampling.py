"""Viewpoints: the direction a camera sees an object from, and farthest-point sampling."""

from __future__ import annotations

import numpy as np

__all__ = ["viewing_directions", "farthest_point_indices"]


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
