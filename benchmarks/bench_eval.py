"""Evaluation throughput: episodes per minute with 1 and 2 workers, grasping on and off, and
the time of each phase of an episode (scene build, rendering, registration, estimation, grasp
planning, grasp execution).

Run: python benchmarks/bench_eval.py [--episodes N] [--estimators oracle,matching]
Prints a table and writes benchmarks/results/bench_eval.json. Runs on a shared machine: the
load average before each run is recorded beside it.

Scene times (issue 35), side by side with other source trees in one run:
    python benchmarks/bench_eval.py --scenes OBJECTS_DIR --trees .,/path/to/other/checkout
runs each case (real objects at visible 0.1-0.5 with clutter 6, real objects at visible
0.9-1.0, procedural: `--no-grasp`, estimator rgbd, 1 worker; procedural with grasps, oracle
and rgbd, 2 workers; real objects at visible 0.1-0.5, `--no-grasp`, oracle and rgbd, 2
workers) once per tree, the trees taking turns case by case so they share the machine's
load, each in its own process with that tree first on PYTHONPATH. Per case and tree: median
scene time (all episodes, and without the first, which loads and compiles the objects'
meshes), the other stages' medians, the CPU seconds of each scene build (1 worker: the
episode's `_build_scene` timed with `time.process_time`, every thread of the process) and of
the whole run per episode (the process and its workers), episodes per minute, and a digest of
the records without timings (equal digests: the trees gave the same records). Writes
benchmarks/results/bench_eval_scenes.json (or --out).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _cli import Parser, user_errors, write_result
from _trees import run_child

from tasks.evaluation.config import EvalConfig
from tasks.evaluation.episode_log import read_records
from tasks.evaluation.runner import check_run, run_eval

RESULTS = Path(__file__).parent / "results" / "bench_eval.json"
SCENE_RESULTS = Path(__file__).parent / "results" / "bench_eval_scenes.json"
# Scene-time cases: name -> EvalConfig fields (objects filled in from --scenes).
SCENE_CASES = {
    "real visible 0.1-0.5 clutter 6": dict(visible=(0.1, 0.5), clutter=6, real=True),
    "real visible 0.9-1.0 clutter 5": dict(visible=(0.9, 1.0), clutter=5, real=True),
    "procedural clutter 5": dict(clutter=5, real=False),
    "procedural, grasps, oracle + rgbd, 2 workers": dict(
        clutter=5, real=False, grasp=True, estimators=["oracle", "rgbd"], workers=2
    ),
    "real visible 0.1-0.5 clutter 6, oracle + rgbd, 2 workers": dict(
        visible=(0.1, 0.5), clutter=6, real=True, estimators=["oracle", "rgbd"], workers=2
    ),
}
PHASES = (
    ("scene_s", "scene build (s)"),
    ("render_s", "scene render + visibility (s)"),
    ("register_s", "registration (s)"),
    ("register_render_s", "  of which reference rendering (s)"),
    ("estimate_ms", "estimation (ms)"),
    ("grasp_plan_s", "grasp planning (s)"),
    ("grasp_exec_s", "grasp execution (s)"),
    ("episode_s", "episode total (s)"),
)


def _phase_medians(records: list[dict]) -> dict:
    out = {}
    for key, _ in PHASES:
        if key == "estimate_ms":
            for name in sorted({r["estimator"] for r in records}):
                v = [r["timings"][key] for r in records if r["estimator"] == name]
                out[f"estimate_ms/{name}"] = float(np.median(v))
            continue
        per_episode = {r["episode"]: r["timings"].get(key) for r in records}
        values = [v for v in per_episode.values() if v is not None]
        if key.startswith("grasp"):  # one grasp per estimate: sum the episode's grasps
            values = [
                sum(r["timings"].get(key, 0.0) for r in records if r["episode"] == e)
                for e in per_episode
            ]
            values = [v for v in values if v > 0] or values
        if values:
            out[key] = float(np.median(values))
    return out


def bench(base: EvalConfig) -> list[dict]:
    """Run `base` with grasping off and on, each with 1 and 2 workers."""
    rows = []
    episodes = base.episodes
    for grasp in (False, True):
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as tmp:
                config = base.with_(grasp=grasp, workers=workers, out=tmp)
                load = os.getloadavg()[0]
                t = time.perf_counter()
                result = run_eval(config, progress=False, report=False)
                wall = time.perf_counter() - t
                records = read_records(Path(tmp) / "episodes.jsonl")
            grasps = [r["grasp_success"] for r in records if r["grasp_success"] is not None]
            rows.append(
                {
                    "grasp": grasp,
                    "workers": workers,
                    "episodes": episodes,
                    "wall_s": wall,
                    "episodes_per_min": 60.0 * episodes / wall,
                    "errors": result.errors,
                    "load_before": load,
                    "grasp_success": float(np.mean(grasps)) if grasps else None,
                    "phases": _phase_medians(records),
                }
            )
            r = rows[-1]
            print(
                f"grasp {'on ' if grasp else 'off'} workers {workers}: "
                f"{r['episodes_per_min']:.1f} episodes/min ({wall:.0f} s, load {load:.1f})",
                flush=True,
            )
    return rows


def scene_case(fields: dict) -> dict:
    """Run one scene-time case in this process (its tree first on the path): timings by stage
    of every episode, the run's wall time and a digest of its records without timings."""
    import resource

    from tasks.evaluation import episode

    fields = dict(fields)
    scene_cpu: list[float] = []
    rgbd_cpu: list[float] = []
    build, estimate = episode._build_scene, episode._estimate_phase

    def timed_build(*args, **kwargs):  # in-process episodes only (1 worker)
        c = time.process_time()
        try:
            return build(*args, **kwargs)
        finally:
            scene_cpu.append(time.process_time() - c)

    def timed_estimate(name, *args, **kwargs):
        c = time.process_time()
        try:
            return estimate(name, *args, **kwargs)
        finally:
            if name == "rgbd":
                rgbd_cpu.append(time.process_time() - c)

    episode._build_scene, episode._estimate_phase = timed_build, timed_estimate
    with tempfile.TemporaryDirectory() as tmp:
        config = EvalConfig(**fields, out=tmp, overlays=0, video=False)
        load = os.getloadavg()[0]
        t = time.perf_counter()
        c = time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
        c += resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime
        result = run_eval(config, progress=False, report=False)
        wall = time.perf_counter() - t
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = time.process_time() + children.ru_utime + children.ru_stime - c
        load_after = os.getloadavg()[0]
        records = read_records(Path(tmp) / "episodes.jsonl")
    rows = sorted(records, key=lambda r: (r["episode"], r["target"] or "", r["estimator"]))
    plain = [{k: v for k, v in r.items() if k != "timings"} for r in rows]
    digest = hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]
    per_episode = {r["episode"]: r["timings"] for r in rows if r.get("timings")}
    rgbd = [r["timings"]["estimate_ms"] / 1e3 for r in rows if r["estimator"] == "rgbd"]
    return {
        "episodes": config.episodes,
        "errors": result.errors,
        "wall_s": wall,
        "episodes_per_min": 60.0 * config.episodes / wall,
        "load_before": load,
        "load_after": load_after,
        "cpu_s_per_episode": cpu / config.episodes,
        "scene_cpu_s": scene_cpu,
        "rgbd_estimate_cpu_s": rgbd_cpu,
        "records_digest": digest,
        "rgbd_estimate_s": rgbd,
        "timings": [per_episode[e] for e in sorted(per_episode)],
    }


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def bench_scenes(
    objects: str, trees: list[str], episodes: int, seed: int, only: str | None = None
) -> dict:
    """Every case of `SCENE_CASES` (those whose name holds `only` or one of its |-separated
    parts, when given; a part that is a case's whole name selects that case only) on every tree,
    the trees alternating case by case."""
    cases = {}
    for name, case in SCENE_CASES.items():
        parts = [] if not only else only.split("|")
        if parts and not (name in parts or any(p in name for p in parts if p not in SCENE_CASES)):
            continue  # a part naming a case exactly selects that case only
        fields = dict(estimators=["rgbd"], grasp=False, workers=1)
        fields.update({k: v for k, v in case.items() if k != "real"})
        fields.update(
            objects=str(Path(objects).resolve()) if case["real"] else "procedural",
            episodes=episodes, seed=seed,
        )  # fmt: skip
        cases[name] = {}
        for tree in trees:
            # One thread, as `boxgrasp eval` and its workers have (`_trees`): with more, a
            # 1-worker case's estimate ran on two cores and its CPU time doubled.
            command = [sys.executable, str(Path(__file__).resolve()), "--child"]
            run = run_child(tree, [*command, json.dumps(fields)], f"{name} on {tree}")
            scene = [t["scene_s"] for t in run["timings"]]
            run["median_s"] = {
                "scene_s": _median(scene),
                "scene_s_warm": _median(scene[1:]),
                "scene_cpu_s": _median(run["scene_cpu_s"]),
                "estimate_cpu_s_rgbd": _median(run["rgbd_estimate_cpu_s"]),
                "render_s": _median([t["render_s"] for t in run["timings"]]),
                "register_s": _median([t["register_s"] for t in run["timings"]]),
                "detect_s": _median([t["detect_ms"] / 1e3 for t in run["timings"]]),
                "estimate_s": _median([t["estimate_ms"] / 1e3 for t in run["timings"]]),
                "estimate_s_rgbd": _median(run["rgbd_estimate_s"]),
                "episode_s": _median([t["episode_s"] for t in run["timings"]]),
            }
            cases[name][tree] = run
            m = run["median_s"]
            cpu = ""
            if m["scene_cpu_s"] is not None and m["estimate_cpu_s_rgbd"] is not None:
                cpu = (
                    f"; cpu {m['scene_cpu_s']:5.3f} s, rgbd {m['estimate_cpu_s_rgbd']:5.3f} s:"
                    f" {m['scene_cpu_s'] / m['estimate_cpu_s_rgbd']:4.2f}x"
                )
            print(
                f"{name:32} {tree:14} scene {m['scene_s']:6.3f} s (warm {m['scene_s_warm']:6.3f}"
                f"{cpu})  rgbd estimate {m['estimate_s_rgbd']:5.3f} s  episode "
                f"{m['episode_s']:6.2f} s  {run['episodes_per_min']:5.1f}/min  run cpu/episode "
                f"{run['cpu_s_per_episode']:5.2f} s  load {run['load_before']:.1f}-"
                f"{run['load_after']:.1f}  records {run['records_digest']}",
                flush=True,
            )
    return {"objects": str(objects), "episodes": episodes, "seed": seed, "cases": cases}


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--estimators", default="oracle,matching")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenes", metavar="OBJECTS", help="scene times on this object folder")
    parser.add_argument("--trees", default=".", help="source trees for --scenes, comma-separated")
    parser.add_argument(
        "--cases", help="only the --scenes cases whose name holds this (or one of A|B|...)"
    )
    parser.add_argument("--out", help=f"--scenes results JSON (default {SCENE_RESULTS})")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # one --scenes case, JSON out
    args = parser.parse_args()
    if args.child:
        print(json.dumps(scene_case(json.loads(args.child))))
        return
    if args.scenes:
        if not Path(args.scenes).is_dir():
            parser.error(f"--scenes: not a folder: {args.scenes}")
        EvalConfig(objects=args.scenes, episodes=args.episodes, seed=args.seed)  # checked here
        trees = args.trees.split(",")
        load = list(os.getloadavg())  # before the runs; each run records its own beside it
        result = bench_scenes(args.scenes, trees, args.episodes, args.seed, args.cases)
        out = Path(args.out) if args.out else SCENE_RESULTS
        command = " ".join(["python benchmarks/bench_eval.py", *map(shlex.quote, sys.argv[1:])])
        write_result(out, {"command": command, "load_average": load, **result})
        return
    estimators = tuple(args.estimators.split(","))
    base = EvalConfig(
        estimators=estimators, episodes=args.episodes, seed=args.seed, overlays=0, video=False
    )
    check_run(base)  # estimator names, grasping: before the first run
    rows = bench(base)
    print()
    head = f"{'':36}" + "".join(
        f"{'grasp ' + ('on' if r['grasp'] else 'off') + ', ' + str(r['workers']) + 'w':>18}"
        for r in rows
    )
    print(head)
    print(f"{'episodes per minute':36}" + "".join(f"{r['episodes_per_min']:>18.1f}" for r in rows))
    keys = []
    for r in rows:
        keys += [k for k in r["phases"] if k not in keys]
    labels = dict(PHASES)
    for k in keys:
        base = k.split("/")[0]
        label = labels.get(base, k) + (f" {k.split('/')[1]}" if "/" in k else "")
        cells = "".join(
            f"{r['phases'][k]:>18.3f}" if k in r["phases"] else f"{'-':>18}" for r in rows
        )
        print(f"{label:36}{cells}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {"estimators": list(estimators), "image_size": [640, 480], "clutter": 5, "runs": rows},
            indent=2,
        )
    )
    print(f"\nwrote {RESULTS}")


if __name__ == "__main__":
    with user_errors():
        main()
