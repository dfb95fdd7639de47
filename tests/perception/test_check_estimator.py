"""`check_estimator` passes the built-in estimators and names the faults of broken ones."""

from __future__ import annotations

import numpy as np
import pytest

from perception.check import check_estimator
from perception.estimators import Estimator
from perception.estimators.base import check_query
from perception.exceptions import EstimatorCheckError
from perception.types import PoseEstimate


@pytest.mark.parametrize("name", ["oracle", "rgbd", "matching", "boxdreamer"])
def test_the_built_in_estimators_keep_the_contract(name):
    report = check_estimator(name, n_queries=1)
    assert report.ok, str(report)
    assert report.timings_ms["estimate"] > 0 or name == "oracle"
    if name == "oracle":
        assert "rotation error 0.0 deg" in " ".join(report.notes)


class Sloppy(Estimator):
    """Breaks the contract four ways: a scaled rotation, global randomness, a raise on an
    RGB-only query, and no check of its inputs."""

    name = "sloppy"

    def estimate(self, query, record):
        if query.depth is None:
            raise ValueError("no depth")
        T = np.eye(4)
        T[:3, :3] *= 2.0
        T[2, 3] = np.random.uniform(0.4, 0.6)  # noqa: NPY002 (the fault under test)
        return PoseEstimate(T, 1.5, timings_ms={"total": 1.0})


class Careful(Sloppy):
    name = "careful"

    def estimate(self, query, record):
        check_query(query, record)
        T = np.eye(4)
        T[2, 3] = 0.5
        return PoseEstimate(T, 0.5, timings_ms={"total": 1.0})


def test_a_broken_estimator_s_faults_are_named():
    with pytest.raises(EstimatorCheckError) as info:
        check_estimator(Sloppy(), n_queries=1)
    text = str(info.value)
    for words in [
        "not a rigid transform",
        "confidence 1.5 is not in [0, 1]",
        "different answers: an estimator must be deterministic",
        "without depth (an RGB-only camera) raised ValueError",
        "a tuple instead of a Query raised AttributeError",
        "a detection box off the image was accepted",
    ]:
        assert words in text, (words, text)
    report = check_estimator(Careful(), n_queries=1)
    assert report.ok, str(report)
