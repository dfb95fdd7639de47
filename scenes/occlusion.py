"""Occluders: distractors placed between the camera and a target until it is partly hidden.

Visible fraction = pixels of the target seen in the scene / pixels of the target rendered
alone from the same camera (same model, every other geom hidden), so truncation by the image
border does not count as occlusion and the ratio is exact: the target's own pixels in the
scene are a subset of its pixels alone.

`segment_geoms` is the one segmentation pass, shared with `sim.scene_render` and
`sim.visibility`; it lives here because the scene builder needs it and `scenes` must not
import `sim`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from scenes.asset import ObjectAsset
from scenes.exceptions import PlacementError, SceneError

if TYPE_CHECKING:  # the builder imports this module
    from scenes.builder import Layout, Placement, SceneConfig

__all__ = ["ALONE_GROUP", "segment_geoms", "OcclusionResult", "reach_visible_fraction"]

# Geom group a geom is moved to while it is rendered alone (no model geom uses it).
ALONE_GROUP = 5

_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
_CANDIDATES = 24  # candidate occluder poses tried per occluder (kinematically, then one settled)
_ASSET_TRIES = 4  # occluder assets tried per occluder slot


def segment_geoms(
    renderer: mujoco.Renderer,
    data: mujoco.MjData,
    camera: int | str,
    only: np.ndarray | None = None,
) -> np.ndarray:
    """Geom id seen at each pixel [H, W] int32 (-1: nothing, or something not a geom).

    only: geom ids to render alone (every other geom hidden); None renders the whole scene.
    The renderer is left in segmentation mode.
    """
    model = renderer.model
    renderer.enable_segmentation_rendering()
    if only is None:
        renderer.update_scene(data, camera)
    else:
        only = np.asarray(only, dtype=np.int64)
        saved = model.geom_group[only].copy()
        option = mujoco.MjvOption()
        option.geomgroup[:] = 0
        option.geomgroup[ALONE_GROUP] = 1
        try:
            model.geom_group[only] = ALONE_GROUP
            renderer.update_scene(data, camera, scene_option=option)
        finally:
            model.geom_group[only] = saved
    seg = renderer.render()
    ids = seg[..., 0]
    ids[seg[..., 1] != _GEOM] = -1
    return ids


@dataclass(frozen=True, eq=False)
class OcclusionResult:
    """What `reach_visible_fraction` reached: the new world, target, occluder names, fraction."""

    world: Layout
    target: str
    occluders: tuple[str, ...]
    visible_fraction: float


def reach_visible_fraction(
    world: Layout, config: SceneConfig, draw: Callable[[], ObjectAsset], rng: np.random.Generator
) -> OcclusionResult:
    """Place occluders until a target's visible fraction is in `config.target_visible`.

    world: the builder's settled layout; draw: the scene's object source. The target is drawn
    among the objects at least as visible as the range's minimum. Each occluder is drawn from
    the source and tried at `_CANDIDATES` poses on the ground projection of the line of sight
    (kinematically, one segmentation pass each); the best is dropped, settled, and the
    fraction measured again. An occluder that hides too much is taken away and another drawn.
    Raises PlacementError saying what it reached.
    """
    lo, hi = config.target_visible
    middle = 0.5 * (lo + hi)
    with _Probe(world) as probe:
        fractions = {p.name: probe.fraction(world, p.name) for p in world.placements}
    eligible = [n for n, v in fractions.items() if v >= lo and v > 0.0]
    if not eligible:
        raise PlacementError(
            f"no object is at least {lo:.2f} visible before occluders (best "
            f"{max(fractions.values()):.2f}); lower the minimum visible fraction"
        )
    target = eligible[int(rng.integers(len(eligible)))]
    v = best = fractions[target]
    occluders: list[str] = []
    tries = 0
    while not lo <= v <= hi:
        if len(occluders) >= config.max_occluders or tries >= config.max_occluders * _ASSET_TRIES:
            raise PlacementError(
                f"could not bring the visible fraction of {target} into [{lo:.2f}, {hi:.2f}]: "
                f"reached {best:.2f} with {len(occluders)} occluders in {tries} tries; widen "
                "the range or allow more occluders (max_occluders)"
            )
        tries += 1
        asset = draw()
        target_p = next(p for p in world.resting_placements() if p.name == target)
        centre = _line_of_sight_sampler(world.eye, target_p, asset)
        candidates = [world.draw_placement(asset, rng, centre) for _ in range(_CANDIDATES)]
        candidates = [p for p in candidates if p is not None]
        if not candidates:
            continue
        trial = world.with_object(candidates[0])
        with _Probe(trial) as probe:
            alone = max(probe.alone_pixels(trial, target), 1)
            scores = []
            for p in candidates:
                _pose_resting(trial, p)
                scores.append(probe.visible_pixels(trial, target) / alone)
        scores = np.array(scores)
        inside = np.flatnonzero((scores >= lo) & (scores <= hi))
        if len(inside):
            pick = int(inside[np.argmin(np.abs(scores[inside] - middle))])
        elif np.all(scores > hi):
            pick = int(np.argmin(scores))
        else:  # the least hiding of those that hide too much
            pick = int(np.argmax(np.where(scores < lo, scores, -1.0)))
        trial = world.with_object(candidates[pick])
        trial.settle(config.settle_time, config.settle_tol)
        if trial.problem(config.settle_tol) is not None:
            continue
        with _Probe(trial) as probe:
            v_new = probe.fraction(trial, target)
        if abs(v_new - middle) < abs(best - middle):
            best = v_new
        if v_new < lo:
            continue
        world, v = trial, v_new
        occluders.append(candidates[pick].name)
    return OcclusionResult(
        world=world, target=target, occluders=tuple(occluders), visible_fraction=v
    )


def _line_of_sight_sampler(
    eye: np.ndarray, target: Placement, asset: ObjectAsset
) -> Callable[[np.random.Generator], np.ndarray]:
    """Centres on the table between the target and the camera's ground projection.

    Along the line: from just clear of the target to 15 cm further; across it: up to the
    distance at which the occluder stops covering the target.
    """
    t_xy = np.asarray(target.pos[:2], dtype=np.float64)
    u = np.asarray(eye[:2], dtype=np.float64) - t_xy
    dist = float(np.linalg.norm(u))
    if dist < 1e-6:
        raise SceneError("the camera is straight above the target: no line of sight to block")
    u /= dist
    n = np.array([-u[1], u[0]])
    r_t = float(np.max(np.linalg.norm(target.hull - t_xy, axis=1)))
    r_o = float(np.max(np.linalg.norm(asset.model_points[:, :2], axis=1)))
    near = r_t + r_o + 0.005
    far = min(near + 0.15, dist - 0.05)

    def centre(rng: np.random.Generator) -> np.ndarray:
        s = rng.uniform(near, max(near, far))
        lateral = rng.uniform(-1.0, 1.0) * (r_t + r_o) * math.sqrt(rng.random())
        return t_xy + s * u + lateral * n

    return centre


def _pose_resting(world: Layout, p: Placement) -> None:
    """Pose the last body (the occluder) as `p`, standing on the table, and update kinematics."""
    b = world.body_id(p.name)
    adr = world.model.jnt_qposadr[world.model.body_jntadr[b]]
    pos = np.array(p.pos, dtype=np.float64)
    pos[2] -= world.config.drop_height
    world.data.qpos[adr : adr + 3] = pos
    world.data.qpos[adr + 3 : adr + 7] = p.quat
    mujoco.mj_kinematics(world.model, world.data)


class _Probe:
    """A segmentation renderer on a world's model at the scene camera's resolution."""

    def __init__(self, world: Layout) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        cam = world.config.camera
        try:
            self.renderer = mujoco.Renderer(world.model, height=cam.height, width=cam.width)
        except Exception as exc:
            raise SceneError(
                f"occluder placement needs offscreen rendering, which failed "
                f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}; install EGL or OSMesa "
                "and set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
            ) from exc

    def __enter__(self) -> _Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.renderer.close()

    def visible_pixels(self, world: Layout, name: str) -> int:
        ids = segment_geoms(self.renderer, world.data, world.stage.camera)
        return int(np.isin(ids, world.object_geoms(name)).sum())

    def alone_pixels(self, world: Layout, name: str) -> int:
        geoms = world.object_geoms(name)
        ids = segment_geoms(self.renderer, world.data, world.stage.camera, only=geoms)
        return int(np.isin(ids, geoms).sum())

    def fraction(self, world: Layout, name: str) -> float:
        alone = self.alone_pixels(world, name)
        return self.visible_pixels(world, name) / alone if alone else 0.0
