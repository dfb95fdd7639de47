"""Grasp success through `GraspPose-v0`: the oracle planner, and the box planner fed by estimators.

Run: python benchmarks/bench_grasp_quality.py [--single N] [--clutter N] [--estimators LIST]
Prints a table and writes benchmarks/results/grasp_quality.json (one record per attempt
plus summaries, and grasp success against pose error in rotation and translation bins); while
it runs, the scenes done so far are in grasp_quality.partial.json beside it.

Scenes: procedural objects of the test split; "single" is one object, "clutter" six (the
target drawn by the scene builder). Scene seed i is used for every method, and each attempt
starts from the same settled scene (`reset(options={"keep_scene": True})`). Methods:

- `oracle_planner`: `OracleGraspPlanner` on the true pose and the true mesh (the upper bound);
- `box+EST`: `GraspPlanner` on the pose estimated by EST from the scene camera (detection box
  from the segmentation) and the box registered from 5 rendered reference views (depth);
- `points+EST`: the same plus the registration's surface points (`record_points`: masked
  reference depth back-projected), to which the candidates are fitted.

A planning failure counts as a failed grasp, as does a failed estimate. `--detector rgbd`:
the estimators' query is made from the `rgbd` detector's best detection (found from the
target's record alone) instead of the segmentation; a target not found is a failed grasp.
Each record carries the detection's facts (`detection`: box, score, IoU with the target's
visible mask).

Obstacles (`--obstacles`, a comma list): `truth` checks the
open hand against the scene's true geometry
(`tasks.obstacles`); `depth` against the occupancy built from the
scene camera's depth, the estimated pose's box and the arm's measured joints
(`tasks.grasp_planner.occupancy`); given both, each `box+EST`/`points+EST` method runs once
per source, the depth one named `...@depth`. Every failure gets a `failure_cause`:
"estimate", "unreachable" (no feasible grasp for the IK), "no clear grasp" (every reachable
one blocked), "hit a neighbour" (the arm touched another object and the grasp failed),
"motion" (a motion ended the attempt early) or "slipped" (not held after lifting).
"""

from __future__ import annotations

import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from _cli import BadArgument, Parser, at_least, user_errors, write_run

from geometry import invert
from perception.detectors import make_detector
from perception.estimators import make_estimator
from perception.estimators.base import registration_features
from perception.references import register
from tasks.envs.grasp_pose import GraspPoseEnv, grasp_action
from tasks.evaluation.config import detector_features
from tasks.exceptions import PlanningError
from tasks.grasp_planner import GraspPlanner, OracleGraspPlanner, record_points, record_symmetries
from tasks.grasp_planner.occupancy import DepthView, OccupancyConfig
from tasks.obstacles import DEFAULT_OBSTACLES, OBSTACLES

RESULTS = Path(__file__).parent / "results" / "grasp_quality.json"
ROT_BINS_DEG = (0.0, 2.0, 5.0, 10.0, 20.0, 45.0, 180.0)
TRANS_BINS_CM = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, math.inf)
PLANNERS = ("oracle", "box", "points")
CLEAR_MS = "clearance_ms_per_candidate"


def _attempt(env: GraspPoseEnv, candidate) -> dict:
    env.reset(options={"keep_scene": True, "target": env.target})
    _, reward, _, _, info = env.step(grasp_action(candidate.T_world_grasp, candidate.opening_m))
    g = info["grasp"]
    return {
        "success": bool(reward > 0),
        "failed_phase": g["failed_phase"],
        "touched_others": g["touched_others"],
        "lift_m": g["lift_m"],
        "timings_s": dict(env.last_timings),
    }


