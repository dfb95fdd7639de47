"""Differential IK of the Panda: a plain function over a mink configuration, as mink does.

The IK works on a kinematic copy of the arm (`build_ik_model`: the arm alone at its base
pose in the scene, plus static copies of the geoms to keep clear of, so its cost does not grow
with the number of objects), and `ArmKinematics` holds that copy with what the solver works
over: a FrameTask on the grasp site, a PostureTask toward the home pose, and the
configuration, velocity and hand-vs-table clearance limits. `ik_step` is one solve
(`mink.solve_ik` with the daqp solver); `solve_ik` iterates whole steps from a configuration
to a target pose, without physics. `sim.arm.ArmController` tracks its references with
`ik_step` and answers `solve_ik` with the function here; a planner can call it on a
configuration of its own without building a controller:

    kin = arm_kinematics(model, data)
    configuration = mink.Configuration(kin.model)
    configuration.update(np.concatenate([q_init, [GRIPPER_MAX_OPENING / 2] * 2]))
    solution = solve_ik(configuration, kin, T_world_grasp, ControllerConfig())
"""

from __future__ import annotations

import ctypes
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import daqp
import mink
import mujoco
import numpy as np
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian
from mink.limits.limit import Constraint
from mink.solve_ik import _compute_qp_inequalities, _compute_qp_objective

from scenes.panda import GRIPPER_MAX_OPENING, HOME_QPOS, add_panda
from sim.exceptions import ControlError, InvalidName
from sim.motions import (
    ControllerConfig,
    IKSolution,
    PoseError,
    check_transform,
    closer_flip,
    pose_error,
)

__all__ = [
    "ArmKinematics",
    "arm_kinematics",
    "ik_step",
    "solve_ik",
    "build_ik_model",
    "ClearanceLimit",
    "site_pose",
    "avoid_geom_id",
    "SOLVER",
]

SOLVER = "daqp"  # quadprog is GPL: never used
_HAND_PARTS = (
    "hand_collision",
    "link7_collision",
    "finger_left_collision",
    "finger_right_collision",
    "pad_left",
    "pad_right",
)
IK_MAX_STEP_RAD = 0.3  # largest joint change per solve_ik iteration


@dataclass(frozen=True, eq=False)
class ArmKinematics:
    """The IK's kinematic copy of the arm and what a solve works over.

    model: the copy (`build_ik_model`; 9 joints: the arm's 7 and the two fingers, one site,
    the grasp site); frame_task: on the grasp site (its target is set per solve);
    posture_task: toward the home pose, fingers open; the limits: joint range, joint speed
    and (when there are geoms to avoid) the hand's clearance from them; q_lo, q_hi [9]: the
    joint range.
    """

    model: mujoco.MjModel
    frame_task: mink.FrameTask
    posture_task: mink.PostureTask
    configuration_limit: mink.ConfigurationLimit
    velocity_limit: mink.VelocityLimit
    collision_limit: ClearanceLimit | None
    q_lo: np.ndarray
    q_hi: np.ndarray
    site: int = 0  # the copy has exactly one site

    @property
    def limits(self) -> list[mink.Limit]:
        """Every limit of a tracking step: joint range, joint speed, clearance."""
        limits: list[mink.Limit] = [self.configuration_limit, self.velocity_limit]
        if self.collision_limit is not None:
            limits.append(self.collision_limit)
        return limits


def arm_kinematics(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    prefix: str = "panda/",
    avoid_geoms: Iterable[str] = ("table",),
    config: ControllerConfig | None = None,
) -> ArmKinematics:
    """The IK of the Panda (written by `scenes.panda.add_panda` with `prefix`) in a compiled
    scene at its state `data`, keeping the hand `config.clearance_m` from `avoid_geoms`
    (static geoms: the table). Task costs, damping and limits come from `config`."""
    config = ControllerConfig() if config is None else config
    avoid = tuple(avoid_geoms)
    ik_model = build_ik_model(model, data, prefix, avoid)
    frame_task = mink.FrameTask(
        f"{prefix}grasp",
        "site",
        position_cost=config.position_cost,
        orientation_cost=config.orientation_cost,
        lm_damping=1e-3,
    )
    posture_task = mink.PostureTask(ik_model, cost=config.posture_cost)
    posture = np.concatenate([HOME_QPOS, [GRIPPER_MAX_OPENING / 2] * 2])
    posture_task.set_target(posture)
    joints = [f"{prefix}joint{i}" for i in range(1, 8)]
    collision_limit = None
    if avoid:
        collision_limit = ClearanceLimit(
            ik_model,
            [f"{prefix}{part}" for part in _HAND_PARTS],
            list(avoid),
            gain=config.collision_gain,
            clearance_m=config.clearance_m,
            detection_m=config.collision_detection_m,
        )
    return ArmKinematics(
        model=ik_model,
        frame_task=frame_task,
        posture_task=posture_task,
        configuration_limit=_JointRangeLimit(ik_model),
        velocity_limit=_SpeedLimit(
            ik_model, dict(zip(joints, config.joint_speed_limits, strict=True))
        ),
        collision_limit=collision_limit,
        q_lo=ik_model.jnt_range[:, 0].copy(),
        q_hi=ik_model.jnt_range[:, 1].copy(),
    )


