"""Value types that travel between detection, estimators and evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.exceptions import InvalidInputError

__all__ = ["Detection", "PoseEstimate"]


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
