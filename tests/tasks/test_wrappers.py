"""PoseEstimateObservation: the target's estimated pose joins the observation every k steps."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import tasks  # noqa: F401  (registers the envs)
from tasks.exceptions import ConfigError
from tasks.wrappers import POSE_KEY, PoseEstimateObservation


@pytest.fixture(scope="module")
def wrapped():
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=96, height=96, max_steps=6)
    env = PoseEstimateObservation(env, estimator="oracle", every=2)
    yield env
    env.close()


def test_oracle_estimate_in_the_observation_is_the_true_pose(wrapped):
    obs, info = wrapped.reset(seed=0)
    assert obs in wrapped.observation_space
    pose = obs[POSE_KEY]
    T = info["T_world_target"]
    np.testing.assert_allclose(pose[:3], T[:3, 3], atol=1e-5)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, pose[3:7].astype(np.float64))
    np.testing.assert_allclose(R.reshape(3, 3), T[:3, :3], atol=1e-5)
    assert pose[7] == 1.0
    assert info["pose_estimate"]["ok"] and info["pose_estimate"]["trans_err_cm"] < 1e-3
    np.testing.assert_allclose(wrapped.estimated_T_world_obj(), T, atol=1e-9)


def test_estimate_is_refreshed_every_k_steps_and_held_in_between(wrapped):
    wrapped.reset(seed=1)
    refreshed = []
    for _ in range(4):
        obs, _, _, _, info = wrapped.step(np.zeros(7, np.float32))
        assert obs in wrapped.observation_space
        refreshed.append("pose_estimate" in info)
    assert refreshed == [False, True, False, True]


def test_registration_record_is_kept_for_the_target(wrapped):
    wrapped.reset(seed=2)
    record = wrapped.record
    assert record is not None and record.box.extents.min() > 0
    assert len(record.crops) == 5


def test_wrapper_refuses_a_non_boxgrasp_env():
    with pytest.raises(ConfigError, match="boxgrasp"):
        PoseEstimateObservation(gym.make("CartPole-v1"))
