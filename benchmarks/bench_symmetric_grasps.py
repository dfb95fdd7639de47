"""Grasp success from poses right only up to the object's symmetry, planned on that frame alone
and over the object's symmetries.

Run: python benchmarks/bench_symmetric_grasps.py [--scenes N] [--seed0 S] [--out PATH]
Prints a table and writes benchmarks/results/symmetric_grasps.json (one record per scene,
each with its three attempts, plus a summary per set).

Each scene's target (`sim.objects[0]`, a procedural object of the test split) is registered
from 5 rendered reference views with depth (`perception.references.register`); its pose is
the true T_world_obj turned about the object's axis of revolution (through the object frame's
origin, the centre of its box: z for cylinder, bottle, cup and bowl, x for the capsule) by an
angle drawn uniformly in [0, 360) degrees from `default_rng(1000 + seed)`. ADD-S would call
that pose right, yet the box it puts the planner on is turned. Three attempts per scene, each
from the same settled scene (`sim.reset()`), each the planner's best candidate
(`tasks.grasp_planner.GraspPlanner.plan` with the registration's surface points,
`record_points`) executed by `tasks.grasp_execution.execute_grasp`, as
`tasks.evaluation.grasping.attempt_grasp` does:

- unturned: the true pose, planned on that frame alone (`symmetries=None`);
- turned before: the turned pose, planned on that frame alone (`symmetries=None`);
- turned after: the turned pose, planned over `record_symmetries(record)` (the symmetries
  found from the reference depth, as the evaluation's grasps plan).

Sets (scene seeds seed0 + 100 k + i, i < --scenes, for set k):
- single_capsule: one capsule (lying probability 0.2);
- single_symmetric: one object of capsule, cylinder, bottle, cup, bowl, lying half the time;
- clutter_symmetric: 6 objects of those families (lying probability 0.2).

A planning failure counts as a failed grasp.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from _cli import Parser, at_least, user_errors, write_run

from perception.references import register
from perception.symmetry import rotation_about
from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from sim.arm import ArmController
from sim.simulation import Simulation
from tasks.exceptions import PlanningError
from tasks.grasp_execution import execute_grasp
from tasks.grasp_planner import GraspPlanner, record_points, record_symmetries

RESULTS = Path(__file__).parent / "results" / "symmetric_grasps.json"
# The object-frame axis of revolution of each symmetric procedural family.
AXIS = {"capsule": 0, "cylinder": 2, "bottle": 2, "cup": 2, "bowl": 2}
# (name, families, objects per scene, lying probability, seed offset)
SETS = (
    ("single_capsule", ("capsule",), 1, 0.2, 0),
    ("single_symmetric", tuple(AXIS), 1, 0.5, 100),
    ("clutter_symmetric", tuple(AXIS), 6, 0.2, 200),
)
ATTEMPTS = ("unturned", "turned_before", "turned_after")
N_VIEWS = 5


def _attempt(sim: Simulation, target: str, T_world_obj, record, points, symmetries) -> dict:
    """Plan on T_world_obj (over `symmetries`, None: that frame alone) and execute the best
    candidate from the settled scene, as `attempt_grasp` does."""
    sim.reset()
    arm = ArmController(sim.model, sim.data)
    planner = GraspPlanner(sim, arm)
    t = time.perf_counter()
    try:
        grasp = planner.plan(
            T_world_obj, record.box, target, points_obj=points, symmetries=symmetries
        )[0]
    except PlanningError as exc:
        return {"success": False, "failure": f"planning: {exc}"}
    rec = {
        "plan_s": time.perf_counter() - t,
        "approach": grasp.approach,
        "face": grasp.face,
        "closing_axis": grasp.closing_axis,
        "opening_m": float(grasp.opening_m),
    }
    t = time.perf_counter()
    out = execute_grasp(sim, arm, grasp.T_world_grasp, grasp.opening_m, target)
    rec["execute_s"] = time.perf_counter() - t
    failure = None
    if not out.success:
        if out.failed_phase is not None:
            failure = f"{out.failed_phase}: {out.motions[out.failed_phase].status}"
        elif not out.held:
            failure = "not held after lifting"
        else:
            failure = f"lifted only {100 * out.lift_m:.1f} cm"
    rec.update(
        success=bool(out.success),
        failure=failure,
        lift_m=float(out.lift_m),
        touched_others=list(out.touched),
    )
    return rec


def run_scene(name: str, families: tuple, n_objects: int, lying: float, seed: int) -> dict:
    """The three attempts on the scene of `seed`."""
    t0 = time.perf_counter()
    cfg = SceneConfig(
        n_objects=n_objects,
        objects=ProceduralObjects(split="test", families=families),
        lying_prob=lying,
    )
    sim = Simulation(build_scene(cfg, np.random.default_rng(seed)))
    target = sim.objects[0]
    asset = sim.asset(target)
    family = asset.meta["family"]
    record = register(asset, N_VIEWS, np.random.default_rng(seed), features=())
    points = record_points(record)
    symmetries = record_symmetries(record)
    T_true = sim.T_world_obj(target)
    theta = float(np.random.default_rng(1000 + seed).uniform(0.0, 2.0 * np.pi))
    T_turned = T_true @ rotation_about(np.eye(3)[AXIS[family]], theta, np.zeros(3))
    axis_world = T_true[:3, AXIS[family]]
    out = {
        "set": name,
        "seed": seed,
        "target": target,
        "family": family,
        "asset": asset.name,
        # the axis of revolution within 45 degrees of horizontal
        "lying": bool(abs(axis_world[2]) < np.sqrt(0.5)),
        "theta_deg": float(np.degrees(theta)),
        "n_symmetries": len(symmetries),
        "setup_s": time.perf_counter() - t0,
    }
    for key, T, syms in (
        ("unturned", T_true, None),
        ("turned_before", T_turned, None),
        ("turned_after", T_turned, symmetries),
    ):
        out[key] = _attempt(sim, target, T, record, points, syms)
    out["scene_s"] = time.perf_counter() - t0
    return out


def summarise(records: list[dict]) -> dict:
    summary = {}
    for name, *_ in SETS:
        sel = [r for r in records if r["set"] == name]
        if not sel:
            continue
        entry = {
            "n": len(sel),
            "families": {f: sum(r["family"] == f for r in sel) for f in sorted(AXIS)},
            "lying": sum(r["lying"] for r in sel),
            "n_symmetries_median": float(np.median([r["n_symmetries"] for r in sel])),
        }
        for key in ATTEMPTS:
            attempts = [r[key] for r in sel]
            plan_s = [a["plan_s"] for a in attempts if "plan_s" in a]
            entry[key] = {
                "successes": sum(a["success"] for a in attempts),
                "success_rate": float(np.mean([a["success"] for a in attempts])),
                "planning_failures": sum("plan_s" not in a for a in attempts),
                "plan_s_median": float(np.median(plan_s)) if plan_s else None,
            }
        summary[name] = entry
    return summary


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=15, help="scenes per set")
    p.add_argument("--seed0", type=int, default=0, help="first scene seed")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    at_least(1, scenes=args.scenes)
    at_least(0, seed0=args.seed0)
    records: list[dict] = []
    t_start = time.perf_counter()
    for name, families, n_objects, lying, offset in SETS:
        for i in range(args.scenes):
            seed = args.seed0 + offset + i
            r = run_scene(name, families, n_objects, lying, seed)
            records.append(r)
            line = " ".join(f"{k}={'ok' if r[k]['success'] else 'FAIL'}" for k in ATTEMPTS)
            print(
                f"[{name} {i + 1}/{args.scenes}] seed {seed} {r['asset']} "
                f"turn {r['theta_deg']:.0f} deg, {r['n_symmetries']} symmetries: {line}"
            )
            sys.stdout.flush()
    summary = summarise(records)
    write_run(args.out, summary, records, args, t_start)
    print(f"\n{'set':20s} {'n':>3s} {'unturned':>9s} {'turned before':>14s} {'turned after':>13s}")
    for name, s in summary.items():
        cells = [f"{s[k]['successes']}/{s['n']}" for k in ATTEMPTS]
        print(f"{name:20s} {s['n']:3d} {cells[0]:>9s} {cells[1]:>14s} {cells[2]:>13s}")
    print(f"wrote {args.out} ({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    with user_errors():
        raise SystemExit(main())
