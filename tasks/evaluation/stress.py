"""Stress sweeps: one factor at a time, each value an eval run, and a combined report.

`run_stress(name, base, out)` runs `base` once per value of the sweep's factor into
`out/<label>/` (each run resumable on its own, so the sweep is too) and writes
`out/report.md`, `out/stress.json` and `out/plots/`. Same seed for every value: each value
sees the same scenes wherever the factor does not change the scene itself.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["Sweep", "SWEEPS", "sweep_names", "run_stress", "write_stress_report"]


@dataclass(frozen=True)
class Sweep:
    """A named sweep: the EvalConfig field it varies, its values, how a value is labelled,
    and what the values mean."""

    name: str
    field: str
    values: tuple
    describe: str
    label: Callable[[object], str] = str


def _range_label(v: tuple[float, float]) -> str:
    return f"{v[0]:g}-{v[1]:g}"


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
            "box-noise",
            "box_noise",
            (0.0, 0.05, 0.1, 0.2),
            "std of each registered box bound, fraction of the box extent",
        ),
    )
}


def sweep_names() -> tuple[str, ...]:
    """Names of the stress sweeps."""
    return tuple(SWEEPS)


def _sweep(name: str) -> Sweep:
    if name not in SWEEPS:
        raise ConfigError(f"unknown stress sweep {name!r}; valid: {', '.join(SWEEPS)}")
    return SWEEPS[name]


def run_stress(
    name: str, base: EvalConfig, out: str | os.PathLike, *, progress: bool = True
) -> Path:
    """Run sweep `name` over `base` into `out` (see the module docstring); returns report.md."""
    from tasks.evaluation.runner import run_eval

    sweep = _sweep(name)
    out = Path(out)
    configs = []
    for value in sweep.values:
        label = sweep.label(value)
        configs.append(base.with_(**{sweep.field: value, "out": str(out / label)}))
    for config in configs:  # every value checked before the first one runs
        config.check()
    for config, value in zip(configs, sweep.values, strict=True):
        if progress:
            print(f"stress {name}: {sweep.field} = {sweep.label(value)}", flush=True)
        run_eval(config, progress=progress)
    return write_stress_report(name, out)


def write_stress_report(name: str, out: str | os.PathLike) -> Path:
    """The combined report of a finished (or partly finished) sweep folder `out`."""
    from tasks.evaluation.report import (
        PLOTS_DIR,
        load,
        metrics_table,
        plot_accuracy_vs_refs,
        refs_table,
    )
    from tasks.evaluation.summary import metrics

    sweep = _sweep(name)
    out = Path(out)
    runs = []
    for value in sweep.values:
        label = sweep.label(value)
        if (out / label / "config.json").is_file():
            runs.append((value, load(out / label, label)))
    if not runs:
        raise ConfigError(f"{out} holds no runs of the {name} sweep; run `boxgrasp stress {name}`")
    estimators: list[str] = []
    for _, run in runs:
        estimators += [e for e in run.config.estimators if e not in estimators]
    table: dict = {}
    for _, run in runs:
        table[run.label] = {
            e: metrics([r for r in run.records if r["estimator"] == e]) for e in estimators
        }
    (out / PLOTS_DIR).mkdir(parents=True, exist_ok=True)
    tmp = out / "stress.json.tmp"
    tmp.write_text(json.dumps({"sweep": name, "field": sweep.field, "runs": table}, indent=2))
    os.replace(tmp, out / "stress.json")
    base = runs[0][1].config
    lines = [
        f"# boxgrasp stress: {name}",
        "",
        f"Sweep of `{sweep.field}` ({sweep.describe}) over {', '.join(r.label for _, r in runs)}; "
        f"{base.episodes} episodes each, seed {base.seed}, objects `{base.objects}`, "
        f"{base.clutter} objects per scene, grasp {'on' if base.grasp else 'off'}. "
        "Each value's own report is in its folder.",
        "",
    ]
    for e in estimators:
        lines += [
            f"## {e}",
            "",
            metrics_table([(lbl, m[e]) for lbl, m in table.items()], sweep.field),
        ]
    plot = _plot_sweep(sweep, runs, estimators, table, out / PLOTS_DIR / f"{name}.png")
    lines += [f"![{name}]({PLOTS_DIR}/{plot.name})", ""]
    if sweep.field == "n_refs":
        plot_accuracy_vs_refs([r for _, r in runs], out / PLOTS_DIR / "accuracy_vs_refs.png")
        lines += [
            refs_table([r for _, r in runs]),
            f"![refs]({PLOTS_DIR}/accuracy_vs_refs.png)",
            "",
        ]
    lines += ["## Runs", ""] + [f"- [{r.label}]({r.label}/report.md)" for _, r in runs] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _plot_sweep(sweep: Sweep, runs, estimators, table, path: Path) -> Path:
    from matplotlib.figure import Figure

    from tasks.evaluation.report import COLORS

    grasp = any(r.config.grasp for _, r in runs)
    fig = Figure(figsize=(9.0 if grasp else 6.4, 4.0), dpi=110, layout="constrained")
    keys = ["ADD(S)-0.1d", "Proj2D@5px"] + (["grasp_success"] if grasp else [])
    axes = [fig.add_subplot(1, 2 if grasp else 1, 1)]
    if grasp:
        axes.append(fig.add_subplot(1, 2, 2))
    labels = [r.label for _, r in runs]
    x = np.arange(len(labels))
    for i, e in enumerate(estimators):
        c = COLORS[i % len(COLORS)]
        for key, style in zip(keys[:2], ("-o", "--s"), strict=True):
            y = [
                np.nan if table[lbl][e][key] is None else 100 * table[lbl][e][key] for lbl in labels
            ]
            axes[0].plot(x, y, style, color=c, label=f"{e} {key}")
        if grasp:
            y = [
                np.nan
                if table[lbl][e]["grasp_success"] is None
                else 100 * table[lbl][e]["grasp_success"]
                for lbl in labels
            ]
            axes[1].plot(x, y, "-o", color=c, label=e)
    titles = ("pose accuracy", "grasp success")
    for ax, title in zip(axes, titles, strict=False):
        ax.set_xticks(x, labels)
        ax.set_xlabel(sweep.field)
        ax.set_ylabel(f"{title} (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(title)
    fig.suptitle(f"stress: {sweep.name} ({sweep.describe})", fontsize=10)
    fig.savefig(path)
    return path
