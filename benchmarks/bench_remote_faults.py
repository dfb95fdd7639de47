"""A served estimator killed twice during an evaluation: every episode recorded once, those
whose estimate fell in a down time failed with the reason, the rest equal to in process.

    python benchmarks/bench_remote_faults.py                  # 40 episodes, killed at 10 and 24
    python benchmarks/bench_remote_faults.py --episodes 20 --kills 5 12 --down 3

Serves examples/my_estimator.py's CentroidEstimator (cheap: the episode's time is the
scene's) with `boxgrasp serve` and runs `boxgrasp eval --estimator
my_estimator:CentroidEstimator,ws://127.0.0.1:P --no-grasp` in its own process: the same
estimator in process is the uninterrupted run, episode by episode. When the run's
episodes.jsonl holds K episodes (each of --kills), the server is killed (SIGKILL, a crash);
it is started again on the same port --down episodes later. Prints the count of episodes
recorded (and recorded twice), the remote estimates that failed and why, and whether every
other remote estimate equals the in-process one bit for bit; writes
benchmarks/results/bench_remote_faults.json.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from _cli import BadArgument, Parser, at_least, user_errors, write_result

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
PLUGIN = "my_estimator:CentroidEstimator"


def _env() -> dict:
    path = f"{ROOT}:{ROOT / 'examples'}:{os.environ.get('PYTHONPATH', '')}"
    return {**os.environ, "PYTHONPATH": path}


def _serve(port: int) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", "serve", PLUGIN, "--port", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=_env(),
    )  # fmt: skip
    line = proc.stdout.readline()
    if not line.startswith("serving "):
        proc.kill()
        raise BadArgument(f"boxgrasp serve did not start on port {port}: {line.strip()!r}")
    return proc


def _episodes_done(path: Path) -> int:
    """Episodes in the run's episodes.jsonl (whole lines only: the run may be writing one)."""
    if not path.is_file():
        return 0
    done = set()
    for line in path.read_text().split("\n")[:-1]:  # the last piece is not yet a whole line
        try:
            done.add(json.loads(line)["episode"])
        except (ValueError, KeyError, TypeError):
            pass
    return len(done)


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=40, help="episodes (40)")
    p.add_argument("--kills", type=int, nargs="+", default=[10, 24], help="kill at K episodes")
    p.add_argument("--down", type=int, default=3, help="episodes the server stays down (3)")
    p.add_argument("--seed", type=int, default=0, help="run seed (0)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_remote_faults.json")
    args = p.parse_args(argv)
    at_least(1, episodes=args.episodes, down=args.down)
    at_least(0, seed=args.seed)
    if sorted(args.kills) != args.kills or any(k >= args.episodes for k in args.kills):
        raise BadArgument("--kills must be increasing episode counts under --episodes")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"ws://127.0.0.1:{port}"
    t_start = time.perf_counter()
    events: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        server = _serve(port)
        run = subprocess.Popen(
            [sys.executable, "-m", "tasks.cli", "eval", "--estimator", f"{PLUGIN},{url}",
             "--episodes", str(args.episodes), "--seed", str(args.seed), "--no-grasp",
             "--quiet", "--overlays", "0", "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(),
        )  # fmt: skip
        plan = [(k, "kill") for k in args.kills] + [(k + args.down, "start") for k in args.kills]
        plan.sort()
        try:
            while run.poll() is None:  # (a crash here kills the run too: finally below)
                done = _episodes_done(out / "episodes.jsonl")
                while plan and done >= plan[0][0]:
                    _, action = plan.pop(0)
                    if action == "kill" and server is not None:
                        server.kill()
                        server.wait()
                        server.stdout.close()
                        server = None
                    elif action == "start" and server is None:
                        server = _serve(port)
                    events.append({"episodes_done": done, "action": action})
                    print(f"after {done} episodes: server {action}", flush=True)
                time.sleep(0.2)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
            if server is not None:
                server.kill()
                server.wait()
                server.stdout.close()
        log = run.stdout.read()
        run.stdout.close()
        if run.returncode != 0:
            raise BadArgument(f"the eval run failed ({run.returncode}): {log.strip()[-300:]}")
        records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    counts = Counter((r["episode"], r["estimator"]) for r in records)
    local = {r["episode"]: r for r in records if r["estimator"] == PLUGIN}
    remote = {r["episode"]: r for r in records if r["estimator"] == url}
    failed = sorted(e for e, r in remote.items() if r["failure"] is not None)
    reasons = Counter(remote[e]["failure"].split(" (")[0].split(";")[0] for e in failed)
    equal = sum(
        local[e]["T_cam_obj_est"] == r["T_cam_obj_est"]
        for e, r in remote.items()
        if r["failure"] is None and e in local
    )
    summary = {
        "episodes": args.episodes,
        "recorded_episodes": len({e for e, _ in counts}),
        "recorded_twice": sum(1 for n in counts.values() if n > 1),
        "remote_failed": len(failed),
        "remote_failed_episodes": failed,
        "failure_reasons": dict(reasons),
        "remote_ok": len(remote) - len(failed),
        "remote_ok_equal_to_local": int(equal),
        "local_failed": sum(r["failure"] is not None for r in local.values()),
        "events": events,
    }
    print()
    for key in ("episodes", "recorded_episodes", "recorded_twice", "remote_failed",
                "remote_ok", "remote_ok_equal_to_local", "local_failed"):  # fmt: skip
        print(f"{key:<28}{summary[key]:>6}")
    print(f"failed episodes: {failed}")
    for reason, n in reasons.items():
        print(f"  {n} x {reason}")
    write_result(
        args.out,
        {
            "command": " ".join(["python", *sys.argv]),
            "load_average": os.getloadavg(),
            "elapsed_s": time.perf_counter() - t_start,
            "summary": summary,
        },
    )


if __name__ == "__main__":
    with user_errors():
        main()
