"""ScriptedPick on Pick-v0: picks from the wrapper's estimated pose as from the truth, plans
again when the target is pushed, and refuses what it cannot drive."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import tasks  # noqa: F401  (registers the envs)
from tasks.evaluation.closed_loop import pose_moved
from tasks.exceptions import ConfigError
from tasks.policies import ScriptedPick
from tasks.wrappers import PoseEstimateObservation


@pytest.fixture(scope="module")
def wrapped():
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=96, height=72)
    env = PoseEstimateObservation(env, "oracle")
    yield env
    env.close()


def pick(env, policy: ScriptedPick, seed: int, push_at: int | None = None) -> dict:
    obs, info = env.reset(seed=seed)
    policy.reset(env.record)
    for step in range(200):
        if step == push_at:  # slide the target 3 cm along the table, as a nudge would
            u = env.unwrapped
            body = u.sim.body_id(u.target)
            adr = u.sim.model.jnt_qposadr[u.sim.model.body_jntadr[body]]
            u.sim.data.qpos[adr] += 0.03
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        if terminated or truncated:
            break
    return info


@pytest.mark.parametrize("pose", ["estimate", "truth"])
def test_the_policy_picks_the_target_from_the_pose_it_reads(wrapped, pose):
    policy = ScriptedPick(wrapped, pose=pose)
    info = pick(wrapped, policy, seed=1)
    assert info["success"], policy.failure
    assert policy.failure is None


def test_the_policy_picks_clear_of_the_obstacles_its_camera_saw(wrapped):
    policy = ScriptedPick(wrapped, pose="estimate", obstacles="depth")
    info = pick(wrapped, policy, seed=1, push_at=10)
    assert info["success"], policy.failure
    assert policy.replans >= 1  # the re-plan after the push saw the scene again
    with pytest.raises(ConfigError, match="obstacles"):
        ScriptedPick(wrapped, obstacles="guess")


def test_a_push_before_the_descent_is_planned_again_and_picked(wrapped):
    policy = ScriptedPick(wrapped, pose="estimate")
    info = pick(wrapped, policy, seed=1, push_at=10)
    assert policy.replans >= 1
    assert info["success"]


def test_a_spin_about_a_symmetry_axis_is_no_move_but_a_push_is():
    # points of a cylinder about z: turning it about z changes nothing a grasp sees
    angle = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = np.stack([0.04 * np.cos(angle), 0.04 * np.sin(angle), np.zeros_like(angle)], 1)
    points = np.concatenate([ring + [0, 0, z] for z in (0.0, 0.03, 0.06)])
    spin = np.eye(4)
    c, s = np.cos(0.5), np.sin(0.5)
    spin[:2, :2] = [[c, -s], [s, c]]
    assert not pose_moved(np.eye(4), spin, points)
    assert pose_moved(np.eye(4), spin)  # without the points, a 29 degree turn is a move
    tilt = np.eye(4)
    tilt[1:3, 1:3] = [[c, -s], [s, c]]
    assert pose_moved(np.eye(4), tilt, points)
    push = np.eye(4)
    push[0, 3] = 0.01
    assert pose_moved(np.eye(4), push, points)


def test_the_policy_refuses_what_it_cannot_drive(wrapped):
    with pytest.raises(ConfigError, match="'estimate' or 'truth'"):
        ScriptedPick(wrapped, pose="guess")
    grasp_env = gym.make("tasks:boxgrasp/GraspPose-v0", width=64, height=64)
    try:
        with pytest.raises(ConfigError, match="drives Pick-v0"):
            ScriptedPick(grasp_env)
    finally:
        grasp_env.close()
    fresh = ScriptedPick(wrapped)
    obs, info = wrapped.reset(seed=0)
    with pytest.raises(ConfigError, match="reset"):
        fresh(obs, info)
