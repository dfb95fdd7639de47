"""Tabletop scenes from a config and an rng: table, settled objects, occluders, lights, cameras.

World frame: z up, the table top is the plane z = 0, the Panda's base sits at the origin facing
+x, objects rest in front of it in the workspace x in [0.35, 0.70], y in [-0.25, 0.25].

`build_scene(config, rng)` samples non-overlapping footprints, drops the objects from a small
height with a random yaw (upright, or lying on a face where that is stable), lets physics settle
them, rejects and resamples a layout that ends interpenetrating, off the table or still moving,
then (when `config.target_visible` is set) places occluders between the camera and the target
until its visible fraction is in range (`scenes.occlusion`). The settled poses are written back
into the spec (body pos/quat and a keyframe named `initial`), so the compiled model, a saved
MJCF file and `Simulation.reset` all start from the same resting state.
"""

from __future__ import annotations

import math
import re
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from geometry import (
    check_number,
    check_vector,
    is_int,
    is_number,
    look_at,
    matrix_from_quat,
    opencv_to_mujoco,
    quat_from_matrix,
)
from scenes.asset import VISUAL_GROUP, ObjectAsset, add_object
from scenes.exceptions import AssetError, PlacementError, SceneError
from scenes.occlusion import reach_visible_fraction
from scenes.panda import add_panda, configure_physics, set_panda_state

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

SCENE_CAMERA = "scene"
INITIAL_KEY = "initial"
# (x range, y range) of the region objects rest in, world frame, metres.
WORKSPACE = ((0.35, 0.70), (-0.25, 0.25))

_TABLE_THICKNESS = 0.05
_FLOOR_Z = -0.75
_MAX_HEIGHT = 0.6  # tallest object accepted: the arm reaches about this high above the table
_ROBOT_KEEPOUT = 0.2  # radius around the Panda's base that no object may cover (metres)
_FOOTPRINT_GAP = 0.004  # clearance between footprints when sampled (metres)
# Widest horizontal extent the Panda's 8 cm gripper closes across with room to spare (metres).
GRASP_WIDTH_MAX = 0.07
# Smallest and largest width or height (pixels, inclusive) of the scene camera's image.
IMAGE_SIDE_RANGE = (16, 4096)


@dataclass(frozen=True)
class ProceduralObjects:
    """Object source drawing procedural objects (`scenes.procedural.sample_object`).

    split: "train" or "test" generator seeds; families: None for all; textured: None draws
    textured or textureless at random.
    """

    split: str = "train"
    families: tuple[str, ...] | None = None
    textured: bool | None = None

    def __call__(self, rng: np.random.Generator) -> ObjectAsset:
        """Draw one object asset."""
        from scenes import procedural

        families = procedural.FAMILIES if self.families is None else self.families
        return procedural.sample_object(
            rng, split=self.split, families=families, textured=self.textured
        )


# A fixed set of assets (drawn from without replacement while it lasts), or a callable that
# draws one asset from an rng.
ObjectSource = Sequence[ObjectAsset] | Callable[[np.random.Generator], ObjectAsset]


@dataclass(frozen=True)
class CameraConfig:
    """The scene camera: image size, vertical field of view, and pose (randomisable).

    eye and target are world points (metres); each is jittered by a uniform offset in
    [-jitter, jitter] per axis. The default looks at the workspace over the Panda's right
    shoulder, clear of the arm in its home pose.
    """

    width: int = 640
    height: int = 480
    fovy_deg: float = 42.0
    eye: tuple[float, float, float] = (0.05, -0.38, 0.62)
    target: tuple[float, float, float] = (0.53, 0.0, 0.0)
    eye_jitter: float = 0.0
    target_jitter: float = 0.0


@dataclass(frozen=True)
class LightConfig:
    """Directional lights drawn per scene: count, direction and intensity from ranges.

    count: inclusive range of the number of lights; intensity: their summed diffuse grey level
    (split among them at random);
    elevation_deg / azimuth_deg: direction the light comes from (90 = straight down);
    ambient: headlight ambient level (keeps shadowed sides from going black).
    """

    count: tuple[int, int] = (1, 3)
    intensity: tuple[float, float] = (0.45, 0.8)
    elevation_deg: tuple[float, float] = (40.0, 85.0)
    azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    ambient: float = 0.3


