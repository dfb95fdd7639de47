"""What the camera saw of the target, in the form the pose search reads it.

`observe` turns a query (RGB-D image, intrinsics, detection mask) and the record's box into an
`Observation`: the target's camera points and colours, a window of min-filtered depth for the
free-space test, where on that window the target may be (seen or hidden), and the support
plane it stands on (`support_plane`). `depth_noise_m` estimates a depth image's noise, and
decides whether the target's depth is averaged first (a sensor's, not a render's).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from perception.record import ObjectRecord
from perception.types import Query

__all__ = ["Observation", "observe", "support_plane", "depth_noise_m", "subsample"]


@dataclass(frozen=True, eq=False)
class Observation:
    """The query's masked depth: camera points [M, 3] with their colours [M, 3] float, and
    the min-filtered depth [h, w] (inf: no reading) of a window at (u0, v0) for free space."""

    points: np.ndarray
    colors: np.ndarray
    window: np.ndarray
    u0: int
    v0: int
    K: np.ndarray
    mask_window: np.ndarray  # [h, w] bool: the detection mask on the window
    allowed_uv: np.ndarray  # [2, h, w]: (u, v) window pixel nearest each where the target may be
    plane: np.ndarray | None = None  # [4] (n, d): the support, n . x + d > 0 on the camera's side
    noise_m: float = 0.0  # the depth's noise on the target (`depth_noise_m`)


def observe(
    query: Query, record: ObjectRecord, erode_px: int, smooth_above_m: float | None = None
) -> Observation | str:
    """The observation of the query's target, or why there is none. With smooth_above_m,
    depth whose noise (`depth_noise_m`) is above it is averaged over each reading's 5 x 5
    neighbours on the target before it is read."""
    mask = query.detection.mask
    depth = query.depth
    # The mask's box grown by the erosion and the 2 pixels read around the readings: the
    # same readings as over the whole frame, from a small part of it.
    r0, r1, c0, c1 = _grown_box(mask, max(erode_px, 2) + 1)
    valid = mask[r0:r1, c0:c1] & (depth[r0:r1, c0:c1] > 0)
    if erode_px > 0:
        k = 2 * erode_px + 1
        eroded = cv2.erode(valid.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        if eroded.sum() >= 10:
            valid = eroded
    v, u = np.nonzero(valid)
    if len(u) < 10:
        return f"no depth inside the detection mask ({len(u)} valid pixels; need 10)"
    rows = slice(max(v.min() - 2, 0), v.max() + 3)
    cols = slice(max(u.min() - 2, 0), u.max() + 3)
    on = valid[rows, cols].astype(np.float32)
    v, u = v + r0, u + c0
    rows = slice(rows.start + r0, rows.stop + r0)
    cols = slice(cols.start + c0, cols.stop + c0)
    z = depth[v, u].astype(np.float64)
    crop = depth[rows, cols].astype(np.float32)
    noise = depth_noise_m(crop, on > 0)
    if smooth_above_m is not None and noise > smooth_above_m:
        total = cv2.boxFilter(crop * on, -1, (5, 5), normalize=False)
        count = cv2.boxFilter(on, -1, (5, 5), normalize=False)
        z = (total / np.maximum(count, 1.0))[v - rows.start, u - cols.start].astype(np.float64)
    near = np.abs(z - np.median(z)) <= record.box.diagonal  # drop stray pixels behind or before
    u, v, z = u[near], v[near], z[near]
    K = query.K
    points = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    colors = query.rgb[v, u].astype(np.float64)
    h, w = depth.shape
    x0, y0, x1, y1 = query.detection.box_xyxy
    # Wide enough for the whole object where the detection shows only part of it.
    mu = mv = max(x1 - x0, y1 - y0) + 10
    u0, v0 = int(max(0, np.floor(x0 - mu))), int(max(0, np.floor(y0 - mv)))
    u1, v1 = int(min(w, np.ceil(x1 + mu) + 1)), int(min(h, np.ceil(y1 + mv) + 1))
    win = depth[v0:v1, u0:u1].astype(np.float32)
    win = np.where(win > 0, win, np.float32(np.inf))
    # A 5 x 5 minimum: the silhouette's own edge pixels must not count against the true pose.
    win = cv2.erode(win, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REPLICATE)
    mask_win = mask[v0:v1, u0:u1]
    # Where the target may be: on its mask, where nothing was read, or behind something that
    # stands in front of it (an occluder).
    allowed = mask_win | ~np.isfinite(win) | (win < np.median(z) - 0.01)
    av, au = distance_transform_edt(~allowed, return_distances=False, return_indices=True)
    around = depth[v0:v1, u0:u1] > 0
    around &= ~cv2.dilate(mask_win.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    plane = support_plane(
        depth[v0:v1, u0:u1], around, K, u0, v0, points, tol=max(0.003, 2.0 * noise)
    )
    allowed_uv = np.stack([au, av])
    return Observation(points, colors, win, u0, v0, K, mask_win, allowed_uv, plane, noise)


def _grown_box(mask: np.ndarray, grow: int) -> tuple[int, int, int, int]:
    """(row start, row stop, column start, column stop) of the box of mask [H, W] bool grown
    by `grow` pixels each way, within the image (an empty box for an empty mask)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return 0, 0, 0, 0
    cols = np.flatnonzero(mask[rows[0] : rows[-1] + 1].any(axis=0))
    h, w = mask.shape
    return (
        max(int(rows[0]) - grow, 0), min(int(rows[-1]) + 1 + grow, h),
        max(int(cols[0]) - grow, 0), min(int(cols[-1]) + 1 + grow, w),
    )  # fmt: skip


