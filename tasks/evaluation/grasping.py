"""The one place evaluation meets grasping: `attempt_grasp` plans and executes a grasp of one
object from an estimated pose, and `grasp_unavailable` says why it cannot (when the grasping
code is missing). The grasping modules are imported here, lazily, so `--no-grasp` runs never
import them.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from perception.record import ObjectRecord
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.exceptions import ConfigError

__all__ = ["GraspOutcome", "attempt_grasp", "grasp_unavailable", "require_grasping"]

# Modules the grasp path needs (the grasp planner and executor of the grasping issue).
_GRASP_MODULES = ("tasks.grasp_planner", "tasks.grasp_execution")


@dataclass(frozen=True, eq=False)
class GraspOutcome:
    """One grasp attempt.

    success: lifted at least 10 cm and still held between both fingers after 1 s (DESIGN.md).
    failure: why it failed (None on success); timings_s: "plan", "execute" seconds;
    info: JSON-able details (lift height, touched others, re-estimates); frames: RGB frames of
    the attempt when asked for.
    """

    success: bool
    failure: str | None
    timings_s: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    frames: tuple[np.ndarray, ...] = ()


def grasp_unavailable() -> str | None:
    """Why grasping cannot run here (a module missing), or None when it can."""
    for name in _GRASP_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            return f"{name} does not exist yet"
    return None


def require_grasping() -> None:
    """Raise ConfigError (suggesting --no-grasp) when grasping cannot run."""
    reason = grasp_unavailable()
    if reason is not None:
        raise ConfigError(
            f"grasping is not available ({reason}); run with --no-grasp to evaluate poses only"
        )


def attempt_grasp(
    sim: Simulation,
    target: str,
    T_world_obj_est: np.ndarray,
    record: ObjectRecord,
    rng: np.random.Generator,
    *,
    reestimate: Callable[[], np.ndarray | None] | None = None,
    perturb_m: float = 0.0,
    renderer: SceneRenderer | None = None,
    record_frames: bool = False,
) -> GraspOutcome:
    """Plan a grasp of `target` from T_world_obj_est [4, 4] and the registered box of
    `record`, and execute it on `sim` from its current state.

    reestimate: closed loop; called during the approach, returns a new T_world_obj estimate
    (or None when it has none). perturb_m: the object is pushed by up to this many metres
    (direction and size from `rng`) during the approach. renderer: renders `frames` when
    record_frames.
    """
    require_grasping()
    raise ConfigError("grasp execution is not wired in yet; run with --no-grasp")
