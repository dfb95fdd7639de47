"""Env speed: steps per second of Pick-v0 and GraspPose-v0 against Gymnasium Robotics' Fetch
pick-and-place rendering every step, in the same run; GraspPose-v0 step time by phase.

Run: python benchmarks/bench_envs.py [--rounds 3] [--steps 40] [--grasp-scenes 8]
Prints a table and writes benchmarks/results/bench_envs.json.

Fetch (`FetchPickAndPlace-v4`, its default 480x480 render) is stepped with random actions and
`render()` after every step. Pick-v0 (20 Hz; Fetch steps at 25 Hz) renders its observation
images every step: by default the scene camera at 640x480 and the wrist camera at 128x128,
no multisampling, no skybox; the other rows vary that (4x MSAA and the sky as Fetch draws
them in the "4xMSAA sky" row). Blocks of each env alternate over
`--rounds` rounds so load from other processes hits them alike; the median round is reported.
Reset time is excluded from steps/s (reported apart). GraspPose-v0 (one step = one whole grasp
attempt) is timed with the oracle planner's grasp, split into planning, IK, physics and
rendering.

gymnasium-robotics 1.4.2 asserts `joint_type in (mjJNT_HINGE, mjJNT_SLIDE)` on a numpy int,
which mujoco 4's enums no longer compare equal to inside a tuple; `_patch_fetch_joint_utils`
replaces those four helpers here, in the benchmark only.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
from _cli import Parser, at_least, user_errors

import tasks  # noqa: F401  (registers the boxgrasp envs)
from perception.box import Box3D
from tasks.envs.grasp_pose import grasp_action
from tasks.exceptions import PlanningError
from tasks.grasp_planner import GraspPlanner, OracleGraspPlanner

RESULTS = Path(__file__).parent / "results" / "bench_envs.json"


def _patch_fetch_joint_utils() -> None:
    """Work around gymnasium-robotics 1.4.2 under mujoco 4 (see the module docstring)."""
    from gymnasium_robotics.utils import mujoco_utils as mu

    def dims(model, name: str, free: int, ball: int) -> tuple[int, int]:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if j < 0:
            raise KeyError(f"Joint with name '{name}' is not part of the model!")
        t = int(model.jnt_type[j])
        if t == int(mujoco.mjtJoint.mjJNT_FREE):
            return j, free
        return j, ball if t == int(mujoco.mjtJoint.mjJNT_BALL) else 1

    def set_joint_qpos(model, data, name, value):
        j, n = dims(model, name, 7, 4)
        a = model.jnt_qposadr[j]
        data.qpos[a : a + n] = np.asarray(value).reshape(n)

    def set_joint_qvel(model, data, name, value):
        j, n = dims(model, name, 6, 3)
        a = model.jnt_dofadr[j]
        data.qvel[a : a + n] = np.asarray(value).reshape(n)

    def get_joint_qpos(model, data, name):
        j, n = dims(model, name, 7, 4)
        a = model.jnt_qposadr[j]
        return data.qpos[a : a + n].copy()

    def get_joint_qvel(model, data, name):
        j, n = dims(model, name, 6, 3)
        a = model.jnt_dofadr[j]
        return data.qvel[a : a + n].copy()

    mu.set_joint_qpos, mu.set_joint_qvel = set_joint_qpos, set_joint_qvel
    mu.get_joint_qpos, mu.get_joint_qvel = get_joint_qpos, get_joint_qvel


def make_fetch() -> gym.Env:
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    _patch_fetch_joint_utils()
    return gym.make("FetchPickAndPlace-v4", render_mode="rgb_array")


def render_fetch(env: gym.Env) -> np.ndarray:
    """Fetch's frame, drawn in Fetch's own GL context.

    Gymnasium's MujocoRenderer makes its context current only when it holds more than one
    viewer; with other renderers in the process (ours) it would draw into whichever context
    was made current last, which is faster and wrong (it made Fetch look 2-4x faster here)."""
    env.unwrapped.mujoco_renderer._get_viewer("rgb_array").make_context_current()
    return env.render()


def time_block(env: gym.Env, steps: int, seed: int, render: bool) -> dict:
    """Reset once, then `steps` random steps (resetting on episode end, not timed)."""
    env.action_space.seed(seed)
    t = time.perf_counter()
    env.reset(seed=seed)
    if render:
        render_fetch(env)
    reset_s = time.perf_counter() - t
    stepping = 0.0
    for _ in range(steps):
        a = env.action_space.sample()
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        if render:
            render_fetch(env)
        stepping += time.perf_counter() - t
        if terminated or truncated:
            env.reset()
    return {"steps_per_s": steps / stepping, "reset_s": reset_s}


def bench_speed(rounds: int, steps: int) -> dict:
    configs = {
        "fetch_pick_and_place 480x480": (make_fetch, True),
        "Pick-v0 640x480 scene + 128x128 wrist (default)": (
            lambda: gym.make("tasks:boxgrasp/Pick-v0", max_steps=10_000),
            False,
        ),
        "Pick-v0 640x480 scene": (
            lambda: gym.make("tasks:boxgrasp/Pick-v0", cameras=("scene",), max_steps=10_000),
            False,
        ),
        "Pick-v0 640x480 scene+wrist": (
            lambda: gym.make("tasks:boxgrasp/Pick-v0", wrist_size=(640, 480), max_steps=10_000),
            False,
        ),
        "Pick-v0 640x480 scene+wrist 4xMSAA sky": (
            lambda: gym.make(
                "tasks:boxgrasp/Pick-v0",
                wrist_size=(640, 480),
                multisamples=4,
                skybox=True,
                max_steps=10_000,
            ),
            False,
        ),
        "Pick-v0 128x128 scene+wrist": (
            lambda: gym.make("tasks:boxgrasp/Pick-v0", width=128, height=128, max_steps=10_000),
            False,
        ),
        "Pick-v0 state (no images)": (
            lambda: gym.make("tasks:boxgrasp/Pick-v0", obs_mode="state", max_steps=10_000),
            False,
        ),
    }
    envs = {name: (make(), render) for name, (make, render) in configs.items()}
    per_round: dict[str, list[dict]] = {name: [] for name in envs}
    try:
        for r in range(rounds):
            for name, (env, render) in envs.items():
                per_round[name].append(time_block(env, steps, seed=r, render=render))
                print(f"round {r + 1} {name}: {per_round[name][-1]['steps_per_s']:.1f} steps/s")
                sys.stdout.flush()
    finally:
        for env, _ in envs.values():
            env.close()
    out = {}
    for name, blocks in per_round.items():
        sps = [b["steps_per_s"] for b in blocks]
        out[name] = {
            "steps_per_s_median": float(np.median(sps)),
            "steps_per_s_rounds": sps,
            "reset_s_median": float(np.median([b["reset_s"] for b in blocks])),
        }
    fetch = out["fetch_pick_and_place 480x480"]["steps_per_s_median"]
    for entry in out.values():
        entry["ratio_to_fetch"] = entry["steps_per_s_median"] / fetch
    return out


def bench_grasp_pose(scenes: int, sizes: list[tuple[int, int]]) -> dict:
    """GraspPose-v0 per-step wall time split by phase, with oracle and box-planner grasps."""
    out = {}
    for width, height in sizes:
        for preset, n_objects in (("single", 1), ("clutter", 6)):
            env = gym.make(
                "tasks:boxgrasp/GraspPose-v0",
                preset=preset,
                n_objects=n_objects,
                width=width,
                height=height,
            )
            rows = []
            try:
                for seed in range(scenes):
                    t = time.perf_counter()
                    env.reset(seed=seed)
                    reset_s = time.perf_counter() - t
                    u = env.unwrapped
                    t = time.perf_counter()
                    try:
                        best = OracleGraspPlanner(u.sim, u.arm).plan_object(u.target)[0]
                    except PlanningError:
                        continue
                    oracle_planning_s = time.perf_counter() - t
                    asset = u.target_asset
                    box = Box3D(asset.box_min, asset.box_max)
                    planner = GraspPlanner(u.sim, u.arm)
                    t = time.perf_counter()
                    try:
                        planner.plan(u.sim.T_world_obj(u.target), box, target=u.target)
                        box_planning_s = time.perf_counter() - t
                        planning_ik_s = planner.last_timings["ik"]
                    except PlanningError:
                        box_planning_s = planning_ik_s = float("nan")
                    t = time.perf_counter()
                    _, reward, *_ = env.step(grasp_action(best.T_world_grasp, best.opening_m))
                    step_s = time.perf_counter() - t
                    timings = dict(u.last_timings)
                    rows.append(
                        {
                            "seed": seed,
                            "success": bool(reward),
                            "reset_s": reset_s,
                            "step_s": step_s,
                            "planning_s": box_planning_s,
                            "planning_ik_s": planning_ik_s,
                            "oracle_planning_s": oracle_planning_s,
                            "ik_s": timings["ik"],
                            "physics_s": timings["physics"],
                            "rendering_s": timings["rendering"],
                        }
                    )
            finally:
                env.close()
            keys = [k for k in rows[0] if k.endswith("_s")] if rows else []
            key = f"GraspPose-v0 {width}x{height} {preset}"
            out[key] = {
                "n": len(rows),
                "success_rate": float(np.mean([r["success"] for r in rows])) if rows else None,
                "median": {k: float(np.nanmedian([r[k] for r in rows])) for k in keys},
                "rows": rows,
            }
            m = out[key]["median"]
            print(
                f"{key}: step {m.get('step_s', 0):.3f} s (IK {m.get('ik_s', 0):.3f}, physics "
                f"{m.get('physics_s', 0):.3f}, rendering {m.get('rendering_s', 0):.3f}); "
                f"planning {m.get('planning_s', 0):.3f} s; reset {m.get('reset_s', 0):.2f} s"
            )
            sys.stdout.flush()
    return out


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=40, help="timed steps per env per round")
    p.add_argument("--grasp-scenes", type=int, default=8)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    at_least(1, rounds=args.rounds, steps=args.steps, grasp_scenes=args.grasp_scenes)
    load_before = os.getloadavg()
    speed = bench_speed(args.rounds, args.steps)
    grasp = bench_grasp_pose(args.grasp_scenes, [(640, 480), (128, 128)])
    payload = {
        "command": " ".join(sys.argv),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "cpu_count": os.cpu_count(),
        "speed": speed,
        "grasp_pose": grasp,
    }
    print(f"\n{'env':48s} {'steps/s':>8s} {'x Fetch':>8s} {'reset s':>8s}")
    for name, e in speed.items():
        print(
            f"{name:48s} {e['steps_per_s_median']:8.1f} {e['ratio_to_fetch']:8.2f} "
            f"{e['reset_s_median']:8.2f}"
        )
    print(
        f"\n{'GraspPose-v0 (median s)':34s} {'step':>6s} {'IK':>6s} {'phys':>6s} {'render':>6s} "
        f"{'plan':>6s}"
    )
    for name, e in grasp.items():
        if not e["n"]:
            print(f"{name:34s} no scene: the oracle planner found no grasp")
            continue
        m = e["median"]
        print(
            f"{name:34s} {m['step_s']:6.3f} {m['ik_s']:6.3f} {m['physics_s']:6.3f} "
            f"{m['rendering_s']:6.3f} {m['planning_s']:6.3f}"
        )
    print(f"load average before {load_before}, after {payload['load_average_after']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    with user_errors():
        raise SystemExit(main())
