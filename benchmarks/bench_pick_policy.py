"""Pick-v0 with perception in the loop: a scripted policy on estimated poses against the same
policy on true poses, and the wrapped env's throughput against the bare env's.

    python benchmarks/bench_pick_policy.py                    # 100 episodes, rgbd, 320x240
    python benchmarks/bench_pick_policy.py --episodes 20 --estimator oracle

Each seeded episode runs twice on the same scene: `tasks.policies.ScriptedPick` reading the
true pose on the bare env (Pick-v0, obs_mode "state"), then reading `target_pose_est` on the
env wrapped in `PoseEstimateObservation` (the estimator tracking the target every step from
the scene camera). Both register the target the same way (5 rendered references). Prints
success of each, the ratio, the tracked pose's error and steps/s of `env.step` alone (the
policy's planning not counted) for the bare and the wrapped env; writes
benchmarks/results/pick_policy.json. `--obstacles` (`tasks.obstacles`) is what the
estimated-pose policy's grasps are planned clear of; the true-pose baseline always plans
against the true scene.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from _cli import Parser, at_least, user_errors, write_result

import tasks  # noqa: F401  (registers the envs)
from perception.estimators.base import registration_features
from perception.metrics import add, adds, diameter
from perception.references import register
from tasks.obstacles import DEFAULT_OBSTACLES, OBSTACLES
from tasks.policies import ScriptedPick
from tasks.wrappers import PoseEstimateObservation

RESULTS = Path(__file__).parent / "results"


def run_episode(env: gym.Env, policy: ScriptedPick, seed: int, record_for) -> dict:
    """One episode of `policy` on `env` from reset(seed); step wall time apart."""
    obs, info = env.reset(seed=seed)
    policy.reset(record_for(env, seed))
    asset = env.unwrapped.target_asset
    error = adds if asset.symmetric else add
    threshold = 0.1 * diameter(asset.model_points)
    step_s, errors, steps = 0.0, [], 0
    while True:
        action = policy(obs, info)
        t = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(action)
        step_s += time.perf_counter() - t
        steps += 1
        # The pose the policy sees: this step's estimate, or the last good one it holds.
        T_est = getattr(env, "estimated_T_world_obj", lambda: None)()
        if T_est is not None:
            T_true = info["T_world_target"]
            errors.append(
                (error(asset.model_points, T_true, T_est),
                 100 * np.linalg.norm(T_true[:3, 3] - T_est[:3, 3]),
                 add(asset.model_points, T_true, T_est))
            )  # fmt: skip
        if terminated or truncated:
            break
    out = {
        "success": bool(info["success"]),
        "steps": steps,
        "step_s": step_s,
        "replans": policy.replans,
        "failure": policy.failure,
        "target": env.unwrapped.target,
    }
    if errors:
        e = np.array(errors)
        out.update(tracked_within_01d=float(np.mean(e[:, 0] < threshold)))
        # Plain ADD, no symmetry forgiven.
        out.update(tracked_within_add_01d=float(np.mean(e[:, 2] < threshold)))
        out.update(trans_err_cm_median=float(np.median(e[:, 1])))
    return out


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--estimator", default="rgbd")
    p.add_argument("--image-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    p.add_argument("--every", type=int, default=1, help="estimate every this many steps")
    p.add_argument("--obstacles", choices=OBSTACLES, default=DEFAULT_OBSTACLES)
    p.add_argument("--out", type=Path, default=RESULTS / "pick_policy.json")
    args = p.parse_args(argv)
    at_least(1, episodes=args.episodes, every=args.every)
    w, h = args.image_size
    make = {"obs_mode": "state", "width": w, "height": h, "max_steps": 200}
    bare = gym.make("tasks:boxgrasp/Pick-v0", **make)
    wrapped = PoseEstimateObservation(
        gym.make("tasks:boxgrasp/Pick-v0", **make), args.estimator, every=args.every
    )
    features = registration_features((wrapped.estimator.name,))

    def bare_record(env: gym.Env, seed: int):  # as the wrapper registers, from the seed's stream
        asset = env.unwrapped.target_asset
        return register(asset, 5, np.random.default_rng(seed), features=features)

    rows = []
    try:
        for seed in range(args.seed, args.seed + args.episodes):
            truth = run_episode(bare, ScriptedPick(bare, "truth", "truth"), seed, bare_record)
            policy = ScriptedPick(wrapped, "estimate", args.obstacles)
            est = run_episode(wrapped, policy, seed, lambda e, _: e.record)
            rows.append({"seed": seed, "truth": truth, "estimate": est})
            print(
                f"seed {seed:3d}  {truth['target']:28s} truth {int(truth['success'])}  "
                f"estimate {int(est['success'])}  replans {est['replans']:2d}  "
                f"tracked within ADD(S)-0.1d {100 * est.get('tracked_within_01d', 0):.0f} % "
                f"of steps, {est.get('trans_err_cm_median', float('nan')):.2f} cm",
                flush=True,
            )
    finally:
        bare.close()
        wrapped.close()
    summary = summarize(rows)
    table = [
        ("policy on true poses (bare env)", f"{100 * summary['truth_success']:.1f} %"),
        (f"policy on {args.estimator} poses (wrapped)",
         f"{100 * summary['estimate_success']:.1f} %"),
        ("estimated / true", f"{100 * summary['ratio']:.1f} %" if summary["ratio"] else "-"),
        ("steps tracked within ADD(S)-0.1d", f"{100 * summary['tracked_within_01d']:.1f} %"),
        ("steps tracked within ADD-0.1d", f"{100 * summary['tracked_within_add_01d']:.1f} %"),
        ("tracked translation error, median (cm)", f"{summary['trans_err_cm_median']:.2f}"),
        ("bare env steps/s", f"{summary['bare_steps_per_s']:.1f}"),
        ("wrapped env steps/s", f"{summary['wrapped_steps_per_s']:.1f}"),
    ]  # fmt: skip
    print()
    for k, v in table:
        print(f"{k:42s} {v}")
    config = {**vars(args), "out": str(args.out)}
    result = {"config": config, "summary": summary, "episodes": rows}
    write_result(args.out, {**result, "load_average": list(os.getloadavg())})


def summarize(rows: list[dict]) -> dict:
    """Success rates, their ratio, the tracked error and both envs' step rates."""
    truth = [r["truth"] for r in rows]
    est = [r["estimate"] for r in rows]
    ts = float(np.mean([r["success"] for r in truth]))
    es = float(np.mean([r["success"] for r in est]))
    errs = [r for r in est if "trans_err_cm_median" in r]
    return {
        "episodes": len(rows),
        "truth_success": ts,
        "estimate_success": es,
        "ratio": es / ts if ts > 0 else None,
        "trans_err_cm_median": float(np.median([r["trans_err_cm_median"] for r in errs])),
        "tracked_within_01d": float(np.mean([r["tracked_within_01d"] for r in errs])),
        "tracked_within_add_01d": float(np.mean([r["tracked_within_add_01d"] for r in errs])),
        "bare_steps_per_s": sum(r["steps"] for r in truth) / sum(r["step_s"] for r in truth),
        "wrapped_steps_per_s": sum(r["steps"] for r in est) / sum(r["step_s"] for r in est),
        "replans_mean": float(np.mean([r["replans"] for r in est])),
    }


if __name__ == "__main__":
    with user_errors():
        main()
