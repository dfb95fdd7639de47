"""The README's results table, made from the committed benchmark results.

    python scripts/results_table.py            # rewrite the table in README.md
    python scripts/results_table.py --check    # exit 1 if README.md's table is not current

Every row reads one JSON file that a benchmark wrote under `benchmarks/results/` and takes the
command from it, so that a number in the README is always one a benchmark measured, with the
command that measured it. The table lies between the markers `<!-- results:begin -->` and
`<!-- results:end -->` of README.md. A row whose file is missing or damaged is an error (exit
2, one line), not a row left out. The test suite runs `--check`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


class ResultsError(Exception):
    """A results file is missing or holds what the table cannot read."""


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.1f} %"


def _num(x: float | None, unit: str = "", digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}{unit}"


def _rgbd(d: dict) -> str:
    v = d["variants"]["rgbd"]
    parts = [f"**{_pct(v['ADD(S)-0.1d'])}** ADD(S)-0.1d"]
    if "ADD-0.1d" in v:
        parts.append(f"{_pct(v['ADD-0.1d'])} ADD-0.1d")
    parts.append(f"{_pct(v['ADD(S)-0.1d_up_to_symmetry'])} up to symmetry")
    parts.append(f"confidence AUROC {_num(v['confidence_auroc'])}")
    return ", ".join(parts) + f" ({d['n_scenes']} scenes)"


def _rgbd_time(d: dict) -> str:
    v = d["variants"]["rgbd"]
    stages = ", ".join(f"{k} {ms:.0f}" for k, ms in v["stage_median_ms"].items())
    return (
        f"{v['median_ms']:.0f} ms median, {v['p90_ms']:.0f} ms p90 per query ({stages} ms); "
        f"registration {d['register_with_model_s_median']:.2f} s"
        f" (load {d['load_average'][0]:.1f})"
    )


def _bin(name: str) -> str:
    return name if name.startswith("visible") else f"visible {name}"


def _detection(d: dict) -> str:
    s = d["summary"]
    bins = ", ".join(
        f"{_pct(b['recall_iou50'])} at {_bin(name)} ({b['n']})" for name, b in s["bins"].items()
    )
    poses = [
        f"{_pct(b['ADD(S)-0.1d_rgbd_detection'])} from its detections against "
        f"{_pct(b['ADD(S)-0.1d_truth_mask'])} from the true mask ({_bin(name)})"
        for name, b in s["bins"].items()
        if "ADD(S)-0.1d_rgbd_detection" in b
    ]
    pose_text = f"; `rgbd` ADD(S)-0.1d {'; '.join(poses)}" if poses else ""
    return (
        f"recall at IoU 0.5: {bins}; false detections with the target out of view "
        f"{_pct(s['false_detection_rate'])}{pose_text}; {s['cpu_ms_median']:.0f} ms CPU per "
        f"frame median ({s['n']} scenes, load {d['load_average'][0]:.1f})"
    )


def _detection_time(d: dict) -> str:
    s = d["summary"]
    medians = s["stage_median_ms"]
    parts = {k[len("fit: ") :]: ms for k, ms in medians.items() if k.startswith("fit: ")}
    inner = ", ".join(f"{k} {ms:.0f}" for k, ms in parts.items())
    stages = ", ".join(
        f"{k} {ms:.0f}" + (f" ({inner})" if k == "fit" and inner else "")
        for k, ms in medians.items()
        if k != "total" and not k.startswith("fit: ")
    )
    return (
        f"{s['cpu_ms_median']:.0f} ms CPU median, {s['cpu_ms_p90']:.0f} ms p90 per frame "
        f"({stages} ms; {s['n']} scenes, load {d['load_average'][0]:.1f})"
    )


def _eval_case(d: dict, name: str) -> dict:
    try:
        return d["cases"][name]["."]  # the tree the bench ran in; others are its comparisons
    except KeyError:
        raise ResultsError(f"bench_eval results lack the case {name!r} of this tree") from None


def _scene_times(d: dict) -> str:
    parts = []
    for name, label in (
        ("real visible 0.1-0.5 clutter 6", "real objects, visible 0.1-0.5, clutter 6"),
        ("real visible 0.9-1.0 clutter 5", "real objects, visible 0.9-1.0"),
    ):
        m = _eval_case(d, name)["median_s"]
        scene, est = m["scene_cpu_s"], m["estimate_cpu_s_rgbd"]
        parts.append(
            f"{label}: **{scene / est:.2f} x** (scene {scene:.3f} s, estimate {est:.3f} s)"
        )
    procedural = _eval_case(d, "procedural clutter 5")["median_s"]["scene_cpu_s"]
    parts.append(f"procedural scene {procedural:.3f} s")
    return "; ".join(parts) + f" (CPU medians, {d['episodes']} episodes a case)"


def _eval_rate(d: dict) -> str:
    grasps = _eval_case(d, "procedural, grasps, oracle + rgbd, 2 workers")
    real = _eval_case(d, "real visible 0.1-0.5 clutter 6, oracle + rgbd, 2 workers")
    return (
        f"procedural with grasps: **{grasps['episodes_per_min']:.0f}** episodes/min "
        f"({grasps['cpu_s_per_episode']:.2f} CPU s an episode); real objects, visible 0.1-0.5, "
        f"no grasp: **{real['episodes_per_min']:.0f}** episodes/min ({d['episodes']} episodes a "
        f"case, load {grasps['load_before']:.1f}-{real['load_after']:.1f})"
    )


def _grasp_detected(d: dict) -> str:
    s, parts = d["summary"], []
    for kind in ("single", "clutter"):
        runs = {k: v for k, v in s.items() if k.startswith(f"{kind}/box+")}
        oracle = s.get(f"{kind}/oracle_planner")
        if not runs or not oracle:
            continue
        n = sum(v["n"] for v in runs.values())
        won = sum(round(v["success_rate"] * v["n"]) for v in runs.values())
        parts.append(
            f"{kind}: **{_pct(won / n)}** ({won} of {n}), oracle planner on the true pose "
            f"{_pct(oracle['success_rate'])}"
        )
    return "; ".join(parts) + f" (load {d['load_average'][0]:.1f})"


def _grasp(d: dict) -> str:
    s = d["summary"]
    parts = []
    for kind in ("single", "clutter"):
        oracle = s.get(f"{kind}/oracle_planner")
        depth = s.get(f"{kind}/points+rgbd@depth")
        truth = s.get(f"{kind}/points+rgbd@truth")
        if not (oracle and depth and truth):
            continue
        parts.append(
            f"{kind}: **{_pct(depth['success_rate'])}** with obstacles from the depth, "
            f"{_pct(truth['success_rate'])} with the true meshes, oracle "
            f"{_pct(oracle['success_rate'])} ({depth['n']} scenes)"
        )
    return "; ".join(parts)


def _clearance(d: dict) -> str:
    s = d["summary"]
    dep, tru, build = s["depth_ms_per_candidate"], s["truth_ms_per_candidate"], s["build_ms"]
    return (
        f"{dep['median']:.2f} ms median ({dep['p90']:.2f} p90) per grasp candidate against the "
        f"depth occupancy, {tru['median']:.2f} ms against the true meshes; the occupancy built in "
        f"{build['median']:.0f} ms per plan ({s['candidates']['depth']} candidates, load "
        f"{d['load_average'][0]:.1f})"
    )


def _symmetry(d: dict) -> str:
    s = d["summary"]
    return ", ".join(
        f"{_pct(s[k]['agreement'])} of {s[k]['objects']} {label}"
        for k, label in (("procedural", "procedural objects"), ("objects", "real objects"))
        if k in s
    )


def _remote(d: dict) -> str:
    s = d["summary"]
    over, reg = s["overhead_ms"], s["register_transfer_ms"]
    return (
        f"**{over['median']:.1f} ms** median ({over['p90']:.1f} p90) over the in-process "
        f"estimate for a {s['query_mb']:.1f} MB RGB-D query on loopback; registration transfer "
        f"(5 references) {reg['median']:.1f} ms; poses equal bit for bit on "
        f"{s['equal_scenes']} of {s['scenes']} scenes (load {d['load_average'][0]:.1f})"
    )


def _bop_export(d: dict) -> str:
    (run,) = d["summary"]["runs"]
    return (
        f"**{run['seconds']:.0f} s** for {run['scenes']} scenes ({run['objects']} objects, "
        f"{d['args']['refs']} onboarding views each) with {run['workers']} workers, "
        f"{run['cpu_s']:.0f} CPU s (load {d['load_average'][0]:.1f})"
    )


@dataclass(frozen=True)
class Row:
    what: str
    file: str
    cell: Callable[[dict], str]


ROWS = (
    Row("`rgbd` pose, procedural, visible >= 0.9 (true mask)", "rgbd_fresh_procedural.json", _rgbd),
    Row(
        "`rgbd` pose, procedural, visible 0.1-0.5 (true mask)",
        "rgbd_fresh_procedural_heavy.json",
        _rgbd,
    ),
    Row("`rgbd` pose, 18 real objects, visible >= 0.9 (true mask)", "rgbd_fresh_real.json", _rgbd),
    Row(
        "`rgbd` pose, real objects, visible 0.1-0.5 (true mask)",
        "rgbd_fresh_real_heavy.json",
        _rgbd,
    ),
    Row("the same on the seeds it was tuned on: procedural", "rgbd_procedural.json", _rgbd),
    Row("tuned seeds: procedural, visible 0.1-0.5", "rgbd_procedural_heavy.json", _rgbd),
    Row("tuned seeds: real objects, visible >= 0.9", "rgbd_real.json", _rgbd),
    Row("tuned seeds: real objects, visible 0.1-0.5", "rgbd_real_heavy.json", _rgbd),
    Row("`rgbd` detector, procedural, visible >= 0.9", "detection_fresh_79.json", _detection),
    Row(
        "`rgbd` detector, procedural, visible 0.1-0.5, clutter 6",
        "detection_fresh_78_heavy.json",
        _detection,
    ),
    Row(
        "`rgbd` detector, 18 real objects, visible >= 0.9",
        "detection_fresh_80_objects_dev.json",
        _detection,
    ),
    Row("`rgbd` detector time, one thread", "detection_timing_51_s42.json", _detection_time),
    Row("grasp success from `rgbd` poses (true mask)", "grasp_quality.json", _grasp),
    Row(
        "grasp success from `rgbd` poses and `rgbd` detections (box planner)",
        "grasp_quality_rgbd_detector_100.json",
        _grasp_detected,
    ),
    Row(
        "the same from the true mask (box planner)",
        "grasp_quality_truth_detector_100.json",
        _grasp_detected,
    ),
    Row("clearance check of a grasp, one thread", "obstacles.json", _clearance),
    Row("inferred symmetry agrees with the asset's", "bench_symmetry.json", _symmetry),
    Row("`rgbd` time, one thread, visible 0.1-0.5", "rgbd_time.json", _rgbd_time),
    Row("`rgbd` served by `boxgrasp serve`, over `ws://`", "remote_ws.json", _remote),
    Row("the same over `tcp://`", "remote_tcp.json", _remote),
    Row("`boxgrasp export-bop`, procedural clutter", "bench_bop_export_main.json", _bop_export),
    Row(
        "scene build against `rgbd`'s estimate, one thread",
        "bench_eval_scenes_quiet_s42.json",
        _scene_times,
    ),
    Row(
        "`boxgrasp eval`, 2 workers, oracle + `rgbd`",
        "bench_eval_scenes_quiet_s42.json",
        _eval_rate,
    ),
)


def _load(name: str) -> dict:
    path = RESULTS / name
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsError(f"{path} is missing; run the benchmark that writes it") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ResultsError(
            f"{path} is not readable JSON ({exc}); run its benchmark again"
        ) from None


def table() -> str:
    """The markdown table of ROWS."""
    lines = ["| what | measured | command |", "| --- | --- | --- |"]
    for row in ROWS:
        data = _load(row.file)
        try:
            cell, command = row.cell(data), data["command"]
        except (KeyError, TypeError, ValueError) as exc:
            raise ResultsError(f"{RESULTS / row.file} lacks {exc} for {row.what!r}") from None
        lines.append(f"| {row.what} | {cell} | `{command}` |")
    return "\n".join(lines)


def render(readme: str) -> str:
    """`readme` with the table between its markers made anew."""
    if (
        readme.count(BEGIN) != 1
        or readme.count(END) != 1
        or readme.index(BEGIN) > readme.index(END)
    ):
        raise ResultsError(f"README.md must hold {BEGIN} once, then {END} once")
    head, rest = readme.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{table()}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if README.md is not current")
    args = p.parse_args(argv)
    try:
        old = README.read_text()
        new = render(old)
    except (ResultsError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if new != old:
            print(
                "error: README.md's results table is not the one benchmarks/results/ makes; "
                "run python scripts/results_table.py",
                file=sys.stderr,
            )
            return 1
        return 0
    if new != old:
        tmp = README.with_suffix(".md.partial")
        tmp.write_text(new)
        tmp.replace(README)
        print(f"wrote the results table into {README}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
