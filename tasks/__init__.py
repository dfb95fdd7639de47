"""Gymnasium envs, grasp planning and execution, evaluation and reports, the CLI."""

from tasks.exceptions import ConfigError, PlanningError, TaskError

__all__ = ["TaskError", "ConfigError", "PlanningError"]
