"""Rotation grids for pose search: icosphere viewpoints and the rotations that look along
them. Pure numpy; rotations are [..., 3, 3] matrices. Axis-angle and the geodesic angle are
`geometry.rotations`'."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["icosphere", "rotation_grid", "rotation_to"]


def icosphere(subdivisions: int) -> np.ndarray:
    """Unit vectors [V, 3] at the vertices of a subdivided icosahedron (12, 42, 162, 642)."""
    phi = (1.0 + 5.0**0.5) / 2.0
    v = [(-1, phi, 0), (1, phi, 0), (-1, -phi, 0), (1, -phi, 0), (0, -1, phi), (0, 1, phi),
         (0, -1, -phi), (0, 1, -phi), (phi, 0, -1), (phi, 0, 1), (-phi, 0, -1),
         (-phi, 0, 1)]  # fmt: skip
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
         (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
         (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]  # fmt: skip
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = list(f)
    for _ in range(subdivisions):
        midpoints: dict[tuple[int, int], int] = {}
        new = []
        for a, b, c in faces:
            ab, bc, ca = (_midpoint(verts, midpoints, i, j) for i, j in ((a, b), (b, c), (c, a)))
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.stack(verts)


def _midpoint(verts: list, midpoints: dict, a: int, b: int) -> int:
    """Index of the unit midpoint of edge (a, b), appended to verts the first time."""
    key = (min(a, b), max(a, b))
    if key not in midpoints:
        m = verts[a] + verts[b]
        verts.append(m / np.linalg.norm(m))
        midpoints[key] = len(verts) - 1
    return midpoints[key]


def _frame_looking_along(v: np.ndarray) -> np.ndarray:
    """R_cam_obj [V, 3, 3] of cameras whose direction to the object is -v [V, 3] (object
    frame), i.e. the object seen from direction v: row 3 of R is -v."""
    z = -v
    a = np.where(np.abs(z[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x = np.cross(a, z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def rotation_grid(subdivisions: int = 1, inplane: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(R [V * inplane, 3, 3], viewpoint index [V * inplane]): rotations R_cam_obj of an object
    seen along the optical axis from each icosphere viewpoint, turned about that axis by
    `inplane` equal steps."""
    views = icosphere(subdivisions)
    R0 = _frame_looking_along(views)
    ang = 2.0 * np.pi * np.arange(inplane) / inplane
    c, s = np.cos(ang), np.sin(ang)
    Rz = np.zeros((inplane, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    R = np.einsum("aij,vjk->vaik", Rz, R0).reshape(-1, 3, 3)
    return R, np.repeat(np.arange(len(views)), inplane)


def rotation_to(direction: np.ndarray) -> np.ndarray:
    """The rotation [3, 3] taking the optical axis (0, 0, 1) onto the unit `direction`."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, direction)
    s, c = np.linalg.norm(axis), float(direction @ z)
    if s < 1e-9:
        return np.eye(3)
    return cv2.Rodrigues(axis / s * np.arctan2(s, c))[0]