def ik_step(
    configuration: mink.Configuration,
    tasks: Sequence[mink.Task],
    dt: float,
    damping: float,
    limits: Sequence[mink.Limit],
) -> np.ndarray:
    """One differential-IK solve: the joint velocity [nv] (rad/s) that moves `configuration`
    toward its tasks' targets over `dt` s inside `limits` (`mink.solve_ik`, solver daqp).
    Raises mink.NoSolutionFound when the QP has none.

    mink.solve_ik's QP and solve, without its joint-limit check (with safety_break off it
    only logs at debug level, and the configurations here are clipped to the limits), and
    with daqp called directly on the arrays qpsolvers would hand it (its inequalities
    G x <= h, lower bounds -1e30, no equalities or box): the same velocity, bit for bit,
    ~20 us less of a step's ~85 (`tests/sim/test_ik.py`)."""
    H, c = _compute_qp_objective(configuration, tasks, damping)
    G, h = _compute_qp_inequalities(configuration, limits, dt)
    if G is None:
        G, h = np.zeros((0, len(c))), np.zeros(0)
    m = len(h)
    x, _, exitflag, _ = daqp.solve(H, c, G, h, np.full(m, -1e30), np.zeros(m, dtype=ctypes.c_int))
    if exitflag <= 0:
        raise mink.NoSolutionFound(SOLVER)
    return x / dt


def solve_ik(
    configuration: mink.Configuration,
    kinematics: ArmKinematics,
    T_world_grasp: np.ndarray,
    config: ControllerConfig,
    max_iters: int = 60,
    avoid_collisions: bool = True,
    allow_flip: bool = True,
) -> IKSolution:
    """Joint angles [7] that put the grasp site at T_world_grasp [4, 4], without physics.

    Iterates damped IK steps (whole steps, dt = 1, each joint's change capped at
    `IK_MAX_STEP_RAD`) on `configuration`, in place, from its current angles, inside the
    joint limits and, with `avoid_collisions`, keeping the hand off the avoid geoms. ok when
    the remaining error is within `config`'s tolerances. `allow_flip`: aim for whichever of
    the target and its 180-degree turn about the approach axis is closer to the hand's
    orientation now (`sim.motions.closer_flip`). Sets the frame task's target.
    """
    T = check_transform(T_world_grasp, "IK target T_world_grasp")
    if allow_flip:
        T = closer_flip(site_pose(configuration.data, kinematics.site), T)
    kinematics.frame_task.set_target(mink.SE3.from_matrix(T))
    # No velocity limit: these are whole steps toward the target, not a trajectory.
    limits: list[mink.Limit] = [kinematics.configuration_limit]
    if avoid_collisions and kinematics.collision_limit is not None:
        limits.append(kinematics.collision_limit)
    err = _error(configuration, kinematics, T)
    for _ in range(max_iters):
        if err.pos_m < config.pos_tol_m / 4 and err.rot_rad < config.rot_tol_rad / 4:
            break
        # The posture task picks the branch of solutions near home; close to the target it
        # would leave a residual (its pull against the frame task), so it is dropped there.
        near = err.pos_m < 0.01 and err.rot_rad < 0.1
        tasks = (
            [kinematics.frame_task] if near else [kinematics.frame_task, kinematics.posture_task]
        )
        try:
            v = ik_step(configuration, tasks, 1.0, config.ik_damping, limits)
        except mink.NoSolutionFound:
            break
        # Trust region: a full Gauss-Newton step far from the target can throw the arm
        # into a distant branch of solutions; cap the largest joint step instead.
        largest = float(np.max(np.abs(v[:7])))
        if largest > IK_MAX_STEP_RAD:
            v *= IK_MAX_STEP_RAD / largest
        configuration.integrate_inplace(v, 1.0)
        err = _error(configuration, kinematics, T)
    ok = err.pos_m < config.pos_tol_m and err.rot_rad < config.rot_tol_rad
    return IKSolution(configuration.q[:7].copy(), bool(ok), err)


