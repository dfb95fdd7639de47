"""A compiled scene at run time: stepping, rendering, cameras, ground truth, arm control."""

from sim.exceptions import (
    ControlError,
    InvalidName,
    InvalidValueError,
    RenderBackendError,
    SimError,
)

__all__ = ["SimError", "RenderBackendError", "InvalidName", "InvalidValueError", "ControlError"]
