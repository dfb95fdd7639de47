"""Matching baseline: accuracy (ADD-0.1d) and time per query on unoccluded textured
procedural objects, and the tuning sweep that chose its defaults.

    python benchmarks/bench_matching.py                 # test seeds, 16 and 5 references
    python benchmarks/bench_matching.py --tune          # sweep settings on training seeds

Queries: each object alone at a random viewpoint, roll and distance (its bounding sphere
spans 30 to 70 % of a 256 x 256 view, fovy 30 deg), random background; the detection is the
mask's box. Writes benchmarks/results/matching.json (or matching_tune.json).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from _cli import Parser, at_least, user_errors

from perception.detection import detection_from_mask
from perception.estimators.matching import MatchingConfig, MatchingEstimator
from perception.metrics import add, add_01d, add_or_adds, adds, diameter
from perception.references import register, render_query, render_references
from perception.types import Query
from scenes.procedural import FAMILIES, TEST_SEEDS, TRAIN_SEEDS, make_object
from sim.object_view import ObjectViewRenderer

RESULTS = Path(__file__).parent / "results"
# Bins of the object's 2D box side in the 256 x 256 query (references: about 200 px).
SIZE_BINS_PX = ((0, 100), (100, 150), (150, 200), (200, 257))


def make_dataset(
    seeds: list[int],
    n_views: int,
    n_queries: int,
    seed: int,
    fill_range: tuple[float, float] = (0.3, 0.9),
) -> list[dict]:
    """One object per family and seed: its reference views, a record without features, and
    n_queries query views."""
    out = []
    for k, (family, s) in enumerate(zip(itertools.cycle(FAMILIES), seeds)):
        asset = make_object(family, s)
        rng = np.random.default_rng([seed, k])
        views = render_references(asset, n_views, rng)
        record = register(asset, n_views, np.random.default_rng([seed, k]), features=())
        with ObjectViewRenderer(asset, 256, 256) as r:
            queries = [render_query(r, asset, rng, fill_range=fill_range) for _ in range(n_queries)]
        out.append({"asset": asset, "views": views, "record": record, "queries": queries})
    return out


def evaluate(estimator, dataset: list[dict]) -> dict:
    """ADD-0.1d, ADD(-S)-0.1d, failure rate and median time per query of `estimator`."""
    add_e, adds_e, diam, sym, ms, size_px, failed = [], [], [], [], [], [], 0
    for item in dataset:
        feats = estimator.prepare(item["views"], item["record"])
        record = item["record"].with_features(estimator.feature_key, feats)
        pts = item["asset"].model_points
        d = diameter(pts)
        for q in item["queries"]:
            det = detection_from_mask(q.mask)
            size_px.append(max(det.box_xyxy[2:] - det.box_xyxy[:2]))
            est = estimator.estimate(Query(q.rgb, q.K, det, q.depth), record)
            ms.append(est.timings_ms["total"])
            failed += not est.ok
            add_e.append(add(pts, q.T_cam_obj, est.T_cam_obj))
            adds_e.append(adds(pts, q.T_cam_obj, est.T_cam_obj))
            diam.append(d)
            sym.append(item["asset"].symmetric)
    add_e, adds_e, diam, size_px = map(np.array, (add_e, adds_e, diam, size_px))
    by_size = {}
    for lo, hi in SIZE_BINS_PX:
        sel = (size_px >= lo) & (size_px < hi)
        if sel.any():
            by_size[f"{lo}-{hi}px"] = {
                "add_01d": add_01d(add_e[sel], diam[sel]),
                "n": int(sel.sum()),
            }
    return {
        "add_01d_by_object_size": by_size,
        "add_01d": add_01d(add_e, diam),
        "add_s_01d": add_01d(add_or_adds(add_e, adds_e, np.array(sym)), diam),
        "failure_rate": failed / len(add_e),
        "median_ms": float(np.median(ms)),
        "n_queries": len(add_e),
    }


def tune(args: argparse.Namespace) -> None:
    """Coordinate-descent sweep on training seeds; prints and saves every setting tried."""
    data = make_dataset(list(TRAIN_SEEDS[: args.objects]), 16, args.queries, seed=1)
    best = asdict(MatchingConfig())
    grid = {
        "contrast_threshold": [0.01, 0.005, 0.0025],
        "ratio": [0.75, 0.8, 0.85, 0.9],
        "mutual": [True, False],
        "reproj_px": [2.0, 3.0, 4.0, 6.0],
        "root_sift": [True, False],
        "pnp": ["ap3p", "sqpnp", "epnp"],
    }
    tried = []
    for _ in range(args.passes):
        for key, values in grid.items():
            scores = {}
            for value in values:
                cfg = {**best, key: value}
                r = evaluate(MatchingEstimator(**cfg), data)
                tried.append({"config": cfg, **r})
                scores[value] = r["add_01d"]
                print(
                    f"{key}={value}: ADD-0.1d {r['add_01d']:.3f}, {r['median_ms']:.0f} ms",
                    flush=True,
                )
            # Ties keep the current (cheaper) value.
            best[key] = max(scores, key=lambda v, k=key: (scores[v], v == best[k]))
        print("best so far:", best)
    RESULTS.mkdir(exist_ok=True)
    out = {"best": best, "tried": tried}
    (RESULTS / "matching_tune.json").write_text(json.dumps(out, indent=1))


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--tune", action="store_true")
    parser.add_argument("--objects", type=int, default=20)
    parser.add_argument("--queries", type=int, default=10)
    parser.add_argument("--passes", type=int, default=1, help="coordinate-descent passes (--tune)")
    args = parser.parse_args()
    at_least(1, objects=args.objects, queries=args.queries, passes=args.passes)
    if args.tune:
        tune(args)
        return
    results = {}
    for n_views in (16, 5):
        t = time.perf_counter()
        data = make_dataset(list(TEST_SEEDS[: args.objects]), n_views, args.queries, seed=2)
        setup_s = time.perf_counter() - t
        r = evaluate(MatchingEstimator(), data)
        results[f"matching/{n_views}"] = r
        print(
            f"matching {n_views:2d} refs: ADD-0.1d {r['add_01d']:.3f}  ADD(S)-0.1d "
            f"{r['add_s_01d']:.3f}  fail {r['failure_rate']:.3f}  {r['median_ms']:.1f} ms "
            f"median per query  ({r['n_queries']} queries, setup {setup_s:.0f} s)"
        )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "matching.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    with user_errors():
        main()
