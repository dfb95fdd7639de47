"""A depth frame cut into segments: the support plane removed, the rest split at depth jumps.

`segment_frame(depth, K)` finds the plane most of the frame's depth lies on (the table:
`perception.pose_search.support_plane`, RANSAC with a fixed seed), keeps the readings that
stand above it (`Segments.foreground`), and labels the connected pieces of those readings
that no depth discontinuity crosses: an object standing in front of another, or beside it
at another depth, is cut from it along the jump between them. A piece is a candidate for a
detector to score, not an object: one object seen through a gap in an occluder is two
pieces, two objects touching at the same depth may be one.

Pure numpy / OpenCV: any depth camera's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.observation import depth_noise_m, support_plane

__all__ = ["JUMP_M", "JUMP_PER_M", "Segments", "back_project", "segment_frame"]

_STRIDE = 4
JUMP_M = 0.008  # `segment_frame`'s depth jump: this + JUMP_PER_M x depth + 4 x noise, metres
JUMP_PER_M = 0.015


@dataclass(frozen=True, eq=False)
class Segments:
    """A frame's segmentation.

    labels [H, W] int32: 0 off the foreground (no reading, the support plane or behind it, a
    depth jump), else the piece's label 1..n; areas [n + 1] pixels per label (areas[0]: the
    rest); foreground [H, W] bool: readings above the support plane; on_plane [H, W] bool:
    readings on it; plane [4] (n, d) with n . x + d > 0 on the camera's side, or None where
    no plane holds enough of the frame (then every reading is foreground); noise_m: the
    depth's noise (`depth_noise_m`); boxes [n + 1, 4] int64: each label's bounding box
    (column, row, width, height; OpenCV's component stats), or None.
    """

    labels: np.ndarray
    areas: np.ndarray
    foreground: np.ndarray
    on_plane: np.ndarray
    plane: np.ndarray | None
    noise_m: float
    boxes: np.ndarray | None = None

    @property
    def count(self) -> int:
        """Number of pieces n."""
        return len(self.areas) - 1


def back_project(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points [M, 3] of pixels (u, v) [M] at depths z [M] (metres), intrinsics K."""
    z = np.asarray(z, dtype=np.float64)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def _rays(shape: tuple[int, int], K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x / z [1, W] and y / z [H, 1] of each pixel's ray."""
    h, w = shape
    u = (np.arange(w, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0])
    v = (np.arange(h, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1])
    return u[None, :], v[:, None]


def segment_frame(
    depth: np.ndarray,
    K: np.ndarray,
    *,
    above_m: float = 0.004,
    jump_m: float = JUMP_M,
    jump_per_m: float = JUMP_PER_M,
) -> Segments:
    """Segments of a depth map [H, W] float32 metres (0: no reading) with intrinsics K.

    A reading is foreground where it stands more than max(above_m, 3 x noise) above the
    support plane (the plane through most of the frame's readings). Two 4-neighbours are
    cut apart where their depths differ by more than jump_m + jump_per_m x depth + 4 x noise
    (a surface seen at a grazing angle steps some millimetres per pixel; a jump between
    objects is centimetres)."""
    valid = depth > 0
    # The plane and the noise from every 4th reading each way (pixel (4i, 4j) is pixel
    # (i, j) of the same camera with its intrinsics divided by 4).
    sub = np.ascontiguousarray(depth[::_STRIDE, ::_STRIDE])
    noise = depth_noise_m(sub, sub > 0)
    K_sub = K.copy()
    K_sub[:2] /= _STRIDE
    plane = support_plane(
        sub, sub > 0, K_sub, 0, 0, np.zeros((1, 3)), tol=max(0.003, 2.0 * noise), min_share=0.2
    )
    if plane is None:
        height = np.full(depth.shape, np.inf, dtype=np.float32)
    else:
        ru, rv = _rays(depth.shape, K)
        n = plane.astype(np.float32)
        height = depth * (n[0] * ru + n[1] * rv + n[2]) + n[3]
    lift = max(above_m, 3.0 * noise)
    foreground = valid & (height > lift)
    on_plane = valid & (np.abs(height) <= lift)
    z = np.asarray(depth, dtype=np.float32)  # read only: a float32 depth is not copied
    tol = np.float32(jump_m + 4.0 * noise) + np.float32(jump_per_m) * z
    keep = foreground.copy()
    # A pixel whose neighbour below or to the right lies across a jump is dropped, so no
    # 4-connected path crosses a jump.
    dv = np.abs(z[1:, :] - z[:-1, :]) > np.minimum(tol[1:, :], tol[:-1, :])
    du = np.abs(z[:, 1:] - z[:, :-1]) > np.minimum(tol[:, 1:], tol[:, :-1])
    keep[:-1, :] &= ~(dv & foreground[1:, :])
    keep[:, :-1] &= ~(du & foreground[:, 1:])
    n, labels, stats, _ = cv2.connectedComponentsWithStats(keep.astype(np.uint8), connectivity=4)
    areas = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    areas[0] = 0
    boxes = stats[:, :4].astype(np.int64)
    labels = np.asarray(labels, dtype=np.int32)  # OpenCV's labels are int32 already
    return Segments(labels, areas, foreground, on_plane, plane, noise, boxes)
