"""Time of the clearance check per grasp candidate: the depth occupancy against the truth.

Run: python benchmarks/bench_obstacles.py [--scenes N] [--objects 6] [--estimator oracle]
Prints a table and writes benchmarks/results/obstacles.json.

On each clutter scene (procedural test split, seeds 0..N-1), the target's pose is estimated
from the scene camera (default `oracle`: the timing does not depend on the pose's error), the
occupancy is built from the same frame's depth (`GraspPlanner.occupancy`, timed), and every
candidate that passes the IK is checked for clearance twice: against the occupancy (`depth`)
and against the scene's true geometry (`truth`, MuJoCo's collision detection on a scratch
`MjData`). Times are wall milliseconds per candidate (three configurations each: pre-grasp,
half-way, grasp), one thread; run it on an idle machine, and read the load average it records.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from _cli import Parser, at_least, user_errors, write_run

from perception.estimators import make_estimator
from perception.estimators.base import registration_features
from perception.references import register
from tasks.envs.grasp_pose import GraspPoseEnv
from tasks.exceptions import PlanningError
from tasks.grasp_planner import GraspPlanner, PlannerConfig, record_points, record_symmetries
from tasks.grasp_planner.occupancy import DepthView, OccupancyConfig

RESULTS = Path(__file__).parent / "results" / "obstacles.json"


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--objects", type=int, default=6, help="objects per scene")
    p.add_argument("--estimator", default="oracle")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    at_least(1, scenes=args.scenes, objects=args.objects)
    estimator = make_estimator(args.estimator)
    rng = np.random.default_rng(0)
    # Every candidate the IK accepts is checked: no early stop at max_results.
    config = PlannerConfig(max_results=10_000)
    env = GraspPoseEnv(preset="clutter" if args.objects > 1 else "single", n_objects=args.objects)
    records: list[dict] = []
    t_start = time.perf_counter()
    try:
        for seed in range(args.scenes):
            env.reset(seed=seed)
            view = env.perception_view()
            if view.query is None:
                continue
            record = register(
                env.target_asset, 5, rng, features=registration_features((args.estimator,))
            )
            pe = estimator.estimate(view.query, record)
            if not pe.ok:
                continue
            T_world_obj = view.T_world_cam @ pe.T_cam_obj
            planner = GraspPlanner(env.sim, env.arm, config)
            seen = DepthView(
                view.query.depth, view.query.K, view.T_world_cam, T_world_obj,
                env.arm.arm_qpos(), env.arm.opening(),
            )  # fmt: skip
            planner.occupancy([seen], record.box)  # warm: the arm's shape is built once
            t = time.perf_counter()
            occupancy = planner.occupancy([seen], record.box)
            build_ms = 1e3 * (time.perf_counter() - t)
            rec = {"seed": seed, "build_ms": build_ms, "voxels": len(occupancy.points)}
            points, symmetries = record_points(record), record_symmetries(record)
            for source, occ in (("depth", occupancy), ("truth", None)):
                try:
                    planner.plan(
                        T_world_obj, record.box, env.target, points, symmetries, occupancy=occ
                    )
                except PlanningError:
                    pass
                lt = planner.last_timings
                rec[f"{source}_n"] = int(lt["n_checked"])
                rec[f"{source}_ms_per_candidate"] = 1e3 * lt["collision"] / max(lt["n_checked"], 1)
            records.append(rec)
            print(
                f"seed {seed}: build {build_ms:.1f} ms, {rec['voxels']} voxels, "
                f"depth {rec['depth_ms_per_candidate']:.2f} ms x {rec['depth_n']}, "
                f"truth {rec['truth_ms_per_candidate']:.2f} ms x {rec['truth_n']}"
            )
            sys.stdout.flush()
    finally:
        env.close()
    summary = {}
    for key in ("build_ms", "depth_ms_per_candidate", "truth_ms_per_candidate"):
        v = np.array([r[key] for r in records])
        summary[key] = {
            "median": float(np.median(v)),
            "p90": float(np.percentile(v, 90)),
            "max": float(v.max()),
        }
    summary["candidates"] = {s: int(sum(r[f"{s}_n"] for r in records)) for s in ("depth", "truth")}
    summary["occupancy_config"] = dataclasses.asdict(OccupancyConfig())
    write_run(args.out, summary, records, args, t_start)
    print(f"\n{'what':28s} {'median':>8s} {'p90':>8s} {'max':>8s}")
    for key in ("build_ms", "depth_ms_per_candidate", "truth_ms_per_candidate"):
        s = summary[key]
        print(f"{key:28s} {s['median']:8.2f} {s['p90']:8.2f} {s['max']:8.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    with user_errors():
        raise SystemExit(main())
