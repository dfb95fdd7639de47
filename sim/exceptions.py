"""Exceptions raised by `sim`: one root, specific subclasses."""

from __future__ import annotations


class SimError(Exception):
    """Root of every error raised by the simulator layer."""


class RenderBackendError(SimError):
    """No usable OpenGL backend for offscreen rendering."""


class InvalidName(SimError, KeyError):
    """A body, camera, site or object name does not exist in the model."""

    def __init__(self, kind: str, name: str, valid: list[str] | tuple[str, ...]) -> None:
        self.kind, self.name, self.valid = kind, name, tuple(valid)
        super().__init__(f"unknown {kind} {name!r}; valid: {', '.join(sorted(self.valid))}")

    def __str__(self) -> str:
        return str(self.args[0])


class InvalidValueError(SimError, ValueError):
    """An argument has the wrong type, is not finite, or is out of range (a field of view, an
    image size, a step count, a transform, ...)."""


class ControlError(SimError):
    """The arm controller was asked for something it cannot do (bad target, NaN, ...)."""
