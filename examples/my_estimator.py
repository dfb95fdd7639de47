"""A complete pose estimator in one file, evaluated by boxgrasp with one command.

It estimates the target's translation from the depth inside its detection mask (the centroid
of the back-projected pixels, pushed back by half the box's depth) and takes the rotation of
the reference view whose silhouette is closest in aspect to the detection's: crude, but it
keeps the whole contract. Run from the repository root:

    PYTHONPATH=examples boxgrasp check my_estimator:CentroidEstimator
    PYTHONPATH=examples boxgrasp eval --estimator my_estimator:CentroidEstimator,rgbd \\
        --estimator-arg my_estimator:CentroidEstimator.push=0.5 --episodes 10 --out runs/mine

or serve it from its own process (its own environment) and evaluate it over the wire:

    PYTHONPATH=examples boxgrasp serve my_estimator:CentroidEstimator --port 8765
    boxgrasp eval --estimator ws://127.0.0.1:8765 --episodes 10 --out runs/mine-remote

An installed package declares it by name instead, in its pyproject.toml:

    [project.entry-points."boxgrasp.estimators"]
    centroid = "my_estimator:CentroidEstimator"
"""

from __future__ import annotations

import numpy as np

from perception.estimators import Estimator
from perception.estimators.base import check_query, stopwatch
from perception.record import ObjectRecord
from perception.types import PoseEstimate, Query, ReferenceView


class CentroidEstimator(Estimator):
    """Translation from the masked depth, rotation from the closest reference silhouette.

    push: the fraction of the box's smallest extent by which the centre lies behind the
    visible surface (0.5: half of it).
    """

    name = "centroid"

    def __init__(self, push: float = 0.5) -> None:
        self.push = float(push)

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """Per reference view, the aspect (width / height) of its mask's box; cached by
        registration in record.features["centroid"]."""
        aspects = []
        for v in views:
            rows, cols = np.nonzero(v.mask)
            aspects.append((np.ptp(cols) + 1) / (np.ptp(rows) + 1))
        return {"aspects": np.asarray(aspects, dtype=np.float64)}

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The pose of the query's target in its camera (T_cam_obj), or a failure; timings
        always hold the "total" milliseconds."""
        check_query(query, record)  # refuses what is no query (InvalidInputError)
        timings: dict[str, float] = {}
        with stopwatch(timings, "total"):
            T_or_reason = self._pose(query, record)
        if isinstance(T_or_reason, str):
            return PoseEstimate.failed(T_or_reason, timings)
        return PoseEstimate(T_or_reason, 0.5, timings_ms=timings)

    def _pose(self, query: Query, record: ObjectRecord) -> np.ndarray | str:
        if query.depth is None or query.detection.mask is None:
            return "centroid needs depth and a detection mask"
        v, u = np.nonzero(query.detection.mask & (query.depth > 0))
        if len(u) == 0:
            return "no depth reading on the target"
        z = query.depth[v, u].astype(np.float64)
        K = query.K
        p = np.array([((u - K[0, 2]) * z / K[0, 0]).mean(),
                      ((v - K[1, 2]) * z / K[1, 1]).mean(), z.mean()])  # fmt: skip
        p += p / np.linalg.norm(p) * self.push * float(np.min(record.box.extents))
        u0, v0, u1, v1 = query.detection.box_xyxy
        aspects = record.features.get(self.name, {}).get("aspects")
        if aspects is None or len(aspects) == 0:  # a record registered without this estimator
            best = 0
        else:
            best = int(np.argmin(np.abs(np.log(aspects * (v1 - v0) / (u1 - u0)))))
        T = np.eye(4)
        T[:3, :3] = record.T_cam_obj[best, :3, :3]
        T[:3, 3] = p - T[:3, :3] @ record.box.center
        return T
