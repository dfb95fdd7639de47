"""The shipped corner-network checkpoint: it loads as the estimator's default, on unseen
objects its corners are placed better than any fixed layout could place them, and on the
easiest query there is (a registered view itself, unoccluded, among its references) PnP on
its corners lands within ADD(S)-0.1d on a fair share of views.

On unoccluded queries from random viewpoints the shipped weights reach ADD(S)-0.1d on only
about 17 % (perception/checkpoints/MODEL_CARD.md); these tests guard what they do reach, so a
damaged, stale or untrained file fails them.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.corner_net import CONFIGS, CornerNet, load_weights
from perception.estimators.boxdreamer import DEFAULT_CHECKPOINT
from perception.metrics import add, adds
from perception.pnp import solve_pnp
from perception.reference_choice import nearest_references, select_references
from perception.training.evaluate import samples_reference_cache
from perception.training.synthetic import (
    SyntheticConfig,
    render_object_samples,
    sample_training_object,
)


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


def test_the_checkpoint_is_shipped() -> None:
    """The weights are part of the project (the estimator's default): missing is a failure."""
    assert DEFAULT_CHECKPOINT.is_file(), f"the shipped checkpoint {DEFAULT_CHECKPOINT} is missing"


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


@torch.no_grad()
def _registered_view_hits(net: CornerNet, objects: list) -> np.ndarray:
    """ADD(S)-0.1d hit [V] for every database view used as the query, with the 5 views
    nearest to it in viewing direction (itself first) as references."""
    hits = []
    for o in objects:
        corners = o.corners_obj[0]
        cache = samples_reference_cache(net, o)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feats, desc = net.encode(torch.from_numpy(o.ref_rgb))
            for j in range(len(feats)):
                idx = nearest_references(o.ref_T, o.ref_T[j], corners.mean(0), 5)
                _, uv = net.decode(feats[j : j + 1], desc[j : j + 1], cache.select(idx))
                res = solve_pnp(corners, uv[0].double().numpy(), o.ref_K[j])
                e = (adds if o.symmetric else add)(o.points, o.ref_T[j], res.T_cam_obj)
                hits.append(res.ok and e < 0.1 * o.diameter)
    return np.array(hits)


def test_a_registered_view_as_the_query_gives_poses_within_add_01d(unseen) -> None:
    net = load_weights(DEFAULT_CHECKPOINT).eval()
    torch.manual_seed(0)
    untrained = CornerNet(CONFIGS["small"]).eval()
    hits = _registered_view_hits(net, unseen)
    rate, rate_untrained = hits.mean(), _registered_view_hits(untrained, unseen).mean()
    print(
        f"ADD(S)-0.1d on {len(hits)} registered views: {rate:.3f} (untrained {rate_untrained:.3f})"
    )
    assert rate >= 0.1  # measured 0.24 over the 512 views of 32 other unseen objects
    assert rate_untrained < 0.05
