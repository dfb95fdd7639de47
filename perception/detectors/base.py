"""The detector interface: `detect(frame, record) -> list[Detection]`.

A detector finds the registered object `record` in one camera frame (RGB, intrinsics and
depth or None) and answers its detections scored best first, possibly none: an empty list
means "not found", never a guess. A detection's box and mask are the target's visible pixels
in the full image; its score is in [0, 1]. `prior` is where the caller believes the target
is (the tracker's last T_cam_obj in this camera), which a detector may use to search near it.

Detectors are found by name in a registry of "module:Class" strings, resolved where they are
used (so spawned and Ray workers resolve them too).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from perception.exceptions import InvalidInputError
from perception.plugins import ENTRY_FORMAT, build, is_entry, load_entry
from perception.record import ObjectRecord
from perception.types import Detection, _check_depth, _check_image

__all__ = ["Detector", "Frame", "detector_names", "make_detector", "register_detector"]


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera frame a detector searches.

    rgb [H, W, 3] uint8; K [3, 3] pinhole intrinsics (pixels); depth [H, W] float32 metres
    along the optical axis (0 or NaN where there is no reading) or None for an RGB-only
    camera. Construction checks shapes and raises InvalidInputError, as `Query` does.
    """

    rgb: np.ndarray
    K: np.ndarray
    depth: np.ndarray | None = None

    def __post_init__(self) -> None:
        rgb = _check_image(self, self.rgb, self.K)
        if self.depth is not None:
            object.__setattr__(self, "depth", _check_depth(self.depth, rgb.shape[:2]))


class Detector(ABC):
    """Finds a registered object in a frame. Subclasses set `name` and `needs_depth`."""

    name: str = ""
    needs_depth: bool = False

    @abstractmethod
    def detect(
        self, frame: Frame, record: ObjectRecord, *, prior: np.ndarray | None = None
    ) -> list[Detection]:
        """The target's detections in `frame`, best first; [] when it is not in view.

        prior: T_cam_obj [4, 4] where the caller believes the target is, or None.
        """


_REGISTRY: dict[str, str] = {
    # The simulator's segmentation with stand-in noise (it reads a sim_query.SimFrame).
    "truth": "perception.sim_query:TruthDetector",
    # Found in the RGB-D frame from the target's ObjectRecord alone.
    "rgbd": "perception.detectors.rgbd:RGBDDetector",
}


def register_detector(name: str, entry: str) -> None:
    """Make `make_detector(name)` build the class at `entry` ("pkg.module:Class")."""
    if not isinstance(name, str) or not name or not is_entry(entry):
        raise InvalidInputError(
            f"register_detector needs a name and a 'pkg.module:Class' entry, got {name!r}, "
            f"{entry!r}"
        )
    _REGISTRY[name] = entry


def detector_names() -> tuple[str, ...]:
    """Registered detector names."""
    return tuple(_REGISTRY)


def make_detector(name: str, **kwargs: object) -> Detector:
    """The detector called `name` (a registered name or "pkg.module:Class", resolved by
    `perception.plugins` as estimators are), built with `kwargs`; an unknown name raises
    InvalidInputError listing the valid ones, a plug-in that cannot be imported, is no
    Detector or whose constructor raises a PluginError."""
    entry = _REGISTRY.get(name) if isinstance(name, str) else None
    if entry is None and is_entry(name):
        entry = name
    if entry is None and isinstance(name, str) and name.startswith(("ws://", "wss://", "tcp://")):
        remote = load_entry("perception.remote.detector:RemoteDetector", Detector, "detector")
        return build(remote, name, kwargs, "detector", (name,))  # served: `boxgrasp serve`
    if entry is None:
        raise InvalidInputError(
            f"unknown detector {name!r}; valid: {', '.join(sorted(_REGISTRY)) or 'none'}, or "
            f"{ENTRY_FORMAT} (a Detector subclass on PYTHONPATH)"
        )
    return build(load_entry(entry, Detector, "detector"), name, kwargs, "detector")
