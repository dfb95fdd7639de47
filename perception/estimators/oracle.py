"""The oracle: returns the ground-truth pose it was given. The upper bound for grasping.

`estimate(query, record)` as every estimator (`perception.estimators.base`); the image is
not looked at beyond the query's checks.

It needs ground truth from outside the image, and takes it explicitly: the query's `truth`
(every simulated query carries it: `perception.sim_query.query_from_camera`), or a pose
given at construction or with `set_ground_truth` before a query, which answers that one
query and then is gone, so a stale pose is never returned for the next one.
"""

from __future__ import annotations

import numpy as np

from geometry import project
from perception.estimators.base import Estimator, check_query, stopwatch
from perception.exceptions import InvalidInputError, PerceptionError
from perception.record import ObjectRecord
from perception.types import PoseEstimate, Query

__all__ = ["OracleEstimator"]


class OracleEstimator(Estimator):
    """Ground truth as an estimate (confidence 1, corners of the record's box projected)."""

    name = "oracle"

    def __init__(self, T_cam_obj: np.ndarray | None = None) -> None:
        self._T: np.ndarray | None = None
        if T_cam_obj is not None:
            self.set_ground_truth(T_cam_obj)

    def set_ground_truth(self, T_cam_obj: np.ndarray) -> None:
        """The true T_cam_obj [4, 4] of the next query's target."""
        T = np.asarray(T_cam_obj, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InvalidInputError(f"ground truth must be a finite [4, 4] pose, got {T.shape}")
        self._T = T.copy()

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The ground-truth pose given for this query (consumed), else the query's truth."""
        timings: dict[str, float] = {}
        with stopwatch(timings, "total"):
            check_query(query, record)
            T, self._T = (query.truth if self._T is None else self._T), None
            if T is None:
                raise PerceptionError(
                    "oracle has no ground truth for this query: build it with "
                    "perception.sim_query.query_from_camera (or Query(truth=T_cam_obj)), or "
                    "call set_ground_truth(T_cam_obj) before the estimate"
                )
            corners = project(query.K, T, record.box.corners())
        return PoseEstimate(T, 1.0, corners, timings)
