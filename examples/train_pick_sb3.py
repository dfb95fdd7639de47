"""Train a stable-baselines3 agent on Pick-v0 from proprioception plus estimated target poses.

Run: python examples/train_pick_sb3.py [--algo sac] [--steps 3000] [--estimator oracle]

Pick-v0 in obs_mode "state" (joint angles, gripper, hand pose, target id) wrapped in
`PoseEstimateObservation`, which adds the target's pose as estimated from the scene camera
every `--every` steps (the oracle by default). A short run shows the learning curve, not a
solved task: episode return and success against environment steps, written to
pick_learning_curve.png (and .json).

Training on estimated poses: `--estimator rgbd --every 1 --image-size 320` gives the policy
what a robot with a depth camera would see. The wrapper registers each target from 5
rendered RGB-D references at reset (about 0.6 s, cached per object), estimates its pose
globally once, then tracks it every step from the last estimate (`Estimator.track`: rgbd's
fine stage, about 20 ms; it falls back to the global search when the track is lost, e.g.
the hand hides the object), so the observation's pose carries the tracker's real errors and
lags; `--no-track` searches from scratch every step instead. The scene render is the larger
cost per step: `benchmarks/bench_pick_policy.py` measures the wrapped env's steps/s against
the bare env's on the same episodes, and how a scripted policy (`tasks.policies.ScriptedPick`)
picks from rgbd's tracked poses against the truth; train on the oracle's poses for speed and
evaluate on rgbd's by changing `--estimator` alone (the observation space is the same).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402

import tasks  # noqa: E402, F401  (registers the envs)
from tasks.wrappers import PoseEstimateObservation  # noqa: E402


class EpisodeLog(BaseCallback):
    """Collects (timestep, return, length, success) of every finished episode."""

    def __init__(self) -> None:
        super().__init__()
        self.episodes: list[dict] = []

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if done and "episode" in info:
                self.episodes.append(
                    {
                        "timestep": int(self.num_timesteps),
                        "return": float(info["episode"]["r"]),
                        "length": int(info["episode"]["l"]),
                        "success": bool(info.get("success", False)),
                    }
                )
                e = self.episodes[-1]
                print(
                    f"step {e['timestep']:6d}  episode {len(self.episodes):4d}  return "
                    f"{e['return']:7.2f}  length {e['length']:3d}  success {e['success']}"
                )
        return True


def make_env(args: argparse.Namespace) -> gym.Env:
    env = gym.make(
        "tasks:boxgrasp/Pick-v0",
        obs_mode="state",
        max_steps=args.episode_steps,
        episodes_per_scene=args.episodes_per_scene,
        width=args.image_size,
        height=args.image_size,
    )
    env = PoseEstimateObservation(
        env, estimator=args.estimator, every=args.every, track=not args.no_track
    )
    return Monitor(env, info_keywords=("success",))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--algo", choices=("sac", "ppo"), default="sac")
    p.add_argument("--steps", type=int, default=3000, help="environment steps to train")
    p.add_argument("--episode-steps", type=int, default=100, help="5 s at 20 Hz")
    p.add_argument("--episodes-per-scene", type=int, default=10)
    p.add_argument("--estimator", default="oracle")
    p.add_argument("--every", type=int, default=10, help="estimate the pose every k steps")
    p.add_argument("--image-size", type=int, default=128, help="scene camera for estimation")
    p.add_argument(
        "--no-track", action="store_true", help="estimate from scratch every time, not tracked"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("pick_learning_curve.png"))
    args = p.parse_args()

    torch.set_num_threads(1)
    env = make_env(args)
    if args.algo == "sac":
        model = SAC(
            "MultiInputPolicy",
            env,
            learning_starts=min(500, args.steps // 4),
            batch_size=128,
            seed=args.seed,
            verbose=0,
        )
    else:
        model = PPO("MultiInputPolicy", env, n_steps=250, batch_size=50, seed=args.seed)
    log = EpisodeLog()
    t = time.perf_counter()
    env.reset(seed=args.seed)
    model.learn(total_timesteps=args.steps, callback=log)
    wall = time.perf_counter() - t
    env.close()
    print(f"trained {args.steps} steps in {wall:.0f} s ({args.steps / wall:.1f} steps/s)")

    episodes = log.episodes
    curve = {"args": {k: str(v) for k, v in vars(args).items()}, "wall_s": wall}
    curve["episodes"] = episodes
    args.out.with_suffix(".json").write_text(json.dumps(curve, indent=1))
    if episodes:
        x = np.array([e["timestep"] for e in episodes])
        r = np.array([e["return"] for e in episodes])
        k = max(1, len(r) // 10)
        smooth = np.convolve(r, np.ones(k) / k, mode="valid")
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(x, r, ".", alpha=0.4, label="episode return")
        ax.plot(x[k - 1 :], smooth, "-", label=f"mean of {k}")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("return (reach + grasp + lift)")
        rate = np.mean([e["success"] for e in episodes])
        ax.set_title(
            f"{args.algo.upper()} on Pick-v0, state + {args.estimator} pose every "
            f"{args.every} steps (success {rate:.0%})"
        )
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out, dpi=120)
        print(f"wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
