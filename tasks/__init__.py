"""Gymnasium envs, grasp planning and execution, evaluation and reports, the CLI.

Importing `tasks` registers the envs `boxgrasp/GraspPose-v0` and `boxgrasp/Pick-v0` with
Gymnasium (string entry points: nothing heavy is imported), so
`gymnasium.make("tasks:boxgrasp/GraspPose-v0")` works.
"""

from tasks.envs import ENV_IDS, register_envs
from tasks.exceptions import ConfigError, InvalidActionError, PlanningError, TaskError

register_envs()

__all__ = [
    "TaskError",
    "ConfigError",
    "InvalidActionError",
    "PlanningError",
    "ENV_IDS",
    "register_envs",
]
