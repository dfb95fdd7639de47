"""The static part of a scene: table, floor, lights, the scene camera and the robot.

`build_stage(config, rng)` draws the table's tone, the lights and the camera jitter and
returns a `Stage`, an uncompiled spec that every layout (`scenes.layout`) and the final scene
(`scenes.builder`) copy and add their objects to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from geometry import look_at, opencv_to_mujoco, quat_from_matrix
from scenes.config import SceneConfig
from scenes.panda import add_panda, configure_physics

__all__ = ["Stage", "build_stage", "offscreen_size", "SCENE_CAMERA", "FLOOR_Z"]

SCENE_CAMERA = "scene"
_TABLE_THICKNESS = 0.05
FLOOR_Z = -0.75


@dataclass(frozen=True, eq=False)
class Stage:
    spec: mujoco.MjSpec  # never compiled; copied for each layout
    eye: np.ndarray
    target: np.ndarray
    lights: list
    robot: bool
    camera: str = SCENE_CAMERA
    # The worker's compiled model of the scene's object set, a `scenes.pool.ObjectPool`, when
    # there is one: layouts then move its bodies instead of compiling (typed loosely: the
    # pool module builds on this one).
    pool: object | None = None


def offscreen_size(width: int, height: int) -> tuple[int, int]:
    """The offscreen buffer (width, height) of a scene whose camera renders width x height:
    at least 640 x 480, so any renderer up to that size (a wrist camera, a preview) fits."""
    return max(width, 640), max(height, 480)


def build_stage(config: SceneConfig, rng: np.random.Generator) -> Stage:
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
    tone = rng.uniform(0.45, 0.75)
    tint = rng.uniform(-0.05, 0.05, size=3)
    table = spec.add_material(name="table", rgba=[*np.clip(tone + tint, 0.0, 1.0).tolist(), 1.0])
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
    lights = []
    n_lights = int(rng.integers(config.lights.count[0], config.lights.count[1] + 1))
    total = rng.uniform(*config.lights.intensity)
    shares = rng.dirichlet(np.full(n_lights, 4.0)) if n_lights else np.zeros(0)
    for i in range(n_lights):
        el = math.radians(rng.uniform(*config.lights.elevation_deg))
        az = math.radians(rng.uniform(*config.lights.azimuth_deg))
        level = float(total * shares[i])
        direction = [-math.cos(el) * math.cos(az), -math.cos(el) * math.sin(az), -math.sin(el)]
        spec.worldbody.add_light(
            name=f"light{i}",
            type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
            pos=[0.5 - 2.0 * direction[0], -2.0 * direction[1], -2.0 * direction[2]],
            dir=direction,
            diffuse=[level] * 3,
            specular=[0.1, 0.1, 0.1],
            castshadow=bool(config.shadows),
        )
        lights.append({"dir": direction, "diffuse": level})

    eye = np.asarray(cam.eye, dtype=np.float64) + rng.uniform(-1, 1, 3) * cam.eye_jitter
    target = np.asarray(cam.target, dtype=np.float64) + rng.uniform(-1, 1, 3) * cam.target_jitter
    T_world_cam = look_at(eye, target)
    quat = quat_from_matrix(opencv_to_mujoco(T_world_cam[:3, :3]))
    spec.worldbody.add_camera(
        name=SCENE_CAMERA, pos=eye.tolist(), quat=quat.tolist(), fovy=cam.fovy_deg
    )

    if config.with_robot:
        add_panda(spec)
        if not config.wrist_camera:
            spec.delete(spec.camera("panda/wrist"))
    return Stage(spec=spec, eye=eye, target=target, lights=lights, robot=config.with_robot)
