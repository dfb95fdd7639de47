"""Stress sweeps: one factor at a time, each value an eval run, and a combined report.

`run_stress(name, base, out)` runs `base` once per value of the sweep's factor into
`out/<label>/` (each run resumable on its own, so the sweep is too) and writes
`out/report.md`, `out/stress.json` and `out/plots/`. Same seed for every value: each value
sees the same scenes wherever the factor does not change the scene itself.

The sweeps of what happens during the grasp (`perturb`, `slide`) run every value once per
loop mode (`LOOP_MODES`: open loop, closed loop from the wrist camera, from the scene
camera) into `out/<label>/<mode>/`, on the same episodes; their report gives grasp success
per value and mode with its 95 % bootstrap interval over episodes, closed loop's paired
difference from open loop, and the share of the unpushed success each mode keeps.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["Sweep", "SWEEPS", "LOOP_MODES", "run_stress", "write_stress_report"]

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


def _sweep(name: str) -> Sweep:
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
    from tasks.evaluation.runner import run_eval

    sweep = _sweep(name)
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
    if sweep.modes:
        return _write_mode_report(sweep, out)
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
        f"{base.clutter} objects per scene, detector `{base.detector}`, "
        f"grasp {'on' if base.grasp else 'off'}. "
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


def _grasp_successes(records: Sequence[dict]) -> dict[tuple, bool]:
    """(episode, object) -> whether the grasp from that record succeeded (no estimate, no
    grasp: a failure)."""
    return {(r["episode"], r["object"]): bool(r.get("grasp_success")) for r in records}


def _rate(successes: dict[tuple, bool]) -> dict:
    """Grasp success of `successes` with its 95 % bootstrap interval over episodes."""
    from perception.metrics import interval_or_none

    if not successes:
        return {"grasp_success": None, "ci95": None, "n": 0}
    v = np.array(list(successes.values()), dtype=np.float64)
    ci = interval_or_none(v, np.array([k[0] for k in successes]))
    return {"grasp_success": float(v.mean()), "ci95": None if ci is None else list(ci), "n": len(v)}


def _difference(a: dict[tuple, bool], b: dict[tuple, bool]) -> dict | None:
    """Paired grasp-success difference a - b over the queries both ran, with its interval."""
    from perception.metrics import interval_or_none

    keys = [k for k in a if k in b]
    if not keys:
        return None
    diff = np.array([float(a[k]) - float(b[k]) for k in keys])
    ci = interval_or_none(diff, np.array([k[0] for k in keys]))
    return {
        "difference": float(diff.mean()),
        "ci95": None if ci is None else list(ci),
        "n": len(keys),
    }


def _write_mode_report(sweep: Sweep, out: Path) -> Path:
    """report.md, stress.json and the plot of a sweep run in loop modes (module docstring)."""
    from tasks.evaluation.report import PLOTS_DIR, load, markdown_table

    modes = [m for m, _ in sweep.modes]
    runs: dict[str, dict[str, object]] = {}  # label -> mode -> Run
    values = []
    for value in sweep.values:
        label = sweep.label(value)
        found = {
            m: load(out / label / m, label)
            for m in modes
            if (out / label / m / "config.json").is_file()
        }
        if found:
            runs[label] = found
            values.append(value)
    if not runs:
        raise ConfigError(
            f"{out} holds no runs of the {sweep.name} sweep; run `boxgrasp stress {sweep.name}`"
        )
    estimators: list[str] = []
    for by_mode in runs.values():
        for run in by_mode.values():
            estimators += [e for e in run.config.estimators if e not in estimators]
    table: dict = {}
    for label, by_mode in runs.items():
        table[label] = {}
        for mode, run in by_mode.items():
            table[label][mode] = {
                e: _grasp_successes([r for r in run.records if r["estimator"] == e])
                for e in estimators
            }
    first = next(iter(runs))  # the smallest value: the baseline each mode keeps a share of
    result: dict = {"sweep": sweep.name, "field": sweep.field, "runs": {}, "paired": {}}
    for label in runs:
        result["runs"][label] = {}
        result["paired"][label] = {}
        for mode, by_est in table[label].items():
            result["runs"][label][mode] = {}
            for e, succ in by_est.items():
                rate = _rate(succ)
                base = _rate(table[first].get(mode, {}).get(e, {}))["grasp_success"]
                rate["kept"] = (
                    None
                    if not base or rate["grasp_success"] is None
                    else rate["grasp_success"] / base
                )
                result["runs"][label][mode][e] = rate
            if mode != "open" and "open" in table[label]:
                result["paired"][label][f"{mode} - open"] = {
                    e: _difference(by_est[e], table[label]["open"][e]) for e in estimators
                }
    (out / PLOTS_DIR).mkdir(parents=True, exist_ok=True)
    tmp = out / "stress.json.tmp"
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out / "stress.json")
    base_config = next(iter(runs[first].values())).config
    counts = sorted({run.config.episodes for by_mode in runs.values() for run in by_mode.values()})
    episodes = (
        f"{counts[0]} episodes each"
        if len(counts) == 1
        else f"{' or '.join(map(str, counts))} episodes a run (a shorter run's are the first "
        "of a longer one's: same seed)"
    )
    lines = [
        f"# boxgrasp stress: {sweep.name}",
        "",
        f"Sweep of `{sweep.field}` ({sweep.describe}) over {', '.join(runs)}, each in "
        f"{', '.join(modes)} loop on the same episodes; {episodes}, "
        f"seed {base_config.seed}, objects `{base_config.objects}`, {base_config.clutter} "
        f"objects per scene, detector `{base_config.detector}`. Grasp success with its 95 % "
        "bootstrap interval over episodes; "
        f"kept: the share of the {first} success of the same mode; closed - open: the paired "
        "difference on the same queries. Each run's own report is in its folder.",
        "",
    ]
    for e in estimators:
        rows = []
        for label in runs:
            for mode in modes:
                rate = result["runs"][label].get(mode, {}).get(e)
                if rate is None:
                    continue
                diff = result["paired"][label].get(f"{mode} - open", {}).get(e)
                rows.append(
                    [label, mode, _pct_ci(rate["grasp_success"], rate["ci95"]),
                     "-" if rate["kept"] is None else f"{100 * rate['kept']:.0f} %",
                     "-" if diff is None else _points_ci(diff["difference"], diff["ci95"]),
                     str(rate["n"])]
                )  # fmt: skip
        lines += [f"## {e}", "", markdown_table(
            [sweep.field, "mode", "grasp success [95 %]", "kept", "closed - open [95 %]", "n"],
            rows,
        ), ""]  # fmt: skip
    plot = _plot_modes(sweep, values, runs, modes, estimators, result, out / PLOTS_DIR)
    lines += [f"![{sweep.name}]({PLOTS_DIR}/{plot.name})", "", "## Runs", ""]
    lines += [
        f"- [{label} {mode}]({label}/{mode}/report.md)"
        for label, by_mode in runs.items()
        for mode in by_mode
    ] + [""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def _pct_ci(v: float | None, ci: list | None) -> str:
    if v is None:
        return "-"
    if ci is None:
        return f"{100 * v:.1f} % (too few episodes for an interval)"
    return f"{100 * v:.1f} % [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def _points_ci(v: float, ci: list | None) -> str:
    if ci is None:
        return f"{100 * v:+.1f} (too few episodes for an interval)"
    return f"{100 * v:+.1f} [{100 * ci[0]:+.0f}, {100 * ci[1]:+.0f}]"


def _plot_modes(sweep, values, runs, modes, estimators, result, folder: Path) -> Path:
    """Grasp success against the swept value, one line per (estimator, mode), with the
    95 % intervals as error bars."""
    from matplotlib.figure import Figure

    from tasks.evaluation.report import COLORS

    fig = Figure(figsize=(7.0, 4.2), dpi=110, layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    styles = ("-o", "--s", ":^", "-.d")
    labels = list(runs)
    x = np.array([float(v) for v in values])
    for i, e in enumerate(estimators):
        for j, mode in enumerate(modes):
            rates = [result["runs"][lbl].get(mode, {}).get(e) for lbl in labels]
            pts = [
                (xi, r)
                for xi, r in zip(x, rates, strict=True)
                if r and r["grasp_success"] is not None
            ]
            if not pts:
                continue
            xs = np.array([p[0] for p in pts])
            ys = np.array([100 * p[1]["grasp_success"] for p in pts])
            # No error bar where there were too few episodes for an interval.
            lo = np.array([100 * (p[1]["ci95"] or [p[1]["grasp_success"]] * 2)[0] for p in pts])
            hi = np.array([100 * (p[1]["ci95"] or [p[1]["grasp_success"]] * 2)[1] for p in pts])
            ax.errorbar(
                xs, ys, yerr=[ys - lo, hi - ys], fmt=styles[j % len(styles)],
                color=COLORS[i % len(COLORS)], capsize=3, label=f"{e}, {mode}",
            )  # fmt: skip
    ax.set_xticks(x, labels)
    ax.set_xlabel(sweep.field)
    ax.set_ylabel("grasp success (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"stress: {sweep.name} ({sweep.describe})", fontsize=9)
    path = folder / f"{sweep.name}.png"
    fig.savefig(path)
    return path
