"""The object's 3D bounding box and its 8 corners: the one place of the corner order.

Corner order (x, y, z signs; - = min, + = max), as docs/architecture.md fixes it:
0 (-,-,-), 1 (-,+,-), 2 (+,+,-), 3 (+,-,-), 4 (-,-,+), 5 (-,+,+), 6 (+,+,+), 7 (+,-,+).
Heatmap channel i is corner i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.exceptions import InvalidInputError

__all__ = ["Box3D", "CORNER_SIGNS"]

# Row i: which bound (0 = min, 1 = max) corner i takes along x, y, z.
CORNER_SIGNS = np.array(
    [[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0], [0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]],
    dtype=np.int64,
)
CORNER_SIGNS.setflags(write=False)


@dataclass(frozen=True, eq=False)
class Box3D:
    """An axis-aligned box in the object frame: `min` [3] and `max` [3], metres."""

    min: np.ndarray
    max: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.min, dtype=np.float64).reshape(-1)
        hi = np.asarray(self.max, dtype=np.float64).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,):
            raise InvalidInputError(f"Box3D min and max must be [3], got {lo.shape}, {hi.shape}")
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise InvalidInputError(f"Box3D bounds must be finite, got min={lo}, max={hi}")
        if (hi < lo).any():
            raise InvalidInputError(f"Box3D needs max >= min on every axis, got {lo} .. {hi}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "min", lo)
        object.__setattr__(self, "max", hi)

    @classmethod
    def from_points(cls, xyz: np.ndarray) -> Box3D:
        """The tightest box around points xyz [N>=1, 3] (metres, object frame)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
            raise InvalidInputError(f"points must be [N>=1, 3], got {xyz.shape}")
        if not np.isfinite(xyz).all():
            raise InvalidInputError("points hold NaN or inf; drop invalid depth first")
        return cls(xyz.min(axis=0), xyz.max(axis=0))

    def corners(self) -> np.ndarray:
        """The 8 corners [8, 3] in the docs/architecture.md order (see the module docstring)."""
        bounds = np.stack([self.min, self.max])  # [2, 3]
        return bounds[CORNER_SIGNS, np.arange(3)]

    @property
    def center(self) -> np.ndarray:
        """Centre [3] of the box, metres."""
        return 0.5 * (self.min + self.max)

    @property
    def extents(self) -> np.ndarray:
        """Side lengths [3], metres."""
        return self.max - self.min

    @property
    def diagonal(self) -> float:
        """Length of the space diagonal, metres (not the object's diameter)."""
        return float(np.linalg.norm(self.extents))

    def __repr__(self) -> str:
        return f"Box3D(min={np.round(self.min, 4).tolist()}, max={np.round(self.max, 4).tolist()})"
