"""Pick-v0 driven by a scripted closed-loop policy: the delta actions, the 20 Hz servo, the
reward terms and the sparse success flag, on real physics (no images: obs_mode "state")."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import tasks  # noqa: F401  (registers the envs)
from tasks.envs.pick import MAX_DELTA_POS_M, MAX_DELTA_ROT_RAD
from tasks.grasp_planner import OracleGraspPlanner


def toward(T_now: np.ndarray, T_goal: np.ndarray, gripper: float) -> np.ndarray:
    """The action that moves the hand from T_now toward T_goal as fast as the env allows."""
    dp = (T_goal[:3, 3] - T_now[:3, 3]) / MAX_DELTA_POS_M
    dr = Rotation.from_matrix(T_goal[:3, :3] @ T_now[:3, :3].T).as_rotvec() / MAX_DELTA_ROT_RAD
    scale = max(1.0, float(np.max(np.abs(dp))))
    rscale = max(1.0, float(np.max(np.abs(dr))))
    return np.concatenate([dp / scale, dr / rscale, [gripper]]).astype(np.float32)


def scripted_pick(seed: int) -> tuple[bool, list[dict], int]:
    """Pre-grasp above the oracle grasp, descend, close, lift and hold; returns success, the
    per-step reward terms and the number of steps."""
    env = gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", max_steps=200)
    try:
        env.reset(seed=seed)
        u = env.unwrapped
        grasp = OracleGraspPlanner(u.sim, u.arm).plan_object(u.target)[0]
        T_grasp = grasp.T_world_grasp
        T_pre = T_grasp.copy()
        T_pre[:3, 3] -= 0.08 * T_grasp[:3, 2]  # back along the approach axis
        T_lift = T_grasp.copy()
        T_lift[2, 3] += 0.2
        open_cmd = 2.0 * min(grasp.opening_m + 0.01, 0.08) / 0.08 - 1.0
        terms, steps, success = [], 0, False
        phases = [(T_pre, open_cmd, 60), (T_grasp, open_cmd, 40), (T_grasp, -1.0, 15)]
        phases.append((T_lift, -1.0, 80))
        for T_goal, gripper, n in phases:
            for _ in range(n):
                action = toward(u.arm.grasp_pose(), T_goal, gripper)
                _, reward, terminated, truncated, info = env.step(action)
                steps += 1
                terms.append({**info["reward_terms"], "reward": reward})
                success = success or info["success"]
                if terminated or truncated:
                    return success, terms, steps
        return success, terms, steps
    finally:
        env.close()


@pytest.mark.parametrize("seed", [0, 1])
def test_scripted_policy_picks_the_target_and_the_reward_terms_add_up(seed: int) -> None:
    success, terms, steps = scripted_pick(seed)
    assert success, f"scripted pick failed on seed {seed} after {steps} steps"
    assert steps < 195, "success must end the episode before the step limit"
    for t in terms:
        assert t["reward"] == pytest.approx(t["reach"] + t["grasp"] + t["lift"])
    # the dense terms rise along the way: reach first, then grasp, then the full lift bonus
    assert terms[0]["reach"] < terms[-1]["reach"]
    assert terms[-1]["grasp"] == 1.0 and terms[-1]["lift"] == pytest.approx(2.0)
