"""sim.ik without a controller: the plain function a planner calls, against ArmController's."""

from __future__ import annotations

import mink
import mujoco
import numpy as np
import pytest

from scenes.panda import GRIPPER_MAX_OPENING, HOME_QPOS, add_panda, configure_physics
from sim.arm import ArmController
from sim.ik import arm_kinematics, ik_step, site_pose, solve_ik
from sim.motions import ControllerConfig

R_TOP_DOWN = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@pytest.fixture(scope="module")
def scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec()
    configure_physics(spec)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.8, 0.8, 0.02], pos=[0.3, 0, -0.02]
    )
    add_panda(spec)
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:7] = HOME_QPOS
    mujoco.mj_forward(model, data)
    return model, data


def _at_home(kin) -> mink.Configuration:
    configuration = mink.Configuration(kin.model)
    configuration.update(np.concatenate([HOME_QPOS, [GRIPPER_MAX_OPENING / 2] * 2]))
    return configuration


def test_solve_ik_without_a_controller_gives_the_controllers_answer(scene):
    model, data = scene
    kin = arm_kinematics(model, data)
    arm = ArmController(model, data)
    rng = np.random.default_rng(2)
    for _ in range(4):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_TOP_DOWN, [rng.uniform(0.4, 0.6), rng.uniform(-0.2, 0.2), 0.15]
        mine = solve_ik(_at_home(kin), kin, T, ControllerConfig())
        theirs = arm.solve_ik(T, q_init=HOME_QPOS)
        assert mine.ok and theirs.ok
        # Same solves; the fingers' starting angles differ (open here, measured there).
        np.testing.assert_allclose(mine.q, theirs.q, atol=1e-10)


def test_solve_ik_reaches_the_target_and_refuses_one_out_of_reach(scene):
    model, data = scene
    kin = arm_kinematics(model, data)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_TOP_DOWN, [0.5, 0.1, 0.2]
    configuration = _at_home(kin)
    solution = solve_ik(configuration, kin, T, ControllerConfig(), allow_flip=False)
    assert solution.ok
    np.testing.assert_allclose(site_pose(configuration.data, kin.site)[:3, 3], T[:3, 3], atol=2e-3)
    T[:3, 3] = [1.5, 0.0, 0.2]
    assert not solve_ik(_at_home(kin), kin, T, ControllerConfig()).ok


def test_one_ik_step_moves_toward_the_target_within_the_joint_speed_limit(scene):
    model, data = scene
    config = ControllerConfig()
    kin = arm_kinematics(model, data, config=config)
    configuration = _at_home(kin)
    start = site_pose(configuration.data, kin.site)
    T = start.copy()
    T[2, 3] -= 0.05
    kin.frame_task.set_target(mink.SE3.from_matrix(T))
    dt = config.control_dt
    v = ik_step(
        configuration, [kin.frame_task, kin.posture_task], dt, config.ik_damping, kin.limits
    )
    assert np.all(np.abs(v[:7]) <= np.asarray(config.joint_speed_limits) + 1e-9)
    configuration.integrate_inplace(v, dt)
    assert site_pose(configuration.data, kin.site)[2, 3] < start[2, 3]


def test_ik_step_is_mink_solve_ik_bit_for_bit(scene):
    # ik_step calls daqp itself; mink.solve_ik goes through qpsolvers: the same QP, the same
    # answer to the last bit, near the table (clearance rows), near joint limits and far off.
    model, data = scene
    config = ControllerConfig()
    kin = arm_kinematics(model, data, config=config)
    rng = np.random.default_rng(0)
    configuration = mink.Configuration(kin.model)
    tasks = [kin.frame_task, kin.posture_task]
    for i in range(40):
        q = np.concatenate([HOME_QPOS, [GRIPPER_MAX_OPENING / 2] * 2])
        q[:7] += rng.normal(0, 0.6 if i % 2 else 0.1, 7)
        configuration.update(np.clip(q, kin.q_lo, kin.q_hi))
        T = site_pose(configuration.data, kin.site)
        T[:3, 3] += rng.normal(0, 0.05, 3)
        T[2, 3] = max(T[2, 3], 0.0) if i % 4 == 0 else T[2, 3]
        kin.frame_task.set_target(mink.SE3.from_matrix(T))
        for dt, limits in ((config.control_dt, kin.limits), (1.0, [kin.configuration_limit])):
            v = ik_step(configuration, tasks, dt, config.ik_damping, limits)
            v_mink = mink.solve_ik(
                configuration, tasks, dt, "daqp", config.ik_damping, limits=limits
            )
            np.testing.assert_array_equal(v, v_mink)
