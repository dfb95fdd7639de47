"""Exceptions raised by `perception`: one root, specific subclasses."""

from __future__ import annotations


class PerceptionError(Exception):
    """Root of every error raised by perception."""


class InvalidInputError(PerceptionError, ValueError):
    """An array has the wrong shape, dtype, or holds NaN/inf."""


class DepthRequiredError(InvalidInputError):
    """A component that needs depth got a frame without it (an RGB-only camera, or a depth
    map without a single reading): an RGB-D detector."""


class RecordError(PerceptionError):
    """An ObjectRecord file is missing, corrupt, or of another format version."""


class CheckpointError(PerceptionError):
    """A network checkpoint is missing, damaged, or does not match its config."""


class UnknownEstimatorError(PerceptionError, KeyError):
    """An estimator name is not registered."""

    def __init__(self, name: str, valid: list[str] | tuple[str, ...], hint: str = "") -> None:
        self.name, self.valid = name, tuple(valid)
        more = f"; {hint}" if hint else ""
        super().__init__(
            f"unknown estimator {name!r}; valid: {', '.join(sorted(self.valid))}{more}"
        )

    def __str__(self) -> str:
        return str(self.args[0])


class PluginError(PerceptionError):
    """A plug-in ("pkg.module:Class", an entry point) cannot be imported, is not of the
    expected base class, or its constructor refused its settings."""


class RemoteEstimatorError(PerceptionError):
    """A served estimator (`ws://HOST:PORT`) is unreachable, too slow, closed the connection,
    answered something that is not the protocol, or speaks another protocol version."""


class EstimatorCheckError(PerceptionError):
    """`perception.check.check_estimator` found an estimator breaking its contract (the
    message lists each problem)."""
