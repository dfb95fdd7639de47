"""Torch versions of the corner heatmaps and their decoding, for the network (differentiable).

Same definitions as `perception.heatmap` (the numpy reference): H_i(u) = exp(-||u - c_i|| /
s_i), s_i = max((r_i / 10)^2, MIN_SPREAD), corners clamped to the border, max-normalised.
"""

from __future__ import annotations

import torch

from perception.heatmap import MIN_SPREAD, TOPK

__all__ = ["corner_heatmaps", "heatmap_target", "soft_argmax", "decode_topk"]


def corner_heatmaps(uv: torch.Tensor, size: int | tuple[int, int]) -> torch.Tensor:
    """Heatmaps [..., 8, H, W] in (0, 1] of corners uv [..., 8, 2] (heatmap pixels)."""
    h, w = (size, size) if isinstance(size, int) else size
    r = torch.linalg.norm(uv - uv.mean(dim=-2, keepdim=True), dim=-1)
    spread = torch.clamp((r / 10.0) ** 2, min=MIN_SPREAD)[..., None, None]
    cu = uv[..., 0].clamp(0, w - 1)
    cv = uv[..., 1].clamp(0, h - 1)
    du = torch.arange(w, dtype=uv.dtype, device=uv.device) - cu[..., None]  # [..., 8, W]
    dv = torch.arange(h, dtype=uv.dtype, device=uv.device) - cv[..., None]  # [..., 8, H]
    d = torch.sqrt(dv[..., :, None] ** 2 + du[..., None, :] ** 2)
    d_min = d.flatten(-2).amin(dim=-1)[..., None, None]
    return torch.exp(-(d - d_min) / spread)


def heatmap_target(uv: torch.Tensor, size: int | tuple[int, int]) -> torch.Tensor:
    """Network target [..., 8, H, W] in [-1, 1]: 2 * corner_heatmaps(uv, size) - 1."""
    return 2.0 * corner_heatmaps(uv, size) - 1.0


def soft_argmax(heatmaps: torch.Tensor, temperature: float = 0.02) -> torch.Tensor:
    """Corners uv [..., C, 2] (pixels), differentiable: expectation under softmax(h / T).

    heatmaps: [..., C, H, W]; temperature in heatmap units (0.02 on [0, 1] maps; use 0.04 on
    [-1, 1] maps for the same sharpness).
    """
    h, w = heatmaps.shape[-2:]
    p = torch.softmax(heatmaps.flatten(-2) / temperature, dim=-1).unflatten(-1, (h, w))
    u = (p.sum(dim=-2) * torch.arange(w, dtype=p.dtype, device=p.device)).sum(dim=-1)
    v = (p.sum(dim=-1) * torch.arange(h, dtype=p.dtype, device=p.device)).sum(dim=-1)
    return torch.stack([u, v], dim=-1)


def decode_topk(heatmaps: torch.Tensor, k: int = TOPK) -> torch.Tensor:
    """Corners uv [..., C, 2] (pixels): mean position of the k largest pixels per channel."""
    h, w = heatmaps.shape[-2:]
    idx = heatmaps.flatten(-2).topk(min(k, h * w), dim=-1).indices
    return torch.stack([(idx % w).float().mean(dim=-1), (idx // w).float().mean(dim=-1)], dim=-1)