def _error(
    configuration: mink.Configuration, kinematics: ArmKinematics, T: np.ndarray
) -> PoseError:
    return pose_error(site_pose(configuration.data, kinematics.site), T)


class _JointRangeLimit(mink.ConfigurationLimit):
    """mink's joint range limit for hinge and slide joints, its constant G built once: the
    same (G, h) as mink's, without stacking the projection anew every step (the IK of a grasp
    takes about a thousand steps)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        super().__init__(model)
        if len(self._ball_qposadr) or self.projection_matrix is None:
            raise ControlError("the IK copy's joints must be hinges or slides with ranges")
        self._G = np.vstack([self.projection_matrix, -self.projection_matrix])
        self._G.flags.writeable = False
        self._up = np.empty(model.nv)
        self._down = np.empty(model.nv)

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> Constraint:
        del dt  # a position limit
        q = configuration.q
        mujoco.mj_differentiatePos(self.model, self._up, 1.0, q, self.upper)
        mujoco.mj_differentiatePos(self.model, self._down, 1.0, self.lower, q)
        h = np.hstack([self.gain * self._up[self.indices], self.gain * self._down[self.indices]])
        return Constraint(G=self._G, h=h)


class _SpeedLimit(mink.VelocityLimit):
    """mink's joint speed limit, its (G, h) built once per dt (they depend on nothing else)."""

    def __init__(self, model: mujoco.MjModel, velocities: dict[str, float]) -> None:
        super().__init__(model, velocities)
        self._by_dt: dict[float, Constraint] = {}

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> Constraint:
        c = self._by_dt.get(dt)
        if c is None:
            c = super().compute_qp_inequalities(configuration, dt)
            for a in c:
                if a is not None:
                    a.flags.writeable = False
            self._by_dt[dt] = c
        return c


