"""`boxgrasp/Pick-v0`: closed-loop picking at 20 Hz with end-effector delta actions."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from scenes.panda import GRIPPER_MAX_OPENING
from sim.motions import ControllerConfig
from tasks.envs.scene_env import ResetNeeded, SceneEnv, check_action
from tasks.exceptions import ConfigError
from tasks.grasp_execution import ContactLog, held_between_pads

__all__ = ["PickEnv", "CONTROL_HZ", "MAX_DELTA_POS_M", "MAX_DELTA_ROT_RAD"]

CONTROL_HZ = 20.0
MAX_DELTA_POS_M = 0.015  # per step at |action| = 1: 0.3 m/s
MAX_DELTA_ROT_RAD = 0.075  # per step at |action| = 1: 1.5 rad/s
CONTROL_DT_S = 0.05  # one IK solve per step; the joint servos track it on the real physics
# The hand's reference stays in this world box (metres): above the table, in front of the base.
_REACH_LOW = np.array([0.15, -0.45, 0.0])
_REACH_HIGH = np.array([0.85, 0.45, 0.55])
_OBS_MODES = ("rgb", "state")


class PickEnv(SceneEnv):
    """Closed-loop picking: move the hand with delta commands at 20 Hz, grasp and lift the target.

    Each step moves the reference of the Panda's grasp site by the commanded delta along a
    straight line over 0.05 s (`sim.arm.ArmController.servo`: differential IK with mink, one
    solve per `controller.control_dt`, 50 ms by default here, joint servos tracking it on the
    real physics) and sets the gripper's opening command. At full speed the hand lags its
    reference by about one step (it covers 12.5 of 15 cm in 10 steps).

    ## Action space

    `Box(-1, 1, (7,), float32)`, scaled:

    | index | meaning                                                         | at +-1        |
    |-------|-----------------------------------------------------------------|---------------|
    | 0-2   | change of the grasp-site position, world frame                  | +-1.5 cm      |
    | 3-5   | change of its orientation, rotation vector in the world frame   | +-0.075 rad   |
    | 6     | gripper opening command: -1 closed, +1 open (8 cm), linear       | 0..0.08 m     |

    The position reference stays in x 0.15..0.85, y -0.45..0.45, z 0..0.55 m; the IK keeps the
    hand 2 mm off the table. Out-of-bounds actions are clipped into [-1, 1] (`info
    ["action_clipped"]`); NaN or inf, or a wrong shape, raises `InvalidActionError`
    (`tasks.exceptions`, a ValueError) and leaves the sim untouched.

    ## Observation space

    `Dict`; with obs_mode "rgb" (default):

    | key       | space                         | meaning                                   |
    |-----------|-------------------------------|-------------------------------------------|
    | rgb       | Box(0, 255, (H, W, 3), uint8) | scene camera colour image                 |
    | wrist_rgb | Box(0, 255, (h, w, 3), uint8) | wrist camera (with "wrist" in cameras),   |
    |           |                               | (w, h) = wrist_size                       |
    | target    | Discrete(max_objects + 1)     | segmentation id of the target (1..N)      |
    | proprio   | Box(15,) float32              | joint angles (7, rad), gripper opening    |
    |           |                               | (m), grasp-site position (3, m) and       |
    |           |                               | quaternion (w, x, y, z)                   |

    obs_mode "state" keeps only `target` and `proprio` (no rendering per step): add the
    target's pose with `tasks.wrappers.PoseEstimateObservation` (estimated from the scene
    camera every k steps by any `perception` estimator).

    ## Reward, termination, info

    Dense, three named terms in `info["reward_terms"]` that add up to the reward: `reach` = 1 -
    tanh(3 d) (d: grasp site to the target's box centre, m), `grasp` = 1 while both pads touch
    the target, `lift` = 2 min(h / 0.10, 1) while it is held (h: height above its resting
    height). `info["success"]` (sparse): the target has been at least 10 cm above its resting
    height and between both fingers for the last 1 s (20 steps), the rule of
    docs/architecture.md; the episode then terminates (unless terminate_on_success=False).
    `truncated` after max_steps steps. `info` also holds the ground truth of `GraspPose-v0`
    (target and object poses, visible fractions at reset, camera pose and intrinsics), `lift_m`,
    `held`, `touched_others` (other objects an arm geom touches at the end of the step),
    `motion_status` (the step's `MotionResult.status`: "timeout" is the normal case, the period
    ended with the hand still moving) and `action_clipped`.

    ## Arguments

    As `GraspPose-v0` (object_set, n_objects, preset, target_visible, width, height,
    render_mode, episodes_per_scene, controller), plus:

    | argument             | default            | meaning                                  |
    |----------------------|--------------------|------------------------------------------|
    | cameras              | ("scene", "wrist") | cameras observed in obs_mode "rgb"       |
    | obs_mode             | "rgb"              | "rgb" (images + proprio), "state"        |
    | max_steps            | 200                | steps before `truncated` (10 s)          |
    | terminate_on_success | True               | end the episode on success               |
    | multisamples         | 0                  | anti-aliasing samples of the images (0:  |
    |                      |                    | off, 2-3x cheaper in software GL; 4 is   |
    |                      |                    | GraspPose-v0's and MuJoCo's default)     |
    | wrist_size           | (128, 128)         | wrist image (width, height), its own     |
    |                      |                    | renderer when it differs from the scene's|
    | skybox               | False              | draw the sky (15 % of a frame in software|
    |                      |                    | GL; the views are of the table)          |

    Seeding as in `GraspPose-v0`: same seed, same scene, same images, same episode for the
    same actions.

    ## Version history

    - v0: initial version (20 Hz; an unreleased 10 Hz draft had 3 cm / 0.15 rad per step).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(CONTROL_HZ)}

    def __init__(
        self,
        *,
        object_set: str = "procedural",
        n_objects: int | None = None,
        preset: str = "single",
        target_visible: tuple[float, float] | None = None,
        width: int = 640,
        height: int = 480,
        cameras: tuple[str, ...] = ("scene", "wrist"),
        render_mode: str | None = None,
        episodes_per_scene: int = 1,
        obs_mode: str = "rgb",
        max_steps: int = 200,
        terminate_on_success: bool = True,
        controller: ControllerConfig | None = None,
        multisamples: int = 0,
        wrist_size: tuple[int, int] = (128, 128),
        skybox: bool = False,
    ) -> None:
        if obs_mode not in _OBS_MODES:
            raise ConfigError(f"obs_mode must be one of {_OBS_MODES}, got {obs_mode!r}")
        if not (isinstance(max_steps, int) and max_steps >= 1):
            raise ConfigError(f"max_steps must be an int >= 1, got {max_steps!r}")
        super().__init__(
            object_set=object_set,
            n_objects=n_objects,
            preset=preset,
            target_visible=target_visible,
            width=width,
            height=height,
            cameras=cameras,
            render_mode=render_mode,
            episodes_per_scene=episodes_per_scene,
            multisamples=multisamples,
            wrist_size=wrist_size,
            skybox=skybox,
            controller=(
                ControllerConfig(control_dt=CONTROL_DT_S) if controller is None else controller
            ),
        )
        self.obs_mode, self.max_steps = obs_mode, max_steps
        self.terminate_on_success = terminate_on_success
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        obs = self._image_spaces() if obs_mode == "rgb" else {}
        obs["target"] = self._target_spaces()["target"]
        obs["proprio"] = self._proprio_space()
        self.observation_space = spaces.Dict(obs)
        self._done = True
        self._steps = 0
        self._held_s = 0.0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """New episode (see `GraspPose-v0` for seeding and options)."""
        super().reset(seed=seed)
        self._new_episode(seed, options)
        self._done = False
        self._steps = 0
        self._held_s = 0.0
        self._allowed = (*self.sim.objects, "table")
        self._gripper_act = self.sim.actuator_id("panda/gripper")
        self._touches = ContactLog(self.sim, self.arm.arm_geoms, exclude=self.target)
        return self._observation(), self._truth()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict]:
        """One 0.05 s control period (see the class docstring)."""
        if self._done:
            raise ResetNeeded("this episode is over (terminated or truncated): call reset()")
        a, clipped = check_action(action, self.action_space)
        period = 1.0 / CONTROL_HZ
        T_goal = self.arm.commanded_grasp_pose()
        T_goal[:3, 3] = np.clip(T_goal[:3, 3] + MAX_DELTA_POS_M * a[:3], _REACH_LOW, _REACH_HIGH)
        dR = Rotation.from_rotvec(MAX_DELTA_ROT_RAD * a[3:6]).as_matrix()
        T_goal[:3, :3] = dR @ T_goal[:3, :3]
        self.sim.data.ctrl[self._gripper_act] = 0.5 * (a[6] + 1.0) * GRIPPER_MAX_OPENING
        result = self.arm.servo(T_goal, period, allowed=self._allowed)
        # Contacts are looked at once per step (per IK tick they cost as much as the physics).
        touched = self._touches
        touched.clear()
        touched(self.sim.model, self.sim.data)
        self._steps += 1

        lift = self.target_lift_m()
        both = self.target in self.arm.held_bodies()
        held = both or held_between_pads(self.sim, self.target)
        self._held_s = self._held_s + period if (held and lift >= 0.10) else 0.0
        success = self._held_s >= 1.0 - 1e-9
        centre = self.sim.T_world_obj(self.target) @ np.append(_box_centre(self), 1.0)
        d = float(np.linalg.norm(self.arm.grasp_pose()[:3, 3] - centre[:3]))
        terms = {
            "reach": float(1.0 - np.tanh(3.0 * d)),
            "grasp": 1.0 if both else 0.0,
            "lift": 2.0 * min(max(lift, 0.0) / 0.10, 1.0) if held else 0.0,
        }
        reward = terms["reach"] + terms["grasp"] + terms["lift"]
        terminated = bool(success and self.terminate_on_success)
        truncated = bool(not terminated and self._steps >= self.max_steps)
        self._done = terminated or truncated
        info = {
            **self._truth(),
            "reward_terms": terms,
            "success": bool(success),
            "lift_m": lift,
            "held": bool(held),
            "touched_others": tuple(sorted(touched.touched)),
            "motion_status": result.status,
            "action_clipped": clipped,
        }
        return self._observation(), float(reward), terminated, truncated, info

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = self._images() if self.obs_mode == "rgb" else {}
        obs["target"] = int(self.sim.object_id(self.target))
        obs["proprio"] = self._proprio()
        return obs


def _box_centre(env: PickEnv) -> np.ndarray:
    asset = env.sim.asset(env.target)
    return 0.5 * (asset.box_min + asset.box_max)
