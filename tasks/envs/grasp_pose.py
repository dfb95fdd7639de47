"""`boxgrasp/GraspPose-v0`: one step is one whole grasp attempt at a given pose."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.spatial.transform import Rotation

from scenes.panda import GRIPPER_MAX_OPENING
from sim.motions import ControllerConfig
from tasks.envs.scene_env import ResetNeeded, SceneEnv, check_action
from tasks.grasp_execution import ExecutionConfig, GraspOutcome, execute_grasp

__all__ = ["GraspPoseEnv", "grasp_action", "grasp_from_action", "WORKSPACE_CENTRE"]

# Action positions are world-frame offsets from this point (metres): the middle of the table
# region objects rest in (x 0.35..0.70), at the table top.
WORKSPACE_CENTRE = np.array([0.525, 0.0, 0.0])
_POS_HALF = np.array([0.325, 0.4])  # x, y half ranges of the action position (metres)
_Z_MAX = 0.5


def grasp_action(T_world_grasp: np.ndarray, opening_m: float) -> np.ndarray:
    """The `GraspPose-v0` action [7] float32 for a grasp-site pose T_world_grasp [4, 4] (z
    approach, x closing; e.g. a `GraspCandidate`'s) and a gripper opening (m)."""
    T = np.asarray(T_world_grasp, dtype=np.float64)
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()  # norm in [0, pi]
    return np.concatenate([T[:3, 3] - WORKSPACE_CENTRE, rotvec / math.pi, [opening_m]]).astype(
        np.float32
    )


def grasp_from_action(action: np.ndarray) -> tuple[np.ndarray, float]:
    """(T_world_grasp [4, 4], opening in m) of a `GraspPose-v0` action [7]."""
    a = np.asarray(action, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(a[3:6] * math.pi).as_matrix()
    T[:3, 3] = a[:3] + WORKSPACE_CENTRE
    return T, float(a[6])


class GraspPoseEnv(SceneEnv):
    """One grasp attempt per episode: the agent gives a grasp pose, the Panda executes it.

    On reset a tabletop scene is built (or reused, see `episodes_per_scene`) with the Panda at
    its home pose and one of the objects as the target. The single step executes the given
    grasp with differential IK on the real physics: open the gripper to the given width, move
    to a pre-grasp pose 10 cm back along the approach, approach, close until the fingers stall,
    lift 15 cm, hold 1 s. Then the episode terminates.

    ## Action space

    `Box(7)`, float32, world frame. Bounds are real, chosen to be symmetric or to start at 0 as
    Gymnasium recommends, hence the offset and the unit of the rotation:

    | index | meaning                                                    | bounds          |
    |-------|------------------------------------------------------------|-----------------|
    | 0-2   | grasp-site position minus `WORKSPACE_CENTRE` (0.525, 0, 0), m | x +-0.325,   |
    |       |                                                            | y +-0.4, z 0..0.5 |
    | 3-5   | rotation vector of the grasp frame / pi (1 means pi rad)   | -1..1           |
    | 6     | gripper opening on approach, m                             | 0..0.08         |

    The grasp frame is the `panda/grasp` site's: z is the approach direction (out of the
    hand), x the closing direction; the site sits between the pad centres. `grasp_action(T,
    opening)` and `grasp_from_action(a)` convert; `GraspCandidate`s of `tasks.grasp_planner`
    give T and the opening. Out-of-bounds actions are clipped into the box (`info
    ["action_clipped"]` says so); NaN or inf, or a wrong shape, raises `InvalidActionError`
    (`tasks.exceptions`, a ValueError) and leaves the sim untouched.

    ## Observation space

    `Dict`:

    | key        | space                         | meaning                                  |
    |------------|-------------------------------|------------------------------------------|
    | rgb        | Box(0, 255, (H, W, 3), uint8) | scene camera colour image                |
    | wrist_rgb  | Box(0, 255, (H, W, 3), uint8) | wrist camera (with "wrist" in cameras)   |
    | depth      | Box(0, 10, (H, W), float32)   | scene camera depth, m (0: nothing hit)   |
    | target     | Discrete(max_objects + 1)     | segmentation id of the target (1..N)     |
    | target_box | Box(0, [W, H, W, H], (4,))    | target's 2D box (u0, v0, u1, v1) in px   |
    |            | float32                       | from the segmentation (zeros: unseen)    |
    | proprio    | Box(15,) float32              | joint angles (7, rad), gripper opening   |
    |            |                               | (m), grasp-site position (3, m) and      |
    |            |                               | quaternion (w, x, y, z)                  |

    ## Reward, termination, info

    Reward 1.0 on success, else 0.0. Success (docs/architecture.md): the target ends at least 10
    cm above its resting height and still between both fingers (both pads touch it, or part of
    it lies between the pads) after 1 s of holding. `terminated` is True after the attempt; step
    again only after reset (ResetNeeded otherwise). `info` (reset and step): `target_name`,
    `object_names`, `T_world_target` [4, 4], `T_world_objects` [max_objects, 4, 4] and
    `visible_fractions` [max_objects] (by segmentation id - 1, zero-padded; fractions measured
    at reset), `target_visible_fraction`, `T_world_cam` [4, 4] (OpenCV axes), `K` [3, 3]; after
    the step also `success`, `grasp` (lift_m, both_pads, between_pads, held, touched_others,
    failed_phase, each motion's status and errors) and `action_clipped`. Wall times of the step
    (IK, physics, rendering) are in `env.unwrapped.last_timings`, not in `info`, so that `info`
    is the same for the same seed.

    ## Arguments

    | argument           | default      | meaning                                            |
    |--------------------|--------------|----------------------------------------------------|
    | object_set         | "procedural" | "procedural" (test split), "procedural-train", or  |
    |                    |              | a folder of objects (`scenes.importer`)            |
    | n_objects          | None         | objects on the table (None: the preset's)          |
    | preset             | "single"     | "single", "clutter", "heavy_occlusion"             |
    | target_visible     | None         | (min, max) visible fraction of the target, reached |
    |                    |              | with occluders (None: the preset's)                |
    | width, height      | 640, 480     | image size of every camera, 16..4096 pixels each   |
    | cameras            | ("scene",)   | "scene" first, optionally "wrist"                  |
    | render_mode        | None         | None or "rgb_array" (the scene camera)             |
    | episodes_per_scene | 1            | resets that reuse a scene before a new one is      |
    |                    |              | built (a reset with a seed always builds one)      |
    | execution          | None         | `ExecutionConfig` (pre-grasp, lift, hold time)     |
    | controller         | None         | `sim.motions.ControllerConfig` of the arm (None:   |
    |                    |              | the defaults with IK ticks of 20 ms)               |
    | multisamples       | 4            | anti-aliasing samples of the images (0: off, 2-3x  |
    |                    |              | faster with software rendering)                    |

    Seeding: `reset(seed=s)` builds the scene from `s` (same seed: same scene, same images,
    same outcome for the same action, in any process). `reset(options=...)` takes `target`
    (object name or segmentation id) and `keep_scene` (True: same scene, everything back at
    rest), e.g. to grasp each object of one scene in turn.

    ## Version history

    - v0: initial version.
    """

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
        execution: ExecutionConfig | None = None,
        controller: ControllerConfig | None = None,
        multisamples: int = 4,
    ) -> None:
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
            # IK every 20 ms: same grasp success as 10 ms, a fifth less wall time per attempt.
            controller=ControllerConfig(control_dt=0.02) if controller is None else controller,
        )
        self.execution = ExecutionConfig() if execution is None else execution
        low = np.array([-_POS_HALF[0], -_POS_HALF[1], 0.0, -1.0, -1.0, -1.0, 0.0], np.float32)
        high = np.array([_POS_HALF[0], _POS_HALF[1], _Z_MAX, 1.0, 1.0, 1.0, GRIPPER_MAX_OPENING])
        self.action_space = spaces.Box(low, high.astype(np.float32), dtype=np.float32)
        obs = self._image_spaces()
        obs["depth"] = spaces.Box(0.0, 10.0, (height, width), np.float32)
        obs.update(self._target_spaces())
        obs["proprio"] = self._proprio_space()
        self.observation_space = spaces.Dict(obs)
        self._done = True
        self.last_outcome: GraspOutcome | None = None
        self.last_timings: dict[str, float] = {}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """New episode (see the class docstring for seeding and options)."""
        super().reset(seed=seed)
        self._new_episode(seed, options)
        self._done = False
        self.last_outcome = None
        return self._observation(), self._truth()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict]:
        """Execute one grasp attempt (see the class docstring)."""
        if self._done:
            raise ResetNeeded("the grasp attempt of this episode is over: call reset()")
        a, clipped = check_action(action, self.action_space)
        T, opening = grasp_from_action(a)
        outcome = execute_grasp(self.sim, self.arm, T, opening, self.target, self.execution)
        self._done = True
        self.last_outcome = outcome
        t = time.perf_counter()
        obs = self._observation()
        rendering = time.perf_counter() - t
        summary = outcome.summary()
        summary.pop("timings_s")
        info = {
            **self._truth(),
            "success": outcome.success,
            "grasp": summary,
            "action_clipped": clipped,
        }
        self.last_timings = {
            "ik": outcome.timings_s["ik"],
            "physics": outcome.timings_s["physics"],
            "rendering": rendering,
            "total": outcome.timings_s["total"] + rendering,
        }
        return obs, float(outcome.success), True, False, info

    def _observation(self) -> dict[str, Any]:
        obs = self._images()
        obs["depth"] = self._depth()
        obs.update(self._target_obs())
        obs["proprio"] = self._proprio()
        return obs
