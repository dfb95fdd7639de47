"""`RemoteDetector`: a detector served from another process (`make_detector("ws://H:P")`).

The same protocol and connection as `perception.remote.client.RemoteEstimator` (whose
faults, reconnection and registration on demand it shares): "register" once per object and
server (the record's reference crops, box and model points), then "detect" per frame, answered
with the detections best first. Every fault is a RemoteEstimatorError naming the server.
"""

from __future__ import annotations

import numpy as np

from perception.detectors.base import Detector, Frame
from perception.exceptions import InvalidInputError, RemoteEstimatorError
from perception.record import ObjectRecord
from perception.remote.client import RemoteEstimator
from perception.types import Detection

__all__ = ["RemoteDetector"]


class RemoteDetector(Detector):
    """The detector served at `url` ("ws://HOST:PORT" or "tcp://HOST:PORT", e.g. by
    `boxgrasp serve NAME --detector`); timeouts as `RemoteEstimator`'s. Nothing is
    contacted until the first `detect`."""

    def __init__(
        self,
        url: str,
        timeout_s: float = 30.0,
        register_timeout_s: float = 60.0,
        connect_timeout_s: float = 5.0,
    ) -> None:
        self._remote = RemoteEstimator(url, timeout_s, register_timeout_s, connect_timeout_s)
        self.name = url

    def detect(
        self, frame: Frame, record: ObjectRecord, *, prior: np.ndarray | None = None
    ) -> list[Detection]:
        """The served detector's detections of `record`'s object in `frame`, best first."""
        if not isinstance(frame, Frame) or not isinstance(record, ObjectRecord):
            raise InvalidInputError(
                f"detect needs a perception.detectors.Frame and an ObjectRecord, got "
                f"{type(frame).__name__} and {type(record).__name__}"
            )
        message = {
            "type": "detect",
            "query": {"rgb": frame.rgb, "K": np.asarray(frame.K, np.float64), "depth": frame.depth},
            "prior": None if prior is None else np.asarray(prior, dtype=np.float64),
        }
        reply = self._remote._ask(message, record, "detections", {})
        return self._detections(reply.get("detections"), frame.rgb.shape[:2])

    def _detections(self, found: object, hw: tuple[int, ...]) -> list[Detection]:
        url = self._remote.url
        if not isinstance(found, list):
            self._remote.close()
            raise RemoteEstimatorError(f"{url} answered detections that are not a list")
        out = []
        for d in found:
            try:
                mask = d.get("mask")
                if mask is not None and (mask.dtype != np.bool_ or mask.shape != tuple(hw)):
                    raise InvalidInputError(f"a mask of {mask.shape} {mask.dtype}, not {hw} bool")
                score = float(d.get("score", 1.0))
                if not 0.0 <= score <= 1.0:
                    raise InvalidInputError(f"score {score} is not in [0, 1]")
                out.append(Detection(d["box_xyxy"], mask, score))
            except (AttributeError, KeyError, TypeError, ValueError, InvalidInputError) as exc:
                self._remote.close()
                raise RemoteEstimatorError(f"{url} answered a malformed detection: {exc}") from exc
        return out
