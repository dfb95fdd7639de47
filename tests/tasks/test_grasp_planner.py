"""Grasp planning: candidates respect the gripper, feasibility is checked, the oracle grasps."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perception.box import Box3D
from perception.references import register
from perception.symmetry import infer_symmetry, rotation_about
from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from scenes.panda import GRIPPER_MAX_OPENING
from sim.arm import ArmController
from sim.simulation import Simulation
from tasks.exceptions import PlanningError
from tasks.grasp_execution import execute_grasp
from tasks.grasp_planner import (
    GraspPlanner,
    OracleGraspPlanner,
    PlannerConfig,
    grasp_candidates,
    record_points,
    record_symmetries,
)


def random_pose(rng: np.random.Generator, upright: bool) -> np.ndarray:
    T = np.eye(4)
    if upright:
        T[:3, :3] = Rotation.from_euler("z", rng.uniform(-math.pi, math.pi)).as_matrix()
    else:
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    T[:3, 3] = [rng.uniform(0.35, 0.7), rng.uniform(-0.25, 0.25), rng.uniform(0.0, 0.1)]
    return T


@pytest.fixture(scope="module")
def single_scene():
    """A settled one-object scene of the procedural test split, with its arm."""
    scene = build_scene(
        SceneConfig(n_objects=1, objects=ProceduralObjects(split="test")),
        np.random.default_rng(3),
    )
    sim = Simulation(scene)
    return sim, ArmController(sim.model, sim.data)


def test_candidates_respect_the_8_cm_opening_with_margin():
    rng = np.random.default_rng(0)
    config = PlannerConfig()
    for trial in range(200):
        extents = rng.uniform(0.01, 0.15, 3)
        box = Box3D(-extents / 2, extents / 2)
        T = random_pose(rng, upright=trial % 2 == 0)
        candidates, _ = grasp_candidates(T, box, config)
        for c in candidates:
            assert c.width_m <= config.max_width_m + 1e-12
            assert c.width_m <= c.opening_m <= GRIPPER_MAX_OPENING + 1e-12
            R = c.T_world_grasp[:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
            assert np.linalg.det(R) == pytest.approx(1.0)
            # Never from below; the pre-grasp lies back along the approach.
            assert R[2, 2] <= config.max_approach_up + 1e-9
            back = c.T_world_grasp[:3, 3] - c.T_world_pregrasp[:3, 3]
            np.testing.assert_allclose(back, config.pregrasp_m * R[:, 2], atol=1e-12)


def test_closing_axis_is_a_box_axis_when_not_rolled():
    rng = np.random.default_rng(1)
    box = Box3D([-0.02, -0.03, -0.05], [0.02, 0.03, 0.05])
    T = random_pose(rng, upright=True)
    candidates, _ = grasp_candidates(T, box)
    assert candidates
    for c in candidates:
        if c.roll_rad == 0.0:
            axis = "xyz".index(c.closing_axis)
            cos = abs(float(c.T_world_grasp[:3, 0] @ T[:3, axis]))
            assert cos == pytest.approx(1.0)


def test_box_wider_than_the_gripper_everywhere_has_no_candidate(single_scene):
    sim, arm = single_scene
    box = Box3D([-0.06, -0.06, -0.06], [0.06, 0.06, 0.06])
    T = sim.T_world_obj(sim.objects[0])
    assert grasp_candidates(T, box)[0] == []
    with pytest.raises(PlanningError, match="0.070"):
        GraspPlanner(sim, arm).plan(T, box, target=sim.objects[0])


def test_unreachable_object_raises_planning_error_with_the_reason(single_scene):
    sim, arm = single_scene
    T = np.eye(4)
    T[:3, 3] = [1.6, 0.0, 0.05]  # twice the Panda's reach
    box = Box3D([-0.02, -0.02, -0.05], [0.02, 0.02, 0.05])
    with pytest.raises(PlanningError, match="unreachable"):
        GraspPlanner(sim, arm).plan(T, box)


def test_planning_leaves_the_simulation_untouched(single_scene):
    sim, arm = single_scene
    sim.reset()
    arm.sync()
    qpos, ctrl, time0 = sim.data.qpos.copy(), sim.data.ctrl.copy(), sim.time
    OracleGraspPlanner(sim, arm).plan_object(sim.objects[0])
    np.testing.assert_array_equal(sim.data.qpos, qpos)
    np.testing.assert_array_equal(sim.data.ctrl, ctrl)
    assert sim.time == time0


def test_feasible_grasps_are_ranked_and_have_ik_solutions(single_scene):
    sim, arm = single_scene
    grasps = OracleGraspPlanner(sim, arm).plan_object(sim.objects[0])
    scores = [g.score for g in grasps]
    assert scores == sorted(scores, reverse=True)
    for g in grasps:
        assert g.q_grasp is not None and g.q_pregrasp is not None
        assert g.q_grasp.shape == (7,) and not g.q_grasp.flags.writeable
        assert set(g.terms) >= {"gravity", "centred", "width", "aligned", "joint_margin"}


def test_oracle_grasp_of_a_single_procedural_object_succeeds(single_scene):
    sim, arm = single_scene
    sim.reset()
    arm.sync()
    name = sim.objects[0]
    best = OracleGraspPlanner(sim, arm).plan_object(name)[0]
    outcome = execute_grasp(sim, arm, best.T_world_grasp, best.opening_m, name)
    assert outcome.success, outcome.summary()
    assert outcome.lift_m >= 0.10 and outcome.held
    assert outcome.failed_phase is None and outcome.touched == ()


def test_box_planner_on_the_true_pose_and_box_succeeds(single_scene):
    sim, arm = single_scene
    sim.reset()
    arm.sync()
    name = sim.objects[0]
    asset = sim.asset(name)
    box = Box3D(asset.box_min, asset.box_max)
    best = GraspPlanner(sim, arm).plan(sim.T_world_obj(name), box, target=name)[0]
    outcome = execute_grasp(sim, arm, best.T_world_grasp, best.opening_m, name)
    assert outcome.success, outcome.summary()


def test_registered_points_let_the_box_planner_grasp_an_l_block():
    """The box of an L-block is centred on its empty corner: fitted to the surface points of
    its registration, the grasp closes on material instead."""
    config = SceneConfig(
        n_objects=1,
        objects=ProceduralObjects(split="test", families=("lblock",)),
        lying_prob=0.0,
    )
    sim = Simulation(build_scene(config, np.random.default_rng(0)))
    arm = ArmController(sim.model, sim.data)
    name = sim.objects[0]
    record = register(sim.asset(name), 5, np.random.default_rng(0), features=())
    points = record_points(record)
    assert points.shape[1] == 3 and len(points) > 1000
    best = GraspPlanner(sim, arm).plan(sim.T_world_obj(name), record.box, name, points)[0]
    outcome = execute_grasp(sim, arm, best.T_world_grasp, best.opening_m, name)
    assert outcome.success, outcome.summary()


@pytest.fixture(scope="module")
def capsule_scene():
    """A settled scene of one capsule lying on its side, with its registration (5 views)."""
    config = SceneConfig(
        n_objects=1, objects=ProceduralObjects(split="test", families=("capsule",))
    )
    sim = Simulation(build_scene(config, np.random.default_rng(0)))
    name = sim.objects[0]
    record = register(sim.asset(name), 5, np.random.default_rng(0), features=())
    return sim, ArmController(sim.model, sim.data), name, record


def _plan_summary(grasps) -> list:
    return [(g.T_world_grasp.tobytes(), g.opening_m, g.score, g.q_grasp.tobytes()) for g in grasps]


def test_a_capsule_pose_turned_about_its_axis_still_grasps_over_its_symmetries(capsule_scene):
    """An ADD-S-correct pose turned 45 degrees about the capsule's axis tilts its box 45
    degrees: in that frame alone every layout approaches from below or closes too steeply.
    Planned over the spins registration finds, it grasps as from the true pose."""
    sim, arm, name, record = capsule_scene
    symmetries = record_symmetries(record)
    assert len(symmetries) == 24  # 12 spins about x, each also end over end
    T_est = sim.T_world_obj(name) @ rotation_about([1, 0, 0], math.radians(45), record.box.center)
    points = record_points(record)
    planner = GraspPlanner(sim, arm)
    with pytest.raises(PlanningError):
        planner.plan(T_est, record.box, name, points)
    best = planner.plan(T_est, record.box, name, points, symmetries=symmetries)[0]
    sim.reset()
    arm.sync()
    outcome = execute_grasp(sim, arm, best.T_world_grasp, best.opening_m, name)
    assert outcome.success, outcome.summary()


def test_the_identity_alone_plans_exactly_as_no_symmetries(capsule_scene):
    sim, arm, name, record = capsule_scene
    points = record_points(record)
    T = sim.T_world_obj(name)
    for pts in (None, points):
        plain = GraspPlanner(sim, arm).plan(T, record.box, name, pts)
        same = GraspPlanner(sim, arm).plan(T, record.box, name, pts, symmetries=np.eye(4)[None])
        assert _plan_summary(same) == _plan_summary(plain)


def test_a_box_s_own_half_turns_lay_out_no_new_grasps(single_scene):
    """The candidates on a box are the same set under its half turns: planning over them
    gives the single frame's plan."""
    sim, arm = single_scene
    name = sim.objects[0]
    asset = sim.asset(name)
    box = Box3D(asset.box_min, asset.box_max)
    turns = np.stack(
        [np.eye(4)] + [rotation_about(np.eye(3)[a], math.pi, box.center) for a in range(3)]
    )
    T = sim.T_world_obj(name)
    plain = GraspPlanner(sim, arm).plan(T, box, name)
    pooled = GraspPlanner(sim, arm).plan(T, box, name, symmetries=turns)
    assert _plan_summary(pooled) == _plan_summary(plain)


