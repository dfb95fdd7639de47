"""Evaluation throughput: episodes per minute with 1 and 2 workers, grasping on and off, and
the time of each phase of an episode (scene build, rendering, registration, estimation, grasp
planning, grasp execution).

Run: python benchmarks/bench_eval.py [--episodes N] [--estimators oracle,matching]
Prints a table and writes benchmarks/results/bench_eval.json. Runs on a shared machine: the
load average before each run is recorded beside it.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from _cli import Parser, user_errors

from tasks.evaluation.config import EvalConfig
from tasks.evaluation.episode_log import read_records
from tasks.evaluation.runner import check_run, run_eval

RESULTS = Path(__file__).parent / "results" / "bench_eval.json"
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


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--estimators", default="oracle,matching")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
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