def _pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    dT = invert(T_true) @ T_est
    cos = np.clip((np.trace(dT[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(100 * np.linalg.norm(dT[:3, 3]))


def run_scene(
    env: GraspPoseEnv,
    kind: str,
    seed: int,
    estimators: dict,
    rng,
    n_views: int = 5,
    planners: tuple[str, ...] = PLANNERS,
    obstacles: tuple[str, ...] = (DEFAULT_OBSTACLES,),
    occupancy_config: OccupancyConfig | None = None,
    detector=None,  # noqa: ANN001 (a perception.detectors.Detector; None: the segmentation)
) -> list[dict]:
    """Every method on the scene of `seed`: one record per method (and obstacle source)."""
    t0 = time.perf_counter()
    env.reset(seed=seed)
    target = env.target
    asset = env.target_asset
    base = {
        "kind": kind,
        "seed": seed,
        "target": target,
        "family": asset.name.split("_")[0],
        "visible_fraction": env.visible_fractions.get(target, 0.0),
        "reset_s": time.perf_counter() - t0,
    }
    out = []
    if "oracle" in planners:
        planner = OracleGraspPlanner(env.sim, env.arm)
        t = time.perf_counter()
        try:
            cands = planner.plan_object(target)
            rec = {**base, "method": "oracle_planner", "planning_s": time.perf_counter() - t}
            rec.update(_attempt(env, cands[0]))
        except PlanningError as exc:
            rec = {**base, "method": "oracle_planner", "success": False}
            rec["planning_error"] = str(exc)
        out.append(rec)
    box_planners = [p for p in planners if p in ("box", "points")]
    if estimators and box_planners:
        out.extend(
            _estimated(
                env, kind, base, estimators, rng, n_views, box_planners, obstacles,
                occupancy_config, detector,
            )
        )  # fmt: skip
    for rec in out:
        rec["failure_cause"] = failure_cause(rec)
    return out


def _estimated(
    env, kind, base, estimators, rng, n_views, box_planners, obstacles, occupancy_config,
    detector=None,
) -> list[dict]:  # fmt: skip
    """The `box+EST` and `points+EST` records of the scene `env` holds (see `run_scene`)."""
    out: list[dict] = []
    target, asset = base["target"], env.target_asset
    env.reset(options={"keep_scene": True, "target": target})
    features = registration_features(tuple(estimators))
    if detector is not None:
        features = tuple(dict.fromkeys((*features, *detector_features(detector))))
    t = time.perf_counter()
    record = register(asset, n_views, rng, features=features)
    register_s = time.perf_counter() - t
    # The target found by `detector` from its record (None: the segmentation).
    view = env.perception_view(detector=detector, record=record if detector else None)
    # The arm's proprioception when the frame was taken (the depth path's only robot state).
    q_arm, opening = env.arm.arm_qpos(), env.arm.opening()
    base = {**base, "detection": view.detection}
    points = record_points(record)
    symmetries = record_symmetries(record)  # as the evaluation's grasps plan
    for name, est in estimators.items():
        base_est = {**base, "register_s": register_s}
        if view.query is None:
            why = "target not detected" if detector is not None else "target not in view"
            failed = {**base_est, "success": False, "estimate_error": why}
            out.extend({**failed, "method": f"{p}+{name}"} for p in box_planners)
            continue
        t = time.perf_counter()
        pe = est.estimate(view.query, record)
        base_est["estimate_s"] = time.perf_counter() - t
        if not pe.ok:
            failed = {**base_est, "success": False, "estimate_error": pe.failure}
            out.extend({**failed, "method": f"{p}+{name}"} for p in box_planners)
            continue
        rot, trans = _pose_errors(pe.T_cam_obj, view.T_cam_target)
        base_est.update(rot_err_deg=rot, trans_err_cm=trans)
        T_world_obj = view.T_world_cam @ pe.T_cam_obj
        planner = GraspPlanner(env.sim, env.arm)
        occupancy, build_s = None, None
        if "depth" in obstacles:
            t = time.perf_counter()
            seen = DepthView(
                view.query.depth, view.query.K, view.T_world_cam, T_world_obj, q_arm, opening
            )
            occupancy = planner.occupancy([seen], record.box, occupancy_config)
            build_s = time.perf_counter() - t
        for p in box_planners:
            for source in obstacles:
                suffix = "" if source == "truth" and len(obstacles) == 1 else f"@{source}"
                rec = {**base_est, "method": f"{p}+{name}{suffix}", "obstacles": source}
                if source == "depth":
                    rec["occupancy_build_s"] = build_s
                    rec["occupancy_voxels"] = len(occupancy.points)
                t = time.perf_counter()
                try:
                    cands = planner.plan(
                        T_world_obj,
                        record.box,
                        target=target,
                        points_obj=points if p == "points" else None,
                        symmetries=symmetries,
                        occupancy=occupancy if source == "depth" else None,
                    )
                except PlanningError as exc:
                    cands, rec["planning_error"] = None, str(exc)
                rec["planning_s"] = time.perf_counter() - t
                lt = planner.last_timings
                if lt.get("n_checked"):
                    rec["clearance_ms_per_candidate"] = 1e3 * lt["collision"] / lt["n_checked"]
                if cands is None:
                    rec["success"] = False
                else:
                    rec.update(_attempt(env, cands[0]))
                out.append(rec)
    return out


def failure_cause(rec: dict) -> str | None:
    """Why an attempt failed (module docstring's causes), None on success."""
    if rec["success"]:
        return None
    if "estimate_error" in rec:
        return "estimate"
    if "planning_error" in rec:
        return "no clear grasp" if "open hand hits" in rec["planning_error"] else "unreachable"
    if rec.get("touched_others"):
        return "hit a neighbour"
    if rec.get("failed_phase"):
        return "motion"
    return "slipped"


def _bins(records: list[dict], key: str, edges: tuple) -> list[dict]:
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = [r for r in records if key in r and lo <= r[key] < hi]
        if sel:
            rows.append(
                {
                    "bin": [lo, hi if math.isfinite(hi) else None],
                    "n": len(sel),
                    "success_rate": float(np.mean([r["success"] for r in sel])),
                }
            )
    return rows


def summarise(records: list[dict]) -> dict:
    out = {}
    for kind in sorted({r["kind"] for r in records}):
        for method in sorted({r["method"] for r in records}):
            sel = [r for r in records if r["kind"] == kind and r["method"] == method]
            if not sel:
                continue
            attempted = [r for r in sel if "failed_phase" in r]
            entry = {
                "n": len(sel),
                "success_rate": float(np.mean([r["success"] for r in sel])),
                "planning_failures": sum("planning_error" in r for r in sel),
                "estimate_failures": sum("estimate_error" in r for r in sel),
                "touched_others_rate": (
                    float(np.mean([bool(r["touched_others"]) for r in attempted]))
                    if attempted
                    else None
                ),
                "step_s_median": (
                    float(np.median([r["timings_s"]["total"] for r in attempted]))
                    if attempted
                    else None
                ),
                "failure_causes": dict(
                    Counter(r["failure_cause"] for r in sel if r.get("failure_cause"))
                ),
                "clearance_ms_per_candidate_median": float(
                    np.median(
                        [
                            r["clearance_ms_per_candidate"]
                            for r in sel
                            if "clearance_ms_per_candidate" in r
                        ]
                        or [np.nan]
                    )
                ),
                "planning_s_median": float(
                    np.median([r["planning_s"] for r in sel if "planning_s" in r] or [np.nan])
                ),
            }
            if method != "oracle_planner":
                entry["by_rot_err_deg"] = _bins(sel, "rot_err_deg", ROT_BINS_DEG)
                entry["by_trans_err_cm"] = _bins(sel, "trans_err_cm", TRANS_BINS_CM)
            out[f"{kind}/{method}"] = entry
    return out


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--single", type=int, default=100, help="single-object scenes")
    p.add_argument("--clutter", type=int, default=100, help="scenes of --clutter-objects")
    p.add_argument("--clutter-objects", type=int, default=6)
    p.add_argument("--estimators", default="oracle,matching", help="comma list; '' for none")
    p.add_argument("--views", type=int, default=5, help="reference views for registration")
    p.add_argument("--planners", default=",".join(PLANNERS), help="comma list of planners")
    p.add_argument(
        "--obstacles",
        default=DEFAULT_OBSTACLES,
        help=f"comma list of {', '.join(OBSTACLES)}: what the clearance check tests against",
    )
    p.add_argument(
        "--shadow-m",
        type=float,
        default=OccupancyConfig().shadow_m,
        help="depth obstacles: unseen space occupied this far behind each seen surface (m)",
    )
    p.add_argument(
        "--detector", default="truth",
        help="what finds the target for the estimators: truth (the segmentation) or a "
        "perception.detectors name such as rgbd (from the target's references alone)",
    )  # fmt: skip
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--seed0", type=int, default=0, help="first scene seed")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    at_least(0, single=args.single, clutter=args.clutter, seed0=args.seed0)
    at_least(1, clutter_objects=args.clutter_objects, views=args.views)
    at_least(1, width=args.width, height=args.height)
    if args.single + args.clutter == 0:
        raise BadArgument("--single and --clutter are both 0; give at least one scene")
    planners = tuple(filter(None, args.planners.split(",")))
    if not planners or not set(planners) <= set(PLANNERS):
        raise BadArgument(
            f"--planners {args.planners!r}: give a comma list of {', '.join(PLANNERS)}"
        )
    obstacles = tuple(filter(None, args.obstacles.split(",")))
    if not obstacles or not set(obstacles) <= set(OBSTACLES):
        raise BadArgument(
            f"--obstacles {args.obstacles!r}: give a comma list of {', '.join(OBSTACLES)}"
        )
    names = tuple(filter(None, args.estimators.split(",")))
    if not names and "oracle" not in planners:
        raise BadArgument("--planners box and points grasp from estimates: give --estimators")
    estimators = {name: make_estimator(name) for name in names}
    detector = None if args.detector == "truth" else make_detector(args.detector)
    partial = args.out.with_suffix(".partial.json")
    rng = np.random.default_rng(12345)
    records: list[dict] = []
    runs = [("single", 1, args.single), ("clutter", args.clutter_objects, args.clutter)]
    t_start = time.perf_counter()
    for kind, n_objects, n_scenes in runs:
        if n_scenes <= 0:
            continue
        env = GraspPoseEnv(
            preset="single" if n_objects == 1 else "clutter",
            n_objects=n_objects,
            width=args.width,
            height=args.height,
        )
        try:
            for i in range(n_scenes):
                seed = args.seed0 + i
                recs = run_scene(
                    env, kind, seed, estimators, rng, args.views, planners, obstacles,
                    OccupancyConfig(shadow_m=args.shadow_m), detector,
                )  # fmt: skip
                records.extend(recs)
                line = " ".join(f"{r['method']}={'ok' if r['success'] else 'FAIL'}" for r in recs)
                print(f"[{kind} {i + 1}/{n_scenes}] seed {seed} {recs[0]['target']}: {line}")
                sys.stdout.flush()
                _write(partial, records, args, t_start)
        finally:
            env.close()
    summary = _write(args.out, records, args, t_start)
    partial.unlink(missing_ok=True)
    print(f"\n{'scenes/method':32s} {'n':>4s} {'success':>8s} {'plan fail':>9s} {'touched':>8s}")
    for key, s in summary.items():
        touched = "-" if s["touched_others_rate"] is None else f"{s['touched_others_rate']:.2f}"
        print(
            f"{key:32s} {s['n']:4d} {s['success_rate']:8.3f} {s['planning_failures']:9d} "
            f"{touched:>8s}"
        )
    print(f"wrote {args.out}")
    return 0


def _write(path: Path, records: list[dict], args, t_start: float) -> dict:
    summary = summarise(records)
    write_run(path, summary, records, args, t_start)
    return summary


if __name__ == "__main__":
    with user_errors():
        raise SystemExit(main())
