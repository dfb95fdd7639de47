"""Overlay images: 3D boxes drawn over a view, ground truth green and estimate blue, as in the
BoxDreamer paper's qualitative figure."""

from __future__ import annotations

import cv2
import numpy as np

from geometry import project
from perception.box import Box3D

__all__ = ["GREEN", "BLUE", "RED", "draw_box", "box_overlay"]

GREEN = (40, 220, 60)
BLUE = (40, 110, 255)
RED = (230, 40, 40)

# Box edges as corner index pairs (docs/architecture.md corner order): bottom ring, top ring,
# pillars.
_EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)  # fmt: skip


def draw_box(
    rgb: np.ndarray,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    box: Box3D,
    color: tuple[int, int, int],
    thickness: int = 2,
    scale: float = 1.0,
) -> np.ndarray:
    """`rgb` [H, W, 3] uint8 (drawn in place and returned) with the edges of `box` under
    T_cam_obj [4, 4] projected with K [3, 3]; coordinates are multiplied by `scale` (an image
    resized by that factor). Nothing is drawn for a box with a corner behind the camera."""
    corners = box.corners()
    z = (corners @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3])[:, 2]
    if np.any(z <= 1e-4):
        return rgb
    uv = project(K, T_cam_obj, corners) * scale
    shift = 4  # sub-pixel precision of cv2.line
    pts = np.rint(uv * (1 << shift)).astype(np.int64)
    limit = 1 << 28  # keep far-off corners from overflowing cv2's int coordinates
    pts = np.clip(pts, -limit, limit)
    for a, b in _EDGES:
        cv2.line(rgb, tuple(map(int, pts[a])), tuple(map(int, pts[b])), color, thickness,
                 cv2.LINE_AA, shift)  # fmt: skip
    return rgb


def box_overlay(
    rgb: np.ndarray,
    K: np.ndarray,
    T_gt: np.ndarray,
    box_gt: Box3D,
    T_est: np.ndarray | None,
    box_est: Box3D,
    *,
    label: str = "",
    margin: float = 0.6,
    height: int = 320,
) -> np.ndarray:
    """A crop [height, W, 3] uint8 around the true box (grown by `margin` of its size each way)
    of `rgb`, with the true box green and the estimate blue (a red label when T_est is None)."""
    H, W = rgb.shape[:2]
    uv = project(K, T_gt, box_gt.corners())
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    side = max(float((hi - lo).max()) * (1.0 + 2.0 * margin), 48.0)
    c = 0.5 * (lo + hi)
    x0 = int(np.clip(round(c[0] - side / 2), 0, max(W - 1, 0)))
    y0 = int(np.clip(round(c[1] - side / 2), 0, max(H - 1, 0)))
    x1 = int(np.clip(round(c[0] + side / 2), x0 + 1, W))
    y1 = int(np.clip(round(c[1] + side / 2), y0 + 1, H))
    s = height / (y1 - y0)
    crop = cv2.resize(
        np.ascontiguousarray(rgb[y0:y1, x0:x1]),
        (max(1, round((x1 - x0) * s)), height),
        interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA,
    )
    K_crop = K.copy()
    K_crop[0, 2] -= x0
    K_crop[1, 2] -= y0
    if T_est is not None:
        draw_box(crop, K_crop, T_est, box_est, BLUE, thickness=3, scale=s)
    # Ground truth on top and thinner, so it stays visible where the estimate coincides.
    draw_box(crop, K_crop, T_gt, box_gt, GREEN, thickness=1, scale=s)
    if label:
        color = (255, 255, 255) if T_est is not None else RED
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        band = crop[: th + 12, : tw + 12]
        band[:] = (0.35 * band).astype(np.uint8)
        cv2.putText(crop, label, (6, th + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
    return crop
