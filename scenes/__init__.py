"""Scene composition: procedural objects, mesh import, MJCF assembly (MjSpec), presets."""

from scenes.asset import ObjectAsset, VisualMesh, add_object
from scenes.exceptions import (
    AssetError,
    InvalidValueError,
    PlacementError,
    SceneError,
    UnknownNameError,
)

__all__ = [
    "ObjectAsset",
    "VisualMesh",
    "add_object",
    "SceneError",
    "AssetError",
    "PlacementError",
    "UnknownNameError",
    "InvalidValueError",
]
