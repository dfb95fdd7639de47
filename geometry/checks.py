"""Argument checkers shared by every package: each raises the exception type its caller names.

A scene's bad camera must be a `SceneError`, a simulator's bad pose a `SimError`, an
estimator's bad intrinsics a `PerceptionError`: the checks are written once here and take
`error`, the caller's exception class (`GeometryError` when none is given). Messages say what
was expected and what arrived.
"""

from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

from geometry.exceptions import GeometryError

__all__ = [
    "is_int",
    "is_number",
    "check_int",
    "check_number",
    "check_vector",
    "check_transform",
    "check_intrinsics",
    "finite_or_none",
]


def is_int(value: object) -> bool:
    """True for a Python or numpy integer (not a bool)."""
    return isinstance(value, Integral) and not isinstance(value, bool)


def is_number(value: object) -> bool:
    """True for a Python or numpy real number (not a bool); NaN and inf included."""
    return isinstance(value, Real) and not isinstance(value, bool)


def check_number(
    value: object,
    name: str,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
    what: str = "",
    error: type[Exception] = GeometryError,
) -> float:
    """value as a float; `error` unless it is a finite number in the interval from low to high
    (each end excluded where low_open / high_open). what: a description for the message
    ("a probability", "a time (s)")."""
    ok = is_number(value) and math.isfinite(value)
    if ok:
        ok = (value > low if low_open else value >= low) and (
            value < high if high_open else value <= high
        )
    if not ok:
        if high < math.inf:
            rule = f" in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}"
        elif low > -math.inf:
            rule = f" > {low}" if low_open else f" >= {low}"
        else:
            rule = ""
        desc = f"{what}, " if what else ""
        raise error(f"{name} must be {desc}a finite number{rule}; got {value!r}")
    return float(value)


def check_int(
    value: object,
    name: str,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    hint: str = "",
    error: type[Exception] = GeometryError,
) -> int:
    """value as an int; `error` unless it is an integer (Python or numpy, not a bool) from low
    to high, both included. hint: said after the value ("a scene needs at least one object")."""
    if not (is_int(value) and low <= value <= high):
        if high < math.inf:
            rule = f" in {low}..{high}"
        elif low > -math.inf:
            rule = f" >= {low}"
        else:
            rule = ""
        extra = f" ({hint})" if hint else ""
        raise error(f"{name} must be an integer{rule}, got {value!r}{extra}")
    return int(value)


def check_vector(
    value: object, n: int, name: str, error: type[Exception] = GeometryError
) -> np.ndarray:
    """value as a float [n] array; `error` when it is not n finite numbers."""
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        v = np.full(0, np.nan)
    if v.shape != (n,) or not np.isfinite(v).all():
        shown = value.tolist() if isinstance(value, np.ndarray) else value
        raise error(f"{name} must be {n} finite numbers, got {shown!r}")
    return v


def check_transform(
    T: object, name: str = "T", error: type[Exception] = GeometryError
) -> np.ndarray:
    """T as a float [4, 4] rigid transform; `error` when it is not finite or not rigid
    (orthonormal rotation to 1e-5, det +1, last row 0 0 0 1)."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be a 4x4 array of numbers: {exc}") from exc
    if T.shape != (4, 4):
        raise error(f"{name} must be a 4x4 homogeneous transform, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise error(f"{name} contains NaN or inf: {T.tolist()}; pass a finite pose")
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho > 1e-5 or np.linalg.det(R) < 0 or not np.allclose(T[3], (0, 0, 0, 1)):
        raise error(
            f"{name} must be rigid (orthonormal rotation, det +1, last row 0 0 0 1); "
            f"rotation is off by {ortho:.2e}; orthonormalise it (e.g. via a quaternion)"
        )
    return T


def check_intrinsics(K: object, error: type[Exception] = GeometryError) -> np.ndarray:
    """K as float64 [3, 3] pinhole intrinsics: finite, fx, fy > 0, last row [0, 0, 1] (a
    crop's intrinsics qualify); `error` otherwise."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"K must be a 3x3 array of numbers: {exc}") from exc
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise error(f"K must be finite [3, 3] intrinsics, got shape {K.shape}: {K}")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or np.abs(K[2] - (0.0, 0.0, 1.0)).max() > 1e-6:
        raise error(
            "K must be pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 "
            f"(pixels), got {K.tolist()}"
        )
    return K


def finite_or_none(x: float) -> float | None:
    """float(x), or None where x is NaN or infinite (JSON has no inf)."""
    return float(x) if np.isfinite(x) else None
