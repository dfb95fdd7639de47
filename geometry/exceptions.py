"""The geometry package's exception root.

The argument checkers in `geometry.checks` raise the exception type their caller passes, so a
scene's bad camera is a `SceneError` and a simulator's bad pose a `SimError`; `GeometryError`
is what they raise when called without one.
"""

from __future__ import annotations

__all__ = ["GeometryError"]


class GeometryError(ValueError):
    """An argument to a geometry function is not what it must be (shape, finiteness, range)."""
