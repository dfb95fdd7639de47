"""Soak: a long `boxgrasp eval` and long runs of the envs, with memory, file descriptors,
threads and MuJoCo warnings watched (issue 22, part 1).

Run: python benchmarks/bench_soak.py [--episodes 2000] [--workers 2] [--pick-steps 100000]
         [--grasp-resets 2000] [--sample-s 60] [--out DIR]
The full soak above takes a few hours on a loaded 2-core machine (eval 2,000 episodes with
grasps at ~35-60 a minute, Pick-v0 at ~80 steps/s, GraspPose-v0 at ~2 resets and grasps a
second); `--episodes 100 --pick-steps 5000 --grasp-resets 50 --sample-s 10` is a short one.
Prints a table and writes benchmarks/results/bench_soak.json.

Eval: `boxgrasp eval --estimator oracle,matching` (poses and grasps, 640x480, 5-object
clutter) in its own process group, and every --sample-s seconds the resident memory of the
parent and of each worker, the parent's open file descriptors and threads, and the episodes
recorded. Memory growth is the last sample against the first after warm-up (--warmup, a
share of the episodes or steps: 0.3), per process; throughput is episodes a minute over the
first and second half of the run after warm-up. After the run: its exit code, episodes
recorded once, errors, and whether any process of its group is left.

Envs: in this process, `Pick-v0` stepped with random actions from its action space (a reset
when an episode ends) and `GraspPose-v0` reset and stepped with a random valid grasp (its
action space's sample); resident memory sampled as they go, MuJoCo's warning counters
(`MjData.warning`) summed before every reset, Python warnings counted, and this process's file
descriptors and threads (native ones, from /proc) counted before the envs are made and after
they are closed.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
from _cli import Parser, at_least, user_errors
from _proc import children, group_members, open_fds, rss_mb, threads

import tasks  # noqa: F401  (registers the envs; imported before the first count of fds)

RESULTS = Path(__file__).parent / "results" / "bench_soak.json"
REPO = Path(__file__).resolve().parents[1]


def recorded_episodes(log: Path) -> int:
    """Episodes with every line in `log` (cheap: counts lines per episode)."""
    if not log.exists():
        return 0
    counts: dict[int, int] = {}
    need: dict[int, int] = {}
    for line in log.read_bytes().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        counts[row["episode"]] = counts.get(row["episode"], 0) + 1
        need[row["episode"]] = row["n_records"]
    return sum(counts[e] == need[e] for e in counts)


def growth(samples: list[dict], key: str, start: int) -> dict | None:
    """Resident memory of process `key` at the first sample from index `start` on and at the
    last, and the growth between them in percent."""
    values = [s["rss_mb"][key] for s in samples[start:] if s["rss_mb"].get(key) is not None]
    if len(values) < 2:
        return None
    return {
        "after_warmup_mb": round(values[0], 1),
        "last_mb": round(values[-1], 1),
        "max_mb": round(max(values), 1),
        "growth_pct": round(100 * (values[-1] - values[0]) / values[0], 1),
    }


def soak_eval(
    episodes: int, workers: int, seed: int, sample_s: float, warmup: float, out: Path
) -> dict:
    """Run the eval in its own process group and watch it (see the module docstring)."""
    cmd = [
        sys.executable, "-m", "tasks.cli", "eval", "--estimator", "oracle,matching",
        "--episodes", str(episodes), "--workers", str(workers), "--seed", str(seed),
        "--overlays", "2", "--quiet", "--out", str(out),
    ]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    )
    samples = []
    worker_pids: set[int] = set()
    log = out / "episodes.jsonl"
    while proc.poll() is None:
        time.sleep(sample_s)
        if proc.poll() is not None:
            break
        kids = [c for c in children(proc.pid) if rss_mb(c) is not None]
        worker_pids |= set(kids)
        rss = {"parent": rss_mb(proc.pid)}
        for i, pid in enumerate(sorted(kids)):
            rss[f"child {i}"] = rss_mb(pid)
        try:
            fds, n_threads = open_fds(proc.pid), threads(proc.pid)
        except OSError:
            break
        samples.append(
            {
                "t_s": round(time.monotonic() - t0, 1),
                "episodes": recorded_episodes(log),
                "rss_mb": rss,
                "parent_fds": fds,
                "parent_threads": n_threads,
            }
        )
        s = samples[-1]
        print(
            f"  {s['t_s']:7.0f} s  {s['episodes']:5d} episodes  "
            + "  ".join(f"{k} {v:.0f} MB" for k, v in rss.items() if v is not None)
            + f"  fds {fds}  threads {n_threads}",
            flush=True,
        )
    stdout, stderr = proc.communicate()
    wall_s = time.monotonic() - t0
    time.sleep(1.0)
    left = group_members(proc.pid)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    lines = log.read_text().splitlines() if log.exists() else []
    rows = [json.loads(x) for x in lines]
    errors = out / "errors.jsonl"
    warm = next((i for i, s in enumerate(samples) if s["episodes"] >= warmup * episodes), None)
    result = {
        "command": " ".join(["boxgrasp", *cmd[3:]]),
        "exit_code": proc.returncode,
        "stderr_tail": stderr.decode(errors="replace").strip().splitlines()[-3:],
        "wall_s": round(wall_s, 1),
        "episodes_recorded": len({r["episode"] for r in rows}),
        "lines": len(lines),
        "episodes_with_error": len({r["episode"] for r in rows if r.get("error")}),
        "attempts_failed": len(errors.read_text().splitlines()) if errors.exists() else 0,
        "worker_pids_seen": len(worker_pids),
        "processes_left": len(left),
        "samples": samples,
    }
    if warm is not None:
        keys = sorted({k for s in samples[warm:] for k in s["rss_mb"]})
        result["memory"] = {k: growth(samples, k, warm) for k in keys}
        after = samples[warm:]
        if len(after) >= 3:
            mid = len(after) // 2
            halves = (after[: mid + 1], after[mid:])
            result["episodes_per_min"] = [
                round(60 * (h[-1]["episodes"] - h[0]["episodes"]) / (h[-1]["t_s"] - h[0]["t_s"]), 1)
                for h in halves
            ]
        result["parent_fds"] = [after[0]["parent_fds"], after[-1]["parent_fds"]]
        result["parent_threads"] = [after[0]["parent_threads"], after[-1]["parent_threads"]]
    return result


def mujoco_warnings(env) -> dict[str, int]:  # noqa: ANN001 (a gymnasium env)
    """MuJoCo's warning counts in the env's current MjData, by warning name."""
    sim = getattr(env.unwrapped, "sim", None)
    if sim is None:
        return {}
    out = {}
    for i in range(int(mujoco.mjtWarning.mjNWARNING)):
        n = int(sim.data.warning[i].number)
        if n:
            out[mujoco.mjtWarning(i).name] = n
    return out


def soak_env(
    env_id: str, steps: int, reset_every_step: bool, seed: int, sample_every: int, warmup: float
) -> dict:
    """Step (or reset and step) env `env_id` with random actions; memory and warnings."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    found: dict[str, int] = {}

    def count(w: dict[str, int]) -> None:
        for k, v in w.items():
            found[k] = found.get(k, 0) + v

    samples = []
    t0 = time.monotonic()
    env.reset(seed=seed)
    for i in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if reset_every_step or terminated or truncated:
            count(mujoco_warnings(env))
            env.reset()
        if (i + 1) % sample_every == 0 or i + 1 == steps:
            samples.append(
                {
                    "step": i + 1,
                    "t_s": round(time.monotonic() - t0, 1),
                    "rss_mb": rss_mb(os.getpid()),
                }
            )
            print(f"  {env_id} {i + 1:7d}  {samples[-1]['rss_mb']:.0f} MB", flush=True)
    count(mujoco_warnings(env))
    env.close()
    warm = min(int(warmup * len(samples)), len(samples) - 1)
    first, last = samples[warm]["rss_mb"], samples[-1]["rss_mb"]
    return {
        "steps": steps,
        "resets": "every step" if reset_every_step else "at episode end",
        "wall_s": round(time.monotonic() - t0, 1),
        "per_s": round(steps / (time.monotonic() - t0), 1),
        "rss_after_warmup_mb": round(first, 1),
        "rss_last_mb": round(last, 1),
        "growth_pct": round(100 * (last - first) / first, 1),
        "mujoco_warnings": found,
        "samples": samples,
    }


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2000, help="eval episodes (2000)")
    parser.add_argument("--workers", type=int, default=2, help="eval workers (2)")
    parser.add_argument("--pick-steps", type=int, default=100_000, help="Pick-v0 steps")
    parser.add_argument("--grasp-resets", type=int, default=2000, help="GraspPose-v0 resets")
    parser.add_argument("--sample-s", type=float, default=60.0, help="eval sampling period, s")
    parser.add_argument(
        "--warmup", type=float, default=0.3, help="share of each run taken as warm-up (0.3)"
    )
    parser.add_argument("--seed", type=int, default=22)
    parser.add_argument("--out", type=Path, default=None, help="eval folder (a temporary one)")
    args = parser.parse_args()
    at_least(0, pick_steps=args.pick_steps, grasp_resets=args.grasp_resets)
    at_least(0, episodes=args.episodes, seed=args.seed)
    at_least(1, workers=args.workers)
    if not 0 <= args.warmup < 1:
        parser.error(f"--warmup must be a share in [0, 1), got {args.warmup}")
    if not args.sample_s > 0:
        parser.error(f"--sample-s must be > 0, got {args.sample_s}")
    result: dict = {"argv": sys.argv[1:]}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    if args.episodes:
        with tempfile.TemporaryDirectory() as tmp:
            out = args.out if args.out is not None else Path(tmp) / "soak"
            print(f"eval: {args.episodes} episodes, {args.workers} workers, into {out}")
            result["eval"] = soak_eval(
                args.episodes, args.workers, args.seed, args.sample_s, args.warmup, out
            )
        RESULTS.write_text(json.dumps(result, indent=1) + "\n")  # kept if the envs fail

    fds0, threads0 = open_fds(), threads()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for name, env_id, steps, every_step in (
            ("pick", "tasks:boxgrasp/Pick-v0", args.pick_steps, False),
            ("grasp_pose", "tasks:boxgrasp/GraspPose-v0", args.grasp_resets, True),
        ):
            if steps:
                result[name] = soak_env(
                    env_id, steps, every_step, args.seed, max(steps // 20, 1), args.warmup
                )
    gc.collect()
    result["envs_process"] = {
        "fds_before": fds0,
        "fds_after": open_fds(),
        "threads_before": threads0,
        "threads_after": threads(),
        "python_warnings": sorted({f"{w.category.__name__}: {w.message}" for w in caught}),
    }
    print_table(result)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    print(f"\nwrote {RESULTS}")


def print_table(result: dict) -> None:
    """The measured figures, one a line."""
    rows = eval_rows(result["eval"]) if "eval" in result else []
    for name in ("pick", "grasp_pose"):
        if name in result:
            r = result[name]
            rss = f"{r['rss_after_warmup_mb']} -> {r['rss_last_mb']} MB ({r['growth_pct']:+} %)"
            rows += [
                (f"{name}: steps, per s", f"{r['steps']}, {r['per_s']}"),
                (f"{name}: RSS after warm-up, last", rss),
                (f"{name}: MuJoCo warnings", r["mujoco_warnings"] or "none"),
            ]
    p = result["envs_process"]
    rows += [
        ("envs: fds before / after", f"{p['fds_before']} / {p['fds_after']}"),
        ("envs: threads before / after", f"{p['threads_before']} / {p['threads_after']}"),
        ("envs: Python warnings", len(p["python_warnings"])),
    ]
    print()
    for label, value in rows:
        print(f"{label:<36}{value}")


def eval_rows(e: dict) -> list[tuple[str, object]]:
    """The table's rows of the eval soak."""
    rows = [
        ("eval", e["command"]),
        ("exit code", e["exit_code"]),
        ("wall", f"{e['wall_s']:.0f} s"),
        ("episodes recorded (lines)", f"{e['episodes_recorded']} ({e['lines']})"),
        ("episodes with an error", e["episodes_with_error"]),
        ("attempts that failed", e["attempts_failed"]),
        ("child processes seen (workers, tracker)", e["worker_pids_seen"]),
        ("processes left after exit", e["processes_left"]),
    ]
    if "episodes_per_min" in e:
        rows.append(("episodes/min, 1st / 2nd half", " / ".join(map(str, e["episodes_per_min"]))))
    for k, g in (e.get("memory") or {}).items():
        if g is not None:
            rss = f"{g['after_warmup_mb']} -> {g['last_mb']} MB ({g['growth_pct']:+} %)"
            rows.append((f"RSS {k}, after warm-up -> last", rss))
    if "parent_fds" in e:
        rows.append(
            ("parent fds, threads (warm, end)", f"{e['parent_fds']}, {e['parent_threads']}")
        )
    return rows


if __name__ == "__main__":
    with user_errors():
        main()