def test_record_symmetries_are_the_registration_s_and_rgb_only_gives_the_identity(capsule_scene):
    _, _, name, record = capsule_scene
    assert record_symmetries(record) is record.symmetry.turns
    no_depth = dataclasses.replace(record, depths=np.zeros_like(record.depths))
    rgb_only = dataclasses.replace(no_depth, symmetry=infer_symmetry(no_depth))
    np.testing.assert_array_equal(record_symmetries(rgb_only), np.eye(4)[None])


@pytest.mark.parametrize(
    ("symmetries", "match"),
    [
        (np.eye(4), "S>=1, 4, 4"),
        (np.stack([rotation_about([0, 0, 1], 1.0, np.zeros(3))]), "start with the identity"),
        (np.stack([np.eye(4), np.diag([1.0, 1.0, -1.0, 1.0])]), "reflections"),
    ],
)
def test_malformed_symmetries_are_refused(single_scene, symmetries, match):
    sim, arm = single_scene
    box = Box3D([-0.02, -0.02, -0.05], [0.02, 0.02, 0.05])
    with pytest.raises(PlanningError, match=match):
        GraspPlanner(sim, arm).plan(sim.T_world_obj(sim.objects[0]), box, symmetries=symmetries)


def test_fitting_candidates_together_gives_each_one_s_own_fit_exactly(single_scene):
    """`fit_candidates` (chunks of candidates at once) against `fit_to_points` one by one:
    the same grasps bit for bit and the same reasons, over more than one chunk."""
    from collections import Counter

    from tasks.grasp_planner.points import fit_candidates, fit_to_points, surface_points

    sim, _ = single_scene
    name = sim.objects[0]
    asset = sim.asset(name)
    box = Box3D(asset.box_min, asset.box_max)
    config = PlannerConfig()
    candidates, fitted, alone = [], [], []
    rng = np.random.default_rng(5)
    for _ in range(4):
        T = random_pose(rng, upright=False)
        candidates += grasp_candidates(T, box, config, max_width_m=np.inf)[0]
    points = surface_points(asset) @ T[:3, :3].T + T[:3, 3]  # fits the last pose's candidates
    assert len(candidates) > 40
    together = Counter()
    fitted = fit_candidates(candidates, points, config, together)
    alone = Counter()
    expected = []
    for c in candidates:
        r = fit_to_points(c, points, config)
        if isinstance(r, str):
            alone[r] += 1
        else:
            expected.append(r)
    assert together == alone and len(expected) > 0 and sum(alone.values()) > 0
    assert len(fitted) == len(expected)
    for a, b in zip(fitted, expected, strict=True):
        assert np.array_equal(a.T_world_grasp, b.T_world_grasp)
        assert a.width_m == b.width_m and a.opening_m == b.opening_m and a.terms == b.terms