@dataclass(frozen=True)
class SceneConfig:
    """Everything `build_scene` needs besides the rng.

    n_objects: objects dropped on the table (occluders come on top of these).
    objects: the object source (None: procedural objects of the train split).
    table_size: table top (x, y) in metres; it spans x from -0.3 and is centred on y = 0.
    with_robot: add the Panda at the origin (its wrist camera too when wrist_camera).
    target_visible: (min, max) visible fraction requested of the target, None for none.
    max_occluders: occluders placed at most to reach target_visible.
    lying_prob: probability of dropping an object lying on a face (where that is stable).
    settle_time / settle_tol: cap (s) and surface-speed threshold (m/s) of settling.
    shadows: shadow maps (about 7x the cost of an RGB frame without them).
    """

    n_objects: int = 5
    objects: ObjectSource | None = None
    table_size: tuple[float, float] = (1.2, 1.2)
    with_robot: bool = True
    wrist_camera: bool = True
    camera: CameraConfig = field(default_factory=CameraConfig)
    lights: LightConfig = field(default_factory=LightConfig)
    target_visible: tuple[float, float] | None = None
    max_occluders: int = 4
    lying_prob: float = 0.2
    drop_height: float = 0.01
    settle_time: float = 3.0
    settle_tol: float = 0.005
    shadows: bool = False
    max_attempts: int = 6


@dataclass(frozen=True, eq=False)
class Scene:
    """A built scene: the spec, its compiled model, and what is where.

    objects: body names in segmentation order (object i has segmentation id i + 1);
    assets: name -> ObjectAsset; body_ids: name -> body id in `model`; target: the object
    the scene is about (None when there are no objects); occluders: the names placed to hide
    the target; camera: the scene camera's name; meta: how it was built (camera eye/target,
    lights, attempts, settle time, visible fraction reached, ...).
    The model's keyframe `initial` holds the settled state (arm at home).
    """

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    objects: tuple[str, ...]
    assets: Mapping[str, ObjectAsset]
    body_ids: Mapping[str, int]
    target: str | None
    occluders: tuple[str, ...]
    config: SceneConfig
    camera: str = SCENE_CAMERA
    meta: Mapping[str, object] = field(default_factory=dict)

    @property
    def initial_key(self) -> int:
        """Id of the keyframe holding the settled state."""
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_KEY, INITIAL_KEY)


@dataclass(frozen=True, eq=False)
class Placement:
    """One object's drop pose: body position [3] and quaternion [4] (w, x, y, z), world frame.

    hull: its footprint, a convex polygon [M, 2] (world xy, counter-clockwise).
    """

    name: str
    asset: ObjectAsset
    pos: np.ndarray
    quat: np.ndarray
    hull: np.ndarray


def build_scene(config: SceneConfig, rng: np.random.Generator) -> Scene:
    """Build, settle and compile a scene from `config`, drawing every random choice from `rng`.

    Raises SceneError for an invalid config (naming the field and its valid range: image
    sides in `IMAGE_SIDE_RANGE`, probabilities in [0, 1], finite times and heights, ...),
    AssetError for an object that cannot fit on the table, PlacementError when the objects or
    occluders cannot be placed as asked (the message says what was reached).
    """
    _check_config(config)
    draw = _asset_drawer(config.objects, rng)
    assets = [draw() for _ in range(config.n_objects)]
    for asset in assets:
        check_fits_table(asset, config)
    stage = _base_stage(config, rng)
    world, attempts, settle_s = _settled_layout(stage, assets, config, rng)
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
    spec = _final_spec(stage, placements, world)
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
        spec=spec,
        model=model,
        objects=objects,
        assets={p.name: p.asset for p in placements},
        body_ids={n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in objects},
        target=target,
        occluders=tuple(occluders),
        config=config,
        meta=meta,
    )


