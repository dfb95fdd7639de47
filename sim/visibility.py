"""Visible fraction of objects: visible pixels in the scene / pixels of the object alone.

"Alone" is the same model, camera and resolution with every other geom hidden (the object's
geoms moved to a render group of their own for one segmentation pass), so the object's
pixels in the scene are exactly a subset of its pixels alone and truncation by the image
border is not counted as occlusion. An object outside the image has fraction 0.
"""

from __future__ import annotations

import numpy as np

from sim.scene_render import SceneRenderer
from sim.simulation import Simulation

__all__ = ["visible_fraction", "visible_fractions", "pixel_counts"]


def pixel_counts(
    sim: Simulation,
    renderer: SceneRenderer,
    camera: str | int,
    names: list[str] | None = None,
    segmentation: np.ndarray | None = None,
) -> dict[str, tuple[int, int]]:
    """(visible pixels, pixels alone) of each object in `names` (default: all) from `camera`.

    One segmentation pass of the scene (none when `segmentation` [H, W], the renderer's
    `segmentation(camera)` of the current state, is given) plus one pass per object alone.
    """
    names = list(sim.objects) if names is None else list(names)
    seg = renderer.segmentation(camera) if segmentation is None else segmentation
    visible = np.bincount(seg.ravel(), minlength=len(sim.objects) + 1)
    out = {}
    for name in names:
        geoms = sim.object_geoms(name)
        alone = renderer.geom_ids(camera, only=geoms)
        out[name] = (int(visible[sim.object_id(name)]), int(np.isin(alone, geoms).sum()))
    return out


def visible_fraction(
    sim: Simulation, renderer: SceneRenderer, camera: str | int, name: str
) -> float:
    """Visible fraction in [0, 1] of object `name` seen from `camera` (0 if out of view)."""
    visible, alone = pixel_counts(sim, renderer, camera, [name])[name]
    return visible / alone if alone else 0.0


def visible_fractions(
    sim: Simulation, renderer: SceneRenderer, camera: str | int
) -> dict[str, float]:
    """Visible fraction of every object, name -> [0, 1], from `camera`."""
    counts = pixel_counts(sim, renderer, camera)
    return {n: (v / a if a else 0.0) for n, (v, a) in counts.items()}
