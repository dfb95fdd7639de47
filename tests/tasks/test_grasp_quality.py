"""Grasp success is judged by docs/architecture.md's rule, through GraspPose-v0 (a small sample; the
measured rates are in benchmarks/bench_grasp_quality.py)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import tasks  # noqa: F401  (registers the envs)
from perception.references import register
from perception.symmetry import rotation_about
from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from sim.simulation import Simulation
from tasks.envs.grasp_pose import grasp_action, grasp_from_action
from tasks.evaluation.grasping import attempt_grasp
from tasks.grasp_planner import OracleGraspPlanner


@pytest.fixture(scope="module")
def env():
    env = gym.make("tasks:boxgrasp/GraspPose-v0", width=64, height=64)
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_oracle_grasps_through_the_env_succeed_and_lift_10_cm(env, seed):
    env.reset(seed=seed)
    u = env.unwrapped
    best = OracleGraspPlanner(u.sim, u.arm).plan_object(u.target)[0]
    obs, reward, terminated, truncated, info = env.step(
        grasp_action(best.T_world_grasp, best.opening_m)
    )
    assert reward == 1.0 and info["success"] and terminated and not truncated
    assert info["grasp"]["lift_m"] >= 0.10 and info["grasp"]["held"]
    # The observation shows the lifted object; the truth in info says where it is now.
    assert info["T_world_target"][2, 3] > 0.10


def test_closing_beside_the_object_is_a_failure_with_the_phase(env):
    env.reset(seed=0)
    u = env.unwrapped
    best = OracleGraspPlanner(u.sim, u.arm).plan_object(u.target)[0]
    T = best.T_world_grasp.copy()
    T[:3, 3] += 0.15 * np.cross(T[:3, 2], [0.0, 0.0, 1.0]) + np.array([0.0, 0.0, 0.05])
    _, reward, terminated, _, info = env.step(grasp_action(T, best.opening_m))
    assert reward == 0.0 and not info["success"] and terminated
    assert info["grasp"]["failed_phase"] == "close"  # closed fully on nothing
    assert abs(info["grasp"]["lift_m"]) < 0.01


def test_grasp_action_round_trips_the_pose(env):
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        T[:3, 3] = [rng.uniform(0.3, 0.7), rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.4)]
        a = grasp_action(T, 0.05)
        assert a in env.action_space
        T2, opening = grasp_from_action(a)
        np.testing.assert_allclose(T2, T, atol=1e-5)
        assert opening == pytest.approx(0.05)


@pytest.mark.parametrize("turn_deg", [45.0, 75.0])
def test_the_evaluation_grasps_a_capsule_from_a_pose_right_up_to_its_spin(turn_deg):
    """attempt_grasp (what `boxgrasp eval` runs) plans over the symmetries the registration
    admits: the true pose turned about the capsule's axis grasps as the true pose does."""
    config = SceneConfig(
        n_objects=1, objects=ProceduralObjects(split="test", families=("capsule",))
    )
    sim = Simulation(build_scene(config, np.random.default_rng(1)))
    name = sim.objects[0]
    record = register(sim.asset(name), 5, np.random.default_rng(1), features=())
    turn = rotation_about([1, 0, 0], np.radians(turn_deg), record.box.center)
    outcome = attempt_grasp(
        sim, name, sim.T_world_obj(name) @ turn, record, np.random.default_rng(0)
    )
    assert outcome.success, outcome.failure
