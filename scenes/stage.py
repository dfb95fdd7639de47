"""The static part of a scene: table, floor, lights, the scene camera and the robot.

`build_stage(config, rng)` draws the table's tone, the lights and the camera jitter and
returns a `Stage`, whose uncompiled spec (made from those draws on first use) every layout
(`scenes.layout`) and the final scene (`scenes.builder`) copy and add their objects to; a
scene on a worker's shared model (`scenes.pool`) reads the draws and never makes the spec
unless asked.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from geometry import look_at, opencv_to_mujoco, quat_from_matrix
from scenes.config import SceneConfig
from scenes.panda import add_panda, configure_physics

__all__ = [
    "Stage",
    "build_stage",
    "add_lights",
    "light_pos",
    "offscreen_size",
    "SCENE_CAMERA",
    "FLOOR_Z",
]

SCENE_CAMERA = "scene"
_TABLE_THICKNESS = 0.05
FLOOR_Z = -0.75


@dataclass(frozen=True, eq=False)
class Stage:
    """The stage's random draws (table colour, lights, camera pose) and its spec, made from
    them on first use (`spec`: never compiled; copied for each layout and the final scene).

    eye, target: the scene camera's position and the point it looks at [3] (world, metres);
    camera_quat: its MuJoCo quaternion [4]; lights: one dict per light (`dir` [3], the
    direction its light travels; `diffuse`, its grey level); table_rgba: the table's colour.
    """

    config: SceneConfig
    eye: np.ndarray
    target: np.ndarray
    camera_quat: np.ndarray
    lights: list
    table_rgba: tuple[float, float, float, float]
    robot: bool
    camera: str = SCENE_CAMERA
    # The worker's compiled model of the scene's object set, a `scenes.pool.ObjectPool`, when
    # there is one: layouts then move its bodies instead of compiling (typed loosely: the
    # pool module builds on this one).
    pool: object | None = None

    @functools.cached_property
    def spec(self) -> mujoco.MjSpec:
        """The stage as an MjSpec (built once per Stage, from the draws)."""
        return _stage_spec(self)


def light_pos(direction: list[float]) -> list[float]:
    """Where a directional light travelling along `direction` [3] is put (world, metres)."""
    return [0.5 - 2.0 * direction[0], -2.0 * direction[1], -2.0 * direction[2]]


def offscreen_size(width: int, height: int) -> tuple[int, int]:
    """The offscreen buffer (width, height) of a scene whose camera renders width x height:
    at least 640 x 480, so any renderer up to that size (a wrist camera, a preview) fits."""
    return max(width, 640), max(height, 480)


def build_stage(config: SceneConfig, rng: np.random.Generator) -> Stage:
    """The stage's random draws from `rng` (table tone, lights, camera jitter, in that
    order); its spec is made when first asked for (`Stage.spec`)."""
    cam = config.camera
    tone = rng.uniform(0.45, 0.75)
    tint = rng.uniform(-0.05, 0.05, size=3)
    table_rgba = (*np.clip(tone + tint, 0.0, 1.0).tolist(), 1.0)
    lights = []
    n_lights = int(rng.integers(config.lights.count[0], config.lights.count[1] + 1))
    total = rng.uniform(*config.lights.intensity)
    shares = rng.dirichlet(np.full(n_lights, 4.0)) if n_lights else np.zeros(0)
    for i in range(n_lights):
        el = math.radians(rng.uniform(*config.lights.elevation_deg))
        az = math.radians(rng.uniform(*config.lights.azimuth_deg))
        level = float(total * shares[i])
        direction = [-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el)]
        lights.append({"dir": direction, "diffuse": level})
    eye = np.asarray(cam.eye, dtype=np.float64) + rng.uniform(-1, 1, 3) * cam.eye_jitter
    target = np.asarray(cam.target, dtype=np.float64) + rng.uniform(-1, 1, 3) * cam.target_jitter
    T_world_cam = look_at(eye, target)
    quat = quat_from_matrix(opencv_to_mujoco(T_world_cam[:3, :3]))
    return Stage(
        config=config, eye=eye, target=target, camera_quat=quat, lights=lights,
        table_rgba=table_rgba, robot=config.with_robot,
    )  # fmt: skip


def add_lights(spec: mujoco.MjSpec, lights: list, shadows: bool) -> None:
    """Add `lights` (`Stage.lights`) to `spec`'s world body as `light0`, `light1`, ..."""
    for i, light in enumerate(lights):
        direction, level = light["dir"], light["diffuse"]
        spec.worldbody.add_light(
            name=f"light{i}",
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
            pos=light_pos(direction),
            dir=direction,
            diffuse=[level] * 3,
            specular=[0.1, 0.1, 0.1],
            castshadow=bool(shadows),
        )


def _stage_spec(stage: Stage) -> mujoco.MjSpec:
    config = stage.config
    spec = mujoco.MjSpec()
    spec.modelname = "boxgrasp_scene"
    configure_physics(spec)
    cam = config.camera
    spec.visual.global_.offwidth, spec.visual.global_.offheight = offscreen_size(
        cam.width, cam.height
    )
    spec.stat.extent = 2.0
    spec.stat.center = [0.4, 0.0, 0.0]
    spec.visual.map.znear = 0.005  # x extent: 1 cm
    spec.visual.map.zfar = 5.0  # x extent: 10 m
    spec.visual.headlight.ambient = [config.lights.ambient] * 3
    spec.visual.headlight.diffuse = [0.1, 0.1, 0.1]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.quality.shadowsize = 4096 if config.shadows else 0

    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.6, 0.65],
        rgb2=[0.15, 0.15, 0.18],
        width=64,
        height=64,
    )
    table = spec.add_material(name="table", rgba=list(stage.table_rgba))
    table.specular, table.shininess = 0.05, 0.1
    sx, sy = config.table_size
    spec.worldbody.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[sx / 2, sy / 2, _TABLE_THICKNESS / 2],
        pos=[-0.3 + sx / 2, 0.0, -_TABLE_THICKNESS / 2],
        material="table",
        friction=[1.0, 0.005, 0.0001],
        condim=4,
    )
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3.0, 3.0, 0.1],
        pos=[0.0, 0.0, FLOOR_Z],
        rgba=[0.35, 0.33, 0.3, 1.0],
    )
    add_lights(spec, stage.lights, config.shadows)
    spec.worldbody.add_camera(
        name=SCENE_CAMERA, pos=stage.eye.tolist(), quat=stage.camera_quat.tolist(),
        fovy=cam.fovy_deg,
    )  # fmt: skip
    if config.with_robot:
        add_panda(spec)
        if not config.wrist_camera:
            spec.delete(spec.camera("panda/wrist"))
    return spec
