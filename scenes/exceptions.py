"""Exceptions raised by `scenes`: one root, specific subclasses."""

from __future__ import annotations


class SceneError(Exception):
    """Root of every error raised while composing a scene."""


class AssetError(SceneError):
    """An object asset is missing, corrupt, or unusable (wrong size, no mesh, ...)."""


class UnknownNameError(SceneError, KeyError):
    """A name (preset, family, object) is not one of the valid ones."""

    def __init__(self, kind: str, name: str, valid: list[str] | tuple[str, ...]) -> None:
        self.kind, self.name, self.valid = kind, name, tuple(valid)
        super().__init__(f"unknown {kind} {name!r}; valid: {', '.join(sorted(self.valid))}")

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class InvalidValueError(SceneError, ValueError):
    """An argument has the wrong type or is out of range (a generator seed, ...)."""


class PlacementError(SceneError):
    """Objects or occluders could not be placed as requested."""