class ClearanceLimit(mink.CollisionAvoidanceLimit):
    """mink's collision avoidance between two geom groups, with the bound on the IK step.

    mink 1.3 bounds the approach per step by gain * (d - d_min) / dt although its QP variable
    is the step dq, not a velocity (with dt = 0.01 s the hand overshoots the clearance by a
    whole step), and once inside d_min it only forbids approaching further, so the hand creeps
    on. Here each step may close at most `gain` of the gap above the clearance, and a hand
    inside the clearance is pushed back out by `gain` of the violation (as dm_robotics' LSQP
    controller, which mink's limit adapts, does in velocity form).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        group_a: list[str],
        group_b: list[str],
        gain: float,
        clearance_m: float,
        detection_m: float,
    ) -> None:
        super().__init__(
            model,
            [(group_a, group_b)],
            gain=gain,
            minimum_distance_from_collisions=clearance_m,
            collision_detection_distance=detection_m,
            broadphase=False,
        )

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float):
        del dt  # the bound is on the step itself
        model, data = self.model, configuration.data
        G = np.zeros((self.max_num_contacts, model.nv))
        h = np.full(self.max_num_contacts, np.inf)
        for row, (g1, g2) in enumerate(self.geom_id_pairs):
            dist = mujoco.mj_geomDistance(
                model, data, g1, g2, self.collision_detection_distance, self._fromto
            )
            if dist >= self.collision_detection_distance - 1e-12:
                continue
            jac_row = compute_contact_normal_jacobian(
                model, data, g1, g2, self._fromto, self._normal, self._jac1, self._jac2
            )
            # The fromto normal flips when the geoms overlap; keep it pointing apart.
            G[row] = (-1.0 if dist >= 0 else 1.0) * jac_row
            h[row] = self.gain * (dist - self.minimum_distance_from_collisions)
        return Constraint(G=G, h=h)


def avoid_geom_id(model: mujoco.MjModel, name: str) -> int:
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    if g < 0:
        valid = [model.geom(i).name for i in range(model.ngeom) if model.geom(i).name]
        raise InvalidName("avoid geom", name, valid)
    return g


def site_pose(data: mujoco.MjData, site: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.site_xmat[site].reshape(3, 3)
    T[:3, 3] = data.site_xpos[site]
    return T


def build_ik_model(
    model: mujoco.MjModel, data: mujoco.MjData, prefix: str, avoid: tuple[str, ...]
) -> mujoco.MjModel:
    """The arm alone at its base pose in the scene, plus static copies of the avoid geoms.

    Compiled once per process for each base pose and set of avoid geoms (their type, size,
    pose and mesh; `IK_MODEL_CACHE_SIZE` kept, least recently used dropped first): every grasp
    of an evaluation builds a controller on a new scene with the same arm and table, and the
    copy is only ever read (each controller's `mink.Configuration` has its own `MjData`)."""
    scratch = mujoco.MjData(model)
    scratch.qpos[:] = data.qpos
    mujoco.mj_kinematics(model, scratch)
    base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}link0")
    geoms = []
    for name in avoid:
        g = avoid_geom_id(model, name)
        if model.body_weldid[model.geom_bodyid[g]] != 0:
            raise ControlError(f"avoid geom {name!r} moves; only static geoms (a table) work")
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_HFIELD:
            raise ControlError(f"avoid geom {name!r} is a height field, which is not supported")
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, scratch.geom_xmat[g])
        vert = None
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            m = model.geom_dataid[g]
            adr, n = model.mesh_vertadr[m], model.mesh_vertnum[m]
            vert = model.mesh_vert[adr : adr + n].copy()
        geoms.append(
            _AvoidGeom(
                name, int(model.geom_type[g]), model.geom_size[g].copy(),
                scratch.geom_xpos[g].copy(), quat, vert,
            )
        )  # fmt: skip
    xpos, xquat = scratch.xpos[base].copy(), scratch.xquat[base].copy()
    key = (prefix, xpos.tobytes(), xquat.tobytes(), tuple(a.key() for a in geoms))
    ik_model = _IK_MODELS.get(key)
    if ik_model is None:
        ik_model = _compile_ik_model(prefix, xpos, xquat, geoms)
        _IK_MODELS[key] = ik_model
        while len(_IK_MODELS) > IK_MODEL_CACHE_SIZE:
            _IK_MODELS.popitem(last=False)
    else:
        _IK_MODELS.move_to_end(key)
    return ik_model


# IK copies kept per process (`build_ik_model`): one per base pose and avoid geoms.
IK_MODEL_CACHE_SIZE = 8
_IK_MODELS: OrderedDict[tuple, mujoco.MjModel] = OrderedDict()


@dataclass(frozen=True, eq=False)
class _AvoidGeom:
    """A static geom the IK keeps the hand off: name, mjtGeom type, size [3], world position
    [3] and quaternion [4] (wxyz), mesh vertices [V, 3] (meshes only)."""

    name: str
    type: int
    size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    vert: np.ndarray | None

    def key(self) -> tuple:
        arrays = (self.size, self.pos, self.quat, self.vert)
        return (self.name, self.type) + tuple(b"" if a is None else a.tobytes() for a in arrays)


def _compile_ik_model(
    prefix: str, xpos: np.ndarray, xquat: np.ndarray, geoms: list[_AvoidGeom]
) -> mujoco.MjModel:
    """The IK copy: the bare arm at base pose (xpos [3], xquat [4]) and the avoid geoms."""
    spec = mujoco.MjSpec()
    add_panda(spec, xpos, xquat, prefix=prefix, visual=False)
    for a in geoms:
        kw = {}
        if a.vert is not None:
            mesh = spec.add_mesh(name=f"{a.name}/mesh")
            mesh.uservert = a.vert.ravel().tolist()
            kw["meshname"] = mesh.name
        spec.worldbody.add_geom(
            name=a.name,
            type=mujoco.mjtGeom(a.type),
            size=a.size.tolist(),
            pos=a.pos.tolist(),
            quat=a.quat.tolist(),
            contype=1,
            conaffinity=1,
            **kw,
        )
    ik_model = spec.compile()
    assert ik_model.nq == 9 and ik_model.nsite == 1, "IK copy must be the bare arm"
    return ik_model
