"""ArmController on real physics: reaching, timeouts, contacts, bad input, a whole pick."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import trimesh

from scenes.asset import ObjectAsset, VisualMesh, add_object
from scenes.panda import HOME_QPOS, add_panda, configure_physics, set_panda_state
from sim.arm import ArmController
from sim.exceptions import ControlError, InvalidName
from sim.motions import ControllerConfig

CUBE = 0.05
CUBE_XY = (0.5, 0.0)
OBSTACLE_XY = (0.45, 0.22)
# Grasp from above: approach (z) straight down, fingers closing along world y.
R_TOP_DOWN = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def box_asset(name: str, size: float, mass: float) -> ObjectAsset:
    """A plain cube built with trimesh (no texture)."""
    mesh = trimesh.creation.box(extents=[size] * 3)
    visual = VisualMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int32))
    return ObjectAsset(name, (visual,), (np.asarray(mesh.vertices),), mass, textured=False)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    spec = mujoco.MjSpec()
    configure_physics(spec)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.8, 0.8, 0.02], pos=[0.3, 0, -0.02]
    )
    add_panda(spec)
    for name, (x, y) in (("cube", CUBE_XY), ("obstacle", OBSTACLE_XY)):
        add_object(spec, box_asset(name, CUBE, 0.1), name, pos=(x, y, CUBE / 2 + 0.0005))
    return spec.compile()


def fresh(model: mujoco.MjModel, **kw) -> tuple[mujoco.MjData, ArmController]:
    """New data at the home pose, objects settled on the table, and a controller over it."""
    data = mujoco.MjData(model)
    set_panda_state(model, data)
    for _ in range(100):
        mujoco.mj_step(model, data)
    return data, ArmController(model, data, **kw)


def pose(xyz, R=R_TOP_DOWN) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, xyz
    return T


def rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_move_to_reaches_reachable_targets_within_5mm_and_3deg(model):
    data, arm = fresh(model)
    targets = [
        pose([0.5, 0.0, 0.2]),
        pose([0.4, -0.2, 0.3], rot_z(0.8) @ R_TOP_DOWN),
        pose([0.6, 0.15, 0.12], rot_y(0.4) @ R_TOP_DOWN),
        pose([0.35, 0.25, 0.25], rot_z(-1.2) @ R_TOP_DOWN),
    ]
    for T in targets:
        result = arm.move_to(T)
        assert result.status == "arrived", result
        assert result.final_pos_err_m < 0.005
        assert result.final_rot_err_rad < math.radians(3)
        # The reported error is the measured one.
        err = np.linalg.norm(arm.grasp_pose()[:3, 3] - T[:3, 3])
        assert err == pytest.approx(result.final_pos_err_m, abs=1e-9)


def test_move_to_at_twice_the_speed_arrives_sooner_and_as_close(model):
    T = pose([0.4, -0.2, 0.3], rot_z(0.8) @ R_TOP_DOWN)
    results = {}
    for scale in (1.0, 2.0):
        data, arm = fresh(model)
        results[scale] = arm.move_to(T, speed_scale=scale)
        assert results[scale].status == "arrived", results[scale]
        assert results[scale].final_pos_err_m < 0.002
    assert results[2.0].sim_time < 0.8 * results[1.0].sim_time
    with pytest.raises(ControlError, match="speed_scale"):
        arm.move_to(T, speed_scale=0.0)


def test_without_ik_when_settled_a_move_arrives_as_close_with_fewer_solves(model, monkeypatch):
    import sim.arm

    solves = []

    def counted(*args, **kwargs):
        solves.append(1)
        return ik_step(*args, **kwargs)

    ik_step = sim.arm.ik_step
    monkeypatch.setattr(sim.arm, "ik_step", counted)
    T = pose([0.45, 0.1, 0.25], rot_z(-0.6) @ R_TOP_DOWN)
    n = {}
    for every_tick in (True, False):
        data, arm = fresh(model)
        arm.ik_when_settled = every_tick
        solves.clear()
        result = arm.move_to(T)
        assert result.status == "arrived", result
        assert result.final_pos_err_m < 0.002 and result.final_rot_err_rad < math.radians(1)
        n[every_tick] = (len(solves), result.steps // arm.steps_per_tick)
    assert n[True][0] == n[True][1]  # one solve a tick
    assert n[False][0] < n[False][1] and n[False][0] < n[True][0]


def test_servo_tracks_a_small_step_in_whole_ticks_and_rejects_bad_durations(model):
    data, arm = fresh(model, config=ControllerConfig(control_dt=0.05))
    start = arm.commanded_grasp_pose()
    goal = start.copy()
    goal[:3, 3] += [0.01, -0.005, 0.0]
    t0 = data.time
    result = arm.servo(goal, 0.05)
    assert result.sim_time == pytest.approx(0.05) and data.time == pytest.approx(t0 + 0.05)
    # the IK reference is on the goal after the step; the hand follows within a few steps
    assert np.linalg.norm(arm.commanded_grasp_pose()[:3, 3] - goal[:3, 3]) < 1e-3
    for _ in range(6):
        result = arm.servo(goal, 0.05)
    assert result.status == "arrived", result
    assert result.final_pos_err_m < 0.002
    with pytest.raises(ControlError, match="duration"):
        arm.servo(goal, float("nan"))
    with pytest.raises(ControlError, match="duration"):
        arm.servo(goal, 0.0)
    bad = goal.copy()
    bad[1, 3] = np.inf
    with pytest.raises(ControlError):
        arm.servo(bad, 0.05)


def test_move_to_an_unreachable_target_times_out(model):
    data, arm = fresh(model)
    result = arm.move_to(pose([1.4, 0.0, 0.3]), timeout_s=2.0)
    assert result.status == "timeout"
    assert result.final_pos_err_m > 0.3
    assert result.sim_time == pytest.approx(2.0, abs=0.011)


def test_solve_ik_matches_forward_kinematics_without_touching_the_sim(model):
    data, arm = fresh(model)
    rng = np.random.default_rng(0)
    qpos_before = data.qpos.copy()
    scratch = mujoco.MjData(model)
    for _ in range(5):
        q_true = np.asarray(HOME_QPOS) + rng.uniform(-0.4, 0.4, 7)
        scratch.qpos[:7] = q_true
        mujoco.mj_kinematics(model, scratch)
        T = np.eye(4)
        T[:3, :3] = scratch.site("panda/grasp").xmat.reshape(3, 3)
        T[:3, 3] = scratch.site("panda/grasp").xpos
        if T[2, 3] < 0.05:
            continue
        solution = arm.solve_ik(T, q_init=HOME_QPOS, allow_flip=False)
        assert solution.ok, solution.err
        scratch.qpos[:7] = solution.q
        mujoco.mj_kinematics(model, scratch)
        assert np.linalg.norm(scratch.site("panda/grasp").xpos - T[:3, 3]) < 0.002
    np.testing.assert_array_equal(data.qpos, qpos_before)
    far = arm.solve_ik(pose([1.5, 0.0, 0.2]))
    assert not far.ok and far.err.pos_m > 0.3


def test_ik_copy_has_the_scene_arms_kinematics(model):
    data, arm = fresh(model)
    ik_data = mujoco.MjData(arm.ik_model)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = np.asarray(HOME_QPOS) + rng.uniform(-0.5, 0.5, 7)
        data.qpos[:7] = ik_data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_kinematics(arm.ik_model, ik_data)
        np.testing.assert_allclose(ik_data.site_xpos[0], data.site("panda/grasp").xpos, atol=1e-12)


def test_the_ik_keeps_the_hand_off_the_table(model):
    data, arm = fresh(model)
    assert arm.move_to(pose([0.45, -0.1, 0.1])).arrived
    result = arm.approach([0.0, 0.0, -1.0], 0.15)
    assert result.status in ("timeout", "stalled")
    assert not any("table" in pair for pair in result.contacts)
    pad = model.geom("panda/pad_left")
    pad_bottom = data.geom("panda/pad_left").xpos[2] - pad.size[2]
    assert pad_bottom > 0.001  # the clearance is 2 mm


def test_moving_into_the_table_is_stopped_and_reported_without_avoidance(model):
    data, arm = fresh(model, avoid_geoms=())
    assert arm.move_to(pose([0.45, -0.1, 0.1])).arrived
    result = arm.approach([0.0, 0.0, -1.0], 0.15)
    assert result.status == "unexpected_contact"
    assert any(other == "table" for _, other in result.unexpected)
    # Stopped at the contact, not pushed on to the goal 5 cm below the table top.
    assert arm.grasp_pose()[2, 3] > 0.0
    arm.hold(0.3)
    assert arm.grasp_pose()[2, 3] > 0.0


def test_hitting_an_object_that_is_not_allowed_is_reported(model):
    data, arm = fresh(model)
    assert arm.move_to(pose([0.45, 0.05, 0.03])).arrived
    start = data.body("obstacle").xpos.copy()
    result = arm.approach([0.0, 1.0, 0.0], 0.3, allowed=["cube"])
    assert result.status == "unexpected_contact"
    assert {other for _, other in result.unexpected} == {"obstacle/collision0"}
    assert np.linalg.norm(data.body("obstacle").xpos - start) < 0.01
    # A contact present when a motion starts does not stop it, so the arm can back away.
    assert arm.go_home().arrived


def test_pressing_on_an_allowed_object_stalls_the_arm(model):
    data, arm = fresh(model)
    cube = data.body("cube").xpos.copy()
    assert arm.move_to(pose(cube + [0.0, 0.0, 0.1])).arrived
    assert arm.close_gripper().status == "arrived"  # closed on nothing
    result = arm.approach([0.0, 0.0, -1.0], 0.1, allowed=["cube"])
    assert result.status == "stalled"
    assert result.unexpected == ()
    assert result.final_pos_err_m > 0.01
    assert any(other == "cube/collision0" for _, other in result.contacts)


def test_nan_inf_and_non_rigid_targets_raise_control_error(model):
    data, arm = fresh(model)
    bad = pose([0.5, 0.0, 0.2])
    bad[0, 3] = np.nan
    with pytest.raises(ControlError, match="NaN"):
        arm.move_to(bad)
    with pytest.raises(ControlError, match="NaN"):
        arm.solve_ik(bad)
    sheared = pose([0.5, 0.0, 0.2])
    sheared[0, 1] = 0.3
    with pytest.raises(ControlError, match="rigid"):
        arm.move_to(sheared)
    with pytest.raises(ControlError):
        arm.approach([0.0, np.inf, -1.0], 0.1)
    with pytest.raises(ControlError):
        arm.approach([0.0, 0.0, -1.0], float("nan"))
    with pytest.raises(ControlError):
        arm.lift(float("inf"))
    with pytest.raises(ControlError):
        arm.open_gripper(float("nan"))
    with pytest.raises(ControlError):
        arm.open_gripper(0.09)
    with pytest.raises(ControlError, match="timeout_s"):
        arm.move_to(pose([0.5, 0.0, 0.2]), timeout_s=float("nan"))
    with pytest.raises(ControlError, match="timeout_s"):
        arm.close_gripper(timeout_s=-1.0)
    with pytest.raises(InvalidName, match="valid"):
        arm.move_to(pose([0.5, 0.0, 0.2]), allowed=["no_such_object"])
    with pytest.raises(InvalidName, match="avoid geom"):
        ArmController(model, data, avoid_geoms=("floor",))
    # Nothing moved: bad input does not corrupt the sim.
    assert data.time == pytest.approx(0.2)


def test_close_gripper_on_nothing_closes_fully(model):
    data, arm = fresh(model)
    result = arm.close_gripper()
    assert result.status == "arrived"
    assert result.gripper_opening_m < 0.002
    assert result.held == ()
    opened = arm.open_gripper(0.06)
    assert opened.arrived and opened.gripper_opening_m == pytest.approx(0.06, abs=0.001)


def test_on_tick_runs_once_per_control_tick(model):
    data, arm = fresh(model)
    times = []
    arm.on_tick = lambda m, d: times.append(d.time)
    result = arm.hold(0.1)
    assert len(times) == 10 and result.steps == 50
    np.testing.assert_allclose(np.diff(times), arm.config.control_dt)


def test_go_home_returns_to_the_home_joint_angles(model):
    data, arm = fresh(model)
    assert arm.move_to(pose([0.55, -0.15, 0.15], rot_z(0.5) @ R_TOP_DOWN)).arrived
    result = arm.go_home()
    assert result.arrived
    np.testing.assert_allclose(arm.arm_qpos(), HOME_QPOS, atol=0.005)


def test_pick_grasps_a_5cm_box_from_above_and_holds_it_lifted(model):
    data, arm = fresh(model)
    cube = data.body("cube")
    rest_z = cube.xpos[2]
    pre = pose(cube.xpos + [0.0, 0.0, 0.10])
    assert arm.move_to(pre).arrived
    approach = arm.approach([0.0, 0.0, -1.0], 0.10, allowed=["cube"])
    assert approach.arrived, approach
    closed = arm.close_gripper(allowed=["cube"])
    assert closed.status == "stalled" and closed.held == ("cube",)
    assert closed.gripper_opening_m == pytest.approx(CUBE, abs=0.003)
    lifted = arm.lift(0.15)
    assert lifted.arrived, lifted
    held = arm.hold(1.0)
    assert held.held == ("cube",), "the box must still be between both pads"
    rise = cube.xpos[2] - rest_z
    print(f"\npick: box rose {100 * rise:.1f} cm and is held after 1 s")
    assert rise >= 0.10
    assert not {other for _, other in held.contacts} - {"cube/collision0"}
