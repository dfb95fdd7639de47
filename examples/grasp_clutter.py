"""Grasp every object of a cluttered scene from estimated poses, through GraspPose-v0.

Run: python examples/grasp_clutter.py [--estimator matching] [--objects 6] [--seed 0]

For each object of one scene (each attempt starts from the same settled scene): register the
object from 5 rendered reference views, estimate its pose in the scene camera's image from its
detection box, plan a grasp on the estimated pose and the registered box (fitted to the
registration's surface points unless --box-only), execute it as one `GraspPose-v0` step.
Prints a line per object and writes a contact sheet of the lifted objects to grasp_clutter.png
(rows of four panels, the last row padded with black).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

import tasks  # noqa: F401  (registers the envs)
from tasks.envs.grasp_pose import grasp_action
from tasks.exceptions import PlanningError
from tasks.grasp_planner import GraspPlanner, record_points
from tasks.wrappers import PoseEstimateObservation


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--estimator", default="matching", help="oracle, matching, boxdreamer, ...")
    p.add_argument("--objects", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--box-only", action="store_true", help="plan on the box alone")
    p.add_argument("--out", type=Path, default=Path("grasp_clutter.png"))
    args = p.parse_args()

    env = PoseEstimateObservation(
        gym.make(
            "tasks:boxgrasp/GraspPose-v0",
            preset="clutter",
            n_objects=args.objects,
            width=args.width,
            height=args.height,
            render_mode="rgb_array",
        ),
        estimator=args.estimator,
    )
    frames, successes = [], 0
    try:
        obs, info = env.reset(seed=args.seed, options={"target": 1})
        names = info["object_names"]
        frames.append(env.render())
        for target in range(1, len(names) + 1):
            if target > 1:
                obs, info = env.reset(options={"keep_scene": True, "target": target})
            name = info["target_name"]
            est = info["pose_estimate"]
            T_world_obj = env.estimated_T_world_obj()
            if not est["ok"] or T_world_obj is None:
                print(f"{name:28s} estimate failed: {est['failure']}")
                continue
            errors = f"pose error {est['rot_err_deg']:5.1f} deg {est['trans_err_cm']:5.1f} cm"
            u = env.unwrapped
            points = None if args.box_only else record_points(env.record)
            planner = GraspPlanner(u.sim, u.arm)
            try:
                grasp = planner.plan(T_world_obj, env.record.box, target=name, points_obj=points)[0]
            except PlanningError as exc:
                print(f"{name:28s} {errors}; no grasp: {exc}")
                continue
            obs, reward, _, _, info = env.step(grasp_action(grasp.T_world_grasp, grasp.opening_m))
            g = info["grasp"]
            successes += int(reward)
            touched = f", touched {', '.join(g['touched_others'])}" if g["touched_others"] else ""
            outcome = "lifted" if reward else f"failed ({g['failed_phase'] or 'not held'})"
            print(
                f"{name:28s} {errors}; {grasp.approach} grasp on {grasp.face}: {outcome}, "
                f"lift {100 * g['lift_m']:.1f} cm{touched}"
            )
            frames.append(env.render())
    finally:
        env.close()
    print(f"{successes}/{len(names)} objects grasped and lifted with {args.estimator} poses")
    sheet = np.concatenate([np.concatenate(frames[i : i + 4], axis=1) for i in _rows(frames)])
    iio.imwrite(args.out, sheet)
    print(f"wrote {args.out}")
    return 0


def _rows(frames: list[np.ndarray]) -> range:
    """Start indices of rows of 4 frames; pads the list with black frames to a full row."""
    while len(frames) % 4:
        frames.append(np.zeros_like(frames[0]))
    return range(0, len(frames), 4)


if __name__ == "__main__":
    raise SystemExit(main())
