"""What both boxgrasp envs share: a scene per episode, the Panda, rendering, ground truth.

`SceneEnv` builds a scene from a preset and the env's `np_random` on reset (every
`episodes_per_scene` resets, and always when `reset` is given a seed), puts the arm at home,
and offers the observation pieces (images, proprio, target detection box) and the ground
truth for `info`. Subclasses define the spaces, `step`, and which pieces they observe.

A renderer (one GL context) is created in the process that uses the env, on the first reset,
so envs can be built in `AsyncVectorEnv` workers (spawn). Close the env to free it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from geometry import check_int
from perception.detection import mask_box
from perception.detectors import Detector
from perception.record import ObjectRecord
from perception.sim_query import camera_query, detection_facts
from perception.types import Query
from scenes.builder import (
    IMAGE_SIDE_RANGE,
    CameraConfig,
    ProceduralObjects,
    Scene,
    SceneConfig,
    build_scene,
    offscreen_size,
)
from scenes.exceptions import SceneError
from scenes.panda import ARM_JOINT_LIMITS, GRIPPER_MAX_OPENING
from scenes.presets import PRESETS
from sim.arm import ArmController
from sim.depth_noise import DepthNoise, as_depth_noise
from sim.motions import ControllerConfig
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import visible_fractions
from tasks.exceptions import ConfigError, InvalidActionError, TaskError

__all__ = [
    "SceneEnv",
    "PerceptionView",
    "CAMERAS",
    "OBJECT_SETS",
    "PROPRIO_DIM",
    "ResetNeeded",
    "check_action",
]

# Public camera names -> camera names in the scene model.
CAMERAS = {"scene": "scene", "wrist": "panda/wrist"}
OBJECT_SETS = ("procedural", "procedural-train")
PROPRIO_DIM = 15  # arm joints (7), gripper opening (1), grasp site position (3), quaternion (4)
_DEPTH_MAX = 10.0  # metres; depth is 0 where nothing is hit
_POS_BOUND = 2.0  # metres: the grasp site stays inside this cube around the base
_RESET_OPTIONS = ("target", "keep_scene")
_PROPRIO_LOW = np.array(
    [lim[0] for lim in ARM_JOINT_LIMITS] + [0.0] + [-_POS_BOUND] * 3 + [-1.0] * 4, np.float32
)
_PROPRIO_HIGH = np.array(
    [lim[1] for lim in ARM_JOINT_LIMITS] + [GRIPPER_MAX_OPENING] + [_POS_BOUND] * 3 + [1.0] * 4,
    np.float32,
)


class ResetNeeded(TaskError):
    """`step` was called on a finished episode (or before the first `reset`)."""


@dataclass(frozen=True, eq=False)
class PerceptionView:
    """What a pose estimator gets from the scene camera now, plus the truth to score it.

    query: the target's `perception.types.Query` (RGB, K, its detector's best detection,
    depth in metres), None when the detector found nothing (the truth detector: no pixel of
    it is in view); T_world_cam [4, 4] (OpenCV axes); T_cam_target [4, 4]: ground truth, for
    the oracle and for scoring only; detection: the detection's facts against the truth
    (`perception.sim_query.detection_facts`: detector, box, score, IoU with the target's
    visible mask, the object it overlaps most), for scoring only.
    """

    query: Query | None
    T_world_cam: np.ndarray
    T_cam_target: np.ndarray
    detection: dict | None = None


def check_action(action: Any, space: spaces.Box) -> tuple[np.ndarray, bool]:
    """The action as float64 [n] clipped into `space`, and whether clipping changed it.

    NaN or infinite entries, a wrong shape or something that is not numbers raise
    InvalidActionError (a TaskError and a ValueError) before anything moves.
    """
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidActionError(
            f"action must be {space.shape[0]} numbers, got {action!r}"
        ) from exc
    if a.shape != space.shape:
        raise InvalidActionError(f"action must have shape {space.shape}, got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.flatnonzero(~np.isfinite(a)).tolist()
        raise InvalidActionError(
            f"action contains NaN or inf at indices {bad}: {a.tolist()}; the env was not "
            "stepped; pass finite numbers (out-of-range values are clipped)"
        )
    clipped = np.clip(a, space.low.astype(np.float64), space.high.astype(np.float64))
    return clipped, bool(np.any(clipped != a))


class SceneEnv(gym.Env):
    """Base of the boxgrasp envs (see the subclasses' docstrings for the user documentation)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        object_set: str = "procedural",
        n_objects: int | None = None,
        preset: str = "single",
        target_visible: tuple[float, float] | None = None,
        width: int = 640,
        height: int = 480,
        cameras: tuple[str, ...] = ("scene",),
        render_mode: str | None = None,
        episodes_per_scene: int = 1,
        controller: ControllerConfig | None = None,
        multisamples: int = 4,
        wrist_size: tuple[int, int] | None = None,
        skybox: bool = True,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got "
                f"{render_mode!r}"
            )
        lo, hi = IMAGE_SIDE_RANGE
        if not all(isinstance(v, int) and lo <= v <= hi for v in (width, height)):
            raise ConfigError(f"width and height must be ints in {lo}..{hi}, got {width}x{height}")
        cameras = tuple(cameras)
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or not cameras or cameras[0] != "scene" or len(set(cameras)) != len(cameras):
            raise ConfigError(
                f"cameras must start with 'scene' and name each of {tuple(CAMERAS)} at most once, "
                f"got {cameras}"
            )
        if not (isinstance(episodes_per_scene, int) and episodes_per_scene >= 1):
            raise ConfigError(f"episodes_per_scene must be an int >= 1, got {episodes_per_scene}")
        wrist_size = (width, height) if wrist_size is None else tuple(wrist_size)
        buffer = offscreen_size(width, height)
        if not (
            len(wrist_size) == 2
            and all(
                isinstance(v, int) and 0 < v <= m for v, m in zip(wrist_size, buffer, strict=True)
            )
        ):
            raise ConfigError(
                f"wrist_size must be (width, height) ints of at most {buffer[0]}x{buffer[1]} "
                f"(the offscreen buffer of a {width}x{height} scene camera), got {wrist_size!r}"
            )
        self.render_mode = render_mode
        self.width, self.height, self.cameras = width, height, cameras
        self.wrist_size, self.skybox = wrist_size, bool(skybox)
        self.episodes_per_scene = episodes_per_scene
        self.scene_config = _scene_config(
            object_set, n_objects, preset, target_visible, width, height, "wrist" in cameras
        )
        self.controller_config = controller
        check_int(multisamples, "multisamples", 0, 16, error=ConfigError)
        self.multisamples = multisamples
        cfg = self.scene_config
        self.max_objects = cfg.n_objects + (cfg.max_occluders if cfg.target_visible else 0)
        self.scene: Scene | None = None
        self.sim: Simulation | None = None
        self.arm: ArmController | None = None
        self._renderer: SceneRenderer | None = None
        self._wrist_renderer: SceneRenderer | None = None  # when wrist_size differs
        self._episodes_on_scene = 0
        self.target: str | None = None
        self._rest_z = 0.0
        self._visible: dict[str, float] = {}
        self._frame: np.ndarray | None = None  # scene-camera RGB of the current state

    # ------------------------------------------------------------------ spaces

    def _image_spaces(self) -> dict[str, spaces.Space]:
        out: dict[str, spaces.Space] = {}
        for cam in self.cameras:
            key = "rgb" if cam == "scene" else f"{cam}_rgb"
            w, h = self.wrist_size if cam == "wrist" else (self.width, self.height)
            out[key] = spaces.Box(0, 255, (h, w, 3), np.uint8)
        return out

    def _target_spaces(self) -> dict[str, spaces.Space]:
        w, h = float(self.width), float(self.height)
        return {
            "target": spaces.Discrete(self.max_objects + 1),
            "target_box": spaces.Box(
                np.zeros(4, np.float32), np.array([w, h, w, h], np.float32), dtype=np.float32
            ),
        }

    @staticmethod
    def _proprio_space() -> spaces.Box:
        return spaces.Box(_PROPRIO_LOW, _PROPRIO_HIGH, dtype=np.float32)

    # ------------------------------------------------------------------- reset

    def _new_episode(self, seed: int | None, options: dict | None) -> None:
        """Build or reuse a scene, put everything at rest, choose the target."""
        options = dict(options or {})
        unknown = sorted(set(options) - set(_RESET_OPTIONS))
        if unknown:
            raise ConfigError(f"unknown reset options {unknown}; valid: {list(_RESET_OPTIONS)}")
        keep = bool(options.get("keep_scene", False))
        if keep and self.scene is None:
            raise ConfigError("reset(options={'keep_scene': True}) needs a scene: reset once first")
        rebuild = not keep and (
            seed is not None
            or self.scene is None
            or self._episodes_on_scene >= self.episodes_per_scene
        )
        if rebuild:
            self._build(self.np_random)
        else:
            self.sim.reset()
            self.arm.sync()
        self._episodes_on_scene += 1
        self.target = self._choose_target(options.get("target"), fresh=rebuild)
        self._rest_z = float(self.sim.T_world_obj(self.target)[2, 3])
        if rebuild:  # every reset of a scene starts from the same state: measure once
            self._visible = visible_fractions(self.sim, self._renderer, "scene")
        self._frame = None

    def _build(self, rng: np.random.Generator) -> None:
        try:
            scene = build_scene(self.scene_config, rng)
        except SceneError as exc:
            raise TaskError(f"could not build a scene for this episode: {exc}") from exc
        self._close_renderers()
        self.scene = scene
        self.sim = Simulation(scene)
        self.arm = ArmController(self.sim.model, self.sim.data, config=self.controller_config)
        # Multisample anti-aliasing is set per model; software GL pays 2-3x for 4 samples.
        self.sim.model.vis.quality.offsamples = self.multisamples
        self._renderer = SceneRenderer(self.sim, self.width, self.height, skybox=self.skybox)
        if "wrist" in self.cameras and self.wrist_size != (self.width, self.height):
            self._wrist_renderer = SceneRenderer(self.sim, *self.wrist_size, skybox=self.skybox)
        self._episodes_on_scene = 0

    def _choose_target(self, requested: Any, fresh: bool) -> str:
        objects = [n for n in self.scene.objects if n not in self.scene.occluders]
        if requested is not None:
            if isinstance(requested, str) and requested in self.scene.objects:
                return requested
            if isinstance(requested, (int, np.integer)) and 1 <= requested <= len(
                self.scene.objects
            ):
                return self.scene.objects[int(requested) - 1]
            raise ConfigError(
                f"reset option target must be an object name or segmentation id 1.."
                f"{len(self.scene.objects)}, got {requested!r}; objects: {list(self.scene.objects)}"
            )
        if fresh or self.scene_config.target_visible is not None:
            return self.scene.target
        return objects[int(self.np_random.integers(len(objects)))]

    # -------------------------------------------------------------- observation

    def _images(self) -> dict[str, np.ndarray]:
        out = {}
        for cam in self.cameras:
            renderer = self._wrist_renderer if cam == "wrist" else None
            rgb = (renderer or self._renderer).rgb(CAMERAS[cam])
            if cam == "scene":
                self._frame = rgb
                out["rgb"] = rgb.copy()
            else:
                out[f"{cam}_rgb"] = rgb
        return out

    def _depth(self) -> np.ndarray:
        return np.clip(self._renderer.depth("scene"), 0.0, _DEPTH_MAX).astype(np.float32)

    def _target_obs(self) -> dict[str, np.ndarray | int]:
        seg = self._renderer.segmentation("scene")
        box = mask_box(seg == self.sim.object_id(self.target))
        box = np.zeros(4) if box is None else box
        w, h = self.width, self.height
        box = np.clip(box, 0.0, [w, h, w, h]).astype(np.float32)
        return {"target": int(self.sim.object_id(self.target)), "target_box": box}

    def _proprio(self) -> np.ndarray:
        arm = self.arm
        T = arm.grasp_pose()
        quat = _mat_to_quat(T[:3, :3])
        v = np.concatenate([arm.arm_qpos(), [arm.opening()], T[:3, 3], quat])
        return np.clip(v, _PROPRIO_LOW, _PROPRIO_HIGH).astype(np.float32)

    # ------------------------------------------------------------ ground truth

    @property
    def visible_fractions(self) -> dict[str, float]:
        """Visible fraction of every object in the scene camera at rest, name -> [0, 1]."""
        return dict(self._visible)

    def target_lift_m(self) -> float:
        """Height of the target above its resting height (m)."""
        return float(self.sim.T_world_obj(self.target)[2, 3]) - self._rest_z

    def _truth(self) -> dict[str, Any]:
        """Ground truth for `info`: fixed shapes (padded to max_objects) for vector envs."""
        sim = self.sim
        poses = np.zeros((self.max_objects, 4, 4))
        visible = np.zeros(self.max_objects)
        for i, name in enumerate(sim.objects[: self.max_objects]):
            poses[i] = sim.T_world_obj(name)
            visible[i] = self._visible.get(name, 0.0)
        return {
            "target_name": self.target,
            "object_names": tuple(sim.objects),
            "T_world_target": sim.T_world_obj(self.target),
            "T_world_objects": poses,
            "visible_fractions": visible,
            "target_visible_fraction": float(self._visible.get(self.target, 0.0)),
            "T_world_cam": sim.T_world_cam("scene"),
            "K": self._renderer.K("scene"),
        }

    def perception_view(
        self,
        rng: np.random.Generator | None = None,
        box_jitter: float = 0.0,
        *,
        depth_noise: float | DepthNoise = 0.0,
        mask_noise: float = 0.0,
        detector: Detector | None = None,
        record: ObjectRecord | None = None,
        prior: np.ndarray | None = None,
    ) -> PerceptionView:
        """The target's query from the scene camera now (`perception.sim_query.
        camera_query`: RGB, depth and `detector`'s best detection), with the camera pose, the
        truth and the detection's facts. detector: what finds the target (None: the truth
        detector, the segmentation with its box jittered by `box_jitter` x its size and its
        mask's boundary moved by `mask_noise` pixels on average, drawn from `rng`; a detector
        given carries its own errors, and these two must be 0). record: the target's
        ObjectRecord, which a detector searches for. prior: T_cam_obj [4, 4] in the scene
        camera where the caller believes the target is (the last estimate), for the detector.
        depth_noise: the depth as a real sensor's, a scale of
        `sim.depth_noise.DepthNoise.scaled` (0: exact, 1: RealSense D435-like) or a
        DepthNoise (drawn from `rng` after the box jitter and mask noise)."""
        if self.sim is None:
            raise ResetNeeded("call reset() before perception_view()")
        cq = camera_query(
            self.sim, self._renderer, "scene", self.target, rng, detector=detector,
            record=record, prior=prior, detection_noise=box_jitter,
            depth_noise=as_depth_noise(depth_noise), mask_noise_px=mask_noise,
        )  # fmt: skip
        return PerceptionView(
            query=cq.query,
            T_world_cam=self.sim.T_world_cam("scene"),
            T_cam_target=self.sim.T_cam_obj("scene", self.target),
            detection=detection_facts(cq, self.sim, self.target),
        )

    @property
    def target_asset(self):
        """The target's ObjectAsset (for registering it from rendered reference views)."""
        if self.sim is None:
            raise ResetNeeded("call reset() first")
        return self.sim.asset(self.target)

    # ----------------------------------------------------------------- render

    def render(self) -> np.ndarray | None:
        """The scene camera's RGB [H, W, 3] uint8 of the current state (render_mode
        "rgb_array"), None without a render mode."""
        if self.render_mode is None:
            return None
        if self._renderer is None:
            raise ResetNeeded("call reset() before render()")
        if self._frame is None:
            self._frame = self._renderer.rgb("scene")
        return self._frame.copy()

    def close(self) -> None:
        """Free the renderers (idempotent)."""
        self._close_renderers()
        super().close()

    def _close_renderers(self) -> None:
        for renderer in (self._renderer, self._wrist_renderer):
            if renderer is not None:
                renderer.close()
        self._renderer = self._wrist_renderer = None


