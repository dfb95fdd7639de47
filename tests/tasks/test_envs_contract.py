"""Contract suite run on every registered boxgrasp env (small images, one object)."""

from __future__ import annotations

import hashlib
import multiprocessing
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env, data_equivalence

import tasks
from tasks.envs.scene_env import ResetNeeded, check_action
from tasks.exceptions import InvalidActionError, TaskError

# Small and fast: 64x64 images, one object, Pick episodes of 4 steps.
SMALL = {
    "boxgrasp/GraspPose-v0": {"width": 64, "height": 64},
    "boxgrasp/Pick-v0": {"width": 64, "height": 64, "max_steps": 4},
}
ENV_IDS = tuple(tasks.ENV_IDS)


def make(env_id: str, **overrides) -> gym.Env:
    return gym.make(f"tasks:{env_id}", **{**SMALL[env_id], **overrides})


def fixed_actions(env: gym.Env, n: int, seed: int = 3) -> list[np.ndarray]:
    space = env.action_space
    space.seed(seed)
    return [space.sample() for _ in range(n)]


def rollout(env_id: str, seed: int) -> tuple[str, list[float], list[bool]]:
    """Digest of every observation of one seeded episode under fixed actions, its rewards and
    success flags. Module level so a spawned process can run it."""
    env = make(env_id)
    try:
        obs, _ = env.reset(seed=seed)
        digest = hashlib.sha256()
        rewards, successes = [], []

        def add(o: dict) -> None:
            for key in sorted(o):
                digest.update(key.encode())
                digest.update(np.ascontiguousarray(o[key]).tobytes())

        add(obs)
        for action in fixed_actions(env, 4):
            obs, reward, terminated, truncated, info = env.step(action)
            add(obs)
            rewards.append(float(reward))
            successes.append(bool(info["success"]))
            if terminated or truncated:
                break
        return digest.hexdigest(), rewards, successes
    finally:
        env.close()


