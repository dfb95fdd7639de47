"""`report.md` and its PNG plots, from one run folder or several (a stress sweep).

Tables in the paper's form (estimators x number of references; per object; per visibility
bin), grasp success against pose error, and plots: accuracy against visible fraction,
accuracy against number of references, grasp success against rotation and translation
error. Plots use matplotlib's object API (`Figure`), so no global backend is switched.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.statistics import MIN_INTERVAL_CLUSTERS
from tasks.evaluation.config import VISIBILITY_BINS, EvalConfig
from tasks.evaluation.detection_summary import detection_markdown
from tasks.evaluation.summary import METRIC_KEYS, PAIRED_KEYS, errors, metrics, summarize

__all__ = [
    "Run",
    "write_report",
    "report_markdown",
    "ROT_BINS_DEG",
    "TRANS_BINS_CM",
    "plot_accuracy_vs_visibility",
    "plot_accuracy_vs_refs",
    "plot_grasp_vs_error",
]

# Bin edges of the grasp-success-against-error tables and plots (the last bin is open).
ROT_BINS_DEG = (0.0, 2.5, 5.0, 10.0, 20.0, 45.0)
TRANS_BINS_CM = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
PLOTS_DIR = "plots"
_MAIN = "ADD(S)-0.1d"
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf")


@dataclass(frozen=True, eq=False)
class Run:
    """One finished eval run: a label (the swept value in a stress report), its folder,
    configuration and records."""

    label: str
    out: Path
    config: EvalConfig
    records: list[dict]


def load(out: str | os.PathLike, label: str = "") -> Run:
    """The Run of the eval output folder `out`."""
    from tasks.evaluation.run_files import load_run

    config, records = load_run(out)
    return Run(label, Path(out), config, records)


def write_report(out: str | os.PathLike) -> Path:
    """Write `report.md` and `plots/*.png` into the run folder `out`; returns report.md."""
    run = load(out)
    out = Path(out)
    (out / PLOTS_DIR).mkdir(exist_ok=True)
    text = report_markdown(run, out)
    path = out / "report.md"
    path.write_text(text)
    return path


def _fmt(v: object, kind: str = "frac") -> str:
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    if kind == "frac":
        return f"{100.0 * float(v):.1f}"
    return f"{float(v):.2f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


_METRIC_FORMAT = {
    "rot_err_deg_median": "num",
    "trans_err_cm_median": "num",
    "n_queries": "int",
}
_HEADERS = {
    "ADD-0.1d": "ADD-0.1d %",
    "ADD-S-0.1d": "ADD-S-0.1d %",
    "ADD(S)-0.1d": "ADD(S)-0.1d %",
    "Proj2D@5px": "Proj2D@5px %",
    "ADD-AUC": "ADD-AUC %",
    "ADD-S-AUC": "ADD-S-AUC %",
    "rot_err_deg_median": "rot err median (deg)",
    "trans_err_cm_median": "trans err median (cm)",
    "grasp_success": "grasp success %",
    "n_queries": "queries",
}


def _metric_cells(m: dict) -> list[str]:
    return [_fmt(m[k], _METRIC_FORMAT.get(k, "frac")) for k in METRIC_KEYS]


def metrics_table(rows: Sequence[tuple[str, dict]], first: str = "estimator") -> str:
    """A markdown table of (label, metrics) rows with every metric as a column."""
    return markdown_table(
        [first, *(_HEADERS[k] for k in METRIC_KEYS)], [[lbl, *_metric_cells(m)] for lbl, m in rows]
    )


def refs_table(runs: Sequence[Run], key: str = _MAIN) -> str:
    """Estimators x number of references: `key` (percent) of each, as the paper tabulates;
    for ADD(S)-0.1d, plain ADD-0.1d beside it ("ADD(S) / ADD": what the symmetric scoring
    forgives)."""
    refs = sorted({r.config.n_refs for r in runs})
    names = _estimators(runs)
    rows = []
    for name in names:
        cells = []
        for n in refs:
            recs = [
                x for r in runs if r.config.n_refs == n for x in r.records if x["estimator"] == name
            ]
            cells.append(_with_plain(metrics(recs), key) if recs else "-")
        rows.append([name, *cells])
    label = f"{key} / ADD-0.1d" if key == _MAIN else key
    return markdown_table([f"{label} % / references", *map(str, refs)], rows)


def _with_plain(m: dict, key: str = _MAIN) -> str:
    """`key` of metrics m in percent, and for ADD(S)-0.1d plain ADD-0.1d beside it."""
    if key != _MAIN:
        return _fmt(m[key])
    return f"{_fmt(m[_MAIN])} / {_fmt(m['ADD-0.1d'])}"


def object_table(records: Sequence[dict], estimators: Sequence[str]) -> str:
    """Per object asset and estimator: ADD(S)-0.1d, ADD-0.1d, median errors, grasp success,
    queries."""
    objects = sorted({r["object"] for r in records if r["object"] is not None})
    rows = []
    for obj in objects:
        for name in estimators:
            recs = [r for r in records if r["object"] == obj and r["estimator"] == name]
            if not recs:
                continue
            m = metrics(recs)
            rows.append([
                obj, name, _fmt(m[_MAIN]), _fmt(m["ADD-0.1d"]),
                _fmt(m["rot_err_deg_median"], "num"),
                _fmt(m["trans_err_cm_median"], "num"), _fmt(m["grasp_success"]),
                str(m["n_queries"]),
            ])  # fmt: skip
    header = ["object", "estimator", "ADD(S)-0.1d %", "ADD-0.1d %", "rot err median (deg)",
              "trans err median (cm)", "grasp success %", "queries"]  # fmt: skip
    return markdown_table(header, rows)


def visibility_table(summary: dict) -> str:
    """Visibility bin x estimator: ADD(S)-0.1d % / ADD-0.1d % (queries)."""
    names = list(summary["estimators"])
    rows = []
    for b, _, _ in VISIBILITY_BINS:
        cells = []
        for name in names:
            m = summary["estimators"][name]["by_visibility"][b]
            cells.append(f"{_with_plain(m)} ({m['n_queries']})")
        rows.append([b, *cells])
    header = ["visible fraction", *(f"{n}: {_MAIN} / ADD-0.1d % (queries)" for n in names)]
    return markdown_table(header, rows)


def paired_table(summary: dict) -> str:
    """Per pair of estimators and visibility bin: the paired difference of each of
    `PAIRED_KEYS` in points, with its 95 % bootstrap interval over episodes."""
    rows = []
    for pair, by in summary["paired"].items():
        for b, d in by.items():
            if not d["n_queries"]:
                continue
            cells = [_difference_ci(d[k]["difference"], d[k]["ci95"]) for k in PAIRED_KEYS]
            rows.append([pair, b, *cells, str(d["n_queries"])])
    header = ["pair", "visible fraction", *(f"{k} points [95 % interval]" for k in PAIRED_KEYS)]
    return markdown_table([*header, "shared queries"], rows)


def _difference_ci(difference: float, ci: list | None) -> str:
    """A paired difference in points with its 95 % interval, or the word that there are too
    few episodes for one (`perception.statistics.MIN_INTERVAL_CLUSTERS`)."""
    if ci is None:
        return f"{100 * difference:+.1f} (under {MIN_INTERVAL_CLUSTERS} episodes: no interval)"
    return f"{100 * difference:+.1f} [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"


def _bin_labels(edges: Sequence[float]) -> list[str]:
    labels = [f"{a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return [*labels, f">{edges[-1]:g}", "no pose"]


def grasp_by_error(
    records: Sequence[dict], key: str, edges: Sequence[float]
) -> list[tuple[int, int]]:
    """(successes, attempts) per error bin of `key` (edges, then "over the last", then "no
    pose" for failed estimates), over records with a grasp result."""
    rows = [r for r in records if r.get("grasp_success") is not None]
    e = errors(rows, key) if rows else np.zeros(0)
    idx = np.where(np.isfinite(e), np.searchsorted(edges, e, side="right") - 1, len(edges))
    idx = np.clip(idx, 0, len(edges))
    out = []
    for b in range(len(edges) + 1):
        sel = [r["grasp_success"] for r, i in zip(rows, idx, strict=True) if i == b]
        out.append((int(sum(sel)), len(sel)))
    return out


def grasp_error_table(records: Sequence[dict]) -> str:
    """Grasp success % (attempts) against rotation and translation error bins."""
    parts = []
    for key, edges, unit in (
        ("rot_err_deg", ROT_BINS_DEG, "deg"),
        ("trans_err_cm", TRANS_BINS_CM, "cm"),
    ):
        counts = grasp_by_error(records, key, edges)
        labels = _bin_labels(edges)
        cells = [f"{100.0 * s / n:.0f} ({n})" if n else "- (0)" for s, n in counts]
        parts.append(
            markdown_table(
                [f"{key.replace('_', ' ')} ({unit})", *labels],
                [["grasp success % (attempts)", *cells]],
            )
        )
    return "\n".join(parts)


def _estimators(runs: Sequence[Run]) -> list[str]:
    names: list[str] = []
    for r in runs:
        for n in r.config.estimators:
            if n not in names:
                names.append(n)
    return names


# ---------------------------------------------------------------------------------------------
# Plots


def _figure(w: float = 6.4, h: float = 4.0):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    return fig


def plot_accuracy_vs_visibility(summary: dict, path: Path) -> Path:
    """ADD(S)-0.1d and Proj2D@5px per visibility bin, per estimator, over a histogram of the
    queries per bin."""
    fig = _figure()
    ax = fig.add_subplot()
    bins = [b for b, _, _ in VISIBILITY_BINS]
    centres = np.array([0.5 * (lo + hi) for _, lo, hi in VISIBILITY_BINS])
    widths = np.array([hi - lo for _, lo, hi in VISIBILITY_BINS])
    counts = None
    for i, (name, est) in enumerate(summary["estimators"].items()):
        c = COLORS[i % len(COLORS)]
        by = est["by_visibility"]
        n = np.array([by[b]["n_queries"] for b in bins])
        counts = n if counts is None else counts
        for key, style in ((_MAIN, "-o"), ("Proj2D@5px", "--s")):
            y = np.array([np.nan if by[b][key] is None else 100 * by[b][key] for b in bins])
            ax.plot(
                centres, y, style, color=c, label=f"{name} {key}", lw=2 if style[0] == "-" else 1.2
            )
    ax2 = ax.twinx()
    ax2.bar(centres, counts, width=widths * 0.95, color="0.85", zorder=0)
    ax2.set_ylabel("queries per bin", color="0.45")
    ax2.tick_params(axis="y", colors="0.45")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.set_xlim(0, 1)
    ax.set_ylim(-2, 102)
    ax.set_xlabel("visible fraction of the target")
    ax.set_ylabel("accuracy (%)")
    ax.set_title("Accuracy against occlusion")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.savefig(path)
    return path


def plot_accuracy_vs_refs(runs: Sequence[Run], path: Path) -> Path:
    """ADD(S)-0.1d against the number of reference views, one line per estimator."""
    fig = _figure()
    ax = fig.add_subplot()
    refs = sorted({r.config.n_refs for r in runs})
    for i, name in enumerate(_estimators(runs)):
        ys = []
        for n in refs:
            recs = [
                x for r in runs if r.config.n_refs == n for x in r.records if x["estimator"] == name
            ]
            v = metrics(recs)[_MAIN] if recs else None
            ys.append(np.nan if v is None else 100 * v)
        ax.plot(refs, ys, "-o", color=COLORS[i % len(COLORS)], label=name, lw=2)
    ax.set_xscale("log", base=2)
    ax.set_xticks(refs, [str(n) for n in refs])
    ax.set_ylim(-2, 102)
    ax.set_xlabel("reference views")
    ax.set_ylabel(f"{_MAIN} (%)")
    ax.set_title("Accuracy against number of references")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path)
    return path


