"""Any boxgrasp estimator behind the remote protocol (what `boxgrasp serve NAME` runs).

`Served(make_estimator(name), name)` turns each "register" into an ObjectRecord (the record
arrays the client sent, the corner heatmaps computed again as registration computes them)
whose features its estimator prepares from the sent views, and each "estimate" / "track" into
a `perception.types.Query`, so that the estimator answers exactly as it does in process.
"""

from __future__ import annotations

import json
from collections import OrderedDict

import numpy as np

from geometry import project
from perception.box import Box3D
from perception.estimators.base import (
    Estimator,
    make_estimator,
    registration_features,
    split_refinements,
)
from perception.exceptions import InvalidInputError, PerceptionError
from perception.heatmap import corner_heatmaps
from perception.record import ObjectRecord
from perception.remote.protocol import ProtocolError, ServedEstimator
from perception.symmetry import Symmetry
from perception.types import Detection, PoseEstimate, Query, ReferenceView

__all__ = ["Served", "ServedDetector", "MAX_OBJECTS"]

MAX_OBJECTS = 64  # registrations kept (least recently used dropped: the client registers again)


class Served(ServedEstimator):
    """The estimator `estimator` (called `name`, built with `settings`) as a
    `perception.remote.protocol.ServedEstimator`. Bad registrations and queries are
    ProtocolErrors (answered "bad_request"); the estimator's failures are failed results."""

    def __init__(self, estimator: Estimator, name: str, settings: dict | None = None) -> None:
        self.estimator = estimator
        self.name = name
        self.settings = dict(settings or {})
        self.can_track = type(estimator).track is not Estimator.track
        base = split_refinements(name)[0]
        # An estimator may say so itself (a `needs_depth` attribute); rgbd and "+rgbd" do.
        self.needs_depth = bool(
            getattr(estimator, "needs_depth", base == "rgbd" or name.endswith("+rgbd"))
        )
        # What registration caches for this estimator: its own features (this instance) and
        # those of the estimators its refinements need ("+rgbd": the fused model).
        self._features = [
            estimator if f == name else make_estimator(f, **(self.settings if f == base else {}))
            for f in registration_features([name])
        ]
        self._records: OrderedDict[str, ObjectRecord] = OrderedDict()

    def register(self, key: str, registration: dict) -> None:
        views, record = _record(registration)
        for source in self._features:
            record = record.with_features(source.feature_key, source.prepare(views, record))
        self._records[key] = record
        self._records.move_to_end(key)
        while len(self._records) > MAX_OBJECTS:
            self._records.popitem(last=False)

    def _record(self, key: str) -> ObjectRecord:
        record = self._records.get(key)
        if record is None:
            raise KeyError(key)
        self._records.move_to_end(key)
        return record

    def estimate(self, key: str, query: dict) -> dict:
        record = self._record(key)
        return _result(self.estimator.estimate(_query(query), record))

    def track(self, key: str, query: dict, T_prev: np.ndarray) -> dict:
        record = self._record(key)
        return _result(self.estimator.track(_query(query), record, T_prev.astype(np.float64)))


class ServedDetector(ServedEstimator):
    """The detector `detector` (called `name`) behind the protocol's "register" and
    "detect"; estimate and track are refused (it is no estimator)."""

    def __init__(self, detector: object, name: str, settings: dict | None = None) -> None:
        self.detector = detector
        self.name = name
        self.settings = dict(settings or {})
        self.needs_depth = bool(getattr(detector, "needs_depth", False))
        self._records: OrderedDict[str, ObjectRecord] = OrderedDict()

    def register(self, key: str, registration: dict) -> None:
        self._records[key] = _record(registration)[1]
        self._records.move_to_end(key)
        while len(self._records) > MAX_OBJECTS:
            self._records.popitem(last=False)

    def detect(self, key: str, query: dict, prior: np.ndarray | None) -> list[dict]:
        from perception.detectors.base import Frame

        record = self._records.get(key)
        if record is None:
            raise KeyError(key)
        depth = query.get("depth")
        try:
            frame = Frame(
                _get(query, "rgb", "frame", np.uint8, 3),
                _get(query, "K", "frame", np.float64, 2),
                None if depth is None else _get(query, "depth", "frame", np.float32, 2),
            )
        except InvalidInputError as exc:
            raise ProtocolError(f"frame does not make a Frame ({exc})") from exc
        found = self.detector.detect(frame, record, prior=prior)
        return [
            {
                "box_xyxy": np.asarray(d.box_xyxy, np.float64),
                "mask": d.mask,
                "score": float(d.score),
            }
            for d in found
        ]

    def estimate(self, key: str, query: dict) -> dict:
        raise ProtocolError(f"{self.name} is a detector: send detect, not estimate")


