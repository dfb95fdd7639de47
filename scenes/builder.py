"""Tabletop scenes from a config and an rng: table, settled objects, occluders, lights, cameras.

World frame: z up, the table top is the plane z = 0, the Panda's base sits at the origin facing
+x, objects rest in front of it in the workspace x in [0.35, 0.70], y in [-0.25, 0.25].

`build_scene(config, rng)` checks the config (`scenes.config`), builds the stage
(`scenes.stage`), samples non-overlapping footprints, drops the objects from a small height
with a random yaw (upright, or lying on a face where that is stable), lets physics settle
them, rejects and resamples a layout that ends interpenetrating, off the table or still moving
(`scenes.layout`), then (when `config.target_visible` is set) places occluders between the
camera and the target until its visible fraction is in range (`scenes.occlusion`). The settled
poses are written back into the spec (body pos/quat and a keyframe named `initial`), so the
compiled model, a saved MJCF file and `Simulation.reset` all start from the same resting state.
With `config.shared_model` and a pooled object set (`scenes.pool`) nothing is compiled: the
scene's model is the worker's pool, its objects the pool's copies (the others parked: out of
collision and of every render, asleep, below the floor), valid until the next scene is built.

This module is the package's front door: the config types and constants that callers use
with `build_scene` are re-exported here from the modules that define them.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from scenes.asset import ObjectAsset, add_object
from scenes.config import (
    IMAGE_SIDE_RANGE,
    WORKSPACE,
    CameraConfig,
    LightConfig,
    ObjectSource,
    ProceduralObjects,
    SceneConfig,
    asset_drawer,
    check_config,
    check_fits_table,
)
from scenes.layout import GRASP_WIDTH_MAX, Placement, grasp_width, settled_layout
from scenes.occlusion import reach_visible_fraction
from scenes.pool import INITIAL_KEY, ObjectPool, pool_for
from scenes.stage import SCENE_CAMERA, Stage, build_stage, offscreen_size

__all__ = [
    "ObjectSource",
    "ProceduralObjects",
    "CameraConfig",
    "LightConfig",
    "SceneConfig",
    "Scene",
    "build_scene",
    "offscreen_size",
    "SCENE_CAMERA",
    "INITIAL_KEY",
    "WORKSPACE",
    "GRASP_WIDTH_MAX",
    "IMAGE_SIDE_RANGE",
    "grasp_width",
]


@dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: the spec, its compiled model, and what is where.

    objects: body names in segmentation order (object i has segmentation id i + 1);
    assets: name -> ObjectAsset; body_ids: name -> body id in `model`; target: the object
    the scene is about (None when there are no objects); occluders: the names placed to hide
    the target; camera: the scene camera's name; meta: how it was built (camera eye/target,
    lights, attempts, settle time, visible fraction reached, ...).
    The model's keyframe `initial` holds the settled state (arm at home).

    pool: the worker's `scenes.pool.ObjectPool` whose model `model` is, for a scene built with
    `SceneConfig.shared_model` (None otherwise). Its model holds the scene's objects plus
    parked copies of the object set (out of collision and of every render, asleep, below the
    floor; no body of `objects`), so `spec` (the scene alone, what `scenes.mjcf_io` saves)
    compiles to the scene without them. Such a scene is valid until the next scene is built
    on the same pool (the same thread and object set); its renderers come from the pool
    (`renderer`).
    """

    model: mujoco.MjModel
    objects: tuple[str, ...]
    assets: Mapping[str, ObjectAsset]
    body_ids: Mapping[str, int]
    target: str | None
    occluders: tuple[str, ...]
    config: SceneConfig
    camera: str = SCENE_CAMERA
    meta: Mapping[str, object] = field(default_factory=dict)
    pool: ObjectPool | None = None
    # The spec, or (a shared scene) a function making it: most episodes never ask for it.
    spec_source: mujoco.MjSpec | Callable[[], mujoco.MjSpec] | None = field(
        default=None, repr=False
    )

    @functools.cached_property
    def spec(self) -> mujoco.MjSpec:
        """The scene as an MjSpec: the stage and exactly the scene's objects at rest, with
        the keyframe `initial` (what `scenes.mjcf_io` saves; compiled, the scene's model
        without a pool's parked copies). Made on first use for a shared scene."""
        source = self.spec_source
        return source() if callable(source) else source

    @property
    def initial_key(self) -> int:
        """Id of the keyframe holding the settled state."""
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, INITIAL_KEY)

    def renderer(self, width: int, height: int):  # noqa: ANN201 (a render_context.Renderer)
        """The pool's kept renderer of a shared scene at width x height (owned by the pool:
        do not close it), or None for a scene with a model of its own."""
        if self.pool is None:
            return None
        return self.pool.scene_renderer(width, height)


