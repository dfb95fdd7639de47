"""Registration: time for 5 and 16 reference views, and the recovered box's error.

    python benchmarks/bench_registration.py [--objects 10] [--repeats 3]

For each view count: wall time of `perception.references.register` (rendering included, a
renderer built per object as the CLI does) split into its steps, and the box error of the
depth and RGB-only variants against the mesh box (max face error, mm, and as a fraction of
the box diagonal). Writes benchmarks/results/registration.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from _cli import Parser, at_least, user_errors

from perception.references import register
from scenes.procedural import FAMILIES, TEST_SEEDS, make_object

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    at_least(1, objects=args.objects, repeats=args.repeats)
    assets = [make_object(FAMILIES[k % len(FAMILIES)], TEST_SEEDS[k]) for k in range(args.objects)]
    results = {}
    for n_views in (5, 16):
        for box_source in ("depth", "rgb"):
            timings, err_mm, err_rel = [], [], []
            for k, asset in enumerate(assets):
                for rep in range(args.repeats):
                    features = ("matching", "rgbd") if box_source == "depth" else ()
                    rec = register(
                        asset, n_views, np.random.default_rng([k, rep]), box_source=box_source,
                        features=features,
                    )  # fmt: skip
                    timings.append(rec.meta["timings_ms"])
                err = np.maximum(
                    np.abs(rec.box.min - asset.box_min), np.abs(rec.box.max - asset.box_max)
                )
                err_mm.append(1e3 * err.max())
                err_rel.append(err.max() / np.linalg.norm(asset.extents))
            steps = {
                key: float(np.median([t.get(key, 0.0) for t in timings])) for key in timings[0]
            }
            key = f"{box_source}/{n_views}"
            results[key] = {
                "median_ms": steps,
                "box_err_mm_max": float(np.max(err_mm)),
                "box_err_mm_median": float(np.median(err_mm)),
                "box_err_rel_diag_max": float(np.max(err_rel)),
            }
            split = ", ".join(f"{s} {v:.0f}" for s, v in steps.items() if s != "total")
            print(
                f"{key:9s} total {steps['total']:6.0f} ms median ({split}); box error max "
                f"{np.max(err_mm):5.2f} mm, median {np.median(err_mm):5.2f} mm, max "
                f"{100 * np.max(err_rel):4.1f} % of the diagonal"
            )
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "registration.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    with user_errors():
        main()
