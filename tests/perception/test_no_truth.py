"""No estimator but the oracle reads the truth: a query with its true pose removed
(`Query.truth = None`) gets the same estimate from each, bit for bit (docs/architecture.md,
"The truth that is left")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from perception.detection import detection_from_mask
from perception.estimators import estimator_names, make_estimator
from perception.estimators.base import REFINEMENTS, registration_features
from perception.references import register, render_query
from perception.types import Query
from scenes.procedural import TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer

# Every registered estimator but the oracle, alone and with each refinement.
NAMES = [
    name
    for base in estimator_names()
    if base != "oracle"
    for name in (base, *(base + suffix for suffix in REFINEMENTS))
]


@pytest.fixture(scope="module")
def scene():
    """A textured mug registered for every estimator, and two rendered queries carrying
    their true pose as a simulated query does (`perception.sim_query`)."""
    asset = make_object("mug", TEST_SEEDS[3])
    features = tuple(registration_features(NAMES))
    record = register(asset, 8, np.random.default_rng(0), features=features)
    with ObjectViewRenderer(asset, 256, 256) as r:
        views = [render_query(r, asset, np.random.default_rng([7, i])) for i in range(2)]
    queries = [
        Query(v.rgb, v.K, detection_from_mask(v.mask), v.depth, truth=v.T_cam_obj) for v in views
    ]
    return record, queries


def test_the_estimators_checked_are_every_non_oracle_one():
    assert {"rgbd", "matching", "boxdreamer"} <= set(NAMES)
    assert not any(n.startswith("oracle") for n in NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_an_estimate_without_the_query_s_truth_is_the_same(scene, name):
    record, queries = scene
    told, untold = make_estimator(name), make_estimator(name)  # no state shared between them
    for query in queries:
        assert query.truth is not None
        with_truth = told.estimate(query, record)
        blind = untold.estimate(dataclasses.replace(query, truth=None), record)
        assert with_truth.ok == blind.ok and with_truth.failure == blind.failure
        if with_truth.ok:
            np.testing.assert_array_equal(with_truth.T_cam_obj, blind.T_cam_obj)
            assert with_truth.confidence == blind.confidence


def test_the_oracle_does_read_it(scene):
    """The test can fail: the one estimator that reads the truth answers differently."""
    record, queries = scene
    query = queries[0]
    assert make_estimator("oracle").estimate(query, record).ok
    blind = dataclasses.replace(query, truth=None)
    with pytest.raises(Exception, match="ground truth"):
        make_estimator("oracle").estimate(blind, record)
