"""CPU seconds of the eval's scene building, per source tree (issue 35): less sensitive to a
shared machine's load than wall time.

Run: python benchmarks/bench_scene_cpu.py --objects DIR --trees TREE1,TREE2 [--case occluded]
         [--scenes 6] [--rounds 2]
For each round and tree (alternating), a process with that tree first on PYTHONPATH builds the
scenes of episodes 1..--scenes of `boxgrasp eval` (after episode 0, which loads the objects and
compiles their meshes or the pool), case occluded (visible 0.1-0.5, clutter 6), visible
(0.9-1.0, clutter 5) or procedural (clutter 5), 640x480, seed 0, and reports each scene's CPU
seconds (`time.process_time`: every thread of the process, the software rasteriser's
included) and wall seconds. Prints a line per round and tree; writes
benchmarks/results/bench_scene_cpu.json (or --out).

--lockstep: one process per tree kept for the whole run, the trees taking turns scene by
scene (episode i on every tree, then episode i + 1), so a load that moves during the run
moves under every tree alike; also counts the scenes whose target and visible fraction are
those of the first tree.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _cli import Parser, at_least, user_errors
from _trees import run_child, tree_env

RESULTS = Path(__file__).parent / "results" / "bench_scene_cpu.json"
CASES = {
    "occluded": dict(visible=(0.1, 0.5), clutter=6),
    "visible": dict(visible=(0.9, 1.0), clutter=5),
    "procedural": dict(clutter=5),
}


def child(case: str, objects: str, n: int) -> dict:
    from tasks.evaluation import episode as ep
    from tasks.evaluation.config import EvalConfig, episode_seed

    source = "procedural" if case == "procedural" else objects
    config = EvalConfig(objects=source, estimators=("rgbd",), grasp=False, **CASES[case])
    ep._build_scene(config, episode_seed(config.seed, 0))
    cpu, wall = [], []
    for i in range(1, n + 1):
        c, w = time.process_time(), time.perf_counter()
        ep._build_scene(config, episode_seed(config.seed, i))
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return {"cpu_s": cpu, "wall_s": wall, "load": os.getloadavg()[0]}


def lockstep_child(case: str, objects: str) -> None:
    """Build episode i's scene for each i read from stdin; print its CPU and wall seconds,
    target and visible fraction as a JSON line (the first line: "ready", after episode 0)."""
    from tasks.evaluation import episode as ep
    from tasks.evaluation.config import EvalConfig, episode_seed

    source = "procedural" if case == "procedural" else objects
    config = EvalConfig(objects=source, estimators=("rgbd",), grasp=False, **CASES[case])
    ep._build_scene(config, episode_seed(config.seed, 0))
    print("ready", flush=True)
    for line in sys.stdin:
        c, w = time.process_time(), time.perf_counter()
        scene = ep._build_scene(config, episode_seed(config.seed, int(line)))
        cpu, wall = time.process_time() - c, time.perf_counter() - w
        fraction = scene.meta.get("target_visible_fraction")
        print(json.dumps([cpu, wall, scene.target, fraction]), flush=True)


def lockstep(case: str, objects: str, trees: list[str], n: int) -> list[dict]:
    """Episodes 1..n on every tree, the trees taking turns scene by scene."""
    procs = []
    for tree in trees:
        env = tree_env(tree)
        cmd = [
            sys.executable, str(Path(__file__).resolve()), "--child", "--lockstep",
            "--case", case, "--objects", objects, "--trees", tree,
        ]  # fmt: skip
        pipes = dict(stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        procs.append(subprocess.Popen(cmd, env=env, **pipes))
    for tree, proc in zip(trees, procs, strict=True):
        if proc.stdout.readline().strip() != "ready":
            raise SystemExit(f"{tree} failed to start")
    load = os.getloadavg()[0]
    rows: dict[str, list] = {t: [] for t in trees}
    for i in range(1, n + 1):
        for tree, proc in zip(trees, procs, strict=True):
            proc.stdin.write(f"{i}\n")
            proc.stdin.flush()
            rows[tree].append(json.loads(proc.stdout.readline()))
    for proc in procs:
        proc.stdin.close()
        proc.wait()
    runs, first = [], rows[trees[0]]
    for tree in trees:
        same = sum(a[2:] == b[2:] for a, b in zip(first, rows[tree], strict=True))
        run = {
            "tree": tree, "cpu_s": [r[0] for r in rows[tree]], "wall_s": [r[1] for r in rows[tree]],
            "load": load, "load_after": os.getloadavg()[0], "same_as_first": same,
        }  # fmt: skip
        runs.append(run)
        print(
            f"{case:10} {tree:30} lockstep: cpu median {statistics.median(run['cpu_s']):.3f} s "
            f"(mean {statistics.mean(run['cpu_s']):.3f}), wall median "
            f"{statistics.median(run['wall_s']):.3f} s, load {load:.1f} -> "
            f"{run['load_after']:.1f}, target and fraction as {trees[0]}: {same}/{n}",
            flush=True,
        )
    return runs


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", required=True, help="a folder of objects")
    parser.add_argument("--trees", required=True, help="source trees, comma-separated")
    parser.add_argument("--case", choices=sorted(CASES), default="occluded")
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default=str(RESULTS))
    parser.add_argument("--lockstep", action="store_true", help="trees take turns per scene")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child and args.lockstep:
        lockstep_child(args.case, args.objects)
        return
    if args.child:
        print(json.dumps(child(args.case, args.objects, args.scenes)))
        return
    with user_errors():
        at_least(1, scenes=args.scenes, rounds=args.rounds)
    if not Path(args.objects).is_dir():
        parser.error(f"--objects: not a folder: {args.objects}")
    for tree in args.trees.split(","):
        if not (Path(tree) / "scenes").is_dir():
            parser.error(f"--trees: {tree} is not a boxgrasp source tree (no scenes/)")
    if args.lockstep:
        runs = lockstep(args.case, args.objects, args.trees.split(","), args.scenes)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        result = {"case": args.case, "lockstep": True, "runs": runs}
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
        return
    runs = []
    for r in range(args.rounds):
        for tree in args.trees.split(","):
            cmd = [
                sys.executable, str(Path(__file__).resolve()), "--child", "--case", args.case,
                "--objects", args.objects, "--trees", tree, "--scenes", str(args.scenes),
            ]  # fmt: skip
            run = run_child(tree, cmd)
            run.update(tree=tree, round=r + 1)
            runs.append(run)
            print(
                f"{args.case:10} {tree:30} round {r + 1}: cpu median "
                f"{statistics.median(run['cpu_s']):.3f} s, wall median "
                f"{statistics.median(run['wall_s']):.3f} s, load {run['load']:.1f}",
                flush=True,
            )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"case": args.case, "runs": runs}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
