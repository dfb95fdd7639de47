"""The wrist camera as a sensor: each estimator's accuracy from the wrist camera at the
pre-grasp pose against the scene camera's, on the same targets at the same instant.

    python benchmarks/bench_wrist_camera.py                              # 30 scenes
    python benchmarks/bench_wrist_camera.py --estimators boxdreamer,matching --visible 0.3 0.7

Scenes as `boxgrasp eval` builds them (same config fields and episode seeds, 640 x 480, the
Panda's wrist camera on). The hand goes to the pre-grasp pose of the target's oracle grasp
(10 cm back along the approach, fingers open), where closed loop re-estimates; there both
cameras render the target, and every estimator estimates its pose from scratch (no
tracking) from each view, against the registration of 5 reference views. Prints per
estimator and camera ADD(S)-0.1d, Proj2D@5px, the median rotation error and the target's
median visible pixels, and how often `--closed-loop-camera best` (more visible pixels, a mask
clear of the border) picks the wrist; writes benchmarks/results/wrist_camera.json.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import torch
from _cli import BadArgument, Parser, at_least, user_errors, write_result
from bench_rgbd import _scene, reference_views

from perception.estimators import make_estimator
from perception.estimators.base import registration_features
from perception.metrics import add, adds, diameter, proj2d, rotation_error_deg
from perception.sim_query import query_from_camera
from sim.arm import ArmController
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.evaluation.closed_loop import view_quality
from tasks.evaluation.config import EvalConfig, episode_seed, phase_rng
from tasks.exceptions import PlanningError
from tasks.grasp_planner import OracleGraspPlanner

RESULTS = Path(__file__).parent / "results"
CAMERAS = ("scene", "wrist")


def pregrasp_views(cfg: EvalConfig, index: int):  # noqa: ANN201
    """Episode `index`: (asset, seed, {camera: (query or None, T_cam_obj truth)}) with the hand
    at the pre-grasp pose of the oracle's best grasp; None when no grasp is reachable."""
    seed = episode_seed(cfg.seed, index)
    scene = _scene(cfg, seed)
    sim = Simulation(scene)
    target = scene.target
    arm = ArmController(sim.model, sim.data)
    try:
        grasp = OracleGraspPlanner(sim, arm).plan_object(target)[0]
    except PlanningError:
        return None
    T_pre = grasp.T_world_grasp.copy()
    T_pre[:3, 3] -= 0.10 * T_pre[:3, 2]
    arm.open_gripper(grasp.opening_m)
    if not arm.move_to(T_pre).arrived:
        return None
    views = {}
    with SceneRenderer(sim, *cfg.image_size) as renderer:
        for name, camera in zip(CAMERAS, (scene.camera, "panda/wrist"), strict=True):
            query = query_from_camera(sim, renderer, camera, target, phase_rng(seed, 2, 0))
            views[name] = (query, sim.T_cam_obj(camera, target))
    return scene.assets[target], seed, views


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", default="procedural")
    p.add_argument("--estimators", default="boxdreamer,matching,rgbd")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=26)
    p.add_argument("--visible", type=float, nargs=2, default=None, metavar=("MIN", "MAX"))
    p.add_argument("--out", type=Path, default=RESULTS / "wrist_camera.json")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.estimators.split(",") if n.strip()]
    at_least(1, episodes=args.episodes)
    if not names:
        raise BadArgument("--estimators is empty; e.g. boxdreamer,matching,rgbd")
    estimators = {n: make_estimator(n) for n in names}
    torch.set_num_threads(1)
    cfg = EvalConfig(
        objects=args.objects, estimators=tuple(names), episodes=args.episodes, seed=args.seed,
        visible=None if args.visible is None else tuple(args.visible), closed_loop=True,
    )  # fmt: skip
    features = registration_features(names)
    rows = []
    for i in range(args.episodes):
        got = pregrasp_views(cfg, i)
        if got is None:
            print(f"scene {i + 1}/{args.episodes}: no reachable pre-grasp pose, skipped")
            continue
        asset, seed, views = got
        refs, record = reference_views(cfg, asset, seed)
        for f in features:
            est = make_estimator(f)
            record = record.with_features(est.feature_key, est.prepare(refs, record))
        pts, d = asset.model_points, diameter(asset.model_points)
        error = adds if asset.symmetric else add
        row = {"object": asset.name, "symmetric": asset.symmetric}
        quality = {c: view_quality(q) for c, (q, _) in views.items()}
        row["best"] = max(quality, key=quality.get)
        for camera, (query, T_gt) in views.items():
            row[camera] = {"pixels": 0 if query is None else int(query.detection.mask.sum())}
            for n, est in estimators.items():
                out = None if query is None else est.estimate(query, record)
                T = None if out is None or not out.ok else out.T_cam_obj
                K = None if query is None else query.K
                row[camera][n] = {
                    "ok_01d": bool(error(pts, T_gt, T) < 0.1 * d),
                    "add_01d": bool(add(pts, T_gt, T) < 0.1 * d),
                    "proj_5px": bool(K is not None and proj2d(pts, K, T_gt, T) < 5.0),
                    "rot_err_deg": _finite(rotation_error_deg(T_gt, T)),
                }
        rows.append(row)
        line = "  ".join(
            f"{c}: " + " ".join(f"{n} {int(row[c][n]['ok_01d'])}" for n in names) for c in CAMERAS
        )
        print(f"scene {i + 1}/{args.episodes}: {asset.name:28s} {line}", flush=True)
    if not rows:
        raise BadArgument("no scene had a reachable pre-grasp pose; try another --seed")
    summary = summarize(rows, names)
    print(f"\n{'estimator':12s} {'camera':7s} {'ADD(S)-0.1d':>12s} {'ADD-0.1d':>9s} "
          f"{'Proj2D@5px':>11s} {'rot med':>8s} {'pixels':>7s}")  # fmt: skip
    for n in names:
        for c in CAMERAS:
            s = summary[n][c]
            rot = "-" if s["rot_err_deg_median"] is None else f"{s['rot_err_deg_median']:.1f}"
            print(
                f"{n:12s} {c:7s} {100 * s['ADD(S)-0.1d']:11.1f}% {100 * s['ADD-0.1d']:8.1f}% "
                f"{100 * s['Proj2D@5px']:10.1f}% "
                f"{rot:>8s} {summary['pixels_median'][c]:7.0f}"
            )
    print(f"best camera picks the wrist in {100 * summary['best_is_wrist']:.0f} % of scenes")
    command = ["python benchmarks/bench_wrist_camera.py", *(sys.argv[1:] if argv is None else argv)]
    write_result(
        args.out,
        {"command": " ".join(command), "load_average": list(os.getloadavg()),
         "summary": summary, "scenes": rows},
    )  # fmt: skip


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def summarize(rows: list[dict], names: list[str]) -> dict:
    """Per estimator and camera: ADD(S)-0.1d, ADD-0.1d, Proj2D@5px, median rotation error;
    pixels."""
    out: dict = {"n_scenes": len(rows)}
    for n in names:
        out[n] = {}
        for c in CAMERAS:
            r = [row[c][n] for row in rows]
            rot = [x["rot_err_deg"] for x in r if x["rot_err_deg"] is not None]
            out[n][c] = {
                "ADD(S)-0.1d": float(np.mean([x["ok_01d"] for x in r])),
                # Plain ADD, no symmetry forgiven.
                "ADD-0.1d": float(np.mean([x["add_01d"] for x in r])),
                "Proj2D@5px": float(np.mean([x["proj_5px"] for x in r])),
                "rot_err_deg_median": float(np.median(rot)) if rot else None,
            }
    out["pixels_median"] = {
        c: float(np.median([row[c]["pixels"] for row in rows])) for c in CAMERAS
    }
    out["best_is_wrist"] = float(np.mean([row["best"] == "wrist" for row in rows]))
    return out


if __name__ == "__main__":
    with user_errors():
        main()