def support_plane(
    depth: np.ndarray,
    around: np.ndarray,
    K: np.ndarray,
    u0: int,
    v0: int,
    target: np.ndarray,
    *,
    tol: float = 0.003,
    min_share: float = 0.3,
    behind_tol: float = 0.01,
) -> np.ndarray | None:
    """The plane the target stands on, from the depth around it: the plane through most of
    the readings `around` [h, w] (a window of the depth at (u0, v0), the target's own pixels
    left out) within tol, found by RANSAC (a fixed seed: the same depth gives the same plane)
    and refit to its inliers, as (n, d) [4] with n . x + d > 0 on the camera's side. None
    where no plane holds min_share of the readings, or where more than 5 % of the target's
    points [M, 3] lie behind it by over behind_tol (a face in front of the target, not its
    support). The space behind a support is solid: the object cannot be there."""
    v, u = np.nonzero(around)
    if len(u) < 50:
        return None
    keep = subsample(len(u), 2000)
    u, v = u[keep] + u0, v[keep] + v0
    z = depth[v - v0, u - u0].astype(np.float64)
    x = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    rng = np.random.default_rng(0)
    tri = x[rng.integers(len(x), size=(128, 3))]  # [T, 3, 3]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    ok = length > 1e-9
    if not ok.any():
        return None
    n = n[ok] / length[ok, None]
    d = -(n * tri[ok, 0]).sum(axis=1)
    residual = x @ n.T  # [P, T]
    residual += d
    inliers = np.abs(residual, out=residual) < tol
    # count_nonzero down the columns: the same counts, several times faster than a bool sum.
    best = int(np.argmax(np.count_nonzero(inliers, axis=0)))
    on = inliers[:, best]
    if np.count_nonzero(on) < min_share * len(x):
        return None
    x_on = x[on]
    centre = x_on.mean(axis=0)
    normal = np.linalg.svd(x_on - centre, full_matrices=False)[2][2]
    offset = -float(normal @ centre)
    if offset < 0:  # the camera, at the origin, on the positive side
        normal, offset = -normal, -offset
    if np.mean(target @ normal + offset < -behind_tol) > 0.05:
        return None
    return np.append(normal, offset)


def depth_noise_m(depth: np.ndarray, valid: np.ndarray) -> float:
    """The noise of the depth over the pixels `valid` [H, W] bool, as a standard deviation
    (metres): the median absolute difference of each reading from the mean of its four
    neighbours (where all are valid), scaled for a Gaussian (x 1.4826 / sqrt(1.25)). Smooth
    surfaces give nearly 0 (a plane exactly 0); the median ignores the few creases and
    self-occlusion edges inside a mask."""
    d = depth.astype(np.float64)
    ok = valid[1:-1, 1:-1] & valid[:-2, 1:-1] & valid[2:, 1:-1] & valid[1:-1, :-2] & valid[1:-1, 2:]
    if ok.sum() < 10:
        return 0.0
    around = 0.25 * (d[:-2, 1:-1] + d[2:, 1:-1] + d[1:-1, :-2] + d[1:-1, 2:])
    residual = np.abs(d[1:-1, 1:-1] - around)[ok]
    return float(1.4826 / np.sqrt(1.25) * np.median(residual))


def subsample(n_total: int, n: int) -> np.ndarray:
    """n (or all) indices spread evenly over range(n_total): deterministic."""
    if n_total <= n:
        return np.arange(n_total)
    return np.linspace(0, n_total - 1, n).round().astype(np.intp)
