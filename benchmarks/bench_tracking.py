"""Tracking with `rgbd`: time and accuracy of `track` from a previous pose, by stage.

    python benchmarks/bench_tracking.py            # 30 scenes, previous pose 5 deg / 2 cm off
    python benchmarks/bench_tracking.py --rot-deg 10 --trans-cm 4 --visible 0.1 0.5 --seed 22

Scenes and queries as `benchmarks/bench_rgbd.py` makes them (the evaluation's, same seeds). The
previous pose is the true one moved by a random rotation of --rot-deg about a random axis and a
random translation of --trans-cm (seeded): what a target pushed or slid between two frames
looks like to the tracker. Prints the median and 90th percentile milliseconds of `track`, how
often it kept the fine stage (the track held) or fell back to the search, and ADD(S)-0.1d of
the tracked poses; writes benchmarks/results/tracking.json.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
from _cli import (
    BadArgument,
    Parser,
    add_episode_args,
    check_episode_args,
    user_errors,
    write_result,
)
from bench_rgbd import evaluation_query, reference_views

from geometry import make_T, rodrigues
from perception.estimators.rgbd import RGBDEstimator
from perception.metrics import add, add_or_adds, adds, diameter
from tasks.evaluation.config import EvalConfig

RESULTS = Path(__file__).parent / "results"


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    add_episode_args(p)
    p.add_argument("--rot-deg", type=float, default=5.0, help="previous pose's rotation error")
    p.add_argument("--trans-cm", type=float, default=2.0, help="its translation error")
    p.add_argument("--out", type=Path, default=RESULTS / "tracking.json")
    args = p.parse_args(argv)
    check_episode_args(args)
    if not (0 <= args.rot_deg <= 180 and 0 <= args.trans_cm < 100):
        raise BadArgument("--rot-deg must be in 0..180 and --trans-cm in 0..100")
    cfg = EvalConfig(
        objects="procedural", estimators=("oracle",), episodes=args.episodes, seed=args.seed,
        visible=tuple(args.visible), grasp=False,
    )  # fmt: skip
    est = RGBDEstimator()
    rng = np.random.default_rng(args.seed)
    ms, held, hits, plain_hits = [], [], [], []
    for i in range(args.episodes):
        asset, query, T_gt, _, seed = evaluation_query(cfg, i)
        if query is None:
            continue
        views, record = reference_views(cfg, asset, seed)
        record = record.with_features("rgbd", est.prepare(views, record))
        axis = rng.normal(size=3)
        axis *= np.radians(args.rot_deg) / np.linalg.norm(axis)
        shift = rng.normal(size=3)
        shift *= 0.01 * args.trans_cm / np.linalg.norm(shift)
        # Moved about the object's box centre, as a push turns it.
        R = rodrigues(axis[None])[0]
        c = record.box.center
        T_prev = T_gt @ make_T(R, c - R @ c + shift)
        out = est.track(query, record, T_prev)
        ms.append(out.timings_ms["total"])
        held.append("coarse" not in out.timings_ms)
        pts, d = asset.model_points, diameter(asset.model_points)
        T = out.T_cam_obj if out.ok else None
        e_add = add(pts, T_gt, T)
        e = add_or_adds(e_add, adds(pts, T_gt, T), asset.symmetric)
        hits.append(bool(e < 0.1 * d))
        plain_hits.append(bool(e_add < 0.1 * d))
    if not ms:
        raise BadArgument("no scene had its target in view; try another --seed")
    held_ms = [m for m, h in zip(ms, held, strict=True) if h]
    result = {
        "command": " ".join(
            ["python benchmarks/bench_tracking.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "load_average": list(os.getloadavg()),
        "n_tracks": len(ms),
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "held_median_ms": float(np.median(held_ms)) if held_ms else None,
        "held_rate": float(np.mean(held)),
        "ADD(S)-0.1d": float(np.mean(hits)),
        # Plain ADD, no symmetry forgiven.
        "ADD-0.1d": float(np.mean(plain_hits)),
    }
    print(
        f"{'tracks':>7}{'median ms':>10}{'p90 ms':>8}{'held':>7}{'held ms':>9}{'ADD(S)-0.1d':>12}"
        f"{'ADD-0.1d':>9}"
    )
    held_text = "-" if result["held_median_ms"] is None else f"{result['held_median_ms']:.1f}"
    print(
        f"{len(ms):>7}{result['median_ms']:>10.1f}{result['p90_ms']:>8.1f}"
        f"{100 * result['held_rate']:>6.0f}%{held_text:>9}{100 * result['ADD(S)-0.1d']:>11.1f}%"
        f"{100 * result['ADD-0.1d']:>8.1f}%"
    )
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
