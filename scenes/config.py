"""What a scene is made of: the config types, their checks, and the object source.

`SceneConfig` (with its `CameraConfig` and `LightConfig`) is everything `build_scene` needs
besides the rng; `check_config` checks one, naming the field and its valid range, and
`asset_drawer` turns its object source into a function that draws the next asset.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from geometry import check_int, check_number, check_vector
from scenes import procedural
from scenes.asset import ObjectAsset
from scenes.exceptions import AssetError, SceneError

__all__ = [
    "ObjectSource",
    "ProceduralObjects",
    "CameraConfig",
    "LightConfig",
    "SceneConfig",
    "check_config",
    "check_fits_table",
    "asset_drawer",
    "WORKSPACE",
    "IMAGE_SIDE_RANGE",
]

# (x range, y range) of the region objects rest in, world frame, metres.
WORKSPACE = ((0.35, 0.70), (-0.25, 0.25))
_MAX_HEIGHT = 0.6  # tallest object accepted: the arm reaches about this high above the table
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
    shared_model: for a pooled object set (a fixed sequence of assets, `scenes.pool`), the
        scene's model is the worker's pool itself, not a compile of its own: no compile and
        no renderer upload per scene, but the scene is valid only until the next one is
        built on the same thread and object set (what an evaluation worker does).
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
    shared_model: bool = False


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


def check_config(config: SceneConfig) -> None:
    check_int(config.n_objects, "n_objects", 0, error=SceneError)
    check_int(config.max_occluders, "max_occluders", 0, error=SceneError)
    check_int(config.max_attempts, "max_attempts", 1, error=SceneError)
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
    check_int(cam.width, "camera.width", lo, hi, hint="pixels", error=SceneError)
    check_int(cam.height, "camera.height", lo, hi, hint="pixels", error=SceneError)
    check_number(
        cam.fovy_deg,
        "camera.fovy_deg",
        1.0,
        170.0,
        low_open=True,
        high_open=True,
        what="a vertical field of view (deg)",
        error=SceneError,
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
    check_int(lo, "lights.count min", 0, error=SceneError)
    check_int(hi, "lights.count max", lo, hint="lights.count is (min, max)", error=SceneError)
    for name, pair, rule, low, high in (
        ("intensity", lights.intensity, "0 <= min <= max", 0.0, math.inf),
        ("elevation_deg", lights.elevation_deg, "0 <= min <= max <= 90", 0.0, 90.0),
        ("azimuth_deg", lights.azimuth_deg, "min <= max", -math.inf, math.inf),
    ):
        a, b = check_vector(pair, 2, f"lights.{name}", SceneError)
        if not low <= a <= b <= high:
            raise SceneError(f"lights.{name} must be a range (min, max) with {rule}, got {pair}")
    check_number(lights.ambient, "lights.ambient", 0.0, 1.0, what="a grey level", error=SceneError)


def asset_drawer(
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