def _get(d: dict, key: str, what: str, dtype: type | None = None, ndim: int | None = None):  # noqa: ANN202
    if key not in d:
        raise ProtocolError(f"{what} lacks {key!r}")
    a = d[key]
    if dtype is not None:
        if (
            not isinstance(a, np.ndarray)
            or a.dtype != dtype
            or (ndim is not None and a.ndim != ndim)
        ):
            got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
            raise ProtocolError(
                f"{what} {key!r} must be a {ndim}-d {np.dtype(dtype)} array, got {got}"
            )
    return a


def _record(reg: dict) -> tuple[list[ReferenceView], ObjectRecord]:
    """The reference views and the ObjectRecord of a registration message (see
    docs/remote_estimator.md)."""
    raw = reg.get("views")
    if not isinstance(raw, list) or not raw:
        raise ProtocolError("registration needs 'views', a non-empty list")
    try:
        views = [
            ReferenceView(
                rgb=_get(v, "rgb", "view", np.uint8, 3),
                depth=_get(v, "depth", "view", np.float32, 2),
                mask=_get(v, "mask", "view", np.bool_, 2),
                K=_get(v, "K", "view", np.float64, 2),
                T_cam_obj=_get(v, "T_cam_obj", "view", np.float64, 2),
            )
            for v in raw
        ]
        rec = _get(reg, "record", "registration")
        box = Box3D(
            _get(reg, "box_min", "registration", np.float64, 1),
            _get(reg, "box_max", "registration", np.float64, 1),
        )
        K_crops = _get(rec, "K_crops", "record", np.float64, 3)
        T_refs = _get(rec, "T_cam_obj", "record", np.float64, 3)
        crops = _get(rec, "crops", "record", np.uint8, 4)
        size = crops.shape[1]
        heatmaps = np.stack(
            [
                corner_heatmaps(project(K, T, box.corners()), size)
                for K, T in zip(K_crops, T_refs, strict=True)
            ]
        )
        record = ObjectRecord(
            name=str(reg.get("name", "object")),
            box=box,
            crops=crops,
            K_crops=K_crops,
            T_cam_obj=T_refs,
            masks=_get(rec, "masks", "record", np.bool_, 3),
            depths=_get(rec, "depths", "record", np.float32, 3),
            heatmaps=heatmaps,
            symmetry=Symmetry(
                _get(reg, "symmetry_turns", "registration", np.float64, 3),
                _get(reg, "symmetry_looks_same", "registration", np.bool_, 1),
                "from the client",
            ),
            meta=json.loads(str(reg.get("meta_json", "{}"))),
        )
    except (PerceptionError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise ProtocolError(f"registration does not make a record ({exc})") from exc
    return views, record


def _query(q: dict) -> Query:
    try:
        depth = q.get("depth")
        mask = q.get("mask")
        return Query(
            rgb=_get(q, "rgb", "query", np.uint8, 3),
            K=_get(q, "K", "query", np.float64, 2),
            detection=Detection(
                _get(q, "box_xyxy", "query", np.float64, 1),
                None if mask is None else _get(q, "mask", "query", np.bool_, 2),
                float(q.get("score", 1.0)),
            ),
            depth=None if depth is None else _get(q, "depth", "query", np.float32, 2),
        )
    except (InvalidInputError, TypeError, ValueError) as exc:
        raise ProtocolError(f"query does not make a Query ({exc})") from exc


def _result(est: PoseEstimate) -> dict:
    return {
        "T_cam_obj": None if est.T_cam_obj is None else np.asarray(est.T_cam_obj, np.float64),
        "confidence": float(est.confidence),
        "corners_uv": None if est.corners_uv is None else np.asarray(est.corners_uv, np.float64),
        "timings_ms": {str(k): float(v) for k, v in est.timings_ms.items()},
        "failure": est.failure,
    }
