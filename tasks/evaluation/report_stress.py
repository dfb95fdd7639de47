"""The combined report of a stress sweep (`tasks.evaluation.sweeps`, run by
`tasks.evaluation.stress`), beside `report.py`'s report of one run.

`write_stress_report(name, out)` reads every finished run of sweep `name` under `out` (each
value's folder, `out/<label>/`, and for the grasp-time sweeps one folder per loop mode,
`out/<label>/<mode>/`) and writes `out/report.md`, `out/stress.json` and `out/plots/`. It
covers what the folder holds, so a partly finished sweep has a report too.

A sweep without modes: each value's metrics per estimator (`tasks.evaluation.summary.metrics`)
as a table and a plot; the `refs` sweep adds the paper's estimators x references table. A sweep
in loop modes (`perturb`, `slide`): grasp success per value and mode with its 95 % bootstrap
interval over episodes, closed loop's paired difference from open loop on the same queries,
and the share of the first (unpushed) value's success each mode keeps.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from perception.statistics import interval_or_none
from tasks.evaluation.report import (
    COLORS,
    PLOTS_DIR,
    load,
    markdown_table,
    metrics_table,
    plot_accuracy_vs_refs,
    refs_table,
)
from tasks.evaluation.summary import metrics
from tasks.evaluation.sweeps import Sweep, sweep_named
from tasks.exceptions import ConfigError

__all__ = ["write_stress_report"]


def write_stress_report(name: str, out: str | os.PathLike) -> Path:
    """The combined report of a finished (or partly finished) sweep folder `out`."""
    sweep = sweep_named(name)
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
    if not successes:
        return {"grasp_success": None, "ci95": None, "n": 0}
    v = np.array(list(successes.values()), dtype=np.float64)
    ci = interval_or_none(v, np.array([k[0] for k in successes]))
    return {"grasp_success": float(v.mean()), "ci95": None if ci is None else list(ci), "n": len(v)}


def _difference(a: dict[tuple, bool], b: dict[tuple, bool]) -> dict | None:
    """Paired grasp-success difference a - b over the queries both ran, with its interval."""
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
