"""Phase 3 of an episode: one estimator's answer to a target's query, a failure as a reason.

`estimate_pose` asks an estimator for a pose (`estimate`, or `track` from a previous pose) and
turns every way it can fail (no view of the target, a `PerceptionError`, a failed
`PoseEstimate`) into a reason, never a raise: the episode records it as an infinite error, and
closed loop (`tasks.evaluation.closed_loop`) goes on without a new pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.estimators.base import Estimator
from perception.exceptions import PerceptionError
from perception.record import ObjectRecord
from perception.types import Query

__all__ = ["Estimate", "estimate_pose", "NOT_DETECTED"]

#: The failure of an estimate whose query has no detection (the detector found nothing): a
#: miss like any other failure, never skipped.
NOT_DETECTED = "not detected"


@dataclass(frozen=True, eq=False)
class Estimate:
    """Phase 3: one estimator's answer to a target's query (T_cam_obj None on failure)."""

    estimator: str
    T_cam_obj: np.ndarray | None
    confidence: float
    failure: str | None
    ms: float


def estimate_pose(
    estimator: Estimator,
    query: Query | None,
    record: ObjectRecord,
    T_prev: np.ndarray | None = None,
) -> tuple[np.ndarray | None, float, str | None]:
    """(T_cam_obj or None, confidence, failure reason or None) of one query (None: the
    detector found nothing: NOT_DETECTED); tracked from T_prev (T_cam_obj [4, 4]) when given."""
    if query is None:
        return None, 0.0, NOT_DETECTED
    try:
        if T_prev is None:
            est = estimator.estimate(query, record)
        else:
            est = estimator.track(query, record, T_prev)
    except PerceptionError as exc:
        return None, 0.0, f"{type(exc).__name__}: {exc}"
    if not est.ok:
        return None, 0.0, est.failure
    return np.asarray(est.T_cam_obj, dtype=np.float64), float(est.confidence), None
