"""Named scene configurations, as module constants (and `PRESETS` by name).

SINGLE: one object, nothing in the way. CLUTTER: eight objects, no occlusion target.
HEAVY_OCCLUSION: six objects plus occluders until the target is 15-45 % visible.
"""

from __future__ import annotations

from types import MappingProxyType

from scenes.config import SceneConfig
from scenes.exceptions import UnknownNameError

__all__ = ["SINGLE", "CLUTTER", "HEAVY_OCCLUSION", "PRESETS", "get_preset"]

SINGLE = SceneConfig(n_objects=1)
CLUTTER = SceneConfig(n_objects=8)
HEAVY_OCCLUSION = SceneConfig(n_objects=6, target_visible=(0.15, 0.45), max_occluders=4)

PRESETS = MappingProxyType(
    {"single": SINGLE, "clutter": CLUTTER, "heavy_occlusion": HEAVY_OCCLUSION}
)


def get_preset(name: str) -> SceneConfig:
    """The preset called `name` (any case, `-` or `_`); UnknownNameError lists the valid ones."""
    key = name.strip().lower().replace("-", "_")
    if key not in PRESETS:
        raise UnknownNameError("preset", name, tuple(PRESETS))
    return PRESETS[key]