def _settled_layout(
    stage: _Stage, assets: Sequence[ObjectAsset], config: SceneConfig, rng: np.random.Generator
) -> tuple[Layout, int, float]:
    """Sample, drop and settle layouts until one passes the checks: (layout, attempts, time)."""
    problem = "no layout without overlap"
    for attempt in range(1, config.max_attempts + 1):
        placements = _sample_layout(assets, config, rng)
        if placements is None:
            problem = "no layout without overlap"
            continue
        world = Layout.create(stage, placements, config)
        settle_s = world.settle(config.settle_time, config.settle_tol)
        problem = world.problem(config.settle_tol)
        if problem is None:
            return world, attempt, settle_s
    raise PlacementError(
        f"could not place {len(assets)} objects in the workspace x {WORKSPACE[0]} "
        f"y {WORKSPACE[1]} in {config.max_attempts} attempts (last: {problem}); use fewer or "
        "smaller objects"
    )


def check_fits_table(asset: ObjectAsset, config: SceneConfig) -> None:
    """Raise AssetError when `asset` standing upright cannot fit in the workspace.

    Catches meshes in the wrong unit (millimetres read as metres) before they wreck a scene.
    """
    ws = np.array([WORKSPACE[0][1] - WORKSPACE[0][0], WORKSPACE[1][1] - WORKSPACE[1][0]])
    ex = asset.extents
    if np.any(np.sort(ex[:2]) > np.sort(ws)) or ex[2] > _MAX_HEIGHT:
        raise AssetError(
            f"object {asset.name!r} ({asset.source or 'no source'}) is "
            f"{ex[0]:.3g} x {ex[1]:.3g} x {ex[2]:.3g} m, too large for the table: it must fit "
            f"the {ws[0]:.2f} x {ws[1]:.2f} m workspace and be under {_MAX_HEIGHT} m tall; "
            "check its unit or give a scale (--scale, or load_object(path, scale=...))"
        )


_MIN_CAMERA_DISTANCE = 0.01  # metres between eye and target, after the largest jitter


def _check_config(config: SceneConfig) -> None:
    if not is_int(config.n_objects) or config.n_objects < 0:
        raise SceneError(f"n_objects must be a non-negative integer, got {config.n_objects!r}")
    if not is_int(config.max_occluders) or config.max_occluders < 0:
        raise SceneError(f"max_occluders must be an integer >= 0, got {config.max_occluders!r}")
    if not is_int(config.max_attempts) or config.max_attempts < 1:
        raise SceneError(f"max_attempts must be an integer >= 1, got {config.max_attempts!r}")
    _check_camera(config.camera)
    _check_lights(config.lights)
    if config.target_visible is not None:
        vmin, vmax = config.target_visible
        if not 0.0 <= vmin <= vmax <= 1.0:
            raise SceneError(
                f"target_visible must be (min, max) with 0 <= min <= max <= 1, got "
                f"{config.target_visible}"
            )
        if config.n_objects < 1:
            raise SceneError("target_visible needs a target: n_objects must be at least 1")
    tx, ty = check_vector(config.table_size, 2, "table_size", SceneError)
    if tx < 1.0 or ty < 2 * max(abs(WORKSPACE[1][0]), abs(WORKSPACE[1][1])) + 0.1:
        raise SceneError(
            f"table_size {config.table_size} does not cover the workspace x {WORKSPACE[0]} "
            f"y {WORKSPACE[1]}; use at least (1.0, 0.6)"
        )
    check_number(config.lying_prob, "lying_prob", 0.0, 1.0, what="a probability", error=SceneError)
    check_number(
        config.drop_height,
        "drop_height",
        0.0,
        math.inf,
        what="a height above the table (m)",
        error=SceneError,
    )
    check_number(
        config.settle_time,
        "settle_time",
        0.0,
        math.inf,
        low_open=True,
        what="a time (s)",
        error=SceneError,
    )
    check_number(
        config.settle_tol,
        "settle_tol",
        0.0,
        math.inf,
        low_open=True,
        what="a speed (m/s)",
        error=SceneError,
    )


