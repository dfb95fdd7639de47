"""Time per estimate of the estimators and their refinements on the same queries, by stage.

    python benchmarks/bench_refinements.py                      # boxdreamer, +sift, matching
    python benchmarks/bench_refinements.py --estimators boxdreamer,boxdreamer+sift --threads 1

Unseen procedural objects (test seeds, one per family in turn), each registered from 5
rendered RGB-D views with the features every estimator needs (as the evaluation harness
registers them), and queries of each object alone at a random viewpoint (its bounding
sphere spans 30 to 70 % of a 256 x 256 view); the detection is the mask's box. Every
estimator answers every query, so the times compare. Prints median and 90th percentile
milliseconds per estimate, the median of each stage the estimator reports, and ADD(S)-0.1d;
writes benchmarks/results/refinements.json.
"""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path

import numpy as np
import torch
from _cli import BadArgument, Parser, at_least, user_errors, write_result

from perception.detection import detection_from_mask
from perception.estimators import make_estimator
from perception.estimators.base import registration_features
from perception.metrics import add, add_01d, add_or_adds, adds, diameter
from perception.references import register, render_query
from perception.types import Query
from scenes.procedural import FAMILIES, TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer

RESULTS = Path(__file__).parent / "results"


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--estimators", default="boxdreamer,boxdreamer+sift,matching")
    p.add_argument("--objects", type=int, default=8)
    p.add_argument("--queries", type=int, default=8, help="queries per object")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=RESULTS / "refinements.json")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.estimators.split(",") if n.strip()]
    at_least(1, objects=args.objects, queries=args.queries, threads=args.threads)
    at_least(0, seed=args.seed)
    if not names:
        raise BadArgument("--estimators is empty; give a comma list such as boxdreamer,matching")
    estimators = {n: make_estimator(n) for n in names}
    torch.set_num_threads(args.threads)
    features = registration_features(names)  # as the evaluation harness registers
    rows = {n: {"ms": [], "stages": {}, "err": [], "ok": 0} for n in names}
    pairs = itertools.cycle(FAMILIES)
    for k, (family, s) in enumerate(zip(pairs, TEST_SEEDS[: args.objects], strict=False)):
        asset = make_object(family, s)
        rng = np.random.default_rng([args.seed, k])
        record = register(asset, 5, rng, features=features)
        pts, d, sym = asset.model_points, diameter(asset.model_points), asset.symmetric
        with ObjectViewRenderer(asset, 256, 256) as r:
            queries = [render_query(r, asset, rng) for _ in range(args.queries)]
        for q in queries:
            query = Query(q.rgb, q.K, detection_from_mask(q.mask), q.depth, truth=q.T_cam_obj)
            for n, est in estimators.items():
                t = time.perf_counter()
                out = est.estimate(query, record)
                row = rows[n]
                row["ms"].append(1e3 * (time.perf_counter() - t))
                for stage, ms in out.timings_ms.items():
                    row["stages"].setdefault(stage, []).append(ms)
                row["ok"] += out.ok
                e_add = add(pts, q.T_cam_obj, out.T_cam_obj)
                e_adds = adds(pts, q.T_cam_obj, out.T_cam_obj)
                row["err"].append((e_add, e_adds, d, sym))
    result = {
        "command": "python benchmarks/bench_refinements.py " + " ".join(argv or []),
        "load_average": list(os.getloadavg()),
        "threads": args.threads,
        "estimators": {},
    }
    header = (
        f"{'estimator':<22}{'median ms':>10}{'p90 ms':>9}{'ADD(S)-0.1d':>13}{'ADD-0.1d':>9}"
        f"{'answered':>10}"
    )
    print(header + "  stages")
    for n, row in rows.items():
        err = np.array(row["err"], dtype=float)
        score = add_01d(add_or_adds(err[:, 0], err[:, 1], err[:, 3].astype(bool)), err[:, 2])
        stages = {k: float(np.median(v)) for k, v in row["stages"].items() if k != "total"}
        summary = {
            "median_ms": float(np.median(row["ms"])),
            "p90_ms": float(np.percentile(row["ms"], 90)),
            "stage_median_ms": stages,
            "ADD(S)-0.1d": score,
            "ADD-0.1d": add_01d(err[:, 0], err[:, 2]),  # plain ADD, no symmetry forgiven
            "answered": row["ok"] / len(row["ms"]),
            "n_queries": len(row["ms"]),
        }
        result["estimators"][n] = summary
        stage_text = ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
        print(
            f"{n:<22}{summary['median_ms']:>10.1f}{summary['p90_ms']:>9.1f}"
            f"{100 * score:>12.1f}%{100 * summary['ADD-0.1d']:>8.1f}%"
            f"{100 * summary['answered']:>9.0f}%  {stage_text}"
        )
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
