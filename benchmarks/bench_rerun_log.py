"""Cost of `--rerun`: eval wall time with and without the Rerun recording, and its size.

    python benchmarks/bench_rerun_log.py [--episodes 2] [--image-size 640 480]

Runs the same serial eval (oracle and matching, 3 objects) with grasping off and on, each with
and without --rerun, into a temporary folder. Prints a table and writes
benchmarks/results/bench_rerun_log.json.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from _cli import Parser, user_errors


def main() -> None:
    from tasks.evaluation.config import EvalConfig
    from tasks.evaluation.rerun_log import require_rerun
    from tasks.evaluation.runner import run_eval

    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--image-size", type=int, nargs=2, default=(640, 480))
    args = ap.parse_args()
    base = EvalConfig(
        estimators=("oracle", "matching"),
        episodes=args.episodes,
        seed=3,
        clutter=3,
        image_size=tuple(args.image_size),
        overlays=0,
        video=False,
    )
    require_rerun()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for grasp in (False, True):
            for rerun in (False, True):
                tag = f"grasp{int(grasp)}_rerun{int(rerun)}"
                rrd = str(Path(tmp) / f"{tag}.rrd") if rerun else None
                config = base.with_(grasp=grasp, out=str(Path(tmp) / tag), rerun=rrd)
                t = time.perf_counter()
                run_eval(config, progress=False, report=False)
                seconds = time.perf_counter() - t
                size = os.path.getsize(rrd) if rrd else 0
                rows.append({"grasp": grasp, "rerun": rerun, "seconds": seconds, "rrd_bytes": size})
    print(f"{'grasp':>6} {'rerun':>6} {'s/episode':>10} {'rrd MB/episode':>15}")
    for r in rows:
        print(
            f"{str(r['grasp']):>6} {str(r['rerun']):>6} {r['seconds'] / args.episodes:>10.2f} "
            f"{r['rrd_bytes'] / 1e6 / args.episodes:>15.2f}"
        )
    out = Path(__file__).parent / "results" / "bench_rerun_log.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"episodes": args.episodes, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    with user_errors():
        main()
