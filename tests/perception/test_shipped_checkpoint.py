"""The shipped corner-network checkpoint: it loads as the estimator's default, and on unseen
objects its corners are placed better than any fixed layout could place them.

The issue's stronger test, a pose within ADD-0.1d on an easy unoccluded query, is not here:
the shipped weights do not reach it (see perception/checkpoints/MODEL_CARD.md), and the test
was not weakened into one they pass. This one guards what they do reach, so a damaged, stale
or untrained file fails it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.corner_net import CONFIGS, CornerNet, load_weights, select_references
from perception.estimators.boxdreamer import DEFAULT_CHECKPOINT
from perception.training.evaluate import samples_reference_cache
from perception.training.synthetic import (
    SyntheticConfig,
    render_object_samples,
    sample_training_object,
)

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")


@pytest.fixture(scope="module")
def unseen():
    """Unoccluded queries of 8 objects of the test split of generator seeds (never trained
    on), with the 16-view database registration would give."""
    cfg = SyntheticConfig(
        queries_per_object=8, occlusion_prob=0.0, truncation_prob=0.0, masking_prob=0.0
    )
    rng = np.random.default_rng(2026)
    return [
        render_object_samples(sample_training_object(rng, "test"), cfg, rng, augment=False)
        for _ in range(8)
    ]


@torch.no_grad()
def _corner_errors(net: CornerNet, objects: list) -> tuple[np.ndarray, np.ndarray]:
    """Corner error [Q] (crop px, mean over corners) of the network with 5 references chosen
    as the estimator chooses them, and of the best fixed layout: the mean of these very
    queries' true corners (an oracle constant)."""
    s = net.cfg.image_size
    pred, truth = [], []
    for o in objects:
        cache = samples_reference_cache(net, o)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feats, desc = net.encode(torch.from_numpy(o.query_rgb))
            pooled = net.view_embedding(feats, desc, torch.from_numpy(o.query_mask))
            for i in range(len(feats)):
                idx = select_references(cache.pooled, pooled[i], 5)
                _, uv = net.decode(feats[i : i + 1], desc[i : i + 1], cache.select(idx))
                pred.append(uv[0].float().numpy())
                truth.append(np.clip(o.query_uv[i], 0, s - 1))
    pred, truth = np.array(pred), np.array(truth)
    layout = truth.mean(0)
    return (
        np.linalg.norm(pred - truth, axis=2).mean(1),
        np.linalg.norm(layout - truth, axis=2).mean(1),
    )


def test_shipped_checkpoint_is_the_small_config_and_loads() -> None:
    net = load_weights(DEFAULT_CHECKPOINT)
    assert net.cfg == CONFIGS["small"]
    assert all(torch.isfinite(p).all() for p in net.parameters())


def test_shipped_corners_beat_the_best_fixed_layout_on_unseen_objects(unseen) -> None:
    net = load_weights(DEFAULT_CHECKPOINT).eval()
    torch.manual_seed(0)
    untrained = CornerNet(CONFIGS["small"]).eval()
    err, layout_err = _corner_errors(net, unseen)
    err_untrained, _ = _corner_errors(untrained, unseen)
    runs = {"shipped": err, "untrained": err_untrained, "layout": layout_err}
    medians = {k: float(np.median(v)) for k, v in runs.items()}
    print("median corner px:", medians)
    assert medians["shipped"] < 0.7 * medians["layout"]  # measured: 16.8 against 30.2 px
    assert medians["untrained"] > 0.9 * medians["layout"]  # the bar is not trivial
