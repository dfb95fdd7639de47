"""The stress sweeps: each one factor of `EvalConfig`, the values it takes, how a value is
labelled and what the values mean (`SWEEPS`, by name), and for the factors that act during
the grasp the loop modes each value runs in (`LOOP_MODES`).

`tasks.evaluation.stress` runs a sweep, `tasks.evaluation.report_stress` reports it; both
read the sweep from here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tasks.exceptions import ConfigError

__all__ = ["Sweep", "SWEEPS", "LOOP_MODES", "sweep_named"]

#: The loop modes a grasp-time sweep runs each value in: (label, EvalConfig overrides).
LOOP_MODES: tuple[tuple[str, dict], ...] = (
    ("open", {"closed_loop": False}),
    ("closed-wrist", {"closed_loop": True, "closed_loop_camera": "wrist"}),
    ("closed-scene", {"closed_loop": True, "closed_loop_camera": "scene"}),
)


@dataclass(frozen=True)
class Sweep:
    """A named sweep: the EvalConfig field it varies, its values, how a value is labelled,
    what the values mean, and the modes each value runs in (none: one run per value)."""

    name: str
    field: str
    values: tuple
    describe: str
    label: Callable[[object], str] = str
    modes: tuple[tuple[str, dict], ...] = ()


def _range_label(v: tuple[float, float]) -> str:
    return f"{v[0]:g}-{v[1]:g}"


def _cm_label(v: float) -> str:
    return f"{100 * v:g}cm"


def _speed_label(v: float) -> str:
    return f"{100 * v:g}cm_s"


SWEEPS: dict[str, Sweep] = {
    s.name: s
    for s in (
        Sweep(
            "visibility",
            "visible",
            ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 0.9), (0.9, 1.0)),
            "visible fraction of the target, from heavy occlusion to none",
            _range_label,
        ),
        Sweep("refs", "n_refs", (1, 2, 3, 5, 8, 16), "reference views per object"),
        Sweep(
            "detection-noise",
            "detection_noise",
            (0.0, 0.05, 0.1, 0.2),
            "std of each detection box edge, fraction of the box size",
        ),
        Sweep(
            "depth-noise",
            "depth_noise",
            (0.0, 0.5, 1.0, 2.0, 4.0),
            "depth sensor noise, times a RealSense D435 at 640x480 (0: exact depth)",
        ),
        Sweep(
            "mask-noise",
            "mask_noise",
            (0.0, 1.0, 2.0, 4.0, 8.0),
            "mean error of the detection mask's boundary, pixels",
        ),
        Sweep(
            "lighting",
            "lighting",
            ("dim", "default", "bright", "grazing"),
            "scene lighting (tasks.evaluation.config.LIGHTING)",
        ),
        Sweep(
            "texture",
            "textured",
            (True, False),
            "textured against textureless objects",
            lambda v: "textured" if v else "textureless",
        ),
        Sweep(
            "perturb",
            "perturb",
            (0.0, 0.01, 0.02, 0.03, 0.05),
            "push of the target when the hand reaches the pre-grasp pose (metres)",
            _cm_label,
            LOOP_MODES,
        ),
        Sweep(
            "slide",
            "slide_speed",
            (0.0, 0.01, 0.02, 0.04),
            "speed at which the target slides along the table from the pre-grasp pose on (m/s)",
            _speed_label,
            LOOP_MODES,
        ),
        Sweep(
            "box-noise",
            "box_noise",
            (0.0, 0.05, 0.1, 0.2),
            "std of each registered box bound, fraction of the box extent",
        ),
    )
}


def sweep_named(name: str) -> Sweep:
    """The sweep called `name` (a ConfigError listing the valid names otherwise)."""
    if name not in SWEEPS:
        raise ConfigError(f"unknown stress sweep {name!r}; valid: {', '.join(SWEEPS)}")
    return SWEEPS[name]