def plot_grasp_vs_error(records: Sequence[dict], path: Path) -> Path:
    """Grasp success rate against rotation and translation error bins (all estimators
    pooled; bars labelled with the attempts), one panel each."""
    fig = _figure(9.0, 3.6)
    for k, (key, edges, unit) in enumerate(
        (("rot_err_deg", ROT_BINS_DEG, "deg"), ("trans_err_cm", TRANS_BINS_CM, "cm"))
    ):
        ax = fig.add_subplot(1, 2, k + 1)
        counts = grasp_by_error(records, key, edges)
        labels = _bin_labels(edges)
        rate = [100.0 * s / n if n else 0.0 for s, n in counts]
        colors = ["#2ca02c"] * (len(labels) - 1) + ["0.6"]
        ax.bar(range(len(labels)), rate, color=colors)
        for x, (_, n) in enumerate(counts):
            ax.text(x, 2, f"n={n}", ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=8)
        ax.set_ylim(0, 105)
        ax.set_xlabel(f"{'rotation' if k == 0 else 'translation'} error ({unit})")
        ax.set_ylabel("grasp success (%)")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Grasp success against pose error")
    fig.savefig(path)
    return path


# ---------------------------------------------------------------------------------------------
# The document


def _config_line(config: EvalConfig) -> str:
    vis = (
        "none requested"
        if config.visible is None
        else f"{config.visible[0]:g}-{config.visible[1]:g}"
    )
    return (
        f"objects `{config.objects}`, estimators {', '.join(f'`{e}`' for e in config.estimators)}, "
        f"{config.n_refs} references, {config.episodes} episodes (seed {config.seed}), "
        f"{config.clutter} objects per scene, target visibility {vis}, detector "
        f"`{config.detector}`, detection noise {config.detection_noise:g}, "
        f"box source `{config.box_source}` "
        f"(noise {config.box_noise:g}), "
        f"lighting `{config.lighting}`, images {config.image_size[0]}x{config.image_size[1]}, "
        f"grasp {'on' if config.grasp else 'off'}"
        + (f" (obstacles `{config.obstacles}`)" if config.grasp else "")
        + (", closed loop" if config.closed_loop else "")
        + (f", perturbation up to {config.perturb:g} m" if config.perturb else "")
    )


