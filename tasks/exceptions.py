"""Exceptions raised by `tasks`: one root, specific subclasses."""

from __future__ import annotations


class TaskError(Exception):
    """Root of every error raised by tasks (envs, planning, evaluation)."""


class ConfigError(TaskError, ValueError):
    """An experiment or env configuration is invalid."""


class PlanningError(TaskError):
    """No feasible grasp could be planned."""