def _check_camera(cam: CameraConfig) -> None:
    lo, hi = IMAGE_SIDE_RANGE
    sides = (cam.width, cam.height)
    fovy_ok = is_number(cam.fovy_deg) and 1.0 < cam.fovy_deg < 170.0
    if not all(is_int(v) and lo <= v <= hi for v in sides) or not fovy_ok:
        raise SceneError(
            f"camera must have an integer width and height of {lo}..{hi} pixels and a fovy in "
            f"(1, 170) degrees, got {cam.width}x{cam.height} fovy {cam.fovy_deg}"
        )
    eye = check_vector(cam.eye, 3, "camera.eye", SceneError)
    target = check_vector(cam.target, 3, "camera.target", SceneError)
    check_number(
        cam.eye_jitter, "camera.eye_jitter", 0.0, math.inf, what="a distance (m)", error=SceneError
    )
    check_number(
        cam.target_jitter,
        "camera.target_jitter",
        0.0,
        math.inf,
        what="a distance (m)",
        error=SceneError,
    )
    reach = math.sqrt(3.0) * (cam.eye_jitter + cam.target_jitter)
    if np.linalg.norm(eye - target) <= reach + _MIN_CAMERA_DISTANCE:
        raise SceneError(
            f"camera eye {cam.eye} is too close to its target {cam.target} (jitter "
            f"{cam.eye_jitter}, {cam.target_jitter}): the view direction is undefined; keep them "
            f"more than {_MIN_CAMERA_DISTANCE} m apart beyond the jitter"
        )


def _check_lights(lights: LightConfig) -> None:
    lo, hi = lights.count
    if not (is_int(lo) and is_int(hi) and 0 <= lo <= hi):
        raise SceneError(f"lights.count must be a range 0 <= min <= max, got {(lo, hi)}")
    for name, pair, rule, low, high in (
        ("intensity", lights.intensity, "0 <= min <= max", 0.0, math.inf),
        ("elevation_deg", lights.elevation_deg, "0 <= min <= max <= 90", 0.0, 90.0),
        ("azimuth_deg", lights.azimuth_deg, "min <= max", -math.inf, math.inf),
    ):
        a, b = check_vector(pair, 2, f"lights.{name}", SceneError)
        if not low <= a <= b <= high:
            raise SceneError(f"lights.{name} must be a range (min, max) with {rule}, got {pair}")
    check_number(lights.ambient, "lights.ambient", 0.0, 1.0, what="a grey level", error=SceneError)


def _asset_drawer(
    source: ObjectSource | None, rng: np.random.Generator
) -> Callable[[], ObjectAsset]:
    """A function drawing the next asset: without replacement from a sequence while it lasts."""
    if source is None:
        source = ProceduralObjects()
    if callable(source):

        def draw_callable() -> ObjectAsset:
            asset = source(rng)
            if not isinstance(asset, ObjectAsset):
                raise SceneError(f"object source returned {type(asset).__name__}, not ObjectAsset")
            return asset

        return draw_callable
    pool = list(source)
    if not pool:
        raise AssetError("the object source is empty: give at least one object")
    for a in pool:
        if not isinstance(a, ObjectAsset):
            raise SceneError(f"object source holds a {type(a).__name__}, not ObjectAsset")
    order: list[int] = []

    def draw_sequence() -> ObjectAsset:
        if not order:
            order.extend(rng.permutation(len(pool)).tolist())
        return pool[order.pop(0)]

    return draw_sequence


# ---------------------------------------------------------------------------------------------
# The static part of the scene: table, floor, lights, cameras, robot.


@dataclass(frozen=True, eq=False)
class _Stage:
    spec: mujoco.MjSpec  # never compiled; copied for each layout
    eye: np.ndarray
    target: np.ndarray
    lights: list
    robot: bool
    camera: str = SCENE_CAMERA


def offscreen_size(width: int, height: int) -> tuple[int, int]:
    """The offscreen buffer (width, height) of a scene whose camera renders width x height:
    at least 640 x 480, so any renderer up to that size (a wrist camera, a preview) fits."""
    return max(width, 640), max(height, 480)


