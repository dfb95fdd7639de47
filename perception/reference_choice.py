"""Which reference views the corner network sees: the most similar, or the nearest in direction.

A record holds M reference views; the network is fed K of them. `select_references` ranks them
by the similarity of their pooled descriptors to the query's (the first pass, before any pose);
`nearest_references` by how close their viewing direction is to a pose's (the second pass,
from the first pose, the choice the network is mostly trained with). See
`perception.estimators.boxdreamer` for the two passes.
"""

from __future__ import annotations

import numpy as np
import torch

from geometry import viewing_directions

__all__ = ["select_references", "nearest_references"]


def select_references(ref_pooled: torch.Tensor, query_pooled: torch.Tensor, k: int) -> torch.Tensor:
    """Indices [k] of the references most similar to the query: cosine similarity of masked,
    mean-pooled descriptors, ref_pooled [M, C] and query_pooled [C] (unit vectors), best
    first. k larger than M takes all M."""
    sim = ref_pooled.float() @ query_pooled.float()
    return torch.argsort(sim, descending=True)[: min(k, len(sim))]


def nearest_references(
    ref_T_cam_obj: np.ndarray,
    T_cam_obj: np.ndarray,
    center: np.ndarray,
    k: int,
    max_angle_deg: float | None = None,
) -> torch.Tensor:
    """Indices of the references whose viewing direction (about the box `center` [3], object
    frame) is nearest to that of the pose T_cam_obj [4, 4], nearest first, at most k:
    ref_T_cam_obj [M, 4, 4]. max_angle_deg: keep only views within this angle of it (but
    always the nearest one). The second pass of the estimator feeds these, the choice the
    network is mostly trained with, once a first pose exists."""
    dirs = viewing_directions(ref_T_cam_obj, center)
    cos = dirs @ viewing_directions(T_cam_obj, center)[0]
    order = np.argsort(-cos, kind="stable")[: min(k, len(dirs))]
    if max_angle_deg is not None:
        order = order[: max(1, int((cos[order] >= np.cos(np.radians(max_angle_deg))).sum()))]
    return torch.as_tensor(order.astype(np.int64))
