"""The remote estimator's cost: ms per estimate in process against over loopback, side by side.

    python benchmarks/bench_remote.py                 # 10 evaluation scenes, 640 x 480, rgbd
    python benchmarks/bench_remote.py --episodes 30 --rounds 3 --estimator rgbd
    python benchmarks/bench_remote.py --estimator my_estimator:CentroidEstimator --rounds 30
    python benchmarks/bench_remote.py --transport tcp     # the same messages on plain TCP

Serves --estimator with `boxgrasp serve` in its own process on 127.0.0.1 and builds the same
estimator here. On each evaluation scene (the queries and registrations `boxgrasp eval`
draws, as `bench_rgbd.py` makes them: 640 x 480 RGB-D, 5 references at 256 px) it registers
the object over the wire once (the registration's transfer: its round trip minus the
server's own time), then estimates the query --rounds times in turn in process and over the
wire. The overhead of a remote call is its round trip minus the server's own estimate time
(the estimator's timings "total", measured in the server); the wall times of both are
printed beside it, and whether the poses are equal bit for bit. The overhead's stages: the
client's (`RemoteEstimator` timings "remote_encode", "remote_send", "remote_wait",
"remote_decode") and the server's decoding and checking of the query (its handling time
minus the estimator's); and the CPU of each side (the client's process time per call; the
server's from /proc, a mean over the calls), since on a loaded machine wall time is mostly
waiting for a core. Prints a table, writes benchmarks/results/bench_remote.json.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _cli import (
    BadArgument,
    Parser,
    add_episode_args,
    at_least,
    check_episode_args,
    user_errors,
    write_result,
)
from bench_rgbd import evaluation_query, reference_views

from perception.estimators.base import make_estimator
from perception.remote.client import RemoteEstimator
from tasks.evaluation.config import EvalConfig

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
EXAMPLES = ROOT / "examples"  # --estimator my_estimator:CentroidEstimator: the transport alone


def _serve(name: str, transport: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", "serve", name, "--port", "0", "--transport",
         transport],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env={**os.environ, "PYTHONPATH": f"{ROOT}:{os.environ.get('PYTHONPATH', '')}:{EXAMPLES}"},
    )  # fmt: skip
    line = proc.stdout.readline()
    if not line.startswith("serving "):
        proc.kill()
        raise BadArgument(f"boxgrasp serve {name} did not start: {line.strip()!r}")
    return proc, line.split(" on ", 1)[1].split()[0]


def _cpu_ms(pid: int) -> float:
    """CPU milliseconds (user + system, all threads) process `pid` has used (Linux: clock
    ticks of 10 ms, so only a sum over many calls means anything); NaN elsewhere."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) * 1e3 / os.sysconf("SC_CLK_TCK")


STAGES = ("remote_encode", "remote_send", "remote_wait", "remote_decode")