def _base_stage(config: SceneConfig, rng: np.random.Generator) -> _Stage:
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
        pos=[0.0, 0.0, _FLOOR_Z],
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
    return _Stage(spec=spec, eye=eye, target=target, lights=lights, robot=config.with_robot)


# ---------------------------------------------------------------------------------------------
# Layout sampling: orientations, footprints, positions.


def _sample_layout(
    assets: Sequence[ObjectAsset], config: SceneConfig, rng: np.random.Generator
) -> list[Placement] | None:
    """Non-overlapping drop poses for `assets`, or None when they do not fit."""
    placed: list[Placement] = []
    for i, asset in enumerate(assets):
        p = sample_placement(
            asset, object_name(i, asset), placed, config, rng, region=WORKSPACE, tries=200
        )
        if p is None:
            return None
        placed.append(p)
    return placed


def object_name(index: int, asset: ObjectAsset) -> str:
    """Body name of the scene's object number `index`: `obj{index}_{asset name}`."""
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", asset.name).strip("-") or "object"
    return f"obj{index}_{slug}"


def sample_placement(
    asset: ObjectAsset,
    name: str,
    placed: Sequence[Placement],
    config: SceneConfig,
    rng: np.random.Generator,
    region: tuple[tuple[float, float], tuple[float, float]] = WORKSPACE,
    tries: int = 200,
    centre: Callable[[np.random.Generator], np.ndarray] | None = None,
    upright: bool = False,
) -> Placement | None:
    """A drop pose for `asset` whose footprint overlaps none of `placed`, or None.

    Orientation: a random yaw, tipped onto a stable side with probability `config.lying_prob`
    (never when `upright`). Only rest poses the gripper can grasp are drawn (`grasp_width` under
    GRASP_WIDTH_MAX); an object that is graspable only lying always lies (unless `upright`), one
    graspable in no pose stands upright. The centre is drawn uniformly in `region` (x range,
    y range) unless `centre(rng)` gives it; the footprint must lie on the table, clear of the robot.
    """
    poses = _rest_poses(asset)
    lying = [q for q in poses[1:] if q.graspable]
    always_lying = not poses[0].graspable and bool(lying)
    circles = [_circle(q.hull) for q in placed]
    for _ in range(tries):
        yaw = rng.uniform(-math.pi, math.pi)
        tip = poses[0]
        if not upright and lying and (always_lying or rng.random() < config.lying_prob):
            tip = lying[int(rng.integers(len(lying)))]
        c, s = math.cos(yaw), math.sin(yaw)
        xy = (
            centre(rng)
            if centre is not None
            else np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
        )
        hull = tip.hull @ np.array([[c, s], [-s, c]]) + xy
        if not _on_table(hull, config.table_size):
            continue
        if config.with_robot and np.min(np.linalg.norm(hull, axis=1)) < _ROBOT_KEEPOUT:
            continue
        centre_xy, radius = _circle(hull)
        if any(
            np.linalg.norm(centre_xy - cq) < radius + rq + _FOOTPRINT_GAP
            and polygons_overlap(hull, q.hull, _FOOTPRINT_GAP)
            for q, (cq, rq) in zip(placed, circles, strict=True)
        ):
            continue
        quat = np.empty(4)
        mujoco.mju_mulQuat(
            quat, np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), tip.quat
        )
        pos = np.array([*xy, config.drop_height - tip.z_min])
        return Placement(name=name, asset=asset, pos=pos, quat=quat, hull=hull)
    return None


@dataclass(frozen=True, eq=False)
class _RestPose:
    """An orientation an object can rest in (before yaw): quat [4], footprint hull [M, 2]
    about the body origin, the height of its lowest point below the origin, and whether the
    gripper can grasp it there (`grasp_width` <= GRASP_WIDTH_MAX)."""

    quat: np.ndarray
    hull: np.ndarray
    z_min: float
    graspable: bool


