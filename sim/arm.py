"""Arm control of the Panda: mink differential IK whose solution the joint servos track.

`ArmController` owns the physics loop of a motion. Each control tick it moves a Cartesian
reference along a straight line, solves one differential-IK step (`sim.ik.ik_step`) on its
own kinematic copy of the arm (`sim.ik.arm_kinematics`: FrameTask on the grasp site,
PostureTask toward the home pose, configuration, velocity and hand-vs-table
collision-avoidance limits, solver daqp), writes the integrated joint angles to the position
actuators, and steps the real physics (`mj_step`) for the tick. Contacts are checked every
tick: an arm geom touching a geom the caller did not allow stops the motion, and the result
says so. `solve_ik` answers with `sim.ik.solve_ik` on a scratch configuration.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable

import mink
import mujoco
import numpy as np

from geometry import check_number
from scenes.panda import GRIPPER_MAX_OPENING, HOME_QPOS, panda_geom_ids, subtree_bodies
from sim.exceptions import ControlError, InvalidName
from sim.ik import arm_kinematics, avoid_geom_id, ik_step, site_pose, solve_ik
from sim.motions import (
    ControllerConfig,
    IKSolution,
    MotionResult,
    MotionStatus,
    PoseError,
    check_transform,
    check_vector,
    closer_flip,
    interpolate_pose,
    pose_error,
    smoothstep,
)
from sim.motions import _so3_exp as so3_exp
from sim.motions import _so3_log as so3_log

__all__ = ["ArmController", "MotionResult", "ControllerConfig", "IKSolution", "PoseError"]

TickCallback = Callable[[mujoco.MjModel, mujoco.MjData], None]

_TRACKING_STALL_RAD = 0.005  # commanded minus measured joint angle that counts as blocked
_STILL_RAD_S = 0.02  # joint speed norm under which the arm counts as standing still
_STILL_M_S = 0.004  # opening speed under which the fingers count as standing still
# With `ik_when_settled` off, a Cartesian motion stops solving IK once its reference is at
# the goal, the commanded pose within half the tolerances of it, and an IK step moves it less
# than this share of the tolerances.
_SETTLED_SHARE = 0.01


class ArmController:
    """Moves the Panda of a compiled scene with IK, stepping the physics itself.

    model, data: the scene (it must contain a Panda written by `scenes.panda.add_panda` with
    `prefix`). avoid_geoms: names of static geoms the hand must keep `config.clearance_m` away
    from (the table). on_tick: called as `on_tick(model, data)` after every control tick, for
    rendering or recording. Motions return a `MotionResult`; bad targets raise ControlError.

    The controller keeps the commanded joint angles between motions (so a held object's weight
    does not make the arm creep); after changing `data.qpos` yourself, call `sync()`.
    `ik_when_settled` (attribute, default True): a Cartesian motion solves IK every tick; set
    False, it stops solving once its reference is at the goal, the commanded pose within half
    the tolerances of it and a solve moves it less than 1 % of the tolerances, and the servos
    settle on that command.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        prefix: str = "panda/",
        avoid_geoms: Iterable[str] = ("table",),
        config: ControllerConfig | None = None,
        on_tick: TickCallback | None = None,
    ) -> None:
        config = ControllerConfig() if config is None else config
        self.model, self.data, self.prefix, self.config = model, data, prefix, config
        self.on_tick = on_tick
        n_sub = config.control_dt / model.opt.timestep
        if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
            raise ControlError(
                f"control_dt {config.control_dt} s must be a multiple of the model timestep "
                f"{model.opt.timestep} s"
            )
        self._n_sub = int(round(n_sub))
        self._ids = _PandaIds(model, prefix)
        self._avoid = tuple(avoid_geoms)
        for name in self._avoid:
            avoid_geom_id(model, name)
        self._arm_geom = np.zeros(model.ngeom, dtype=bool)
        self._arm_geom[panda_geom_ids(model, prefix)] = True
        self._arm_geom.flags.writeable = False

        self.kinematics = arm_kinematics(model, data, prefix, self._avoid, config)
        self.ik_model = self.kinematics.model
        self._cfg = mink.Configuration(self.ik_model)
        self._scratch = mink.Configuration(self.ik_model)
        self._frame_task = self.kinematics.frame_task
        self._posture_task = self.kinematics.posture_task
        self._limits = self.kinematics.limits
        self._ik_lo, self._ik_hi = self.kinematics.q_lo, self.kinematics.q_hi
        self._gripper_cmd = float(data.ctrl[self._ids.gripper_act])
        self._ik_wall = 0.0
        self._physics_wall = 0.0
        self.ik_when_settled = True
        self.sync()

    # ---------------------------------------------------------------- state

    @property
    def steps_per_tick(self) -> int:
        """Physics steps (`mj_step`) per control tick."""
        return self._n_sub

    @property
    def arm_geoms(self) -> np.ndarray:
        """Mask [ngeom] (bool, read-only) of the Panda's geoms, found once per controller: the
        planner, the contact log and the slide of a grasp take it from here."""
        return self._arm_geom

    def sync(self) -> None:
        """Take the commanded joint angles from the measured ones (after an external reset)."""
        q = self._ik_q_from_data()
        self._cfg.update(q)
        self._gripper_cmd = float(np.clip(self.opening(), 0.0, GRIPPER_MAX_OPENING))
        self._command_arm(q[:7])

    def arm_qpos(self) -> np.ndarray:
        """Measured arm joint angles [7] (rad)."""
        return self.data.qpos[self._ids.arm_qadr].copy()

    def commanded_qpos(self) -> np.ndarray:
        """Joint angles [7] (rad) the servos are driving toward."""
        return self._cfg.q[:7].copy()

    def opening(self) -> float:
        """Measured distance between the pads (m)."""
        return float(self.data.ten_length[self._ids.opening_tendon])

    def grasp_pose(self) -> np.ndarray:
        """Measured T_world_grasp [4, 4] of the grasp site (frame: see scenes.panda)."""
        return site_pose(self.data, self._ids.grasp_site)

    def commanded_grasp_pose(self) -> np.ndarray:
        """T_world_grasp [4, 4] of the IK's commanded configuration."""
        return site_pose(self._cfg.data, self.kinematics.site)

    def held_bodies(self) -> tuple[str, ...]:
        """Names of root bodies touched by both pads now (objects between the fingers)."""
        touching: dict[int, set[int]] = {self._ids.pad_left: set(), self._ids.pad_right: set()}
        for g1, g2 in self._contact_pairs():
            for pad, other in ((g1, g2), (g2, g1)):
                if pad in touching and not self._arm_geom[other]:
                    touching[pad].add(int(self.model.body_rootid[self.model.geom_bodyid[other]]))
        both = touching[self._ids.pad_left] & touching[self._ids.pad_right]
        return tuple(sorted(self.model.body(b).name for b in both))

    # ------------------------------------------------------------- kinematics

    def solve_ik(
        self,
        T_world_grasp: np.ndarray,
        q_init: np.ndarray | None = None,
        max_iters: int = 60,
        avoid_collisions: bool = True,
        allow_flip: bool = True,
    ) -> IKSolution:
        """Joint angles [7] that put the grasp site at T_world_grasp [4, 4], without physics.

        Iterates damped IK steps (`sim.ik.solve_ik`) on a scratch copy of the arm (the
        simulation is untouched), from q_init [7] (default: the commanded angles), inside the
        joint limits and, with `avoid_collisions`, keeping the hand off the avoid geoms. ok
        when the remaining error is within the controller's tolerances. `allow_flip`: as in
        `move_to`, relative to the hand orientation at q_init.
        """
        T = check_transform(T_world_grasp, "IK target T_world_grasp")
        q0 = self._cfg.q.copy()
        if q_init is not None:
            q0[:7] = check_vector(q_init, 7, "q_init")
        self._scratch.update(np.clip(q0, self._ik_lo, self._ik_hi))
        return solve_ik(
            self._scratch,
            self.kinematics,
            T,
            self.config,
            max_iters=max_iters,
            avoid_collisions=avoid_collisions,
            allow_flip=allow_flip,
        )

    # ---------------------------------------------------------------- motions

    def move_to(
        self,
        T_world_grasp: np.ndarray,
        allowed: Iterable[str] = (),
        timeout_s: float | None = None,
        allow_flip: bool = True,
        speed_scale: float = 1.0,
    ) -> MotionResult:
        """Move the grasp site to T_world_grasp [4, 4] along a straight line.

        allowed: geom or body names the arm may touch (bodies held between the pads, and
        geoms it touches when the motion starts, are always allowed). Ends on arrival, timeout
        or an unexpected contact. The two-finger gripper is symmetric under a half turn about
        the approach (z) axis: with `allow_flip` the goal is whichever of T_world_grasp and its
        half-turned twin is closer to the current hand orientation (the result's errors refer
        to that one). speed_scale: the reference moves at this multiple of the controller's
        `max_linear_speed` and `max_angular_speed` (a free-space move can go faster than one
        among objects; the IK's joint speed limits still hold).
        """
        T_goal = check_transform(T_world_grasp, "move_to target T_world_grasp")
        check_number(
            speed_scale, "move_to speed_scale", 0, low_open=True, what="a factor",
            error=ControlError,
        )  # fmt: skip
        if allow_flip:
            self._resync_if_diverged()
            T_goal = closer_flip(self.commanded_grasp_pose(), T_goal)
        return self._cartesian(T_goal, allowed, timeout_s, speed_scale)

    def approach(
        self,
        direction: np.ndarray,
        distance: float,
        allowed: Iterable[str] = (),
        timeout_s: float | None = None,
    ) -> MotionResult:
        """Move the grasp site `distance` metres along the world-frame `direction` [3] in a
        straight line, keeping its orientation (e.g. along the grasp's z to approach)."""
        d = check_vector(direction, 3, "approach direction")
        if np.linalg.norm(d) < 1e-9:
            raise ControlError("approach direction must be a nonzero 3-vector, got zeros")
        check_number(distance, "approach distance", 0, what="a distance (m)", error=ControlError)
        self._resync_if_diverged()
        T_goal = self.commanded_grasp_pose()
        T_goal[:3, 3] += distance * d / np.linalg.norm(d)
        return self._cartesian(T_goal, allowed, timeout_s)

    def lift(
        self, height: float, allowed: Iterable[str] = (), timeout_s: float | None = None
    ) -> MotionResult:
        """Raise the grasp site `height` metres (>= 0) straight up (world +z)."""
        check_number(height, "lift height", 0, what="a distance (m)", error=ControlError)
        return self.approach(np.array([0.0, 0.0, 1.0]), height, allowed, timeout_s)

    def go_home(self, allowed: Iterable[str] = (), timeout_s: float | None = None) -> MotionResult:
        """Move the arm to `HOME_QPOS` by joint interpolation (the gripper keeps its command).

        No IK and so no table clearance on the way: lift out of clutter first. Contacts are
        still checked as in `move_to`; the errors refer to the home pose of the grasp site.
        """
        self._resync_if_diverged()
        q_start = self._cfg.q[:7].copy()
        q_goal = np.asarray(HOME_QPOS)
        speeds = np.asarray(self.config.joint_speed_limits) * 0.5
        duration = max(float(np.max(np.abs(q_goal - q_start) / speeds)) * 1.5, 0.2)
        self._scratch.update(np.concatenate([q_goal, self._cfg.q[7:]]))
        T_home = site_pose(self._scratch.data, self.kinematics.site)
        allowed_mask = self._allowed_mask(allowed)
        deadline = _deadline(duration + self.config.settle_s, timeout_s)
        ticks, t, unexpected, status = 0, 0.0, (), "timeout"
        while t < deadline - 1e-9:
            s = smoothstep(t / duration)
            q = q_start + s * (q_goal - q_start)
            self._cfg.update(np.concatenate([q, self._finger_q()]))
            self._command_arm(q)
            unexpected = self._tick(allowed_mask)
            ticks, t = ticks + 1, t + self.config.control_dt
            if unexpected:
                status = "unexpected_contact"
                self._freeze()
                break
            if t >= duration and np.max(np.abs(self.arm_qpos() - q_goal)) < 0.005:
                status = "arrived"
                break
        return self._result(status, ticks, T_home, unexpected)

    def servo(
        self, T_world_grasp: np.ndarray, duration_s: float, allowed: Iterable[str] = ()
    ) -> MotionResult:
        """Track a reference that moves linearly from the commanded pose to T_world_grasp
        [4, 4] over `duration_s` (rounded to whole control ticks, at least one), one IK solve
        per tick: the end-effector servo of a teleoperation or policy step, no smoothstep,
        no settling. Ends "arrived" (within tolerance at the last tick), "timeout" (the hand
        lags: the next call starts from the commanded pose, so the lag does not accumulate)
        or "unexpected_contact"."""
        T_goal = check_transform(T_world_grasp, "servo target T_world_grasp")
        check_number(
            duration_s, "servo duration_s", 0, low_open=True, what="a time (s)", error=ControlError
        )
        self._resync_if_diverged()
        allowed_mask = self._allowed_mask(allowed)
        T_start = self.commanded_grasp_pose()
        n = max(1, int(round(duration_s / self.config.control_dt)))
        tasks = [self._frame_task, self._posture_task]
        unexpected: tuple[tuple[str, str], ...] = ()
        status: MotionStatus = "timeout"
        for i in range(n):
            T_ref = interpolate_pose(T_start, T_goal, (i + 1) / n)
            self._frame_task.set_target(mink.SE3.from_matrix(T_ref))
            self._ik_step(tasks)
            unexpected = self._tick(allowed_mask)
            if unexpected:
                status = "unexpected_contact"
                self._freeze()
                return self._result(status, i + 1, T_goal, unexpected)
        e = pose_error(self.grasp_pose(), T_goal)
        if e.pos_m < self.config.pos_tol_m and e.rot_rad < self.config.rot_tol_rad:
            status = "arrived"
        return self._result(status, n, T_goal, unexpected)

    def close_gripper(
        self, allowed: Iterable[str] | None = None, timeout_s: float = 2.0
    ) -> MotionResult:
        """Close the fingers until they stall on something or close fully, then squeeze.

        status `stalled`: stopped on an object (see `held` for what is between the pads);
        `arrived`: closed fully on nothing. allowed: geoms or bodies the arm may touch
        meanwhile; None (default) allows every contact.
        """
        return self._gripper(0.0, allowed, timeout_s)

    def open_gripper(
        self,
        width: float = GRIPPER_MAX_OPENING,
        allowed: Iterable[str] | None = None,
        timeout_s: float = 2.0,
    ) -> MotionResult:
        """Open the fingers to `width` metres between the pads (0..0.08)."""
        check_number(
            width, "gripper width", 0.0, GRIPPER_MAX_OPENING, what="an opening (m)",
            error=ControlError,
        )  # fmt: skip
        return self._gripper(width, allowed, timeout_s)

    def hold(self, duration_s: float) -> MotionResult:
        """Keep every command as it is for `duration_s` simulated seconds (contacts allowed)."""
        check_number(duration_s, "hold duration_s", 0, what="a time (s)", error=ControlError)
        T_goal = self.commanded_grasp_pose()
        n = int(round(duration_s / self.config.control_dt))
        for _ in range(n):
            self._tick(None)
        return self._result("arrived", n, T_goal, ())

    # --------------------------------------------------------------- internals

    def _cartesian(
        self,
        T_goal: np.ndarray,
        allowed: Iterable[str],
        timeout_s: float | None,
        speed_scale: float = 1.0,
    ) -> MotionResult:
        self._resync_if_diverged()
        allowed_mask = self._allowed_mask(allowed)
        T_start = self.commanded_grasp_pose()
        err = pose_error(T_start, T_goal)
        cfg = self.config
        duration = max(
            1.5 * err.pos_m / (speed_scale * cfg.max_linear_speed),
            1.5 * err.rot_rad / (speed_scale * cfg.max_angular_speed),
            0.1,
        )
        deadline = _deadline(duration + cfg.settle_s, timeout_s)
        tasks = [self._frame_task, self._posture_task]
        path = _StraightLine(T_start, T_goal)
        ticks, t, still_s, unexpected = 0, 0.0, 0.0, ()
        status: MotionStatus = "timeout"
        s_set = None  # the reference's last fraction: once at the goal it stays set
        settled = False
        while t < deadline - 1e-9:
            s = smoothstep(t / duration)
            if s != s_set:
                self._frame_task.set_target(mink.SE3.from_matrix(path(s)))
                s_set = s
            if not settled:
                before = self.commanded_grasp_pose() if s == 1.0 else None
                self._ik_step(tasks)
                # The reference at the goal and the solve no longer moving the commanded pose:
                # what is left is a slow creep of the posture; the servos settle on the command.
                settled = (
                    before is not None and not self.ik_when_settled and self._still(before, T_goal)
                )
            unexpected = self._tick(allowed_mask)
            ticks, t = ticks + 1, t + cfg.control_dt
            if unexpected:
                status = "unexpected_contact"
                self._freeze()
                break
            if t >= duration:
                e = pose_error(self.grasp_pose(), T_goal)
                if e.pos_m < cfg.pos_tol_m and e.rot_rad < cfg.rot_tol_rad:
                    status = "arrived"
                    break
            still_s = still_s + cfg.control_dt if self._arm_blocked() else 0.0
            if still_s >= cfg.stall_s:
                status = "stalled"
                break
        return self._result(status, ticks, T_goal, unexpected)

    def _still(self, T_before: np.ndarray, T_goal: np.ndarray) -> bool:
        """Whether the commanded grasp pose moved less than `_SETTLED_SHARE` of the
        tolerances from T_before [4, 4] (the last IK step's) and lies within half the
        tolerances of T_goal [4, 4] (a command short of the goal keeps being solved)."""
        cfg = self.config
        T_cmd = self.commanded_grasp_pose()
        step, off = pose_error(T_cmd, T_before), pose_error(T_cmd, T_goal)
        return (
            step.pos_m < _SETTLED_SHARE * cfg.pos_tol_m
            and step.rot_rad < _SETTLED_SHARE * cfg.rot_tol_rad
            and off.pos_m < 0.5 * cfg.pos_tol_m
            and off.rot_rad < 0.5 * cfg.rot_tol_rad
        )

    def _gripper(
        self, target: float, allowed: Iterable[str] | None, timeout_s: float
    ) -> MotionResult:
        timeout_s = _deadline(timeout_s, timeout_s)
        self._resync_if_diverged()
        cfg = self.config
        allowed_mask = None if allowed is None else self._allowed_mask(allowed)
        T_goal = self.commanded_grasp_pose()
        # Ramp from where the fingers are, not from a stale command beyond them.
        opening = self.opening()
        if target < opening:
            cmd = min(self._gripper_cmd, opening + 0.002)
        else:
            cmd = max(self._gripper_cmd, opening - 0.002)
        ticks, t, still_s, unexpected = 0, 0.0, 0.0, ()
        status: MotionStatus = "timeout"
        step = cfg.gripper_speed * cfg.control_dt
        while t < timeout_s - 1e-9:
            cmd = max(cmd - step, target) if target < cmd else min(cmd + step, target)
            self._gripper_cmd = cmd
            self.data.ctrl[self._ids.gripper_act] = cmd
            before = self.opening()
            unexpected = self._tick(allowed_mask)
            ticks, t = ticks + 1, t + cfg.control_dt
            if unexpected:
                status = "unexpected_contact"
                break
            opening = self.opening()
            if abs(opening - target) < 0.001 and cmd == target:
                status = "arrived"
                break
            moving = abs(opening - before) / cfg.control_dt > _STILL_M_S
            lagging = abs(cmd - opening) > 0.003
            still_s = still_s + cfg.control_dt if (lagging and not moving) else 0.0
            if still_s >= cfg.stall_s:
                status = "stalled"
                break
        if status == "stalled" and target < self.opening():
            # Squeeze: the servo saturates at its force limit on anything wider than 2 cm.
            self._gripper_cmd = target
            self.data.ctrl[self._ids.gripper_act] = target
            for _ in range(int(round(cfg.gripper_settle_s / cfg.control_dt))):
                self._tick(None)
                ticks += 1
        return self._result(status, ticks, T_goal, unexpected, gripper=True)

    def _ik_step(self, tasks: list) -> None:
        t0 = time.perf_counter()
        dt = self.config.control_dt
        try:
            v = ik_step(self._cfg, tasks, dt, self.config.ik_damping, self._limits)
        except mink.NoSolutionFound:
            v = np.zeros(self.ik_model.nv)  # hold still: the result will report it
        q = self._cfg.integrate(v, dt)
        q[7:] = self._finger_q()
        self._cfg.update(np.clip(q, self._ik_lo, self._ik_hi))
        self._command_arm(self._cfg.q[:7])
        self._ik_wall += time.perf_counter() - t0

    def _tick(self, allowed_mask: np.ndarray | None) -> tuple[tuple[str, str], ...]:
        """Step physics for one control period; return the unexpected contacts, if any."""
        t0 = time.perf_counter()
        mujoco.mj_step(self.model, self.data, nstep=self._n_sub)
        self._physics_wall += time.perf_counter() - t0
        if self.on_tick is not None:
            self.on_tick(self.model, self.data)
        n = self.data.ncon
        if allowed_mask is None or n == 0:
            return ()
        g = self.data.contact.geom[:n]
        a, b = g[:, 0], g[:, 1]
        hit = (self._arm_geom[a] != self._arm_geom[b]) & ~(allowed_mask[a] | allowed_mask[b])
        if not hit.any():
            return ()
        return tuple(self._name_pair(int(g1), int(g2)) for g1, g2 in g[hit])

    def _contact_pairs(self) -> list[tuple[int, int]]:
        n = self.data.ncon
        if n == 0:
            return []
        geoms = self.data.contact.geom[:n]
        return [(int(a), int(b)) for a, b in geoms]

    def _arm_contacts(self) -> tuple[tuple[str, str], ...]:
        return tuple(
            self._name_pair(g1, g2)
            for g1, g2 in self._contact_pairs()
            if self._arm_geom[g1] != self._arm_geom[g2]
        )

    def _name_pair(self, g1: int, g2: int) -> tuple[str, str]:
        arm, other = (g1, g2) if self._arm_geom[g1] else (g2, g1)
        return (self.model.geom(arm).name, self.model.geom(other).name)

    def _allowed_mask(self, allowed: Iterable[str]) -> np.ndarray:
        """Geoms [ngeom] the arm may touch: the named geoms, all geoms of the named bodies
        (and their subtrees), every geom of the bodies held between the pads, and the geoms
        the arm touches already (so a motion can back away from a reported contact)."""
        if isinstance(allowed, str):
            allowed = (allowed,)
        mask = np.zeros(self.model.ngeom, dtype=bool)
        roots = [
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in self.held_bodies()
        ]
        for name in allowed:
            g = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
            b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
            if g >= 0:
                mask[g] = True
            elif b >= 0:
                roots.append(b)
            else:
                valid = [self.model.body(i).name for i in range(1, self.model.nbody)]
                raise InvalidName("allowed geom or body", name, valid)
        for b in roots:
            mask |= np.isin(self.model.geom_bodyid, subtree_bodies(self.model, b))
        for g1, g2 in self._contact_pairs():
            if self._arm_geom[g1] != self._arm_geom[g2]:
                mask[g2 if self._arm_geom[g1] else g1] = True
        return mask

    def _arm_blocked(self) -> bool:
        """The servos lag their command and the arm stands still: something holds it.
        (Called every tick of a Cartesian motion: the speed is looked at only when the arm
        lags, which it mostly does not.)"""
        lag = np.max(np.abs(self._cfg.q[:7] - self.data.qpos[self._ids.arm_qadr]))
        if not lag > _TRACKING_STALL_RAD:
            return False
        qvel = self.data.qvel[self._ids.arm_dofadr]
        return bool(math.sqrt(qvel.dot(qvel)) < _STILL_RAD_S)  # np.linalg.norm's arithmetic

    def _freeze(self) -> None:
        """Stop where the arm is: command the measured angles."""
        q = self._ik_q_from_data()
        self._cfg.update(q)
        self._command_arm(q[:7])

    def _resync_if_diverged(self) -> None:
        if np.max(np.abs(self._cfg.q[:7] - self.arm_qpos())) > 0.1:
            self.sync()

    def _command_arm(self, q: np.ndarray) -> None:
        self.data.ctrl[self._ids.arm_act] = q

    def _finger_q(self) -> np.ndarray:
        return np.clip(self.data.qpos[self._ids.finger_qadr], 0.0, GRIPPER_MAX_OPENING / 2)

    def _ik_q_from_data(self) -> np.ndarray:
        q = np.concatenate([self.data.qpos[self._ids.arm_qadr], self._finger_q()])
        return np.clip(q, self._ik_lo, self._ik_hi)

    def _result(
        self,
        status: MotionStatus,
        ticks: int,
        T_goal: np.ndarray,
        unexpected: tuple[tuple[str, str], ...],
        gripper: bool = False,
    ) -> MotionResult:
        err = PoseError(0.0, 0.0) if gripper else pose_error(self.grasp_pose(), T_goal)
        result = MotionResult(
            status=status,
            steps=ticks * self._n_sub,
            sim_time=ticks * self.config.control_dt,
            final_pos_err_m=err.pos_m,
            final_rot_err_rad=err.rot_rad,
            contacts=self._arm_contacts(),
            unexpected=tuple(dict.fromkeys(unexpected)),
            gripper_opening_m=self.opening(),
            held=self.held_bodies(),
            ik_wall_s=self._ik_wall,
            physics_wall_s=self._physics_wall,
        )
        self._ik_wall = self._physics_wall = 0.0
        return result


