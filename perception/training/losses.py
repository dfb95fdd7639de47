"""Losses of the corner network (Yu et al., ICCV 2025, Sec. 3.3, plus a correspondence term).

- coarse: SmoothL1 between predicted and target heatmaps, both in [-1, 1];
- fine: lambda x L1 between soft-argmax corners and the true corners clamped into the crop
  (coordinates divided by the crop size), the same decode the estimator uses;
- spread (optional, weight 0 by default): |log| of the ratio of the soft-argmax corners' RMS
  spread about their mean to the true (clamped) corners', so that uncertainty does not pull
  the corners towards their mean, which shrinks the box and puts PnP's pose too far away;
- correspondence: InfoNCE of each query patch descriptor against all N x P reference patch
  descriptors, positives from depth and poses (any reference patch that sees the same surface
  point). It gives the encoder matching gradient from the first step, which is what the
  from-scratch prototype lacked.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from perception.corner_net import CornerNetOutput
from perception.heatmap_torch import heatmap_target

__all__ = ["LossWeights", "corner_losses", "correspondence_nce"]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms; `nce_temperature` scales descriptor cosine similarities."""

    heatmap: float = 1.0
    corners: float = 2.0
    correspondence: float = 0.5
    spread: float = 0.0
    nce_temperature: float = 0.1


def correspondence_nce(
    query_desc: torch.Tensor, ref_desc: torch.Tensor, corr: torch.Tensor, temperature: float
) -> torch.Tensor:
    """Multi-positive InfoNCE. query_desc [B, P, C], ref_desc [B, N, P, C] unit vectors;
    corr [B, P, N] long (reference patch index per reference, -1 none) -> scalar (0 when no
    query patch has a positive)."""
    b, n, p, c = ref_desc.shape
    logits = query_desc @ ref_desc.reshape(b, n * p, c).transpose(1, 2) / temperature
    target = torch.zeros(b, p, n * p, dtype=torch.bool, device=logits.device)
    valid = corr >= 0
    flat = (torch.arange(n, device=corr.device) * p)[None, None] + corr.clamp(min=0)
    target.scatter_(2, flat, valid)
    has_pos = target.any(-1)
    if not has_pos.any():
        return logits.sum() * 0.0
    log_p = torch.log_softmax(logits, dim=-1)
    pos = torch.logsumexp(log_p.masked_fill(~target, float("-inf")), dim=-1)
    return -(pos[has_pos]).mean()


def corner_losses(
    out: CornerNetOutput,
    query_uv: torch.Tensor,
    corr: torch.Tensor,
    weights: LossWeights = LossWeights(),
) -> dict[str, torch.Tensor]:
    """Loss terms and their weighted sum ("total"). query_uv [B, 8, 2] true corners (crop
    pixels, may lie outside the crop); corr [B, P, N] long."""
    size = out.heatmaps.shape[-1]
    target = heatmap_target(query_uv.float(), size)
    coarse = F.smooth_l1_loss(out.heatmaps.float(), target)
    fine = (out.corners - query_uv.clamp(0, size - 1)).abs().mean() / size
    terms = {"heatmap": coarse, "corners": fine}
    total = weights.heatmap * coarse + weights.corners * fine
    if weights.spread > 0:
        truth = query_uv.float().clamp(0, size - 1)
        ratio = torch.log(_spread(out.corners.float())) - torch.log(_spread(truth))
        terms["spread"] = ratio.abs().mean()
        total = total + weights.spread * terms["spread"]
    if out.ref_desc is not None and weights.correspondence > 0:
        nce = correspondence_nce(out.query_desc, out.ref_desc, corr, weights.nce_temperature)
        terms["correspondence"] = nce
        total = total + weights.correspondence * nce
    terms["total"] = total
    return terms


def _spread(uv: torch.Tensor) -> torch.Tensor:
    """RMS distance [B] of corners uv [B, 8, 2] from their mean (at least 1e-3 px)."""
    d2 = ((uv - uv.mean(1, keepdim=True)) ** 2).sum(-1).mean(1)
    return d2.clamp_min(1e-6).sqrt()