_REST_POSES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _rest_poses(asset: ObjectAsset) -> list[_RestPose]:
    """Upright first, then the 90-degree tips onto a side that are stable (cached per asset)."""
    if asset not in _REST_POSES:
        points = np.concatenate([asset.model_points, *map(np.asarray, asset.collision)])
        s = math.sqrt(0.5)
        tips = [(1.0, 0, 0, 0), (s, s, 0, 0), (s, -s, 0, 0), (s, 0, s, 0), (s, 0, -s, 0)]
        poses = []
        for i, q in enumerate(tips):
            quat = np.array(q, dtype=np.float64)
            rotated = points @ matrix_from_quat(quat).T
            if i == 0 or _is_stable(rotated):
                hull = _hull2d(rotated[:, :2])
                graspable = grasp_width(hull) <= GRASP_WIDTH_MAX
                poses.append(_RestPose(quat, hull, float(rotated[:, 2].min()), graspable))
        _REST_POSES[asset] = poses
    return _REST_POSES[asset]


def grasp_width(xy: np.ndarray) -> float:
    """Narrowest horizontal extent (metres) of a resting object with points (or footprint) xy
    [N, 2], world frame: the least width of their convex hull over all directions.

    This is what a parallel gripper must close across. From above the fingers close along a
    horizontal direction of the gripper's choosing (its yaw), so the narrowest one counts; from
    the side they close across a horizontal direction too (the same widths), or across the
    height, which would need a finger under the object, through the table. So the height alone
    never makes an object graspable, and a low object qualifies exactly when it is narrow.
    """
    xy = np.asarray(xy, dtype=np.float64)
    try:
        ring = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):  # collinear or too few points: a segment
        d = xy - xy.mean(axis=0)
        return float(0.0 if len(xy) < 2 else np.ptp(d @ np.linalg.svd(d)[2][-1]))
    edges = np.roll(ring, -1, axis=0) - ring
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    proj = ring @ normals.T  # [M points, M directions]
    return float(np.min(proj.max(axis=0) - proj.min(axis=0)))  # rotating calipers


def _circle(hull: np.ndarray) -> tuple[np.ndarray, float]:
    """A circle (centre [2], radius) around a polygon [M, 2]: a cheap first overlap test."""
    centre = hull.mean(axis=0)
    return centre, float(np.max(np.linalg.norm(hull - centre, axis=1)))


def _is_stable(points: np.ndarray, band: float = 0.002) -> bool:
    """Whether the object resting on its lowest points has a broad support under its centre.

    A face resting flat qualifies; a cylinder on its side (a line of support) does not. The
    centre of the box stands in for the centre of mass.
    """
    low = points[points[:, 2] < points[:, 2].min() + band][:, :2]
    try:
        support = ConvexHull(low)
        footprint = ConvexHull(points[:, :2])
    except (QhullError, ValueError):
        return False
    if support.volume < 0.3 * footprint.volume:  # 2D hull "volume" is its area
        return False
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))[:2]
    eqs = support.equations
    return bool(np.all(eqs[:, :2] @ centre + eqs[:, 2] <= -0.002))


def _hull2d(xy: np.ndarray) -> np.ndarray:
    hull = ConvexHull(xy)
    return xy[hull.vertices]  # counter-clockwise for 2D input


