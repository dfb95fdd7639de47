"""Reference choice: by pooled-descriptor similarity, and by viewing direction."""

from __future__ import annotations

import numpy as np
import torch

from perception.corner_net import pool_descriptors
from perception.reference_choice import nearest_references, select_references


def test_reference_choice_takes_the_most_similar_pooled_descriptors() -> None:
    desc = torch.nn.functional.normalize(torch.randn(6, 16, 8), dim=-1)
    pooled = pool_descriptors(desc, None, 4)
    idx = select_references(pooled, pooled[3], 2)
    assert idx[0].item() == 3 and len(idx) == 2
    # the mask decides which patches count: masking out all but patch 0 gives its descriptor
    mask = torch.zeros(1, 16, 16, dtype=torch.bool)
    mask[0, :4, :4] = True
    torch.testing.assert_close(pool_descriptors(desc[:1], mask, 4)[0], desc[0, 0])


def test_nearest_references_rank_views_by_viewing_direction_not_roll() -> None:
    from geometry import invert, look_at

    center = np.array([0.02, -0.01, 0.03])  # the box centre need not be the object origin
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(12, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    refs = np.stack([invert(look_at(center + 0.5 * d, center)) for d in dirs])
    # a query near view 4's direction, from farther away and rolled about its optical axis
    d = dirs[4] + 0.05 * rng.normal(size=3)
    T = invert(look_at(center + 0.9 * d / np.linalg.norm(d), center, up=rng.normal(size=3)))
    idx = nearest_references(refs, T, center, 3)
    assert idx.tolist()[0] == 4 and len(idx) == 3
    cos = dirs[idx.numpy()] @ (d / np.linalg.norm(d))
    assert (np.diff(cos) <= 1e-12).all()  # nearest first
    assert len(nearest_references(refs, T, center, 50)) == 12
    # an angle limit keeps the views within it, and always the nearest one
    within = np.degrees(np.arccos(np.clip(dirs @ (d / np.linalg.norm(d)), -1, 1))) <= 70.0
    assert len(nearest_references(refs, T, center, 12, 70.0)) == within.sum()
    assert nearest_references(refs, T, center, 5, 1e-3).tolist() == [4]
    assert len(nearest_references(refs, T, center, 5, 180.0)) == 5
