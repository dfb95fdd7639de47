"""Executing a parallel-jaw grasp with the Panda, judged by the rule of docs/architecture.md.

`execute_grasp` runs open -> pre-grasp -> approach -> close -> lift -> hold on the real
physics through `sim.arm.ArmController` and returns a `GraspOutcome`. Closed loop, a
`waypoint` callback is asked at the pre-grasp pose and at `approach_checks` points along the
approach whether the grasp still holds; when it gives a new one, the hand backs out along the
approach and starts over from the new grasp's pre-grasp pose (at most `max_corrections`
times). The judgement:

- success: the target was lifted at least `success_lift_m` (10 cm) above its resting height
  and is still held between both fingers (both pads touch it, or part of it lies between the
  pads) after `hold_s` (1 s) of simulated holding;
- touched: the other scene objects any arm geom touched during the attempt (a grasp in clutter
  that shoves neighbours is reported, not hidden);
- the outcome of every motion, and wall-time per phase kind (IK, physics).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import MappingProxyType

import mujoco
import numpy as np

from geometry import check_int, check_number
from scenes.panda import GRIPPER_MAX_OPENING
from sim.arm import ArmController
from sim.motions import MotionResult, check_transform
from sim.simulation import Simulation
from tasks.exceptions import ConfigError
from tasks.grasp_planner import PAD_HALF_LENGTH, PAD_HALF_WIDTH

__all__ = [
    "ExecutionConfig",
    "GraspOutcome",
    "ContactLog",
    "execute_grasp",
    "chain_ticks",
    "held_between_pads",
]


@dataclass(frozen=True)
class ExecutionConfig:
    """Settings of a grasp attempt (metres, seconds).

    pregrasp_m: start this far back along the approach; overshoot_m: approach this much past
    the grasp pose (pads slide onto the object instead of stopping just short of it when the
    pose is a little off; 0 to stop exactly there). lift_m: lift height; success_lift_m: how
    high the object must end up above its resting height; hold_s: holding time before judging.
    approach_checks: waypoints along the approach (evenly spaced, besides the pre-grasp pose)
    where a `waypoint` callback is asked; max_corrections: new grasps it may give in all.
    sleep: let the objects at rest sleep during the attempt (MuJoCo's sleeping islands,
    `mjENBL_SLEEP`, at the model's `sleep_tolerance`, 1 mm/s by default): a tree still for 10
    steps drops out of the dynamics and of collision detection with the table and its
    neighbours until an awake body touches it or its state is set. The arm is actuated and
    never sleeps, nor does anything touching it (a held object), so what the hand meets
    behaves as awake; the resting clutter costs nothing. The physics is not bit-identical to
    the flag off (a sleeping object's last sub-millimetre creep is stopped). The evaluation's
    grasps turn it on (`tasks.evaluation.grasping.attempt_grasp`).
    pregrasp_speed_scale: the move to the pre-grasp pose (through free space above the
    clutter, the approach and lift after it at the controller's speeds) at this multiple of
    the controller's speeds (`ArmController.move_to`'s speed_scale); the evaluation's grasps
    use 2 (`tasks.evaluation.grasping.PREGRASP_SPEED_SCALE`).
    ik_when_settled: solve IK every tick of a motion (True), or stop once the reference and
    the commanded pose are at the goal (`ArmController.ik_when_settled`; the evaluation's
    grasps: False, `tasks.evaluation.grasping.IK_WHEN_SETTLED`).
    """

    pregrasp_m: float = 0.10
    overshoot_m: float = 0.0
    lift_m: float = 0.15
    success_lift_m: float = 0.10
    hold_s: float = 1.0
    approach_checks: int = 1
    max_corrections: int = 3
    sleep: bool = False
    pregrasp_speed_scale: float = 1.0
    ik_when_settled: bool = True

    def __post_init__(self) -> None:
        for key in ("pregrasp_m", "overshoot_m", "lift_m", "success_lift_m", "hold_s"):
            check_number(getattr(self, key), f"ExecutionConfig.{key}", 0, error=ConfigError)
        check_number(
            self.pregrasp_speed_scale, "ExecutionConfig.pregrasp_speed_scale", 0,
            low_open=True, error=ConfigError,
        )  # fmt: skip
        if self.lift_m < self.success_lift_m:
            raise ConfigError(
                f"lift_m {self.lift_m} must be at least success_lift_m {self.success_lift_m}"
            )
        for key in ("approach_checks", "max_corrections"):
            check_int(getattr(self, key), f"ExecutionConfig.{key}", 0, error=ConfigError)
        for key in ("sleep", "ik_when_settled"):
            if not isinstance(getattr(self, key), bool):
                raise ConfigError(
                    f"ExecutionConfig.{key} must be True or False, got {getattr(self, key)!r}"
                )


@dataclass(frozen=True, eq=False)
class GraspOutcome:
    """Result of one grasp attempt.

    success = lifted and held (see module docstring); lift_m: target height gain over its
    resting height at the end (m); both_pads: both pads touch the target at the end;
    between_pads: part of the target lies between the pads at the end; touched: other objects
    the arm touched at any time; failed_phase: the motion that ended the attempt early (None
    when every phase ran); motions: phase name -> MotionResult, in order (the last of each
    kind where corrections repeated one; a correction's back-out is "retreat"); corrections:
    new grasps taken from the `waypoint` callback; timings_s: wall seconds ("ik", "physics",
    "total").
    """

    success: bool
    lift_m: float
    both_pads: bool
    between_pads: bool
    touched: tuple[str, ...]
    failed_phase: str | None
    motions: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    timings_s: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    corrections: int = 0

    @property
    def held(self) -> bool:
        """Still between both fingers: both pads touch it or it lies between them."""
        return self.both_pads or self.between_pads

    @property
    def touched_others(self) -> bool:
        """True when the arm touched an object other than the target."""
        return bool(self.touched)

    def summary(self) -> dict:
        """JSON-able facts of the attempt (for `info` dicts and logs)."""
        return {
            "success": self.success,
            "lift_m": self.lift_m,
            "both_pads": self.both_pads,
            "between_pads": self.between_pads,
            "held": self.held,
            "touched_others": list(self.touched),
            "failed_phase": self.failed_phase,
            "motions": {k: _motion_summary(m) for k, m in self.motions.items()},
            "corrections": self.corrections,
            "timings_s": dict(self.timings_s),
        }


def _motion_summary(m: MotionResult) -> dict:
    return {
        "status": m.status,
        "sim_time": m.sim_time,
        "final_pos_err_m": m.final_pos_err_m,
        "final_rot_err_rad": m.final_rot_err_rad,
        "unexpected": [list(p) for p in m.unexpected],
        "held": list(m.held),
        "gripper_opening_m": m.gripper_opening_m,
    }


class ContactLog:
    """Per-tick record of the scene objects other than `exclude` that an arm geom touches
    (an `ArmController.on_tick` callback); `touched` holds their names, `clear()` forgets.
    arm_geoms: the mask [ngeom] of the arm's geoms (`ArmController.arm_geoms`)."""

    def __init__(self, sim: Simulation, arm_geoms: np.ndarray, exclude: str) -> None:
        model = sim.model
        self._arm = arm_geoms
        self._object = np.full(model.ngeom, -1, dtype=np.int64)
        for i, name in enumerate(sim.objects):
            if name != exclude:
                self._object[model.geom_bodyid == sim.body_id(name)] = i
        self._names = sim.objects
        self.touched: set[str] = set()

    def clear(self) -> None:
        """Forget what was touched so far."""
        self.touched = set()

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        n = data.ncon
        if n == 0:
            return
        g = data.contact.geom[:n]
        a, b = g[:, 0], g[:, 1]
        arm_a, arm_b = self._arm[a], self._arm[b]
        if not (arm_a.any() or arm_b.any()):
            return
        hit = np.concatenate([self._object[b][arm_a], self._object[a][arm_b]])
        for i in set(hit[hit >= 0].tolist()):
            self.touched.add(self._names[i])


#: Closed loop's callback: asked at the pre-grasp pose (`stage` "pregrasp", approached_m 0)
#: and at each check along the approach ("approach", metres approached so far), it returns a
#: new grasp (T_world_grasp [4, 4], opening_m) to go to instead, or None to go on.
Waypoint = Callable[[str, float], tuple[np.ndarray, float] | None]


def execute_grasp(
    sim: Simulation,
    arm: ArmController,
    T_world_grasp: np.ndarray,
    opening_m: float,
    target: str,
    config: ExecutionConfig | None = None,
    *,
    waypoint: Waypoint | None = None,
) -> GraspOutcome:
    """Attempt to grasp `target` at T_world_grasp [4, 4] (grasp-site pose, z approach, x
    closing) with the gripper opened to `opening_m` (0..0.08 m) on approach.

    Starts from the current state (call `sim.reset()` and `arm.sync()` before for a fresh
    attempt). An unreachable pose or an unexpected contact ends the attempt at that phase.
    waypoint: closed loop's correction callback (`Waypoint`, see the module docstring).
    """
    config = ExecutionConfig() if config is None else config
    T = check_transform(T_world_grasp, "grasp pose T_world_grasp")
    _check_opening(opening_m)
    sim.object_id(target)  # name check
    t0 = time.perf_counter()
    rest_z = float(sim.T_world_obj(target)[2, 3])
    log = ContactLog(sim, arm.arm_geoms, exclude=target)
    previous_tick = arm.on_tick
    arm.on_tick = log if previous_tick is None else chain_ticks(previous_tick, log)
    motions: dict[str, MotionResult] = {}
    corrections = 0
    flags = sim.model.opt.enableflags
    ik_when_settled = arm.ik_when_settled
    arm.ik_when_settled = config.ik_when_settled
    if config.sleep:
        sim.model.opt.enableflags = flags | int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    try:
        failed = _reach(arm, T, opening_m, target, config, waypoint, motions)
        if isinstance(failed, int):
            corrections, failed = failed, None
            for name, motion in (
                ("close", lambda: arm.close_gripper()),
                ("lift", lambda: arm.lift(config.lift_m, allowed=(target,))),
                ("hold", lambda: arm.hold(config.hold_s)),
            ):
                motions[name] = motion()
                if not _phase_ok(name, motions[name]):
                    failed = name
                    break
    finally:
        arm.on_tick = previous_tick
        arm.ik_when_settled = ik_when_settled
        sim.model.opt.enableflags = flags
    lift = float(sim.T_world_obj(target)[2, 3]) - rest_z
    both = target in arm.held_bodies()
    between = held_between_pads(sim, target)
    success = failed is None and lift >= config.success_lift_m and (both or between)
    timings = {
        "ik": sum(m.ik_wall_s for m in motions.values()),
        "physics": sum(m.physics_wall_s for m in motions.values()),
        "total": time.perf_counter() - t0,
    }
    return GraspOutcome(
        success=bool(success),
        lift_m=lift,
        both_pads=bool(both),
        between_pads=bool(between),
        touched=tuple(sorted(log.touched)),
        failed_phase=failed,
        motions=MappingProxyType(motions),
        timings_s=MappingProxyType(timings),
        corrections=corrections,
    )


def _reach(
    arm: ArmController,
    T: np.ndarray,
    opening_m: float,
    target: str,
    config: ExecutionConfig,
    waypoint: Waypoint | None,
    motions: dict[str, MotionResult],
) -> int | str:
    """Open, go to the pre-grasp pose and approach the grasp T, taking the new grasps
    `waypoint` gives on the way (each motion into `motions`); returns the number of
    corrections taken, or the name of the phase that failed."""
    # Evenly spaced checks along the pre-grasp distance (one straight leg when nobody asks);
    # the overshoot goes with the last leg.
    n_legs = 1 if waypoint is None else config.approach_checks + 1
    legs = [config.pregrasp_m / n_legs] * n_legs
    legs[-1] += config.overshoot_m
    corrections = 0
    while True:
        approach = T[:3, 2]
        T_pre = T.copy()
        T_pre[:3, 3] -= config.pregrasp_m * approach
        motions["open"] = arm.open_gripper(opening_m)
        motions["pregrasp"] = arm.move_to(T_pre, speed_scale=config.pregrasp_speed_scale)
        if not _phase_ok("pregrasp", motions["pregrasp"]):
            return "pregrasp"
        done, new = 0.0, None
        for i, leg in enumerate(legs):
            if waypoint is not None and corrections < config.max_corrections:
                new = waypoint("pregrasp" if i == 0 else "approach", done)
                if new is not None:
                    break
            motions["approach"] = arm.approach(approach, leg, allowed=(target,))
            if not _phase_ok("approach", motions["approach"]):
                return "approach"
            done += leg
            if motions["approach"].status == "stalled":
                break  # pushed against the target: close here
        if new is None:
            return corrections
        corrections += 1
        T = check_transform(new[0], "corrected grasp pose T_world_grasp")
        opening_m = _check_opening(new[1])
        if done > 0:
            motions["retreat"] = arm.approach(-approach, done, allowed=(target,))
            if not _phase_ok("retreat", motions["retreat"]):
                return "retreat"


def _check_opening(opening_m: float) -> float:
    if not (np.isfinite(opening_m) and 0.0 <= opening_m <= GRIPPER_MAX_OPENING):
        raise ConfigError(
            f"gripper opening must be in [0, {GRIPPER_MAX_OPENING}] m, got {opening_m}"
        )
    return float(opening_m)


def _phase_ok(name: str, result: MotionResult) -> bool:
    """Whether the attempt goes on after this motion."""
    if result.status == "unexpected_contact":
        return False
    if name == "pregrasp":
        return result.arrived
    if name in ("approach", "retreat"):
        return result.status in ("arrived", "stalled")  # stalled: pushed against the target
    if name == "close":
        return result.status == "stalled"  # closed fully on nothing: missed
    return True


def chain_ticks(first: Callable, second: Callable) -> Callable:
    """An `ArmController.on_tick` callback that calls `first`, then `second`."""

    def both(model: mujoco.MjModel, data: mujoco.MjData) -> None:
        first(model, data)
        second(model, data)

    return both


def held_between_pads(sim: Simulation, target: str, prefix: str = "panda/") -> bool:
    """Whether any of the target's mesh points lies in the space between the two pads now."""
    data = sim.data
    left = sim.geom_id(f"{prefix}pad_left")
    right = sim.geom_id(f"{prefix}pad_right")
    site = sim.site_id(f"{prefix}grasp")
    R, p = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
    # Pad centres sit half a pad thickness (3 mm) outside their inner faces.
    half_gap = 0.5 * float(np.linalg.norm(data.geom_xpos[left] - data.geom_xpos[right])) - 0.003
    T = sim.T_world_obj(target)
    pts = sim.asset(target).model_points @ T[:3, :3].T + T[:3, 3]
    local = (pts - p) @ R
    inside = (
        (np.abs(local[:, 0]) <= half_gap)
        & (np.abs(local[:, 1]) <= PAD_HALF_WIDTH)
        & (np.abs(local[:, 2]) <= PAD_HALF_LENGTH)
    )
    return bool(inside.any())
