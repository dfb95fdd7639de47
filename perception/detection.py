"""Detections from an object's mask (in an instance segmentation, `seg == id`), with noise
that stands for a real detector.

Pure numpy/cv2: the mask can come from the sim or from anywhere else.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from geometry import check_number
from perception.exceptions import InvalidInputError
from perception.types import Detection

__all__ = ["detection_from_mask", "mask_box", "noisy_mask"]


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
    mask_noise_px: float = 0.0,
) -> Detection | None:
    """A Detection from a bool mask [H, W]; None if the mask is empty.

    box_jitter: standard deviation of each box edge's shift, as a fraction of the box's width
    (u edges) or height (v edges); needs `rng` when > 0. mask_erosion_px: erode the mask by
    this radius (kept as it was if erosion would empty it). with_mask: attach the mask.
    mask_noise_px: the mean distance (pixels) by which the returned mask's boundary is moved
    in or out, as a real detector's mask errs (`noisy_mask`); needs `rng` when > 0 and drawn
    after the box's jitter, so 0 draws nothing and gives the box and mask of no noise. The
    box stays the exact mask's extent plus `box_jitter`: a detector's box and mask are
    separate outputs, and this keeps the box's errors what `box_jitter` says. Erosion is
    applied to the noisy mask.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise InvalidInputError(f"mask must be [H, W] bool, got {mask.shape} {mask.dtype}")
    for name, value in (("box_jitter", box_jitter), ("mask_erosion_px", mask_erosion_px),
                        ("mask_noise_px", mask_noise_px)):  # fmt: skip
        check_number(value, name, 0, error=InvalidInputError)
    if mask_noise_px > 0 and with_mask and rng is None:
        raise InvalidInputError("mask_noise_px > 0 needs an rng (np.random.Generator)")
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
        if mask_noise_px > 0:
            out_mask = noisy_mask(mask, rng, mask_noise_px)
        if mask_erosion_px > 0:
            r = int(mask_erosion_px)
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            eroded = cv2.erode(out_mask.astype(np.uint8), kernel).astype(bool)
            out_mask = eroded if eroded.any() else out_mask
    return Detection(box_xyxy=box, mask=out_mask)


def noisy_mask(mask: np.ndarray, rng: np.random.Generator, noise_px: float) -> np.ndarray:
    """A new bool mask [H, W] whose boundary is that of `mask` [H, W] bool moved in and out by
    a spatially coherent random amount: `noise_px` pixels on average.

    The boundary moves by e(x) = noise_px * sqrt(pi / 2) * f(x), where f is white noise blurred
    to a correlation length of max(3, 2 noise_px) pixels and scaled to unit variance (clipped
    to +-3), so that E|e| = noise_px and neighbouring boundary pixels err together, as a real
    detector's mask does (a bulge here, a bite there). A pixel is in the new mask when its
    signed distance to the old boundary (negative inside, from distance transforms) is below
    e(x): erosion where e < 0, dilation where e > 0. Dilation is not confined to background:
    where another object touches the mask the new mask bleeds onto it, as a detector's does.
    Random draws cover the mask's box grown by the largest possible shift, so they depend on
    the mask and `noise_px` alone. Never empty for a non-empty mask (the mask is returned
    unchanged if the noise would empty it); an empty mask stays empty with no draws.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2 or mask.dtype != np.bool_:
        raise InvalidInputError(f"mask must be [H, W] bool, got {mask.shape} {mask.dtype}")
    check_number(noise_px, "mask noise", 0, what="a distance (px)", error=InvalidInputError)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(f"rng must be a np.random.Generator, got {type(rng).__name__}")
    extent = mask_box(mask)
    if noise_px == 0 or extent is None:
        return mask.copy()
    h, w = mask.shape
    amplitude = float(noise_px) * math.sqrt(math.pi / 2.0)
    reach = math.ceil(_NOISE_CLIP * amplitude) + 2
    # First and one-past-last pixel of the mask's extent (its edges lie on half pixels).
    u0, v0, u1, v1 = (int(x + 0.5) for x in extent)
    u0, v0 = max(u0 - reach, 0), max(v0 - reach, 0)
    u1, v1 = min(u1 + reach, w), min(v1 + reach, h)
    crop = mask[v0:v1, u0:u1].astype(np.uint8)
    # Pad by one background pixel so the distance inside reaches the crop's border too.
    padded = np.pad(crop, 1)
    inside = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    outside = cv2.distanceTransform(1 - padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    signed = np.where(crop > 0, 0.5 - inside, outside - 0.5)
    field = _smooth_unit_field(rng, crop.shape, max(3.0, 2.0 * float(noise_px)))
    out_crop = signed < amplitude * field
    if not out_crop.any():
        return mask.copy()
    out = np.zeros_like(mask)
    out[v0:v1, u0:u1] = out_crop
    return out


_NOISE_CLIP = 3.0  # the unit field is clipped to +-this many standard deviations


def _smooth_unit_field(rng: np.random.Generator, shape: tuple[int, int], corr_px: float):
    """Gaussian white noise [H, W] blurred with a Gaussian of `corr_px` pixels and rescaled to
    unit variance (the blur kernel's L2 norm), clipped to +-_NOISE_CLIP."""
    white = rng.standard_normal(shape).astype(np.float32)
    ksize = 2 * math.ceil(3.0 * corr_px) + 1
    g = cv2.getGaussianKernel(ksize, corr_px)[:, 0]
    blurred = cv2.sepFilter2D(white, -1, g, g, borderType=cv2.BORDER_REFLECT_101)
    return np.clip(blurred / float(np.sum(g**2)), -_NOISE_CLIP, _NOISE_CLIP)
