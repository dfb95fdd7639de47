"""The boxgrasp Gymnasium environments and their registration.

`register_envs()` (run when `tasks` is imported) registers `boxgrasp/GraspPose-v0` and
`boxgrasp/Pick-v0` with string entry points, so registering imports nothing heavy; then
`gymnasium.make("tasks:boxgrasp/GraspPose-v0")` works from a fresh interpreter too (Gymnasium
imports the module named before the colon, here `tasks`, and looks the id up).
"""

from __future__ import annotations

import gymnasium

__all__ = ["ENV_IDS", "register_envs", "GraspPoseEnv", "PickEnv"]

ENV_IDS = {
    "boxgrasp/GraspPose-v0": "tasks.envs.grasp_pose:GraspPoseEnv",
    "boxgrasp/Pick-v0": "tasks.envs.pick:PickEnv",
}


def register_envs() -> None:
    """Register every boxgrasp env with Gymnasium (idempotent)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


def __getattr__(name: str):
    # The env classes import MuJoCo and the whole stack: only on first use.
    if name == "GraspPoseEnv":
        from tasks.envs.grasp_pose import GraspPoseEnv

        return GraspPoseEnv
    if name == "PickEnv":
        from tasks.envs.pick import PickEnv

        return PickEnv
    raise AttributeError(f"module 'tasks.envs' has no attribute {name!r}")
