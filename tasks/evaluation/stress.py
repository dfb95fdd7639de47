"""Stress sweeps: one factor at a time, each value an eval run, and a combined report.

`run_stress(name, base, out)` runs `base` once per value of the sweep's factor into
`out/<label>/` (each run resumable on its own, so the sweep is too), then writes the combined
report (`tasks.evaluation.report_stress`: `out/report.md`, `out/stress.json`, `out/plots/`)
beside each value's own. Same seed for every value: each value sees the same scenes wherever
the factor does not change the scene itself.

The sweeps of what happens during the grasp (`perturb`, `slide`) run every value once per
loop mode (`LOOP_MODES`: open loop, closed loop from the wrist camera, from the scene
camera) into `out/<label>/<mode>/`, on the same episodes, so that their report can pair
closed loop with open loop on the same queries.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["Sweep", "SWEEPS", "LOOP_MODES", "run_stress", "sweep_named"]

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


# The fields only the truth detector takes (its box jitter and mask noise).
_TRUTH_NOISE = ("detection_noise", "mask_noise")


def sweep_named(name: str) -> Sweep:
    """The sweep called `name` (a ConfigError listing the valid names otherwise)."""
    if name not in SWEEPS:
        raise ConfigError(f"unknown stress sweep {name!r}; valid: {', '.join(SWEEPS)}")
    return SWEEPS[name]


def run_stress(
    name: str,
    base: EvalConfig,
    out: str | os.PathLike,
    *,
    values: Sequence | None = None,
    progress: bool = True,
) -> Path:
    """Run sweep `name` over `base` into `out` (see the module docstring); returns report.md.
    values: a subset of the sweep's values to run (default: all of them)."""
    from tasks.evaluation.report_stress import write_stress_report
    from tasks.evaluation.runner import run_eval

    sweep = sweep_named(name)
    runs = _runs(sweep, base, Path(out), sweep.values if values is None else values)
    for _, _, config in runs:  # every value checked before the first one runs
        config.check()
    for value, mode, config in runs:
        if progress:
            where = "" if mode is None else f" ({mode})"
            print(f"stress {name}: {sweep.field} = {sweep.label(value)}{where}", flush=True)
        run_eval(config, progress=progress)
    return write_stress_report(name, out)


def _runs(
    sweep: Sweep, base: EvalConfig, out: Path, values: Sequence
) -> list[tuple[object, str | None, EvalConfig]]:
    """(value, mode label or None, config) of each run of the sweep, in order."""
    unknown = [v for v in values if v not in sweep.values]
    if unknown:
        raise ConfigError(
            f"{sweep.name} sweeps {sweep.field} over {', '.join(map(str, sweep.values))}; "
            f"{', '.join(map(str, unknown))} is not one of them"
        )
    if sweep.field in _TRUTH_NOISE and base.detector != "truth":
        raise ConfigError(
            f"the {sweep.name} sweep varies the truth detector's stand-in noise; run it with "
            f"--detector truth (got --detector {base.detector})"
        )
    runs = []
    for value in values:
        folder = out / sweep.label(value)
        changed = base.with_(**{sweep.field: value})
        if not sweep.modes:
            runs.append((value, None, changed.with_(out=str(folder))))
        for mode, overrides in sweep.modes:
            runs.append((value, mode, changed.with_(**overrides, out=str(folder / mode))))
    return runs