def _stats(values: list[float]) -> dict:
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "n": len(a)}


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--estimator", default="rgbd", help="the estimator served and local (rgbd)")
    add_episode_args(p, episodes=10)
    p.add_argument("--rounds", type=int, default=3, help="estimates per scene and side (3)")
    p.add_argument("--transport", choices=("ws", "tcp"), default="ws", help="(ws)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_remote.json")
    args = p.parse_args(argv)
    check_episode_args(args)
    at_least(1, rounds=args.rounds)
    if args.out.is_dir():
        raise BadArgument(f"--out {args.out} is a folder; give a .json file")
    sys.path.append(str(EXAMPLES))
    local = make_estimator(args.estimator)  # an unknown name fails here, before the server
    cfg = EvalConfig(
        estimators=(args.estimator,), episodes=args.episodes, seed=args.seed,
        visible=tuple(args.visible), grasp=False,
    )  # fmt: skip
    t_start = time.perf_counter()
    proc, url = _serve(args.estimator, args.transport)
    rows, equal = [], 0
    server_cpu = [0.0, 0]  # the server's CPU ms over the remote estimates, their number
    load_start = os.getloadavg()
    try:
        remote = RemoteEstimator(url, timeout_s=120.0, register_timeout_s=120.0)
        for i in range(args.episodes):
            asset, query, _, _, seed = evaluation_query(cfg, i)
            if query is None:
                continue
            views, record = reference_views(cfg, asset, seed)
            rec = record.with_features(local.feature_key, local.prepare(views, record))
            rec_remote = record.with_features(remote.feature_key, remote.prepare(views, record))
            register_ms = remote.register(rec_remote)
            row = {
                "episode": i,
                "query_mb": (query.rgb.nbytes + query.depth.nbytes + query.detection.mask.nbytes)
                / 2**20,
                "register_ms": register_ms,
                "register_server_ms": remote.last_register_ms,
                "local_ms": [],
                "remote_ms": [],
                "server_ms": [],
                "handler_ms": [],
                **{f"{k}_ms": [] for k in STAGES},
                "local_cpu_ms": [],
                "remote_client_cpu_ms": [],
            }
            same = True
            for _ in range(args.rounds):
                t, c = time.perf_counter(), time.process_time()
                a = local.estimate(query, rec)
                row["local_ms"].append(1e3 * (time.perf_counter() - t))
                row["local_cpu_ms"].append(1e3 * (time.process_time() - c))
                s0 = _cpu_ms(proc.pid)
                t, c = time.perf_counter(), time.process_time()
                b = remote.estimate(query, rec_remote)
                row["remote_ms"].append(1e3 * (time.perf_counter() - t))
                row["remote_client_cpu_ms"].append(1e3 * (time.process_time() - c))
                server_cpu[0] += _cpu_ms(proc.pid) - s0
                server_cpu[1] += 1
                row["server_ms"].append(b.timings_ms["server_total"])
                row["handler_ms"].append(b.timings_ms.get("server_handler", np.nan))
                for k in STAGES:
                    row[f"{k}_ms"].append(b.timings_ms.get(k, np.nan))
                same &= a.ok == b.ok and (
                    not a.ok or bool(np.array_equal(a.T_cam_obj, b.T_cam_obj))
                )
            row["equal_poses"] = same
            equal += same
            rows.append(row)
            print(
                f"episode {i:3d}: local {np.median(row['local_ms']):7.1f} ms, remote "
                f"{np.median(row['remote_ms']):7.1f} ms (server {np.median(row['server_ms']):7.1f}"
                f"), register {register_ms:6.1f} ms (server {remote.last_register_ms:6.1f}), "
                f"{'equal' if same else 'DIFFERENT'}",
                flush=True,
            )
        remote.close()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    if not rows:
        raise BadArgument("no scene had a visible target; raise --episodes")
    pairs = [
        (r, s, h)
        for row in rows
        for r, s, h in zip(row["remote_ms"], row["server_ms"], row["handler_ms"], strict=True)
    ]
    overhead = [r - s for r, s, _ in pairs]
    wire = [r - h for r, _, h in pairs]  # the transport alone: no decoding, no estimator
    transfer = [row["register_ms"] - row["register_server_ms"] for row in rows]
    flat = {k: [v for row in rows for v in row[k]] for k in rows[0] if isinstance(rows[0][k], list)}
    server_side = [h - s for _, s, h in pairs]  # decoding and checking the query, the reply
    summary = {
        "local_ms": _stats([v for row in rows for v in row["local_ms"]]),
        "remote_ms": _stats([v for row in rows for v in row["remote_ms"]]),
        "server_ms": _stats([v for row in rows for v in row["server_ms"]]),
        "overhead_ms": _stats(overhead),
        "transport_ms": _stats(wire),
        "register_ms": _stats([row["register_ms"] for row in rows]),
        "register_transfer_ms": _stats(transfer),
        **{f"{k}_ms": _stats(flat[f"{k}_ms"]) for k in STAGES},
        "server_decode_check_ms": _stats(server_side),
        "local_cpu_ms": _stats(flat["local_cpu_ms"]),
        "remote_client_cpu_ms": _stats(flat["remote_client_cpu_ms"]),
        # the server's CPU per remote estimate (the estimator's included): a mean, from ticks
        "server_cpu_ms_mean": server_cpu[0] / max(server_cpu[1], 1),
        "equal_scenes": equal,
        "scenes": len(rows),
        "query_mb": float(np.median([row["query_mb"] for row in rows])),
    }
    print()
    print(f"{'':<28}{'median ms':>12}{'p90 ms':>10}")
    for key, label in [
        ("local_ms", "estimate in process"),
        ("remote_ms", "estimate over loopback"),
        ("server_ms", "  of which the server's"),
        ("overhead_ms", "remote overhead"),
        ("transport_ms", "  of which transport"),
        ("remote_encode_ms", "    client: msgpack"),
        ("remote_send_ms", "    client: frame + write"),
        ("remote_wait_ms", "    client: wait for reply"),
        ("remote_decode_ms", "    client: decode reply"),
        ("server_decode_check_ms", "    server: decode + check"),
        ("register_ms", "registration (5 refs)"),
        ("register_transfer_ms", "  of which transfer"),
        ("local_cpu_ms", "CPU in process"),
        ("remote_client_cpu_ms", "CPU remote, client"),
    ]:
        s = summary[key]
        print(f"{label:<28}{s['median']:>12.2f}{s['p90']:>10.2f}")
    print(f"{'CPU remote, server (mean)':<28}{summary['server_cpu_ms_mean']:>12.2f}")
    mb = summary["query_mb"]
    print(f"poses equal bit for bit on {equal} / {len(rows)} scenes; query {mb:.2f} MB")
    result = {
        "command": " ".join(["python", *sys.argv]),
        "load_average": os.getloadavg(),
        "load_average_start": load_start,
        "elapsed_s": time.perf_counter() - t_start,
        "estimator": args.estimator,
        "transport": args.transport,
        "summary": summary,
        "rows": rows,
    }
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
