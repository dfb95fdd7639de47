"""Exceptions raised by `tasks`: one root, specific subclasses."""

from __future__ import annotations


class TaskError(Exception):
    """Root of every error raised by tasks (envs, planning, evaluation)."""


class ConfigError(TaskError, ValueError):
    """An experiment or env configuration is invalid."""


class InvalidActionError(TaskError, ValueError):
    """An env action has the wrong shape or is not finite (the env was not stepped)."""


class PlanningError(TaskError):
    """No feasible grasp could be planned."""


class RunFolderInUseError(TaskError):
    """Another live run holds the lock of the run folder (`tasks.evaluation.run_folder`)."""


class OutputWriteError(TaskError):
    """The run's output could not be written (a full disk, a read-only filesystem); what was
    written before is intact."""