class _PandaIds:
    """Addresses of the Panda's joints, actuators, tendon, site and pads in a model."""

    def __init__(self, model: mujoco.MjModel, prefix: str) -> None:
        def lookup(kind: mujoco.mjtObj, label: str, name: str) -> int:
            i = mujoco.mj_name2id(model, kind, name)
            if i < 0:
                n = {
                    mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
                    mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu,
                    mujoco.mjtObj.mjOBJ_SITE: model.nsite,
                    mujoco.mjtObj.mjOBJ_TENDON: model.ntendon,
                    mujoco.mjtObj.mjOBJ_GEOM: model.ngeom,
                }[kind]
                valid = [mujoco.mj_id2name(model, kind, j) or "" for j in range(n)]
                raise InvalidName(f"{label} (is the Panda prefix {prefix!r}?)", name, valid)
            return i

        J, A = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR
        joints = [lookup(J, "joint", f"{prefix}joint{i}") for i in range(1, 8)]
        fingers = [lookup(J, "joint", f"{prefix}finger_{s}") for s in ("left", "right")]
        self.arm_qadr = model.jnt_qposadr[joints].copy()
        self.arm_dofadr = model.jnt_dofadr[joints].copy()
        self.finger_qadr = model.jnt_qposadr[fingers].copy()
        self.arm_act = np.array(
            [lookup(A, "actuator", f"{prefix}actuator{i}") for i in range(1, 8)]
        )
        self.gripper_act = lookup(A, "actuator", f"{prefix}gripper")
        self.opening_tendon = lookup(mujoco.mjtObj.mjOBJ_TENDON, "tendon", f"{prefix}opening")
        self.grasp_site = lookup(mujoco.mjtObj.mjOBJ_SITE, "site", f"{prefix}grasp")
        G = mujoco.mjtObj.mjOBJ_GEOM
        self.pad_left = lookup(G, "geom", f"{prefix}pad_left")
        self.pad_right = lookup(G, "geom", f"{prefix}pad_right")


class _StraightLine:
    """`sim.motions.interpolate_pose` from T_start to T_goal [4, 4] with the relative
    rotation's log taken once per motion: the same arithmetic, so the same poses."""

    def __init__(self, T_start: np.ndarray, T_goal: np.ndarray) -> None:
        self._p0, self._p1 = T_start[:3, 3], T_goal[:3, 3]
        self._R0 = T_start[:3, :3]
        self._w = so3_log(T_start[:3, :3].T @ T_goal[:3, :3])

    def __call__(self, s: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = (1.0 - s) * self._p0 + s * self._p1
        T[:3, :3] = self._R0 @ so3_exp(s * self._w)
        return T


def _deadline(default_s: float, timeout_s: float | None) -> float:
    """The motion's time limit (s): `timeout_s` when given, else the default."""
    if timeout_s is None:
        return default_s
    return check_number(
        timeout_s, "timeout_s", 0, low_open=True, what="a time (s)", error=ControlError
    )
