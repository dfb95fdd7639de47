"""Detectors: find a registered object in a camera frame from its record.

`make_detector(name).detect(frame, record) -> list[Detection]`, best first, empty when the
target is not in view. See `perception.detectors.base`.
"""

from perception.detectors.base import (
    Detector,
    Frame,
    detector_names,
    make_detector,
    register_detector,
)

__all__ = ["Detector", "Frame", "detector_names", "make_detector", "register_detector"]
