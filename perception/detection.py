"""Detections from an instance-segmentation image, with noise that stands for a real detector.

Pure numpy/cv2: the segmentation can come from the sim or from anywhere else.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from perception.exceptions import InvalidInputError
from perception.types import Detection

__all__ = ["detection_from_mask", "detections_from_segmentation", "mask_box"]


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """Continuous extent (u_min, v_min, u_max, v_max) [4] of a bool mask [H, W], or None if empty.

    Pixel-centre convention: a mask on columns a..b spans a - 0.5 .. b + 0.5.
    """
    rows, cols = np.any(mask, axis=1), np.any(mask, axis=0)
    if not rows.any():
        return None
    v0, v1 = np.flatnonzero(rows)[[0, -1]]
    u0, u1 = np.flatnonzero(cols)[[0, -1]]
    return np.array([u0 - 0.5, v0 - 0.5, u1 + 0.5, v1 + 0.5])


def detection_from_mask(
    mask: np.ndarray,
    rng: np.random.Generator | None = None,
    *,
    box_jitter: float = 0.0,
    mask_erosion_px: int = 0,
    with_mask: bool = True,
) -> Detection | None:
    """A Detection from a bool mask [H, W]; None if the mask is empty.

    box_jitter: standard deviation of each box edge's shift, as a fraction of the box's width
    (u edges) or height (v edges); needs `rng` when > 0. mask_erosion_px: erode the mask by
    this radius (kept as it was if erosion would empty it). with_mask: attach the mask.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise InvalidInputError(f"mask must be [H, W] bool, got {mask.shape} {mask.dtype}")
    if box_jitter < 0 or mask_erosion_px < 0:
        raise InvalidInputError(
            f"box_jitter and mask_erosion_px must be >= 0, got {box_jitter}, {mask_erosion_px}"
        )
    box = mask_box(mask)
    if box is None:
        return None
    if box_jitter > 0:
        if rng is None:
            raise InvalidInputError("box_jitter > 0 needs an rng (np.random.Generator)")
        w, h = box[2] - box[0], box[3] - box[1]
        box = box + rng.normal(0.0, box_jitter, 4) * np.array([w, h, w, h])
        # Keep a valid box of at least 2 px around the jittered centre.
        c = 0.5 * (box[:2] + box[2:])
        half = np.maximum(0.5 * (box[2:] - box[:2]), 1.0)
        box = np.concatenate([c - half, c + half])
    out_mask = None
    if with_mask:
        out_mask = mask
        if mask_erosion_px > 0:
            r = int(mask_erosion_px)
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            eroded = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
            out_mask = eroded if eroded.any() else mask
    return Detection(box_xyxy=box, mask=out_mask)


def detections_from_segmentation(
    segmentation: np.ndarray,
    ids: Iterable[int],
    rng: np.random.Generator | None = None,
    *,
    box_jitter: float = 0.0,
    mask_erosion_px: int = 0,
    min_pixels: int = 1,
    with_mask: bool = True,
) -> dict[int, Detection]:
    """Detections {id: Detection} for each id with at least `min_pixels` pixels in an instance
    segmentation image [H, W] (int ids). Noise as in `detection_from_mask`, drawn from `rng`
    in the order of `ids`."""
    seg = np.asarray(segmentation)
    if seg.ndim != 2 or not np.issubdtype(seg.dtype, np.integer):
        raise InvalidInputError(
            f"segmentation must be [H, W] integers, got {seg.shape} {seg.dtype}"
        )
    out = {}
    for i in ids:
        mask = seg == i
        if int(mask.sum()) < max(min_pixels, 1):
            continue
        det = detection_from_mask(
            mask, rng, box_jitter=box_jitter, mask_erosion_px=mask_erosion_px, with_mask=with_mask
        )
        if det is not None:
            out[int(i)] = det
    return out
