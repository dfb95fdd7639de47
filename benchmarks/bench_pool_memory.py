"""Resident memory of one process building real-object scenes from several object sets in
turn (issue 35): the per-thread object pools (`scenes.pool`, at most POOLS_PER_THREAD, least
recently used dropped) keep memory on a plateau however many sets come and go.

Run: python benchmarks/bench_pool_memory.py --objects DIR [--scenes 60] [--sets 3]
Builds `--scenes` occluded scenes (visible 0.1-0.5, clutter 6, 640x480), cycling over
`--sets` object sets cut from DIR's objects (the whole folder, then halves of it), so the
pools are made, dropped and made again; prints resident memory every 5 scenes and writes
benchmarks/results/bench_pool_memory.json.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from _cli import Parser, at_least, user_errors
from _proc import rss_mb

from scenes.builder import CameraConfig, SceneConfig, build_scene
from scenes.exceptions import PlacementError
from scenes.importer import load_objects
from scenes.pool import POOLS_PER_THREAD

RESULTS = Path(__file__).parent / "results" / "bench_pool_memory.json"


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", required=True, help="a folder of objects")
    parser.add_argument("--scenes", type=int, default=60)
    parser.add_argument("--sets", type=int, default=3)
    parser.add_argument("--out", default=str(RESULTS))
    args = parser.parse_args()
    with user_errors():
        at_least(1, scenes=args.scenes, sets=args.sets)
        assets = tuple(load_objects(args.objects))
    half = max(1, len(assets) // 2)
    sets = [assets, assets[:half], assets[half:]][: max(1, args.sets)]
    samples = []
    t0 = time.perf_counter()
    for i in range(args.scenes):
        config = SceneConfig(
            n_objects=6, objects=sets[(i // 5) % len(sets)], camera=CameraConfig(),
            target_visible=(0.1, 0.5),
        )  # fmt: skip
        try:
            build_scene(config, np.random.default_rng(i))
        except PlacementError:
            pass  # a seed whose layout cannot be occluded: memory is what is measured
        if (i + 1) % 5 == 0:
            rss = rss_mb(os.getpid())
            samples.append({"scenes": i + 1, "rss_mb": rss, "s": time.perf_counter() - t0})
            print(f"{i + 1:5d} scenes  rss {rss:7.1f} MB  {time.perf_counter() - t0:6.0f} s")
    result = {
        "objects": args.objects, "sets": [len(s) for s in sets],
        "pools_per_thread": POOLS_PER_THREAD, "samples": samples,
        "load_end": os.getloadavg()[0],
    }  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