def polygons_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Whether convex polygons a [N, 2] and b [M, 2] come closer than `gap` (separating axes).

    Conservative near corners (the gap is measured along edge normals only).
    """
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        pa, pb = a @ normals.T, b @ normals.T
        if np.any(
            (pa.min(axis=0) > pb.max(axis=0) + gap) | (pb.min(axis=0) > pa.max(axis=0) + gap)
        ):
            return False
    return True


def _on_table(hull: np.ndarray, table_size: tuple[float, float], margin: float = 0.02) -> bool:
    sx, sy = table_size
    return bool(
        np.all(hull[:, 0] > -0.3 + margin)
        and np.all(hull[:, 0] < -0.3 + sx - margin)
        and np.all(np.abs(hull[:, 1]) < sy / 2 - margin)
    )


# ---------------------------------------------------------------------------------------------
# A compiled layout: settling and checks.


@dataclass(eq=False)
class Layout:
    """A stage plus objects, compiled, with its MjData: what settling and occluding work on.

    placements: the scene's objects, in order. parked: bodies compiled into the model but not
    (yet) part of the scene, resting on the floor out of every camera's view (occluder
    candidates). Internal to `scenes` (the builder and `scenes.occlusion`).
    """

    stage: _Stage
    placements: list[Placement]
    model: mujoco.MjModel
    data: mujoco.MjData
    config: SceneConfig
    parked: list[Placement] = field(default_factory=list)

    @classmethod
    def create(
        cls,
        stage: _Stage,
        placements: Sequence[Placement],
        config: SceneConfig,
        parked: Sequence[ObjectAsset] = (),
        parked_names: Sequence[str] = (),
    ) -> Layout:
        """Compile `placements` at their poses (and `parked` assets off stage), arm at home."""
        spec = stage.spec.copy()
        for p in placements:
            add_object(spec, p.asset, p.name, pos=p.pos, quat=p.quat)
        parked_p = [
            _parking(asset, name, k)
            for k, (asset, name) in enumerate(zip(parked, parked_names, strict=True))
        ]
        for p in parked_p:
            add_object(spec, p.asset, p.name, pos=p.pos, quat=p.quat)
        model = spec.compile()
        data = mujoco.MjData(model)
        world = cls(stage, list(placements), model, data, config, parked_p)
        if stage.robot:
            set_panda_state(model, data)
        mujoco.mj_forward(model, data)
        return world

    def without_parked(self) -> Layout:
        """A fresh layout of the scene's objects at their resting poses, nothing parked."""
        return Layout.create(self.stage, self.resting_placements(), self.config)

    def body_id(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)

    @property
    def eye(self) -> np.ndarray:
        """World position [3] of the scene camera."""
        return self.stage.eye

    @property
    def camera(self) -> str:
        """Name of the scene camera."""
        return self.stage.camera

    def draw_placement(
        self,
        asset: ObjectAsset,
        name: str,
        rng: np.random.Generator,
        centre: Callable[[np.random.Generator], np.ndarray],
        tries: int = 20,
        placed: Sequence[Placement] | None = None,
    ) -> Placement | None:
        """An upright pose for `asset` centred by `centre(rng)`, clear of `placed` (default:
        the scene's objects where they are now)."""
        return sample_placement(
            asset,
            name,
            self.resting_placements() if placed is None else placed,
            self.config,
            rng,
            tries=tries,
            centre=centre,
            upright=True,
        )

    def pose_body(self, p: Placement, on_table: bool) -> None:
        """Put body `p.name` at rest at p's pose (lowered by the drop height when on_table);
        kinematics only when on_table (for a quick look), a full mj_forward otherwise."""
        b = self.body_id(p.name)
        jnt = self.model.body_jntadr[b]
        adr, dof = self.model.jnt_qposadr[jnt], self.model.jnt_dofadr[jnt]
        pos = np.array(p.pos, dtype=np.float64)
        if on_table:
            pos[2] -= self.config.drop_height
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = p.quat
        self.data.qvel[dof : dof + 6] = 0.0
        if on_table:
            mujoco.mj_kinematics(self.model, self.data)
        else:
            mujoco.mj_forward(self.model, self.data)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, list[Placement]]:
        """State to come back to with `restore`: (qpos, qvel, placements)."""
        return self.data.qpos.copy(), self.data.qvel.copy(), list(self.placements)

    def restore(self, snap: tuple[np.ndarray, np.ndarray, list[Placement]]) -> None:
        """Return to a `snapshot` (positions, velocities and the scene's object list)."""
        self.data.qpos[:], self.data.qvel[:] = snap[0], snap[1]
        self.placements = list(snap[2])
        mujoco.mj_forward(self.model, self.data)

    def object_speeds(self) -> np.ndarray:
        """Surface speed bound (m/s) of each object: |v| + |w| * radius."""
        speeds = []
        for p in self.placements:
            b = self.body_id(p.name)
            dof = self.model.jnt_dofadr[self.model.body_jntadr[b]]
            v = self.data.qvel[dof : dof + 3]
            w = self.data.qvel[dof + 3 : dof + 6]
            radius = float(np.linalg.norm(p.asset.extents)) / 2
            speeds.append(np.linalg.norm(v) + np.linalg.norm(w) * radius)
        return np.array(speeds)

    def settle(self, max_time: float, tol: float) -> float:
        """Step until every object moves slower than `tol` (m/s) for 0.1 s; returns the time."""
        return settle(self.model, self.data, self.object_speeds, max_time, tol)

    def problem(self, tol: float) -> str | None:
        """What is wrong with the settled layout (None: nothing)."""
        if len(self.placements) and self.object_speeds().max() > tol:
            return "objects still moving when settling ran out of time"
        for p in self.placements:
            b = self.body_id(p.name)
            pos, R = self.data.xpos[b], self.data.xmat[b].reshape(3, 3)
            z = (p.asset.model_points @ R.T + pos)[:, 2]
            if z.min() < -0.005:
                return f"{p.name} fell below the table top"
            hull = _hull2d((p.asset.model_points @ R.T + pos)[:, :2])
            if not _on_table(hull, self.config.table_size, margin=0.0):
                return f"{p.name} left the table"
        obj_bodies = {self.body_id(p.name) for p in self.placements}
        for c in self.data.contact[: self.data.ncon]:
            bodies = {self.model.geom_bodyid[c.geom[0]], self.model.geom_bodyid[c.geom[1]]}
            if bodies & obj_bodies and c.dist < -0.003:
                return f"interpenetration of {c.dist * 1000:.1f} mm"
        return None

    def resting_placements(self) -> list[Placement]:
        """The scene's objects at their current poses (hulls updated)."""
        out = []
        for p in self.placements:
            b = self.body_id(p.name)
            pos, quat = self.data.xpos[b].copy(), self.data.xquat[b].copy()
            R = matrix_from_quat(quat)
            hull = _hull2d((p.asset.model_points @ R.T + pos)[:, :2])
            out.append(Placement(p.name, p.asset, pos, quat, hull))
        return out

    def object_geoms(self, name: str) -> np.ndarray:
        """Ids of the visual geoms of body `name`."""
        b = self.body_id(name)
        return np.flatnonzero(
            (self.model.geom_bodyid == b) & (self.model.geom_group == VISUAL_GROUP)
        )


