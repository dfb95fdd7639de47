"""A scripted picking policy for `Pick-v0` that knows the target only through a pose.

`ScriptedPick` plans a grasp (`tasks.grasp_planner.GraspPlanner`, over the registration's
box, surface points and symmetries) from the target's pose, then drives the hand with
Pick-v0's delta actions: to the pre-grasp pose 8 cm back along the approach, down to the
grasp, closes, and lifts 20 cm. The pose comes from the observation's `target_pose_est`
(`tasks.wrappers.PoseEstimateObservation`, an estimator tracking the target every step) or,
for the baseline it is measured against, from the truth in `info`. Until the gripper closes,
a pose that moved more than 5 mm or 5 degrees (`tasks.evaluation.closed_loop.pose_moved`) from
the one the grasp was planned from is planned again (closed loop at 20 Hz), and a hand
already on its way down goes back to the new pre-grasp pose.

    env = PoseEstimateObservation(gym.make("boxgrasp/Pick-v0", obs_mode="state"), "rgbd")
    obs, info = env.reset(seed=0)
    policy = ScriptedPick(env, pose="estimate")
    policy.reset(env.record)
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        ...
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from perception.record import ObjectRecord
from sim.motions import closer_flip, pose_error
from tasks.envs.pick import MAX_DELTA_POS_M, MAX_DELTA_ROT_RAD, PickEnv
from tasks.evaluation.closed_loop import pose_moved
from tasks.exceptions import ConfigError, PlanningError
from tasks.grasp_planner import GraspPlanner, record_points, record_symmetries
from tasks.grasp_planner.occupancy import DepthView
from tasks.obstacles import DEFAULT_OBSTACLES, OBSTACLES
from tasks.wrappers import POSE_KEY

__all__ = ["ScriptedPick", "toward"]

PREGRASP_M = 0.08  # start of the descent, back along the approach axis
LIFT_M = 0.20
DESCEND_REPLAN_M = 0.02  # a move on the way down that sends the hand back up
# (phase, steps at most); a phase also ends when the hand is within ARRIVED of its goal.
_PHASES = (("pregrasp", 60), ("descend", 40), ("close", 15), ("lift", 80))
_ARRIVED_M, _ARRIVED_RAD = 0.004, np.radians(3.0)


def toward(T_now: np.ndarray, T_goal: np.ndarray, gripper: float) -> np.ndarray:
    """Pick-v0's action [7] that moves the hand from T_now toward T_goal [4, 4] as fast as
    the env allows (position and rotation scaled down together when over a step), with the
    gripper command `gripper` (-1 closed .. 1 open)."""
    dp = (T_goal[:3, 3] - T_now[:3, 3]) / MAX_DELTA_POS_M
    dr = Rotation.from_matrix(T_goal[:3, :3] @ T_now[:3, :3].T).as_rotvec() / MAX_DELTA_ROT_RAD
    dp = dp / max(1.0, float(np.max(np.abs(dp))))
    dr = dr / max(1.0, float(np.max(np.abs(dr))))
    return np.concatenate([dp, dr, [gripper]]).astype(np.float32)


class ScriptedPick:
    """Pre-grasp, descend, close, lift, from the target pose `pose` names: "estimate" (the
    observation's `target_pose_est`; needs `PoseEstimateObservation`) or "truth"
    (`info["T_world_target"]`). Call `reset(record)` after each env reset, then
    `policy(obs, info)` for each step's action. `replans` counts the plans after the first;
    `failure` says why it gave up (no pose yet, no feasible grasp), or is None.

    obstacles (`tasks.obstacles`): "depth" plans each grasp clear of what the scene camera's
    depth shows at that step (`tasks.grasp_planner.occupancy`, the target removed at the pose
    planned from, the arm at its measured joints; where the target is out of view, the last
    such frame); "truth" against the true scene (the ablation)."""

    def __init__(
        self, env: gym.Env, pose: str = "estimate", obstacles: str = DEFAULT_OBSTACLES
    ) -> None:
        if pose not in ("estimate", "truth"):
            raise ConfigError(f"pose must be 'estimate' or 'truth', got {pose!r}")
        if obstacles not in OBSTACLES:
            raise ConfigError(f"obstacles must be one of {', '.join(OBSTACLES)}, got {obstacles!r}")
        self.obstacles = obstacles
        if not isinstance(env.unwrapped, PickEnv):
            raise ConfigError(f"ScriptedPick drives Pick-v0, got {type(env.unwrapped).__name__}")
        self.env, self.pose = env, pose
        self.record: ObjectRecord | None = None

    def reset(self, record: ObjectRecord) -> None:
        """A new episode, of the target registered as `record` (the wrapper's `record`)."""
        u: PickEnv = self.env.unwrapped
        self.record = record
        self._planner = GraspPlanner(u.sim, u.arm)
        points = record_points(record)
        self._points = points if len(points) else None
        self._symmetries = None if self._points is None else record_symmetries(record)
        self._phase, self._steps = 0, 0
        self._grasp = None
        self._planned_from: np.ndarray | None = None
        self.replans = 0
        self.failure: str | None = None
        self._seen: DepthView | None = None

    def target_pose(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray | None:
        """T_world_obj [4, 4] the policy reads this step (None: no estimate yet)."""
        if self.pose == "truth":
            return np.asarray(info["T_world_target"], dtype=np.float64)
        v = np.asarray(obs[POSE_KEY], dtype=np.float64)
        if v[7] <= 0.0:  # confidence 0: no good estimate so far
            return None
        T = np.eye(4)
        mat = np.empty(9)
        mujoco.mju_quat2Mat(mat, v[3:7] / np.linalg.norm(v[3:7]))
        T[:3, :3], T[:3, 3] = mat.reshape(3, 3), v[:3]
        return T

    def __call__(self, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        if self.record is None:
            raise ConfigError("call ScriptedPick.reset(record) after the env's reset")
        u: PickEnv = self.env.unwrapped
        T_hand = u.arm.grasp_pose()
        name = _PHASES[self._phase][0]
        if name in ("pregrasp", "descend"):
            T_obj = self.target_pose(obs, info)
            if T_obj is not None and (self._grasp is None or self._moved(name, T_obj)):
                self._plan(T_obj)
        if self._grasp is None:
            return np.zeros(7, np.float32)  # nothing to go to: stay
        T_grasp = self._grasp.T_world_grasp
        opened = 2.0 * min(self._grasp.opening_m + 0.01, 0.08) / 0.08 - 1.0
        if name == "pregrasp":
            goal, gripper = T_grasp.copy(), opened
            goal[:3, 3] -= PREGRASP_M * T_grasp[:3, 2]
        elif name == "descend":
            goal, gripper = T_grasp, opened
        elif name == "close":
            goal, gripper = T_grasp, -1.0
        else:
            goal, gripper = T_grasp.copy(), -1.0
            goal[2, 3] += LIFT_M
        goal = closer_flip(T_hand, goal)
        self._advance(name, pose_error(T_hand, goal))
        return toward(T_hand, goal, gripper)

    def _moved(self, phase: str, T_obj: np.ndarray) -> bool:
        """On the way to the pre-grasp pose, any move plans again; on the way down, the
        fingers nudge the object, and only a push of DESCEND_REPLAN_M does."""
        if phase == "descend":
            return (
                float(np.linalg.norm(T_obj[:3, 3] - self._planned_from[:3, 3])) > DESCEND_REPLAN_M
            )
        return pose_moved(self._planned_from, T_obj, self._points)

    def _occupancy(self, T_obj: np.ndarray):
        """The obstacles the scene camera shows now (None for the truth ablation)."""
        if self.obstacles == "truth":
            return None
        u: PickEnv = self.env.unwrapped
        view = u.perception_view()
        if view.query is not None and view.query.depth is not None:
            q = view.query
            self._seen = DepthView(
                q.depth, q.K, view.T_world_cam, T_obj, u.arm.arm_qpos(), u.arm.opening()
            )
        if self._seen is None:
            raise PlanningError("no depth frame of the target yet to see the obstacles in")
        return self._planner.occupancy([self._seen], self.record.box)

    def _plan(self, T_obj: np.ndarray) -> None:
        try:
            grasp = self._planner.plan(
                T_obj,
                self.record.box,
                self.env.unwrapped.target,
                points_obj=self._points,
                symmetries=self._symmetries,
                occupancy=self._occupancy(T_obj),
            )[0]
        except PlanningError as exc:
            self.failure = f"planning: {exc}"
            return
        if self._grasp is not None:
            self.replans += 1
            if _PHASES[self._phase][0] == "descend":
                self._phase, self._steps = 0, 0  # back up to the new pre-grasp pose
        self._grasp, self._planned_from, self.failure = grasp, T_obj, None

    def _advance(self, name: str, err) -> None:
        self._steps += 1
        limit = _PHASES[self._phase][1]
        arrived = err.pos_m < _ARRIVED_M and err.rot_rad < _ARRIVED_RAD
        if self._phase < len(_PHASES) - 1 and (
            self._steps >= limit or (arrived and name in ("pregrasp", "descend"))
        ):
            self._phase, self._steps = self._phase + 1, 0
