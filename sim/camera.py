"""Camera model of MuJoCo cameras: intrinsics from a field of view and back.

Camera frame is OpenCV: x right, y down, z forward. MuJoCo cameras look down their -z with
y up; that conversion is written once, in `geometry.camera` (`mujoco_to_opencv`,
`T_world_cam_from_mujoco`, re-exported here for the callers of `sim.camera`), beside the
rest of the pure geometry (projection, look-at, inverses).
"""

from __future__ import annotations

import math

import numpy as np

from geometry.camera import T_world_cam_from_mujoco, mujoco_to_opencv
from geometry.checks import check_int, check_number
from sim.exceptions import InvalidValueError

__all__ = [
    "intrinsics_from_fovy",
    "fovy_from_intrinsics",
    "mujoco_to_opencv",
    "T_world_cam_from_mujoco",
]


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """K [3, 3] of a MuJoCo camera with vertical field of view `fovy_deg` (square pixels).

    The centre of the top-left pixel is (0, 0), so the principal point is ((W-1)/2, (H-1)/2).
    Raises InvalidValueError unless 0 < fovy_deg < 180 and width, height are integers >= 1.
    """
    check_int(width, "image width", 1, hint="pixels", error=InvalidValueError)
    check_int(height, "image height", 1, hint="pixels", error=InvalidValueError)
    check_number(
        fovy_deg, "fovy_deg", 0, 180, low_open=True, high_open=True,
        what="a vertical field of view (degrees)", error=InvalidValueError,
    )  # fmt: skip
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def fovy_from_intrinsics(K: np.ndarray, height: int) -> float:
    """Vertical field of view in degrees of intrinsics K [3, 3] for an image `height` tall.

    Raises InvalidValueError for a K that is not a finite [3, 3] with focal length fy > 0, or
    a height that is not an integer >= 1.
    """
    check_int(height, "image height", 1, hint="pixels", error=InvalidValueError)
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidValueError(f"K must be a 3x3 array of numbers: {exc}") from exc
    if K.shape != (3, 3) or not np.isfinite(K).all() or not K[1, 1] > 0.0:
        raise InvalidValueError(
            f"K must be finite 3x3 intrinsics with a focal length fy = K[1, 1] > 0, got "
            f"{K.tolist()}"
        )
    return math.degrees(2.0 * math.atan(0.5 * height / float(K[1, 1])))