def _parking(asset: ObjectAsset, name: str, k: int) -> Placement:
    """A resting pose on the floor behind the robot, out of the cameras' view, slot k."""
    rest = _rest_poses(asset)[0]
    xy = np.array([-1.2 - 0.3 * (k % 5), -1.2 - 0.3 * (k // 5)])
    pos = np.array([*xy, _FLOOR_Z - rest.z_min])
    return Placement(name, asset, pos, rest.quat.copy(), rest.hull + xy)


def settle(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    speeds: Callable[[], np.ndarray],
    max_time: float,
    tol: float,
    hold_time: float = 0.1,
) -> float:
    """Step physics until max(speeds()) < tol (m/s) for `hold_time` s, or `max_time` s passed.

    Returns the simulated time spent (seconds).
    """
    dt = model.opt.timestep
    chunk = max(1, int(round(0.02 / dt)))
    t, calm = 0.0, 0.0
    while t < max_time:
        mujoco.mj_step(model, data, nstep=chunk)
        t += chunk * dt
        s = speeds()
        calm = calm + chunk * dt if (len(s) == 0 or s.max() < tol) else 0.0
        if calm >= hold_time:
            break
    return t


def _final_spec(stage: _Stage, placements: Sequence[Placement], world: Layout) -> mujoco.MjSpec:
    """The stage with every object at its resting pose and a keyframe of the settled state."""
    spec = stage.spec.copy()
    for p in placements:
        add_object(spec, p.asset, p.name, pos=p.pos, quat=p.quat)
    qpos = world.data.qpos.copy()
    ctrl = world.data.ctrl.copy()
    spec.add_key(name=INITIAL_KEY, qpos=qpos.tolist(), ctrl=ctrl.tolist() if len(ctrl) else [])
    return spec