def test_every_env_is_registered_on_import_of_tasks():
    assert set(ENV_IDS) == {"boxgrasp/GraspPose-v0", "boxgrasp/Pick-v0"}
    for env_id in ENV_IDS:
        assert env_id in gym.registry


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_check_env_passes_without_warnings(env_id):
    env = make(env_id)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
    finally:
        env.close()
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_stable_baselines3_check_env_passes(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    # SB3 steps 10 episodes of GraspPose-v0 after its seeded reset: let them share the scene.
    env = make(env_id, episodes_per_scene=20)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            sb3_check_env(env.unwrapped, warn=True)
    finally:
        env.close()
    messages = [str(w.message) for w in caught]
    if env_id == "boxgrasp/GraspPose-v0":
        # Documented choices SB3 flags: the action has real bounds (metres), and depth is an
        # [H, W] image (as the issue specifies), which SB3's default policies do not expect.
        expected = ("symmetric and normalized Box action space", "observation depth")
        messages = [m for m in messages if not any(e in m for e in expected)]
    assert messages == []


@pytest.fixture(scope="module")
def first_rollouts() -> dict:
    """rollout(env_id, 5) of each env, made once in this process."""
    return {}


def cached_rollout(cache: dict, env_id: str) -> tuple:
    if env_id not in cache:
        cache[env_id] = rollout(env_id, 5)
    return cache[env_id]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_gives_the_same_episode_in_two_runs(env_id, first_rollouts):
    assert rollout(env_id, 5) == cached_rollout(first_rollouts, env_id)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_gives_the_same_episode_in_another_process(env_id, first_rollouts):
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        other = pool.apply(rollout, (env_id, 5))
    assert other == cached_rollout(first_rollouts, env_id)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_different_seeds_give_different_scenes(env_id):
    env = make(env_id)
    try:
        obs_a, _ = env.reset(seed=1)
        obs_b, _ = env.reset(seed=2)
    finally:
        env.close()
    assert not np.array_equal(obs_a["rgb"], obs_b["rgb"])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_nan_action_raises_invalid_action_error_and_leaves_the_sim_untouched(env_id):
    env = make(env_id)
    try:
        env.reset(seed=0)
        sim = env.unwrapped.sim
        qpos, time0 = sim.data.qpos.copy(), sim.time
        bad = env.action_space.sample()
        bad[1] = np.nan
        with pytest.raises(InvalidActionError, match="NaN"):
            env.step(bad)
        assert sim.time == time0
        np.testing.assert_array_equal(sim.data.qpos, qpos)
        obs, *_ = env.step(fixed_actions(env, 1)[0])  # still usable
        assert obs in env.observation_space
    finally:
        env.close()


@pytest.mark.parametrize(
    "action, message",
    [
        (np.zeros(6), r"shape \(7,\), got \(6,\)"),
        (0.5, r"shape \(7,\), got \(\)"),
        ([0.0] * 6 + [np.inf], r"NaN or inf at indices \[6\]"),
        (["a"] * 7, "must be 7 numbers"),
        (None, r"shape \(7,\), got \(\)"),
    ],
)
def test_check_action_raises_invalid_action_error_saying_what_is_wrong(action, message):
    space = spaces.Box(-1.0, 1.0, (7,), np.float32)
    with pytest.raises(InvalidActionError, match=message) as err:
        check_action(action, space)
    assert isinstance(err.value, TaskError) and isinstance(err.value, ValueError)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_out_of_bounds_action_is_clipped_as_documented(env_id):
    results = []
    for beyond in (100.0, 0.0):
        env = make(env_id)
        try:
            env.reset(seed=4)
            space = env.action_space
            # Alternate corners of the box, then pushed 100 further out (or not).
            even = np.arange(space.shape[0]) % 2 == 0
            action = np.where(even, space.high + beyond, space.low - beyond)
            obs, reward, _, _, info = env.step(action.astype(np.float32))
            results.append((obs, reward, info["action_clipped"]))
        finally:
            env.close()
    (obs_far, rew_far, clipped_far), (obs_edge, rew_edge, clipped_edge) = results
    assert clipped_far and not clipped_edge
    assert rew_far == rew_edge
    assert data_equivalence(obs_far, obs_edge, exact=True)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_step_after_the_episode_ended_asks_for_reset(env_id):
    env = make(env_id, **({"max_steps": 1} if env_id == "boxgrasp/Pick-v0" else {}))
    try:
        env.reset(seed=0)
        _, _, terminated, truncated, _ = env.step(fixed_actions(env, 1)[0])
        assert terminated or truncated
        with pytest.raises(ResetNeeded):
            env.step(fixed_actions(env, 1)[0])
    finally:
        env.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_env_works_in_vector_envs(env_id, mode):
    kwargs = {"context": "spawn"} if mode == "async" else {}
    envs = gym.make_vec(
        f"tasks:{env_id}",
        num_envs=2,
        vectorization_mode=mode,
        vector_kwargs=kwargs,
        **SMALL[env_id],
    )
    try:
        obs, _ = envs.reset(seed=[0, 1])
        assert obs["rgb"].shape == (2, 64, 64, 3)
        assert not np.array_equal(obs["rgb"][0], obs["rgb"][1])
        for _ in range(2):  # the second step of GraspPose auto-resets after termination
            obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
            assert reward.shape == (2,) and obs["proprio"].shape == (2, 15)
            assert obs in envs.observation_space
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_record_video_writes_a_video(env_id, tmp_path):
    env = gym.wrappers.RecordVideo(
        make(env_id, render_mode="rgb_array"),
        video_folder=str(tmp_path / "videos"),
        episode_trigger=lambda episode: True,
        disable_logger=True,
    )
    try:
        env.reset(seed=0)
        for action in fixed_actions(env, 4):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    finally:
        env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 0


def test_reset_options_keep_the_scene_and_choose_the_target():
    env = make("boxgrasp/GraspPose-v0", preset="clutter", n_objects=3)
    try:
        obs, info = env.reset(seed=2)
        names = info["object_names"]
        for target_id in range(1, len(names) + 1):
            obs2, info2 = env.reset(options={"keep_scene": True, "target": target_id})
            assert info2["target_name"] == names[target_id - 1]
            assert obs2["target"] == target_id
            np.testing.assert_array_equal(obs2["rgb"], obs["rgb"])  # same scene, at rest
        with pytest.raises(ValueError, match="target"):
            env.reset(options={"keep_scene": True, "target": 99})
        with pytest.raises(ValueError, match="unknown reset options"):
            env.reset(options={"tragt": 1})
    finally:
        env.close()


def test_bad_constructor_arguments_fail_at_once_with_the_valid_choices():
    with pytest.raises(ValueError, match="single"):
        make("boxgrasp/GraspPose-v0", preset="cluttr")
    with pytest.raises(ValueError, match="cameras"):
        make("boxgrasp/Pick-v0", cameras=("top",))
    with pytest.raises(ValueError, match="object_set"):
        make("boxgrasp/Pick-v0", object_set="/no/such/folder")
    with pytest.raises(ValueError, match="obs_mode"):
        make("boxgrasp/Pick-v0", obs_mode="pixels")
    with pytest.raises(ValueError, match="16..4096"):
        make("boxgrasp/GraspPose-v0", width=8)
    with pytest.raises(ValueError, match="wrist_size"):
        make("boxgrasp/Pick-v0", wrist_size=(128, 481))  # above the 640x480 offscreen buffer
    with pytest.raises(ValueError, match="wrist_size"):
        make("boxgrasp/Pick-v0", wrist_size=(128.0, 128))


def test_pick_reward_is_the_sum_of_its_named_terms():
    env = make("boxgrasp/Pick-v0", obs_mode="state")
    try:
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"target", "proprio"}
        for action in fixed_actions(env, 3):
            _, reward, _, _, info = env.step(action)
            terms = info["reward_terms"]
            assert set(terms) == {"reach", "grasp", "lift"}
            assert reward == pytest.approx(sum(terms.values()), abs=1e-12)
    finally:
        env.close()
