"""Wrappers for the boxgrasp envs.

`PoseEstimateObservation` adds a pose estimate of the target to the observation, made from the
scene camera every k steps by any estimator of `perception.estimators`, so a policy (or a grasp
planner) can consume estimated poses instead of the truth. On reset it registers the target
from rendered reference views (`perception.references.register`; records are cached per
object asset), the way the evaluation protocol does: the estimator never sees the mesh.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from geometry import invert, quat_from_matrix, rotation_angle_deg
from perception.detectors import Detector
from perception.estimators import Estimator, make_estimator
from perception.estimators.base import registration_features
from perception.exceptions import PerceptionError
from perception.record import ObjectRecord
from perception.references import register
from perception.sim_query import detector_for
from perception.types import PoseEstimate
from sim.depth_noise import DepthNoise, as_depth_noise
from sim.exceptions import InvalidValueError
from tasks.envs.scene_env import SceneEnv
from tasks.evaluation.config import DEFAULT_DETECTOR, detector_features
from tasks.exceptions import ConfigError

__all__ = ["PoseEstimateObservation", "POSE_KEY"]

POSE_KEY = "target_pose_est"
_POS_BOUND = 2.0


class PoseEstimateObservation(gym.Wrapper):
    """Adds `target_pose_est` to a boxgrasp env's Dict observation.

    `target_pose_est`: Box(8,) float32 = world position of the target's object frame (3, m),
    its orientation as a quaternion (w, x, y, z) (4), and the estimator's confidence (1, 0 when
    the estimate failed or the target was not in view). Estimated on reset and then every
    `every` steps from the scene camera's current query (`SceneEnv.perception_view`: RGB,
    depth and the target's detection by `detector`, searched near the last good estimate,
    and `depth_noise` for a real depth sensor); in between, and after a failed estimate, the
    last good estimate is repeated (its confidence kept as it was, or 0 before the first good
    one). `info["pose_estimate"]` holds that step's PoseEstimate-facts (when one was made):
    ok, failure, confidence, translation and rotation error against the truth (cm, degrees),
    and detection: the detection's facts against the truth (`perception.sim_query.
    detection_facts`: box, score, IoU with the target's visible mask, the object it overlaps
    most); the PoseEstimate itself (with its timings) is `last_estimate`.

    | argument        | default  | meaning                                                     |
    | --------------- | -------- | ----------------------------------------------------------- |
    | estimator       | "oracle" | a name for `make_estimator` ("oracle", "matching",          |
    |                 |          | "boxdreamer", "rgbd", with "+sift" or "+rgbd") or an        |
    |                 |          | Estimator                                                   |
    | every           | 1        | estimate every this many steps                              |
    | track           | True     | after a good estimate, track it (`Estimator.track` from the |
    |                 |          | last pose: rgbd refines it in ~20 ms instead of searching)  |
    | n_views         | 5        | reference views for registration                            |
    | detector        | "truth"  | what finds the target: a name for `make_detector` ("truth": |
    |                 |          | the segmentation, the ablation; "rgbd": from the record     |
    |                 |          | alone; "pkg.module:Class") or a Detector                    |
    |                 |          | (`tasks.evaluation.config.DEFAULT_DETECTOR`)                |
    | box_jitter      | 0.0      | std of each detection box edge, a fraction of the box size  |
    |                 |          | (the truth detector's alone)                                |
    | register_kwargs | None     | keyword arguments of `perception.references.register`       |
    | depth_noise     | 0.0      | the query's depth as a real sensor's: a scale of            |
    |                 |          | `sim.depth_noise.DepthNoise.scaled` (0: exact, 1: RealSense |
    |                 |          | D435-like at 640x480) or a DepthNoise                       |
    | mask_noise      | 0.0      | mean error of the detection mask's boundary, pixels         |
    |                 |          | (`perception.detection.noisy_mask`; bleeds onto touching    |
    |                 |          | objects; the truth detector's alone)                        |

    The oracle reads the ground truth the query carries (`perception.types.Query.truth`).
    Randomness (reference viewpoints, box jitter, mask and depth noise) comes from a
    generator seeded by `reset(seed=...)`, independent of the env's own; without noise the
    queries draw nothing from it.
    Each estimate is `estimator.estimate(query, record)`, or with `track` and a previous good
    estimate `estimator.track(query, record, T_prev)` (estimators without a tracker estimate).
    """

    def __init__(
        self,
        env: gym.Env,
        estimator: str | Estimator = "oracle",
        every: int = 1,
        n_views: int = 5,
        box_jitter: float = 0.0,
        register_kwargs: dict[str, Any] | None = None,
        depth_noise: float | DepthNoise = 0.0,
        mask_noise: float = 0.0,
        track: bool = True,
        detector: str | Detector = DEFAULT_DETECTOR,
    ) -> None:
        super().__init__(env)
        if not isinstance(env.unwrapped, SceneEnv):
            raise ConfigError(
                f"PoseEstimateObservation wraps boxgrasp envs, got {type(env.unwrapped).__name__}"
            )
        if not isinstance(env.observation_space, spaces.Dict):
            raise ConfigError("PoseEstimateObservation needs a Dict observation space")
        if not (isinstance(every, int) and every >= 1):
            raise ConfigError(f"every must be an int >= 1, got {every!r}")
        if not (isinstance(n_views, int) and n_views >= 1):
            raise ConfigError(f"n_views must be an int >= 1, got {n_views!r}")
        self.estimator = make_estimator(estimator) if isinstance(estimator, str) else estimator
        self.every, self.n_views, self.box_jitter = every, n_views, float(box_jitter)
        self.track = bool(track)
        try:
            self.depth_noise = as_depth_noise(depth_noise)
        except InvalidValueError as exc:
            raise ConfigError(f"depth_noise: {exc}") from exc
        if not (isinstance(mask_noise, (int, float)) and 0 <= mask_noise < float("inf")):
            raise ConfigError(f"mask_noise must be a finite number >= 0 (px), got {mask_noise!r}")
        self.mask_noise = float(mask_noise)
        if isinstance(detector, Detector):
            if self.box_jitter or self.mask_noise:
                raise ConfigError(
                    "box_jitter and mask_noise are the truth detector's stand-in noise; a "
                    f"Detector given ({detector.name!r}) carries its own (set them to 0)"
                )
            self.detector = detector
        else:
            try:
                self.detector = detector_for(detector, self.box_jitter, self.mask_noise)
            except PerceptionError as exc:
                raise ConfigError(f"detector: {exc}") from exc
        self.register_kwargs = dict(register_kwargs or {})
        self.register_kwargs.setdefault(
            "features",
            registration_features((self.estimator.name, *detector_features(self.detector))),
        )
        low = np.array([-_POS_BOUND] * 3 + [-1.0] * 4 + [0.0], np.float32)
        high = np.array([_POS_BOUND] * 3 + [1.0] * 4 + [1.0], np.float32)
        self.observation_space = spaces.Dict(
            {**env.observation_space.spaces, POSE_KEY: spaces.Box(low, high, dtype=np.float32)}
        )
        self._rng = np.random.default_rng()
        self._records: dict[int, tuple[Any, ObjectRecord]] = {}
        self._pose = np.zeros(8, np.float32)
        self._T_world_obj: np.ndarray | None = None
        self._steps = 0
        self.record: ObjectRecord | None = None
        self.last_estimate: PoseEstimate | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Reset the env, register its target (cached per asset) and estimate its pose."""
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._records.clear()
        self.record = self._record_for(self.env.unwrapped.target_asset)
        self._pose = np.zeros(8, np.float32)
        self._T_world_obj = None
        self._steps = 0
        info = dict(info)
        info["pose_estimate"] = self._estimate()
        return self._with_pose(obs), info

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Step the env; estimate the target's pose again every `every` steps."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self._steps % self.every == 0:
            info = dict(info)
            info["pose_estimate"] = self._estimate()
        return self._with_pose(obs), reward, terminated, truncated, info

    def _record_for(self, asset) -> ObjectRecord:
        key = id(asset)
        cached = self._records.get(key)
        if cached is not None and cached[0] is asset:
            return cached[1]
        record = register(asset, self.n_views, self._rng, **self.register_kwargs)
        self._records[key] = (asset, record)
        return record

    def _estimate(self) -> dict[str, Any]:
        env: SceneEnv = self.env.unwrapped
        noisy = self.box_jitter or self.mask_noise or self.depth_noise is not None
        prior = None
        if self._T_world_obj is not None:
            prior = invert(env.sim.T_world_cam("scene")) @ self._T_world_obj
        view = env.perception_view(
            self._rng if noisy else None,
            depth_noise=self.depth_noise,
            detector=self.detector,
            record=self.record,
            prior=prior,
        )
        if view.query is None:
            est = PoseEstimate.failed("target not detected")
        else:
            if self.track and self._T_world_obj is not None:
                T_prev = invert(view.T_world_cam) @ self._T_world_obj
                est = self.estimator.track(view.query, self.record, T_prev)
            else:
                est = self.estimator.estimate(view.query, self.record)
        facts: dict[str, Any] = {
            "ok": est.ok,
            "failure": est.failure or "",
            "confidence": float(est.confidence),
            "detection": view.detection,
        }
        self.last_estimate = est
        if est.ok:
            T_world_obj = view.T_world_cam @ est.T_cam_obj
            self._T_world_obj = T_world_obj
            q = quat_from_matrix(T_world_obj[:3, :3])
            pos = np.clip(T_world_obj[:3, 3], -_POS_BOUND, _POS_BOUND)
            self._pose = np.concatenate([pos, q, [np.clip(est.confidence, 0, 1)]]).astype(
                np.float32
            )
            facts["rot_err_deg"] = float(
                rotation_angle_deg(view.T_cam_target[:3, :3], est.T_cam_obj[:3, :3])
            )
            facts["trans_err_cm"] = float(
                100 * np.linalg.norm(est.T_cam_obj[:3, 3] - view.T_cam_target[:3, 3])
            )
        return facts

    def _with_pose(self, obs: dict[str, Any]) -> dict[str, Any]:
        out = dict(obs)
        out[POSE_KEY] = self._pose.copy()
        return out

    def estimated_T_world_obj(self) -> np.ndarray | None:
        """The current estimate as T_world_obj [4, 4] (None before a good one)."""
        return None if self._T_world_obj is None else self._T_world_obj.copy()
