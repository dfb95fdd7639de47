"""Value types and path maths of arm motions: results, controller settings, pose errors.

Pure functions and frozen dataclasses; the stateful controller is `sim.arm.ArmController`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

import geometry
from sim.exceptions import ControlError, SimError

__all__ = [
    "MotionStatus",
    "MotionResult",
    "ControllerConfig",
    "PoseError",
    "IKSolution",
    "check_transform",
    "check_vector",
    "closer_flip",
    "pose_error",
    "interpolate_pose",
    "smoothstep",
]

MotionStatus = Literal["arrived", "timeout", "unexpected_contact", "stalled"]


@dataclass(frozen=True)
class MotionResult:
    """Outcome of one motion of `ArmController`.

    status: `arrived` (goal reached within tolerance; for `close_gripper`: closed fully on
    nothing), `timeout` (goal not reached in time, e.g. unreachable), `unexpected_contact` (an
    arm geom touched a geom the caller did not allow; the arm was stopped where it was),
    `stalled` (motion stopped short of its goal and stopped moving: for `close_gripper` the
    fingers closed on an object, the normal outcome of a grasp; for the arm, blocked by an
    allowed contact).
    steps: physics steps taken; sim_time: simulated seconds.
    final_pos_err_m, final_rot_err_rad: grasp-site error to the motion's goal at the end (0 for
    gripper motions; for `go_home`, the site error to the home pose's site).
    contacts: (arm geom, other geom) name pairs in contact at the end.
    unexpected: the pairs that stopped the motion (empty unless status is unexpected_contact).
    gripper_opening_m: distance between the pads at the end.
    held: names of the (root) bodies touched by both pads at the end: the grasped objects.
    ik_wall_s, physics_wall_s: wall time spent in inverse kinematics and in `mj_step`.
    """

    status: MotionStatus
    steps: int
    sim_time: float
    final_pos_err_m: float
    final_rot_err_rad: float
    contacts: tuple[tuple[str, str], ...]
    unexpected: tuple[tuple[str, str], ...]
    gripper_opening_m: float
    held: tuple[str, ...]
    ik_wall_s: float
    physics_wall_s: float

    @property
    def arrived(self) -> bool:
        """True when the motion reached its goal."""
        return self.status == "arrived"

    @property
    def holding(self) -> bool:
        """True when some object is between (touched by both) pads at the end."""
        return bool(self.held)


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of `ArmController` (SI units).

    control_dt: period of one control tick (IK solve + servo set points), a multiple of the
    model timestep. Cartesian references move at most `max_linear_speed` / `max_angular_speed`
    along a straight line with smoothstep timing. A motion arrives when the grasp site is within
    `pos_tol_m` / `rot_tol_rad` of its goal; it times out `settle_s` after its reference
    reached the goal (or after the `timeout_s` the caller gives). `clearance_m`: least
    distance the IK keeps between the hand (hand, fingers, pads, link 7) and the avoid geoms;
    each IK step closes at most `collision_gain` of the gap left above that clearance (and
    pushes a hand found inside it back out by that fraction of the violation).
    `stall_s`: how long an arm or fingers must stand still short of the goal to count as stalled.
    joint_speed_limits: rad/s per arm joint (Franka datasheet). Costs and `ik_damping` weigh
    the IK's FrameTask (position, orientation), PostureTask (toward the home pose, resolving
    the 7th degree of freedom) and Levenberg-Marquardt damping. The gripper command moves at
    `gripper_speed` (m/s of opening); after the fingers stall on an object they squeeze for
    `gripper_settle_s` before the motion returns.
    """

    control_dt: float = 0.01
    max_linear_speed: float = 0.5
    max_angular_speed: float = 2.5
    joint_speed_limits: tuple[float, ...] = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
    pos_tol_m: float = 0.002
    rot_tol_rad: float = math.radians(1.0)
    settle_s: float = 1.5
    position_cost: float = 1.0
    orientation_cost: float = 1.0
    posture_cost: float = 1e-2
    ik_damping: float = 1e-3
    clearance_m: float = 0.002
    collision_gain: float = 0.5
    collision_detection_m: float = 0.05
    gripper_speed: float = 0.15
    gripper_settle_s: float = 0.15
    stall_s: float = 0.15

    def __post_init__(self) -> None:
        for key in ("control_dt", "max_linear_speed", "max_angular_speed", "pos_tol_m",
                    "rot_tol_rad", "gripper_speed", "stall_s", "collision_gain"):  # fmt: skip
            geometry.check_number(
                getattr(self, key), f"ControllerConfig.{key}", 0, low_open=True, error=ControlError
            )
        if len(self.joint_speed_limits) != 7 or min(self.joint_speed_limits) <= 0:
            raise ControlError(
                f"joint_speed_limits must be 7 positive rad/s, got {self.joint_speed_limits}"
            )


@dataclass(frozen=True)
class PoseError:
    """Distance between two poses: translation (m) and geodesic rotation angle (rad)."""

    pos_m: float
    rot_rad: float


class IKSolution(NamedTuple):
    """Result of `sim.ik.solve_ik`: joint angles q [7] (rad), whether the target was
    reached within tolerance inside the joint limits, and the remaining error."""

    q: np.ndarray
    ok: bool
    err: PoseError


def check_transform(
    T: np.ndarray, what: str = "target pose", error: type[SimError] = ControlError
) -> np.ndarray:
    """T as a float [4, 4] rigid transform; `error` (ControlError by default) when it is not
    finite or not rigid (`geometry.check_transform`)."""
    return geometry.check_transform(T, what, error)


def check_vector(v: np.ndarray, n: int, what: str) -> np.ndarray:
    """v as a finite float [n] array; ControlError otherwise (`geometry.check_vector`)."""
    return geometry.check_vector(v, n, what, ControlError)


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> PoseError:
    """Translation distance and rotation angle between two [4, 4] poses."""
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    cos = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0) / 2.0
    return PoseError(dp, float(math.acos(min(1.0, max(-1.0, cos)))))


def closer_flip(T_ref: np.ndarray, T: np.ndarray) -> np.ndarray:
    """T [4, 4] or T turned half a turn about its own z axis, whichever has the smaller
    rotation from T_ref: the two are the same grasp for a symmetric two-finger gripper."""
    T_flip = T.copy()
    T_flip[:3, :2] = -T[:3, :2]
    if pose_error(T_ref, T_flip).rot_rad < pose_error(T_ref, T).rot_rad:
        return T_flip
    return T


def smoothstep(s: float) -> float:
    """Cubic time scaling on [0, 1]: zero velocity at both ends."""
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


def interpolate_pose(T_start: np.ndarray, T_goal: np.ndarray, s: float) -> np.ndarray:
    """Pose [4, 4] a fraction s in [0, 1] along the straight line from T_start to T_goal:
    position linear, rotation along the geodesic (constant axis)."""
    T = np.eye(4)
    T[:3, 3] = (1.0 - s) * T_start[:3, 3] + s * T_goal[:3, 3]
    R_rel = T_start[:3, :3].T @ T_goal[:3, :3]
    T[:3, :3] = T_start[:3, :3] @ _so3_exp(s * _so3_log(R_rel))
    return T


def _so3_log(R: np.ndarray) -> np.ndarray:
    cos = min(1.0, max(-1.0, (np.trace(R) - 1.0) / 2.0))
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:
        # Near a half turn the axis is the dominant column of R + I.
        M = (R + np.eye(3)) / 2.0
        axis = M[:, int(np.argmax(np.diag(M)))]
        return angle * axis / np.linalg.norm(axis)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return angle * w / (2.0 * math.sin(angle))


def _so3_exp(w: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
