"""The remote call's overhead, this checkout against another commit's, interleaved in one run.

    git archive main | tar -x -C /tmp/base     # the commit to compare against
    python benchmarks/bench_remote_ab.py --baseline /tmp/base
    python benchmarks/bench_remote_ab.py --baseline /tmp/base --estimator rgbd --rounds 10

On a shared machine the load changes from one minute to the next, so two runs of
`bench_remote.py` minutes apart compare the load as much as the code. This serves the
estimator four times (this checkout's `boxgrasp serve` and the baseline's, each on ws and
tcp), builds the client of each (the baseline's `perception/remote/client.py` and
`protocol.py` loaded from its folder), and on each round estimates one evaluation query
(640 x 480 RGB-D, as `bench_remote.py` draws it) in process and through the four, in an
order that rotates from round to round. Overhead: the round trip minus the server's own
estimate time. Prints a table, writes benchmarks/results/bench_remote_ab.json.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _cli import BadArgument, Parser, at_least, user_errors, write_result
from bench_remote import EXAMPLES, ROOT, _cpu_ms, _stats
from bench_rgbd import evaluation_query, reference_views

from perception.estimators.base import make_estimator
from perception.remote.client import RemoteEstimator
from tasks.evaluation.config import EvalConfig

RESULTS = Path(__file__).parent / "results"


def _baseline_client(folder: Path) -> type:
    """The RemoteEstimator class of the checkout in `folder` (its protocol.py with it)."""
    remote = folder / "perception" / "remote"
    spec = importlib.util.spec_from_file_location("baseline_protocol", remote / "protocol.py")
    protocol = importlib.util.module_from_spec(spec)
    sys.modules["baseline_protocol"] = protocol
    spec.loader.exec_module(protocol)
    source = (remote / "client.py").read_text()
    source = source.replace(
        "from perception.remote.protocol import", "from baseline_protocol import"
    )
    client = type(sys)("baseline_client")
    client.__file__ = str(remote / "client.py")
    sys.modules["baseline_client"] = client
    exec(compile(source, client.__file__, "exec"), client.__dict__)  # noqa: S102
    return client.RemoteEstimator


def _serve(root: Path, name: str, transport: str) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONPATH": f"{root}:{EXAMPLES}"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", "serve", name, "--port", "0", "--transport",
         transport],
        cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
    )  # fmt: skip
    line = proc.stdout.readline()
    if not line.startswith("serving "):
        proc.kill()
        raise BadArgument(f"{root}: boxgrasp serve {name} did not start: {line.strip()!r}")
    return proc, line.split(" on ", 1)[1].split()[0]


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", type=Path, required=True, help="a checkout to compare with")
    p.add_argument("--estimator", default="my_estimator:CentroidEstimator",
                   help="served by both (my_estimator:CentroidEstimator: 1 ms, the transport "
                   "alone)")  # fmt: skip
    p.add_argument("--scenes", type=int, default=2, help="evaluation scenes (2)")
    p.add_argument("--rounds", type=int, default=40, help="estimates per scene and side (40)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_remote_ab.json")
    args = p.parse_args(argv)
    at_least(1, rounds=args.rounds, scenes=args.scenes)
    base = args.baseline.resolve()
    if not (base / "perception" / "remote" / "client.py").is_file():
        raise BadArgument(f"--baseline {base} holds no perception/remote/client.py")
    sys.path.append(str(EXAMPLES))
    local = make_estimator(args.estimator)
    Baseline = _baseline_client(base)
    cfg = EvalConfig(estimators=("rgbd",), episodes=args.scenes, grasp=False)
    t_start, load_start = time.perf_counter(), os.getloadavg()
    sides: dict[str, dict] = {}
    try:
        for label, root, cls in (("this", ROOT, RemoteEstimator), ("baseline", base, Baseline)):
            for transport in ("ws", "tcp"):
                proc, url = _serve(root, args.estimator, transport)
                sides[f"{label} {transport}"] = {
                    "proc": proc, "client": cls(url, timeout_s=120, register_timeout_s=120),
                    "overhead_ms": [], "wall_ms": [], "client_cpu_ms": [], "server_cpu": [0, 0],
                }  # fmt: skip
        local_ms = []
        for i in range(args.scenes):
            asset, query, _, _, seed = evaluation_query(cfg, i)
            if query is None:
                continue
            views, record = reference_views(cfg, asset, seed)
            rec_local = record.with_features(local.feature_key, local.prepare(views, record))
            recs = {}
            for name, side in sides.items():
                c = side["client"]
                recs[name] = record.with_features(c.feature_key, c.prepare(views, record))
                c.estimate(query, recs[name])  # registers; not counted
            names = list(sides)
            for r in range(args.rounds):
                t = time.perf_counter()
                local.estimate(query, rec_local)
                local_ms.append(1e3 * (time.perf_counter() - t))
                for name in names[r % len(names) :] + names[: r % len(names)]:
                    side = sides[name]
                    s0 = _cpu_ms(side["proc"].pid)
                    t, c = time.perf_counter(), time.process_time()
                    est = side["client"].estimate(query, recs[name])
                    wall = 1e3 * (time.perf_counter() - t)
                    side["client_cpu_ms"].append(1e3 * (time.process_time() - c))
                    side["server_cpu"][0] += _cpu_ms(side["proc"].pid) - s0
                    side["server_cpu"][1] += 1
                    side["wall_ms"].append(wall)
                    side["overhead_ms"].append(wall - est.timings_ms["server_total"])
    finally:
        for side in sides.values():
            side["proc"].kill()
            side["proc"].wait()
            side["proc"].stdout.close()
    if not local_ms:
        raise BadArgument("no scene had a visible target; raise --scenes")
    summary = {
        name: {
            "overhead_ms": _stats(side["overhead_ms"]),
            "wall_ms": _stats(side["wall_ms"]),
            "client_cpu_ms": _stats(side["client_cpu_ms"]),
            "server_cpu_ms_mean": side["server_cpu"][0] / max(side["server_cpu"][1], 1),
        }
        for name, side in sides.items()
    }
    print(f"\nin process: {np.median(local_ms):.2f} ms median; load {load_start[0]:.1f} at start")
    print(f"{'':<16}{'overhead median':>17}{'p90':>8}{'client CPU':>12}{'server CPU':>12}")
    for name, s in summary.items():
        o = s["overhead_ms"]
        print(
            f"{name:<16}{o['median']:>17.2f}{o['p90']:>8.2f}{s['client_cpu_ms']['median']:>12.2f}"
            f"{s['server_cpu_ms_mean']:>12.2f}"
        )
    result = {
        "command": " ".join(["python", *sys.argv]),
        "load_average": os.getloadavg(),
        "load_average_start": load_start,
        "elapsed_s": time.perf_counter() - t_start,
        "estimator": args.estimator,
        "baseline": str(base),
        "local_ms": _stats(local_ms),
        "summary": summary,
    }
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
