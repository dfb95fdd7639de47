"""CPU seconds of an evaluation episode by stage, side by side for source trees (issue 35).

Run: python benchmarks/bench_episode_cpu.py --trees .,/tmp/base [--episodes 5] [--rounds 2]
    [--together]

Each tree runs in its own process with that tree first on PYTHONPATH and an eval worker's
thread limits (`_trees.tree_env`), the trees taking turns round by round so they share the
machine's load. A process runs one warm-up episode
(episode 0), then `--episodes` more (1..N) of `EvalConfig(estimators=("oracle", "rgbd"),
grasp=True, clutter=5)` (procedural objects, 640x480, seed 0), in-process, and reports
`time.process_time` (every thread of the process) per episode: the whole episode and the
stages below, measured by wrapping the functions that do them (stages nest: grasp holds
grasp_plan, grasp_exec and grasp_arm; grasp_exec holds exec_ik and exec_tick; register holds
reg_render, reg_fuse and reg_symmetry). Functions a tree lacks are left out of its stages.
`--no-sleep`: the grasps with every object awake, where a tree can (records comparable with
a tree from before `tasks.evaluation.grasping.EXECUTION_SLEEP`). `--pregrasp-speed-scale X`:
the move to the pre-grasp pose at X times the controller's speeds where a tree has the setting
(`tasks.evaluation.grasping.PREGRASP_SPEED_SCALE`; 1: records comparable with a tree before it).
`--together`: each round starts every tree's process at once (in turns, the order reversed
every other round), so that on a machine others load unevenly each tree sees the same load.
Prints a table (seconds per episode, each tree's rounds) and the load average, and writes
benchmarks/results/bench_episode_cpu.json (or --out), with a digest of the records without
timings per tree (equal digests: the trees gave the same records).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _trees import child_result, tree_env

RESULTS = Path(__file__).parent / "results" / "bench_episode_cpu.json"
# stage -> (module, attribute path) of the function whose CPU time it is.
STAGES = {
    "scene": ("tasks.evaluation.episode", "_build_scene"),
    "render": ("tasks.evaluation.episode", "_see"),
    "register": ("tasks.evaluation.episode", "registration"),
    "reg_render": ("perception.references", "render_references"),
    "reg_fuse": ("perception.estimators.rgbd", "fuse_object_model"),
    "reg_symmetry": ("perception.registration", "infer_symmetry"),
    "detect": ("tasks.evaluation.episode", "camera_query"),
    "estimate": ("tasks.evaluation.episode", "_estimate_phase"),
    "grasp": ("tasks.evaluation.episode", "_grasp"),
    "grasp_arm": ("sim.arm", "ArmController.__init__"),
    "grasp_plan": ("tasks.evaluation.grasping", "GraspAttempt.plan"),
    "plan_candidates": ("tasks.grasp_planner.planner", "pooled_candidates"),
    "plan_occupancy": ("tasks.grasp_planner.planner", "build_occupancy"),
    "plan_feasible": ("tasks.grasp_planner.planner", "GraspPlanner._feasible"),
    "grasp_exec": ("tasks.grasp_execution", "execute_grasp"),
    "exec_ik": ("sim.arm", "ArmController._ik_step"),
    "exec_tick": ("sim.arm", "ArmController._tick"),
}
TOP = ("scene", "render", "register", "detect", "estimate", "grasp")


def _wrap(acc: dict, stage: str, module: str, path: str) -> None:
    import functools
    import importlib

    owner = importlib.import_module(module)
    *parents, name = path.split(".")
    for p in parents:
        owner = getattr(owner, p, None)
    f = getattr(owner, name, None) if owner is not None else None
    if f is None:
        return

    @functools.wraps(f)
    def timed(*args, **kwargs):
        c = time.process_time()
        try:
            return f(*args, **kwargs)
        finally:
            acc[stage] = acc.get(stage, 0.0) + time.process_time() - c

    setattr(owner, name, timed)


def child(episodes: int, sleep: bool = True, pregrasp_scale: float | None = None) -> dict:
    """This process's tree: CPU seconds per episode by stage, after one warm-up episode;
    sleep False: the grasps execute with every object awake (where the tree has the switch,
    `tasks.evaluation.grasping.EXECUTION_SLEEP`), for records comparable with a tree
    without it."""
    from tasks.evaluation import episode as ep
    from tasks.evaluation import grasping
    from tasks.evaluation.config import EvalConfig

    if hasattr(grasping, "EXECUTION_SLEEP"):
        grasping.EXECUTION_SLEEP = sleep
    if pregrasp_scale is not None and hasattr(grasping, "PREGRASP_SPEED_SCALE"):
        grasping.PREGRASP_SPEED_SCALE = pregrasp_scale

    acc: dict[str, float] = {}
    for stage, (module, path) in STAGES.items():
        _wrap(acc, stage, module, path)
    config = EvalConfig(estimators=("oracle", "rgbd"), grasp=True, clutter=5)
    ep.run_episode(config, 0)
    acc.clear()
    c, w = time.process_time(), time.perf_counter()
    records = []
    for i in range(1, 1 + episodes):
        records += ep.run_episode(config, i).records
    cpu, wall = time.process_time() - c, time.perf_counter() - w
    out = {k: v / episodes for k, v in acc.items()}
    out["episode"] = cpu / episodes
    out["other"] = out["episode"] - sum(out.get(k, 0.0) for k in TOP)
    plain = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    return {
        "cpu_s": out,
        "wall_s_per_episode": wall / episodes,
        "grasp_success": [r["grasp_success"] for r in records],
        "records_digest": hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[
            :16
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trees", default=".", help="source trees, comma-separated")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", help=f"results JSON (default {RESULTS})")
    parser.add_argument(
        "--no-sleep", action="store_true", help="grasps with every object awake (records as before)"
    )
    parser.add_argument(
        "--pregrasp-speed-scale",
        type=float,
        help="the pre-grasp move's speed factor, where a tree has it",
    )
    parser.add_argument(
        "--together",
        action="store_true",
        help="run the trees' processes at the same time each round (the same load on each)",
    )
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, not args.no_sleep, args.pregrasp_speed_scale)))
        return
    extra = ["--no-sleep"] if args.no_sleep else []
    if args.pregrasp_speed_scale is not None:
        extra += ["--pregrasp-speed-scale", str(args.pregrasp_speed_scale)]
    trees = args.trees.split(",")
    runs: dict[str, list[dict]] = {t: [] for t in trees}
    command = [sys.executable, str(Path(__file__).resolve()), "--child", str(args.episodes)]
    for r in range(args.rounds):
        # One tree after the other, or (--together) all at once, started in turns.
        order = trees if r % 2 == 0 or not args.together else trees[::-1]
        groups = [order] if args.together else [[t] for t in order]
        for group in groups:
            load = os.getloadavg()[0]
            procs = {}
            for tree in group:
                procs[tree] = subprocess.Popen(
                    command + extra, env=tree_env(tree), stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE, text=True,
                )  # fmt: skip
            for tree, proc in procs.items():
                stdout, stderr = proc.communicate()
                run = child_result(tree, proc.returncode, stdout, stderr)
                run["load_before"] = load
                runs[tree].append(run)
                print(
                    f"round {r} {tree}: {run['cpu_s']['episode']:.3f} CPU s/episode, "
                    f"load {load:.1f}, records {run['records_digest']}",
                    flush=True,
                )
    stages = list(STAGES) + ["other", "episode"]
    cols = [f"{t} r{i}" for t in trees for i in range(args.rounds)]
    print("\nCPU s per episode" + "".join(f"{c:>16}" for c in cols))
    for s in stages:
        cells = "".join(
            f"{run['cpu_s'].get(s, float('nan')):>16.3f}" for t in trees for run in runs[t]
        )
        print(f"{s:17}{cells}")
    path = Path(args.out) if args.out else RESULTS
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"episodes": args.episodes, "runs": runs}, indent=2) + "\n")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
