"""Arm control benchmark: IK time per tick, physics rate with the arm, pick success, slip.

Run: python benchmarks/arm_control.py [--picks N] [--scenes N]
Prints a table and writes benchmarks/results/arm_control.json.

Picks use the true object pose and box (a plain top-down grasp across the narrower horizontal
side of the box), so they measure the controller, not a planner or an estimator.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import mujoco
import numpy as np
import trimesh
from _cli import Parser, at_least, user_errors

from scenes.asset import ObjectAsset, VisualMesh, add_object
from scenes.builder import SceneConfig, build_scene
from scenes.panda import (
    GRIPPER_MAX_OPENING,
    HOME_QPOS,
    add_panda,
    configure_physics,
    set_panda_state,
)
from sim.arm import ArmController

RESULTS = Path(__file__).parent / "results" / "arm_control.json"


def _cube_scene(rng: np.random.Generator) -> tuple[mujoco.MjModel, mujoco.MjData]:
    mesh = trimesh.creation.box(extents=[0.05] * 3)
    asset = ObjectAsset(
        "cube",
        (VisualMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int32)),),
        (np.asarray(mesh.vertices),),
        mass=0.1,
        textured=False,
    )
    spec = mujoco.MjSpec()
    configure_physics(spec)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.8, 0.8, 0.02], pos=[0.3, 0, -0.02]
    )
    add_panda(spec)
    yaw = rng.uniform(-math.pi, math.pi)
    pos = (rng.uniform(0.35, 0.7), rng.uniform(-0.25, 0.25), 0.0255)
    add_object(spec, asset, "cube", pos=pos, quat=(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)))
    model = spec.compile()
    data = mujoco.MjData(model)
    set_panda_state(model, data)
    for _ in range(100):
        mujoco.mj_step(model, data)
    return model, data


def top_down_grasp(data: mujoco.MjData, body: str, box_min, box_max) -> np.ndarray | None:
    """T_world_grasp across the narrower horizontal side of the object's box, 2 cm below its
    top (or at mid-height for low objects); None when no side fits the gripper."""
    R = data.body(body).xmat.reshape(3, 3)
    centre_obj = (np.asarray(box_min) + np.asarray(box_max)) / 2
    extents = np.asarray(box_max) - np.asarray(box_min)
    up = int(np.argmax(np.abs(R[2])))
    sides = [i for i in range(3) if i != up]
    across = min(sides, key=lambda i: extents[i])
    if extents[across] > GRIPPER_MAX_OPENING - 0.008:
        return None
    centre = data.body(body).xpos + R @ centre_obj
    top = centre[2] + extents[up] / 2
    height = max(top - min(0.02, extents[up] / 2), 0.015)
    x = R[:, across].copy()
    x[2] = 0.0
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = [centre[0], centre[1], height]
    return T


def pick(arm: ArmController, data: mujoco.MjData, body: str, T: np.ndarray) -> dict:
    """Pre-grasp, approach, close, lift 15 cm, hold 1 s; success as docs/architecture.md
    defines it."""
    rest_z = data.body(body).xpos[2]
    T_pre = T.copy()
    T_pre[2, 3] += 0.10
    t0 = time.perf_counter()
    results = [arm.open_gripper(), arm.move_to(T_pre)]
    if results[-1].arrived:
        results.append(arm.approach([0.0, 0.0, -1.0], 0.10, allowed=[body]))
    if results[-1].arrived:
        results.append(arm.close_gripper(allowed=[body]))
    grasped = results[-1].status == "stalled" and body in results[-1].held
    if grasped:
        results.append(arm.lift(0.15))
    T_start = _rel(arm, data, body)
    held = arm.hold(1.0)
    slip_mm = float(np.linalg.norm(_rel(arm, data, body)[:3, 3] - T_start[:3, 3]) * 1000)
    results.append(held)
    wall = time.perf_counter() - t0
    rise = float(data.body(body).xpos[2] - rest_z)
    ticks = sum(r.steps for r in results) / arm.steps_per_tick
    ik_ticks = sum(r.steps for r in results[:-1] if r.ik_wall_s > 0) / arm.steps_per_tick
    return {
        "success": bool(grasped and rise >= 0.10 and body in held.held),
        "statuses": [r.status for r in results],
        "unexpected": sorted({other for r in results for _, other in r.unexpected}),
        "rise_m": rise,
        "slip_mm": slip_mm if body in held.held else None,
        "wall_s": wall,
        "sim_s": sum(r.sim_time for r in results),
        "ik_s": sum(r.ik_wall_s for r in results),
        "physics_s": sum(r.physics_wall_s for r in results),
        "steps": sum(r.steps for r in results),
        "ticks": ticks,
        "ik_ticks": ik_ticks,
    }


def _rel(arm: ArmController, data: mujoco.MjData, body: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.body(body).xmat.reshape(3, 3)
    T[:3, 3] = data.body(body).xpos
    return np.linalg.inv(arm.grasp_pose()) @ T


def physics_rate(model: mujoco.MjModel, data: mujoco.MjData, steps: int = 2000) -> float:
    t0 = time.perf_counter()
    mujoco.mj_step(model, data, nstep=steps)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--picks", type=int, default=20, help="single 5 cm cubes to pick")
    parser.add_argument("--scenes", type=int, default=3, help="10-object scenes to clear")
    args = parser.parse_args()
    at_least(1, picks=args.picks, scenes=args.scenes)
    rng = np.random.default_rng(0)

    cube_runs = []
    for _ in range(args.picks):
        model, data = _cube_scene(rng)
        arm = ArmController(model, data)
        T = top_down_grasp(data, "cube", [-0.025] * 3, [0.025] * 3)
        cube_runs.append(pick(arm, data, "cube", T))

    # Reachability checks as a grasp planner makes them: top-down targets over the workspace.
    model, data = _cube_scene(rng)
    arm = ArmController(model, data)
    ik_ms, ik_ok = [], []
    for _ in range(50):
        yaw = rng.uniform(-math.pi, math.pi)
        xyz = (rng.uniform(0.35, 0.7), rng.uniform(-0.25, 0.25), rng.uniform(0.02, 0.2))
        T = np.eye(4)
        T[:3, :3] = np.array(
            [[math.cos(yaw), math.sin(yaw), 0], [math.sin(yaw), -math.cos(yaw), 0], [0, 0, -1]]
        )
        T[:3, 3] = xyz
        t0 = time.perf_counter()
        ik_ok.append(arm.solve_ik(T, q_init=HOME_QPOS).ok)
        ik_ms.append(1000 * (time.perf_counter() - t0))

    clutter_runs, rates = [], []
    for seed in range(args.scenes):
        scene = build_scene(SceneConfig(n_objects=10), np.random.default_rng(seed))
        data = mujoco.MjData(scene.model)
        mujoco.mj_resetDataKeyframe(scene.model, data, scene.initial_key)
        rates.append(physics_rate(scene.model, data))
        mujoco.mj_resetDataKeyframe(scene.model, data, scene.initial_key)
        mujoco.mj_forward(scene.model, data)
        arm = ArmController(scene.model, data)
        for name in scene.objects:
            asset = scene.assets[name]
            T = top_down_grasp(data, name, asset.box_min, asset.box_max)
            if T is None:
                continue
            run = pick(arm, data, name, T)
            run["object"] = asset.source
            clutter_runs.append(run)
            arm.open_gripper()
            arm.go_home()

    def summary(runs: list[dict]) -> dict:
        ok = [r for r in runs if r["success"]]
        slips = [r["slip_mm"] for r in runs if r["slip_mm"] is not None]
        ticks = sum(r["ik_ticks"] for r in runs)
        return {
            "attempts": len(runs),
            "success_rate": len(ok) / max(len(runs), 1),
            "ik_ms_per_tick": 1000 * sum(r["ik_s"] for r in runs) / max(ticks, 1),
            "physics_steps_per_s": sum(r["steps"] for r in runs)
            / max(sum(r["physics_s"] for r in runs), 1e-9),
            "wall_s_per_attempt": float(np.mean([r["wall_s"] for r in runs])) if runs else 0.0,
            "sim_s_per_attempt": float(np.mean([r["sim_s"] for r in runs])) if runs else 0.0,
            "slip_mm_median": float(np.median(slips)) if slips else None,
            "slip_mm_max": float(np.max(slips)) if slips else None,
        }

    report = {
        "cube_5cm": summary(cube_runs),
        "clutter_10": summary(clutter_runs),
        "free_physics_steps_per_s_arm_plus_10_objects": float(np.mean(rates)) if rates else None,
        "solve_ik_ms_median": float(np.median(ik_ms)),
        "solve_ik_ok_rate": float(np.mean(ik_ok)),
        "failures": [
            {k: r[k] for k in ("object", "statuses", "unexpected", "rise_m") if k in r}
            for r in cube_runs + clutter_runs
            if not r["success"]
        ],
    }
    keys = ("attempts", "success_rate", "ik_ms_per_tick", "physics_steps_per_s",
            "wall_s_per_attempt", "sim_s_per_attempt", "slip_mm_median", "slip_mm_max")  # fmt: skip
    print(f"{'metric':<24}{'cube_5cm':>14}{'clutter_10':>14}")
    for k in keys:
        row = [report["cube_5cm"][k], report["clutter_10"][k]]
        print(f"{k:<24}" + "".join(f"{v:>14.3f}" if v is not None else f"{'-':>14}" for v in row))
    rate = report["free_physics_steps_per_s_arm_plus_10_objects"]
    print(f"free physics steps/s, arm + 10 objects: {rate:.0f}" if rate else "")
    print(
        f"solve_ik (top-down targets over the workspace): {report['solve_ik_ms_median']:.1f} ms "
        f"median, {100 * report['solve_ik_ok_rate']:.0f} % solved"
    )
    for f in report["failures"]:
        print("failed:", f)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    with user_errors():
        main()
