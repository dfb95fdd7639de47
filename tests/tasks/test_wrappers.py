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


def test_perception_view_is_the_targets_query_with_depth(wrapped):
    from perception.types import Query

    wrapped.reset(seed=0)
    env = wrapped.unwrapped
    view = env.perception_view()
    assert isinstance(view.query, Query) and view.query.image_size == (96, 96)
    mask = view.query.detection.mask
    assert mask.any() and (view.query.depth[mask] > 0).all()
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    a, b = (env.perception_view(r, box_jitter=0.1).query for r in (rng_a, rng_b))
    np.testing.assert_array_equal(a.detection.box_xyxy, b.detection.box_xyxy)
    assert not np.array_equal(a.detection.box_xyxy, view.query.detection.box_xyxy)


def test_a_depth_estimator_gets_the_depth_through_the_wrapper():
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=96, height=96, max_steps=6)
    env = PoseEstimateObservation(env, estimator="oracle+rgbd")
    try:
        obs, info = env.reset(seed=0)
        assert info["pose_estimate"]["ok"], info["pose_estimate"]["failure"]
        assert "fine" in env.last_estimate.timings_ms  # the search ran on the query's depth
        assert info["pose_estimate"]["trans_err_cm"] < 0.5
    finally:
        env.close()


def test_perception_view_degrades_depth_and_mask_when_asked(wrapped):
    wrapped.reset(seed=0)
    env = wrapped.unwrapped
    exact = env.perception_view().query
    noisy = env.perception_view(np.random.default_rng(5), depth_noise=2.0, mask_noise=2.0).query
    assert not np.array_equal(noisy.depth, exact.depth)
    assert (noisy.depth[exact.depth == 0] == 0).all()  # no reading stays no reading
    assert not np.array_equal(noisy.detection.mask, exact.detection.mask)
    np.testing.assert_array_equal(noisy.detection.box_xyxy, exact.detection.box_xyxy)
    same = env.perception_view(np.random.default_rng(5), depth_noise=2.0, mask_noise=2.0).query
    np.testing.assert_array_equal(same.depth, noisy.depth)


def test_the_wrapper_passes_sensor_noise_and_refuses_bad_values():
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=96, height=96, max_steps=6)
    for bad in ({"depth_noise": -1.0}, {"mask_noise": float("nan")}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            PoseEstimateObservation(env, **bad)
    wrapped = PoseEstimateObservation(env, estimator="oracle+rgbd", depth_noise=1.0, mask_noise=1.0)
    try:
        obs, info = wrapped.reset(seed=0)
        assert obs in wrapped.observation_space
        assert info["pose_estimate"]["ok"], info["pose_estimate"]["failure"]
    finally:
        wrapped.close()


def test_rgbd_tracks_the_target_every_step_close_to_the_truth():
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=320, height=240, max_steps=8)
    env = PoseEstimateObservation(env, estimator="rgbd")
    try:
        _, info = env.reset(seed=3)
        first = info["pose_estimate"]
        assert first["ok"] and "coarse" in env.last_estimate.timings_ms  # searched
        for _ in range(3):
            _, _, _, _, info = env.step(np.zeros(7, np.float32))
            facts = info["pose_estimate"]
            assert facts["ok"] and "coarse" not in env.last_estimate.timings_ms  # tracked
            assert facts["trans_err_cm"] < 1.0
        # Without tracking every step searches again.
        untracked = PoseEstimateObservation(env.env, estimator="rgbd", track=False)
        untracked.reset(seed=3)
        untracked.step(np.zeros(7, np.float32))
        assert "coarse" in untracked.last_estimate.timings_ms
    finally:
        env.close()


def test_the_wrapper_records_its_detector_s_facts_and_refuses_noise_for_another(wrapped):
    obs, info = wrapped.reset(seed=0)
    facts = info["pose_estimate"]["detection"]
    assert facts["detector"] == "truth" and facts["found"] and facts["score"] == 1.0
    assert facts["iou"] == 1.0 and facts["overlaps"] == wrapped.unwrapped.target
    assert "rgbd" not in wrapped.record.features  # the oracle and truth need no model
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=96, height=96, max_steps=6)
    try:
        with pytest.raises(ConfigError, match="unknown detector 'nope'"):
            PoseEstimateObservation(env, detector="nope")
        with pytest.raises(ConfigError, match="truth detector alone"):
            PoseEstimateObservation(
                env, detector="perception.sim_query:TruthDetector", box_jitter=0.1
            )
    finally:
        env.close()


def test_the_wrapper_s_detector_finding_nothing_is_a_failed_estimate():
    from perception.detectors import Detector

    class Blind(Detector):
        name = "blind"

        def detect(self, frame, record, *, prior=None):
            return []

    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", width=96, height=96, max_steps=6)
    wrapped = PoseEstimateObservation(env, detector=Blind())
    try:
        obs, info = wrapped.reset(seed=0)
        assert not info["pose_estimate"]["ok"]
        assert info["pose_estimate"]["failure"] == "target not detected"
        assert info["pose_estimate"]["detection"]["found"] is False
        assert info["pose_estimate"]["detection"]["target_px"] > 0  # it was in view
        assert obs[POSE_KEY][7] == 0.0
        # A detector that does not read the truth gets the fused model to search with.
        assert "rgbd" in wrapped.record.features
    finally:
        wrapped.close()
