"""Simulator benchmark: scene build time, physics rate, render rates, visible fractions.

Run: python benchmarks/bench_sim.py [--seeds N] [--frames N]
Prints a table and writes benchmarks/results/bench_sim.json.

Scenes are built with the Panda and procedural objects. Physics: the arm holding its home
pose with 10 objects resting on the table. Rendering: 640x480 from the scene camera, one
process (Mesa's software rasteriser uses every core unless LP_NUM_THREADS says otherwise),
shadow maps off (the default) and on.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
from _cli import Parser, at_least, user_errors

from scenes.builder import SceneConfig, build_scene
from scenes.presets import CLUTTER, HEAVY_OCCLUSION
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import visible_fractions

RESULTS = Path(__file__).parent / "results" / "bench_sim.json"


def _build_times(config: SceneConfig, seeds: range) -> list[float]:
    times = []
    for seed in seeds:
        t = time.perf_counter()
        build_scene(config, np.random.default_rng(seed))
        times.append(time.perf_counter() - t)
    return times


def _steps_per_second(sim: Simulation, steps: int) -> float:
    sim.reset()
    t = time.perf_counter()
    sim.step(steps)
    return steps / (time.perf_counter() - t)


def _fps(render, frames: int) -> float:
    render()  # the first frame uploads textures and warms the rasteriser
    t = time.perf_counter()
    for _ in range(frames):
        render()
    return frames / (time.perf_counter() - t)


def main() -> None:
    """Run the benchmark, print a table, write the JSON file."""
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="scenes built per configuration")
    parser.add_argument("--frames", type=int, default=30, help="frames rendered per mode")
    parser.add_argument("--steps", type=int, default=5000, help="physics steps timed")
    args = parser.parse_args()
    at_least(1, seeds=args.seeds, frames=args.frames, steps=args.steps)

    rows: list[tuple[str, float, str]] = []
    results: dict = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_average_at_start": os.getloadavg(),
        },
        "args": vars(args),
    }

    ten = dataclasses.replace(CLUTTER, n_objects=10)
    for label, config, seeds in (
        ("build, 8 objects + arm (clutter)", CLUTTER, range(args.seeds)),
        ("build, 10 objects + arm", ten, range(args.seeds)),
        ("build, heavy_occlusion (6 + occluders)", HEAVY_OCCLUSION, range(max(2, args.seeds // 2))),
    ):
        times = _build_times(config, seeds)
        key = label.split(",")[1].strip()
        results[f"build_s[{key}]"] = {"median": statistics.median(times), "all": times}
        rows.append((label, statistics.median(times), "s (median)"))

    sim = Simulation(build_scene(ten, np.random.default_rng(0)))
    sps = _steps_per_second(sim, args.steps)
    results["physics_steps_per_s[arm+10 objects]"] = sps
    results["physics_realtime_factor"] = sps * sim.timestep
    rows.append(("physics, arm + 10 objects", sps, "steps/s"))
    rows.append(("  = real-time factor", sps * sim.timestep, "x"))

    no_arm = dataclasses.replace(ten, with_robot=False)
    sim = Simulation(build_scene(no_arm, np.random.default_rng(0)))
    with SceneRenderer(sim) as r:
        for mode, fn in (("rgb", r.rgb), ("segmentation", r.segmentation)):
            fps = _fps(lambda fn=fn: fn("scene"), args.frames)
            results[f"render_fps[{mode}, 640x480, shadows off, no arm]"] = fps
            rows.append((f"render {mode} 640x480, no arm", fps, f"fps ({1000 / fps:.1f} ms)"))

    for shadows in (False, True):
        config = dataclasses.replace(ten, shadows=shadows)
        sim = Simulation(build_scene(config, np.random.default_rng(0)))
        tag = "shadows on" if shadows else "shadows off"
        with SceneRenderer(sim) as r:
            modes = {
                "rgb": lambda r=r: r.rgb("scene"),
                "depth": lambda r=r: r.depth("scene"),
                "segmentation": lambda r=r: r.segmentation("scene"),
                "wrist rgb": lambda r=r: r.rgb("panda/wrist"),
            }
            for mode, fn in modes.items():
                fps = _fps(fn, args.frames)
                results[f"render_fps[{mode}, 640x480, {tag}]"] = fps
                rows.append((f"render {mode} 640x480, {tag}", fps, f"fps ({1000 / fps:.1f} ms)"))
            if not shadows:
                t = time.perf_counter()
                n = 3
                for _ in range(n):
                    visible_fractions(sim, r, "scene")
                ms = (time.perf_counter() - t) / n * 1000
                results["visible_fractions_ms[10 objects, 640x480]"] = ms
                rows.append(("visible fractions, 10 objects, 640x480", ms, "ms"))

    width = max(len(r[0]) for r in rows)
    print(f"{'measure'.ljust(width)}  {'value':>10}  unit")
    for label, value, unit in rows:
        print(f"{label.ljust(width)}  {value:10.3f}  {unit}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    with user_errors():
        main()