def _scene_config(
    object_set: str | Path,
    n_objects: int | None,
    preset: str,
    target_visible: tuple[float, float] | None,
    width: int,
    height: int,
    wrist: bool,
) -> SceneConfig:
    key = str(preset).strip().lower().replace("-", "_")
    if key not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    base = PRESETS[key]
    if n_objects is not None and not (isinstance(n_objects, int) and n_objects >= 1):
        raise ConfigError(f"n_objects must be an int >= 1 or None (the preset's), got {n_objects}")
    if target_visible is not None:
        lo, hi = (float(v) for v in target_visible)
        if not 0.0 <= lo <= hi <= 1.0:
            raise ConfigError(
                f"target_visible must be (min, max) with 0 <= min <= max <= 1, got {target_visible}"
            )
        target_visible = (lo, hi)
    else:
        target_visible = base.target_visible
    return dataclasses.replace(
        base,
        n_objects=base.n_objects if n_objects is None else n_objects,
        objects=_object_source(object_set),
        camera=dataclasses.replace(CameraConfig(), width=width, height=height),
        target_visible=target_visible,
        wrist_camera=wrist,
    )


def _object_source(object_set: str | Path):
    if object_set == "procedural":
        return ProceduralObjects(split="test")
    if object_set == "procedural-train":
        return ProceduralObjects(split="train")
    path = Path(object_set)
    if not path.is_dir():
        raise ConfigError(
            f"object_set must be one of {OBJECT_SETS} or a folder of objects, got "
            f"{str(object_set)!r} (no such folder)"
        )
    from scenes.importer import load_objects

    try:
        return tuple(load_objects(path))
    except SceneError as exc:
        raise ConfigError(f"object_set folder {path}: {exc}") from exc


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q
