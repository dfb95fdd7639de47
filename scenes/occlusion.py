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
_CANDIDATES = 32  # candidate occluder poses tried per occluder (kinematically, then one settled)
_ASSET_TRIES = 4  # occluder assets tried per occluder slot
_TARGET_TRIES = 3  # targets tried before giving up
_DRAWS = 3  # assets drawn per occluder, the tallest kept
_SCORE_WIDTH = 240  # image width at which candidates are scored (the final check is full size)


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
    with _Probe(world) as probe:
        fractions = {p.name: probe.fraction(world, p.name) for p in world.placements}
    eligible = [n for n, v in fractions.items() if v >= lo and v > 0.0]
    if not eligible:
        raise PlacementError(
            f"no object is at least {lo:.2f} visible before occluders (best "
            f"{max(fractions.values()):.2f}); lower the minimum visible fraction"
        )
    order = rng.permutation(len(eligible))[:_TARGET_TRIES]
    failures = []
    for k in order:
        target = eligible[int(k)]
        try:
            occluded, names, v = _occlude(world, target, fractions[target], config, draw, rng)
        except _Unreached as exc:
            failures.append(f"{target} reached {exc.best:.2f} in {exc.tries} tries")
            continue
        return OcclusionResult(
            world=occluded, target=target, occluders=tuple(names), visible_fraction=v
        )
    raise PlacementError(
        f"could not bring a target's visible fraction into [{lo:.2f}, {hi:.2f}] with at most "
        f"{config.max_occluders} occluders ({'; '.join(failures)}); widen the range or allow "
        "more occluders (max_occluders)"
    )


class _Unreached(Exception):
    def __init__(self, best: float, tries: int) -> None:
        self.best, self.tries = best, tries


def _occlude(
    world: Layout,
    target: str,
    v: float,
    config: SceneConfig,
    draw: Callable[[], ObjectAsset],
    rng: np.random.Generator,
) -> tuple[Layout, list[str], float]:
    """Add occluders in front of `target` (visible fraction `v` now) until v is in range."""
    lo, hi = config.target_visible
    middle = 0.5 * (lo + hi)
    best = v
    occluders: list[str] = []
    tries = 0
    while not lo <= v <= hi:
        if len(occluders) >= config.max_occluders or tries >= config.max_occluders * _ASSET_TRIES:
            raise _Unreached(best, tries)
        tries += 1
        # The tallest of a few draws: from a camera looking down, low objects hide little.
        asset = max((draw() for _ in range(_DRAWS)), key=lambda a: float(a.extents[2]))
        target_p = next(p for p in world.resting_placements() if p.name == target)
        centre = _line_of_sight_sampler(world.eye, target_p, asset)
        candidates = [world.draw_placement(asset, rng, centre) for _ in range(_CANDIDATES)]
        candidates = [p for p in candidates if p is not None]
        if not candidates:
            continue
        trial = world.with_object(candidates[0])
        with _Probe(trial, max_width=_SCORE_WIDTH) as probe:
            alone = max(probe.alone_pixels(trial, target), 1)
            scores = []
            for p in candidates:
                _pose(trial, p, on_table=True)
                scores.append(probe.visible_pixels(trial, target) / alone)
        scores = np.array(scores)
        inside = np.flatnonzero((scores >= lo) & (scores <= hi))
        if len(inside):
            pick = int(inside[np.argmin(np.abs(scores[inside] - middle))])
        elif np.all(scores > hi):
            pick = int(np.argmin(scores))
        else:  # the least hiding of those that hide too much
            pick = int(np.argmax(np.where(scores < lo, scores, -1.0)))
        _pose(trial, candidates[pick], on_table=False)
        trial.placements[-1] = candidates[pick]
        trial.settle(config.settle_time, config.settle_tol)
        if trial.problem(config.settle_tol) is not None:
            continue
        with _Probe(trial) as probe:
            v_new = probe.fraction(trial, target)
        if abs(v_new - middle) < abs(best - middle):
            best = v_new
        if v_new < lo:
            continue  # hides too much: leave it out, draw another
        world, v = trial, v_new
        occluders.append(candidates[pick].name)
    return world, occluders, v


def _line_of_sight_sampler(
    eye: np.ndarray, target: Placement, asset: ObjectAsset
) -> Callable[[np.random.Generator], np.ndarray]:
    """Centres on the table between the target and the camera's ground projection.

    Along the line: from touching the target to 12 cm beyond; across it: up to about the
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
    near = 0.3 * (r_t + r_o)  # closer than the radii allow; footprint checks reject overlaps
    far = min(r_t + r_o + 0.12, dist - 0.05)

    def centre(rng: np.random.Generator) -> np.ndarray:
        s = near + (max(near, far) - near) * rng.random() ** 2  # denser close to the target
        lateral = rng.uniform(-0.9, 0.9) * (r_t + r_o)
        return t_xy + s * u + lateral * n

    return centre


def _pose(world: Layout, p: Placement, on_table: bool) -> None:
    """Pose the occluder body as `p` (standing on the table, or at its drop height), at rest."""
    b = world.body_id(p.name)
    jnt = world.model.body_jntadr[b]
    adr, dof = world.model.jnt_qposadr[jnt], world.model.jnt_dofadr[jnt]
    pos = np.array(p.pos, dtype=np.float64)
    if on_table:
        pos[2] -= world.config.drop_height
    world.data.qpos[adr : adr + 3] = pos
    world.data.qpos[adr + 3 : adr + 7] = p.quat
    world.data.qvel[dof : dof + 6] = 0.0
    if on_table:
        mujoco.mj_kinematics(world.model, world.data)
    else:
        mujoco.mj_forward(world.model, world.data)


class _Probe:
    """A segmentation renderer on a world's model at the scene camera's resolution."""

    def __init__(self, world: Layout, max_width: int | None = None) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        cam = world.config.camera
        scale = 1.0 if max_width is None else min(1.0, max_width / cam.width)
        width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
        try:
            self.renderer = mujoco.Renderer(world.model, height=height, width=width)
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
