"""Value types that travel between detection, estimators and evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from geometry import check_intrinsics, check_transform
from perception.exceptions import InvalidInputError

__all__ = ["Detection", "PoseEstimate", "Query"]


@dataclass(frozen=True, eq=False)
class ReferenceView:
    """A reference image of the object alone with its known pose.

    rgb [H, W, 3] uint8, depth [H, W] float32 metres (0 = none; all zeros for RGB-only),
    mask [H, W] bool, K [3, 3], T_cam_obj [4, 4]. `sim.object_view.ObjectView` has the same
    fields, so a rendered view can be passed as it is.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray


@dataclass(frozen=True, eq=False)
class Detection:
    """A detected object in a full image.

    box_xyxy [4]: (u_min, v_min, u_max, v_max) in pixels, the continuous extent of the object
    (pixel-centre convention: a mask covering columns a..b spans a - 0.5 .. b + 0.5).
    mask [H, W] bool or None; score in [0, 1].
    """

    box_xyxy: np.ndarray
    mask: np.ndarray | None = None
    score: float = 1.0

    def __post_init__(self) -> None:
        box = np.asarray(self.box_xyxy, dtype=np.float64).reshape(-1)
        if box.shape != (4,) or not np.isfinite(box).all():
            raise InvalidInputError(f"box_xyxy must be 4 finite numbers, got {self.box_xyxy}")
        if box[2] <= box[0] or box[3] <= box[1]:
            raise InvalidInputError(f"box_xyxy needs u_max > u_min and v_max > v_min, got {box}")
        box.setflags(write=False)
        object.__setattr__(self, "box_xyxy", box)
        if self.mask is not None:
            mask = np.asarray(self.mask)
            if mask.ndim != 2 or mask.dtype != np.bool_:
                raise InvalidInputError(f"mask must be [H, W] bool, got {mask.shape} {mask.dtype}")


@dataclass(frozen=True, eq=False)
class Query:
    """What an estimator is given: one camera frame and the detected target in it.

    rgb [H, W, 3] uint8; K [3, 3] pinhole intrinsics (pixels); detection: the target's box
    (and mask, where the detector gives one) in this image; depth [H, W] float32 metres along
    the optical axis, 0 or NaN where the sensor has no reading, or None for an RGB-only camera.
    truth [4, 4]: the target's true T_cam_obj where the query comes from a simulation
    (`perception.sim_query.query_from_camera`), for the oracle alone; no other estimator reads
    it. None for a real camera.

    Construction checks shapes and types and raises InvalidInputError: depth must match the
    image, hold no negative or infinite value and at least one valid reading (an all-NaN map
    is no depth; pass None). A map of zeros is valid input: an estimator that needs depth then
    fails with a reason, as it does when `depth` is None.
    """

    rgb: np.ndarray
    K: np.ndarray
    detection: Detection
    depth: np.ndarray | None = None
    truth: np.ndarray | None = None

    def __post_init__(self) -> None:
        rgb = _check_image(self, self.rgb, self.K)
        if not isinstance(self.detection, Detection):
            raise InvalidInputError(
                f"detection must be a Detection, got {type(self.detection).__name__}"
            )
        mask = self.detection.mask
        if mask is not None and mask.shape != rgb.shape[:2]:
            raise InvalidInputError(
                f"detection mask {mask.shape} does not match the image {rgb.shape[:2]}"
            )
        if self.depth is not None:
            object.__setattr__(self, "depth", _check_depth(self.depth, rgb.shape[:2]))
        if self.truth is not None:
            truth = check_transform(self.truth, "query truth (true T_cam_obj)", InvalidInputError)
            object.__setattr__(self, "truth", truth)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the image, pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


def _check_image(frame: object, rgb: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Set `frame`'s rgb and K (a frozen dataclass: `Query`, `perception.detectors.Frame`)
    to the checked arrays and return the rgb [H, W, 3] uint8; InvalidInputError otherwise."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InvalidInputError(f"rgb must be [H, W, 3] uint8, got {rgb.shape} {rgb.dtype}")
    object.__setattr__(frame, "rgb", rgb)
    object.__setattr__(frame, "K", check_intrinsics(K, InvalidInputError))
    return rgb


def _check_depth(depth: np.ndarray, hw: tuple[int, ...]) -> np.ndarray:
    """depth as float32 [H, W] with NaN turned into 0 (no reading); see `Query`."""
    d = np.asarray(depth)
    if d.shape != tuple(hw) or d.dtype.kind not in "fiu":
        raise InvalidInputError(
            f"depth must be [H, W] = {tuple(hw)} metres (float) matching the image, got "
            f"{d.shape} {d.dtype}"
        )
    d = d.astype(np.float32)
    lo, hi = float(d.min(initial=0.0)), float(d.max(initial=0.0))
    if 0.0 <= lo and hi < np.inf:  # no NaN (it would show in min and max), none < 0, no inf
        return d
    nan = np.isnan(d)
    if nan.all():
        raise InvalidInputError(
            "depth is NaN everywhere: no reading at all; pass depth=None for an RGB-only camera"
        )
    if np.isinf(d).any() or (d[~nan] < 0).any():
        raise InvalidInputError(
            "depth must be metres >= 0 (0 or NaN where there is no reading), got "
            f"{'infinite' if np.isinf(d).any() else 'negative'} values"
        )
    if nan.any():
        d = np.where(nan, np.float32(0.0), d)
    return d


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """What an estimator returns for one query.

    T_cam_obj [4, 4] (None on failure); confidence in [0, 1] (0 on failure); corners_uv [8, 2]
    full-image pixels of the predicted box corners, or None where the method has none;
    timings_ms: stage name -> milliseconds (always has "total"); failure: reason or None.
    """

    T_cam_obj: np.ndarray | None
    confidence: float
    corners_uv: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    failure: str | None = None

    def __post_init__(self) -> None:
        if self.failure is None:
            T = None if self.T_cam_obj is None else np.asarray(self.T_cam_obj, dtype=np.float64)
            if T is None or T.shape != (4, 4) or not np.isfinite(T).all():
                raise InvalidInputError("a successful PoseEstimate needs a finite [4, 4] T_cam_obj")

    @property
    def ok(self) -> bool:
        """True when the estimator produced a pose."""
        return self.failure is None

    @classmethod
    def failed(
        cls,
        reason: str,
        timings_ms: dict[str, float] | None = None,
        corners_uv: np.ndarray | None = None,
    ) -> PoseEstimate:
        """A failed estimate with `reason` (and whatever timings and corners it got to)."""
        return cls(None, 0.0, corners_uv, dict(timings_ms or {}), reason)


class FeatureSource(Protocol):
    """What registration caches features from (`perception.registration.build_record`): an
    estimator's `feature_key`, `name` and `prepare(views, record)` (`Estimator` has them)."""

    name: str

    @property
    def feature_key(self) -> str: ...

    def prepare(self, views: list[ReferenceView], record: Any) -> dict: ...