def report_markdown(run: Run, out: Path) -> str:
    """The text of report.md for `run` (plots written under out/plots)."""
    config, records = run.config, run.records
    summary = summarize(records, config.to_dict(), config.estimators)
    episodes = sorted({r["episode"] for r in records})
    crashed = sorted({r["episode"] for r in records if r.get("error")})
    lines = [
        "# boxgrasp evaluation report",
        "",
        _config_line(config) + ".",
        "",
        f"{len(episodes)} of {config.episodes} episodes finished, {len(records)} queries"
        + (
            f"; {len(crashed)} episodes crashed twice and count as misses: {crashed}"
            if crashed
            else ""
        )
        + ". Failed estimates count as misses (infinite error), never skipped. "
        "ADD(S) uses ADD-S for objects flagged symmetric (the asset's flag, used only to "
        "score), plain ADD for every object beside it; thresholds are 10 % of the object's "
        "diameter (the largest distance between mesh vertices) and 5 px for Proj2D; AUCs "
        "integrate accuracy over 0-10 cm.",
        "",
        "## Accuracy",
        "",
        metrics_table([(n, e["metrics"]) for n, e in summary["estimators"].items()]),
        refs_table([run]),
        "## Detection",
        "",
        *detection_markdown(summary["detection"]),
        "## Timing",
        "",
        "One thread per worker. An estimate's time is the steady state's: what an estimator "
        "does once per object (the corner network's encoding of the references, `Estimator."
        "load`) is in the registration's time, with rendering the references and fusing the "
        "object model.",
        "",
        markdown_table(
            ["estimator", "estimate ms median", "estimate ms p90", "register s median"],
            [
                [
                    n,
                    _fmt(e["timing"]["estimate_ms_median"], "num"),
                    _fmt(e["timing"]["estimate_ms_p90"], "num"),
                    _fmt(e["timing"]["register_s_median"], "num"),
                ]
                for n, e in summary["estimators"].items()
            ],
        ),  # fmt: skip
        *_stage_lines(summary.get("stages")),
        "## By visibility",
        "",
        visibility_table(summary),
        f"![accuracy against visible fraction]({PLOTS_DIR}/accuracy_vs_visibility.png)",
        "",
        "## Paired differences",
        "",
        "A minus B on the queries both answered (the same episode and target), with a 95 % "
        "bootstrap interval over episodes: an interval that excludes 0 is a difference the "
        "episodes drawn do not explain by luck.",
        "",
        paired_table(summary) if summary["paired"] else "(one estimator: nothing to pair)\n",
        "## By number of references",
        "",
        f"![accuracy against references]({PLOTS_DIR}/accuracy_vs_refs.png)",
        "",
        "(one run has one number of references; `boxgrasp stress refs` sweeps it)",
        "",
        "## Per object",
        "",
        object_table(records, config.estimators),
    ]
    plots = out / PLOTS_DIR
    plots.mkdir(exist_ok=True)
    plot_accuracy_vs_visibility(summary, plots / "accuracy_vs_visibility.png")
    plot_accuracy_vs_refs([run], plots / "accuracy_vs_refs.png")
    lines += ["## Grasp success against pose error", ""]
    if config.grasp:
        lines += [
            grasp_error_table(records),
            f"![grasp success against pose error]({PLOTS_DIR}/grasp_vs_error.png)",
            "",
        ]
        plot_grasp_vs_error(records, plots / "grasp_vs_error.png")
    else:
        lines += ["Grasping was off in this run (`--no-grasp`).", ""]
    overlays = sorted((out / "overlays").glob("*.png")) if (out / "overlays").is_dir() else []
    if overlays:
        lines += ["## Overlays", "", "True box green, estimate blue.", ""]
        lines += [f"![{p.stem}](overlays/{p.name})" for p in overlays[:24]]
        lines.append("")
    if (out / "grasp.gif").exists():
        lines += ["## One grasp", "", "![a grasp](grasp.gif)", ""]
    return "\n".join(lines)


def _stage_lines(stages: dict | None) -> list[str]:
    """The time per episode by stage (`summary.stage_times`) as a table, or nothing."""
    if not stages or not stages.get("n_episodes"):
        return []
    rows = [
        [name, _fmt(v["median_s"], "num"), _fmt(v["total_s"], "num"), _fmt(v["share"])]
        for name, v in stages.items()
        if name != "n_episodes"
    ]
    return [
        f"Time per episode by stage, seconds, over {stages['n_episodes']} episodes (estimates "
        "and grasps summed over the estimators; other: what the stages leave out).",
        "",
        markdown_table(["stage", "median s", "total s", "share %"], rows),
    ]
