"""Stress sweeps: one factor at a time, each value an eval run, and a combined report.

`run_stress(name, base, out)` runs `base` once per value of the sweep's factor into
`out/<label>/` (each run resumable on its own, so the sweep is too), then writes the combined
report (`tasks.evaluation.report_stress`: `out/report.md`, `out/stress.json`, `out/plots/`)
beside each value's own. Same seed for every value: each value sees the same scenes wherever
the factor does not change the scene itself.

The sweeps of what happens during the grasp (`perturb`, `slide`) run every value once per
loop mode (`LOOP_MODES`: open loop, closed loop from the wrist camera, from the scene
camera) into `out/<label>/<mode>/`, on the same episodes, so that their report can pair
closed loop with open loop on the same queries. The sweeps themselves (`Sweep`, `SWEEPS`,
`LOOP_MODES`) are `tasks.evaluation.sweeps`', re-exported here.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from tasks.evaluation.config import EvalConfig
from tasks.evaluation.report_stress import write_stress_report
from tasks.evaluation.sweeps import LOOP_MODES, SWEEPS, Sweep, sweep_named
from tasks.exceptions import ConfigError

__all__ = ["Sweep", "SWEEPS", "LOOP_MODES", "run_stress", "sweep_named"]

# The fields only the truth detector takes (its box jitter and mask noise).
_TRUTH_NOISE = ("detection_noise", "mask_noise")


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
