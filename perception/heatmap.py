"""BoxDreamer corner heatmaps (numpy): synthesis from projected corners and decoding back.

Heatmap of corner i at pixel u (Yu et al., ICCV 2025, Sec. 3.1):
    H_i(u) = exp(-||u - c_i|| / s_i),   s_i = (r_i / 10)^2,
with r_i the distance (heatmap pixels) of corner i to the mean of the 8 projected corners.
Each channel is max-normalised to 1; a corner outside the heatmap is clamped to the border,
so it peaks there. Network targets are 2H - 1 in [-1, 1] (`heatmap_target`).

The torch versions for the network live in `perception.heatmap_torch`, so numpy users do not
import torch.
"""

from __future__ import annotations

import numpy as np

from perception.exceptions import InvalidInputError

__all__ = [
    "corner_heatmaps",
    "heatmap_target",
    "heatmap_spread",
    "decode_topk",
    "decode_soft_argmax",
    "TOPK",
    "MIN_SPREAD",
]

TOPK = 20  # pixels averaged per channel when decoding (BoxDreamer)
MIN_SPREAD = 0.25  # floor of s_i (pixels): the r_i = 0 guard, r_i < 5 px acts as 5 px


def _check_uv(uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim < 2 or uv.shape[-2:] != (8, 2):
        raise InvalidInputError(f"corners must be [..., 8, 2] pixels, got {uv.shape}")
    if not np.isfinite(uv).all():
        raise InvalidInputError("corners hold NaN or inf (a corner behind the camera?)")
    return uv


def heatmap_spread(uv: np.ndarray) -> np.ndarray:
    """Spread s_i [..., 8] (pixels) of each corner's heatmap from corners uv [..., 8, 2]."""
    uv = _check_uv(uv)
    r = np.linalg.norm(uv - uv.mean(axis=-2, keepdims=True), axis=-1)
    return np.maximum((r / 10.0) ** 2, MIN_SPREAD)


def corner_heatmaps(uv: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """Heatmaps [..., 8, H, W] float32 in (0, 1] of corners uv [..., 8, 2] (heatmap pixels).

    size: S (square) or (H, W). Corners outside the heatmap are clamped to its border; their
    spread s_i still comes from the unclamped corners.
    """
    uv = _check_uv(uv)
    h, w = (size, size) if np.isscalar(size) else size
    if h < 1 or w < 1:
        raise InvalidInputError(f"heatmap size must be positive, got {size}")
    spread = heatmap_spread(uv)[..., None, None]
    c = np.stack([np.clip(uv[..., 0], 0, w - 1), np.clip(uv[..., 1], 0, h - 1)], axis=-1)
    du = np.arange(w, dtype=np.float64) - c[..., 0, None]  # [..., 8, W]
    dv = np.arange(h, dtype=np.float64) - c[..., 1, None]  # [..., 8, H]
    d = np.sqrt(dv[..., :, None] ** 2 + du[..., None, :] ** 2)  # [..., 8, H, W]
    # Max-normalise in the exponent (the peak is the pixel nearest c_i): no underflow there.
    d_min = d.min(axis=(-2, -1), keepdims=True)
    return np.exp(-(d - d_min) / spread).astype(np.float32)


def heatmap_target(uv: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """Network target [..., 8, H, W] float32 in [-1, 1]: 2 * corner_heatmaps(uv, size) - 1."""
    return 2.0 * corner_heatmaps(uv, size) - 1.0


def _check_heatmaps(heatmaps: np.ndarray) -> np.ndarray:
    heatmaps = np.asarray(heatmaps)
    if heatmaps.ndim < 3:
        raise InvalidInputError(f"heatmaps must be [..., C, H, W], got {heatmaps.shape}")
    if not np.isfinite(heatmaps).all():
        raise InvalidInputError("heatmaps hold NaN or inf")
    return heatmaps


def decode_topk(heatmaps: np.ndarray, k: int = TOPK) -> np.ndarray:
    """Corners uv [..., C, 2] (pixels): per channel, the mean position of the k largest pixels.

    heatmaps: [..., C, H, W], any monotone scale ([0, 1] or [-1, 1]).
    """
    heatmaps = _check_heatmaps(heatmaps)
    h, w = heatmaps.shape[-2:]
    k = int(min(max(k, 1), h * w))
    flat = heatmaps.reshape(*heatmaps.shape[:-2], h * w)
    idx = np.argpartition(flat, h * w - k, axis=-1)[..., h * w - k :]
    return np.stack([(idx % w).mean(axis=-1), (idx // w).mean(axis=-1)], axis=-1)


def decode_soft_argmax(heatmaps: np.ndarray, temperature: float = 0.02) -> np.ndarray:
    """Corners uv [..., C, 2] (pixels): expected position under softmax(heatmap / temperature).

    heatmaps: [..., C, H, W]. The temperature is in heatmap units: 0.02 on [0, 1] maps is
    sharp enough that the wide tails of an exp(-d/s) map barely pull the estimate
    (0.05 biases corners near the border by more than a pixel).
    """
    heatmaps = _check_heatmaps(heatmaps).astype(np.float64)
    if not temperature > 0:
        raise InvalidInputError(f"temperature must be positive, got {temperature}")
    h, w = heatmaps.shape[-2:]
    logits = heatmaps.reshape(*heatmaps.shape[:-2], h * w) / temperature
    p = np.exp(logits - logits.max(axis=-1, keepdims=True))
    p /= p.sum(axis=-1, keepdims=True)
    p = p.reshape(heatmaps.shape)
    u = (p.sum(axis=-2) * np.arange(w)).sum(axis=-1)
    v = (p.sum(axis=-1) * np.arange(h)).sum(axis=-1)
    return np.stack([u, v], axis=-1)