def build_scene(config: SceneConfig, rng: np.random.Generator) -> Scene:
    """Build, settle and compile a scene from `config`, drawing every random choice from `rng`.

    Raises SceneError for an invalid config (naming the field and its valid range: image
    sides in `IMAGE_SIDE_RANGE`, probabilities in [0, 1], finite times and heights, ...),
    AssetError for an object that cannot fit on the table, PlacementError when the objects or
    occluders cannot be placed as asked (the message says what was reached).
    """
    check_config(config)
    draw = asset_drawer(config.objects, rng)
    assets = [draw() for _ in range(config.n_objects)]
    for asset in assets:
        check_fits_table(asset, config)
    stage = dataclasses.replace(build_stage(config, rng), pool=pool_for(config))
    world, attempts, settle_s = settled_layout(stage, assets, config, rng)
    placements = world.resting_placements()
    names = [p.name for p in placements]
    target = names[int(rng.integers(len(names)))] if names else None
    occluders: list[str] = []
    reached = None
    if config.target_visible is not None:
        result = reach_visible_fraction(world, config, draw, rng)
        world, target = result.world, result.target
        occluders, reached = list(result.occluders), result.visible_fraction
        placements = world.resting_placements()
    shared = stage.pool if config.shared_model else None
    if shared is not None:  # the pool's copies are the scene's objects: take their names
        names = {p.name: shared.model.body(world.body_id(p.name)).name for p in placements}
        target = None if target is None else names[target]
        occluders = [names[n] for n in occluders]
        placements = [dataclasses.replace(p, name=names[p.name]) for p in placements]
    qpos, ctrl = world.initial_qpos(), world.data.ctrl.copy()
    if shared is not None:
        model = shared.scene_model(stage, world.data.qpos, world.data.ctrl)
        spec = functools.partial(_final_spec, stage, placements, qpos, ctrl)
    else:
        spec = _final_spec(stage, placements, qpos, ctrl)
        model = spec.compile()
    objects = tuple(p.name for p in placements)
    meta = {
        "attempts": attempts,
        "settle_time_s": settle_s,
        "camera_eye": stage.eye.tolist(),
        "camera_target": stage.target.tolist(),
        "lights": stage.lights,
        "target_visible_fraction": reached,
    }
    return Scene(
        spec_source=spec,
        model=model,
        objects=objects,
        assets={p.name: p.asset for p in placements},
        body_ids={n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in objects},
        target=target,
        occluders=tuple(occluders),
        config=config,
        meta=meta,
        pool=shared,
    )


def _final_spec(
    stage: Stage, placements: Sequence[Placement], qpos: np.ndarray, ctrl: np.ndarray
) -> mujoco.MjSpec:
    """The stage with every object at its resting pose and a keyframe of the settled state
    (`qpos` [nq] of the scene alone, `ctrl` [nu])."""
    spec = stage.spec.copy()
    for p in placements:
        add_object(spec, p.asset, p.name, pos=p.pos, quat=p.quat)
    spec.add_key(name=INITIAL_KEY, qpos=qpos.tolist(), ctrl=ctrl.tolist() if len(ctrl) else [])
    return spec
