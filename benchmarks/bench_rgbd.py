"""The RGB-D estimator on the evaluation's scenes: accuracy and time per query by stage.

    python benchmarks/bench_rgbd.py                                  # 30 scenes, visible >= 0.9
    python benchmarks/bench_rgbd.py --visible 0.1 0.5 --seed 22      # heavy occlusion
    python benchmarks/bench_rgbd.py --variants rgbd,rgbd-none,boxdreamer+rgbd,boxdreamer+rgbd-seeds

Scenes as `boxgrasp eval` builds them (same config fields, same episode seeds; 640 x 480,
detection from the segmentation with the evaluation's default box noise, which is 0): the
target of each scene is registered from 5 rendered RGB-D views and every variant estimates
its pose from the same query, on one thread. Variants: `rgbd` (the default search),
`rgbd-none` / `rgbd-keypoints` (its appearance tie-break off / by SIFT votes instead of
colour), `boxdreamer+rgbd` (seeded by the corner network, with the grid),
`boxdreamer+rgbd-seeds` (the seeds alone, no grid), and any registered estimator name (e.g.
`boxdreamer+sift`, `matching`). Prints ADD(S)-0.1d, plain ADD-0.1d beside it, the same up to
the symmetries of the objects whose look is uniform (`true_symmetries`), the median rotation
error, the confidence's AUROC (right poses above wrong ones), median and 90th percentile
milliseconds and the median of each stage; and the registration time with the object model.
Writes benchmarks/results/rgbd.json.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _cli import (
    BadArgument,
    Parser,
    add_episode_args,
    check_episode_args,
    user_errors,
    write_result,
)

from perception.box import Box3D
from perception.estimators import make_estimator
from perception.estimators.base import registration_features
from perception.estimators.rgbd import RGBDEstimator, SearchConfig, Seeded
from perception.metrics import (
    add,
    add_01d,
    add_or_adds,
    add_up_to,
    adds,
    diameter,
    rotation_error_deg,
)
from perception.references import render_references
from perception.registration import build_record
from perception.sim_query import query_from_camera
from perception.symmetry import object_symmetries
from scenes.builder import build_scene
from scenes.exceptions import PlacementError
from sim.depth_noise import DepthNoise
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import pixel_counts
from tasks.evaluation.config import EvalConfig, episode_seed, phase_rng
from tasks.evaluation.episode import scene_config
from tasks.grasp_planner import surface_points

RESULTS = Path(__file__).parent / "results"

VARIANTS = {
    "rgbd": lambda: make_estimator("rgbd"),
    "rgbd-none": lambda: RGBDEstimator(SearchConfig(appearance="none")),
    "rgbd-keypoints": lambda: RGBDEstimator(SearchConfig(appearance="keypoints")),
    "boxdreamer+rgbd": lambda: make_estimator("boxdreamer+rgbd"),
    "boxdreamer+rgbd-seeds": lambda: Seeded(make_estimator("boxdreamer"), grid=False),
}


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _median(x: np.ndarray) -> float | None:
    return float(np.median(x)) if len(x) else None


def _auroc(score: np.ndarray, hit: np.ndarray) -> float | None:
    """The chance that a right pose has a higher confidence than a wrong one (ties count
    half): 0.5 for a confidence that says nothing, 1 for one that ranks every right pose
    above every wrong one; None without both."""
    right, wrong = score[hit], score[~hit]
    if not len(right) or not len(wrong):
        return None
    above = (right[:, None] > wrong[None, :]).mean() + 0.5 * (
        right[:, None] == wrong[None, :]
    ).mean()
    return float(above)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _make(name: str):  # noqa: ANN202
    return VARIANTS[name]() if name in VARIANTS else make_estimator(name)


def _scene(cfg: EvalConfig, seed: int):  # noqa: ANN202
    """The episode's scene, as `boxgrasp eval` draws it (streams 0, 1, 2 of its seed)."""
    for attempt in range(3):
        try:
            return build_scene(scene_config(cfg), phase_rng(seed, 0, attempt))
        except PlacementError:
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def evaluation_query(cfg: EvalConfig, index: int, depth_noise: DepthNoise | None = None):  # noqa: ANN201
    """Episode `index` of `cfg` as `boxgrasp eval` draws it: (asset, query or None, T_cam_obj of
    the target, its visible fraction, the episode seed)."""
    seed = episode_seed(cfg.seed, index)
    scene = _scene(cfg, seed)
    sim = Simulation(scene)
    target = scene.target
    with SceneRenderer(sim, *cfg.image_size) as renderer:
        query = query_from_camera(
            sim, renderer, scene.camera, target, phase_rng(seed, 2, 0),
            detection_noise=cfg.detection_noise, depth_noise=depth_noise,
            mask_noise_px=cfg.mask_noise,
        )  # fmt: skip
        T_gt = sim.T_cam_obj(scene.camera, target)
        visible, alone = pixel_counts(sim, renderer, scene.camera, [target])[target]
    return scene.assets[target], query, T_gt, visible / max(alone, 1), seed


def true_symmetries(asset) -> np.ndarray:  # noqa: ANN001
    """The symmetries [S, 4, 4] of shape and appearance that the evaluation can know from the
    asset: those of its mesh (`object_symmetries` on 20000 points spread over its surface by
    area, `surface_points`, a complete surface: an imported mesh's vertices alone are too
    unevenly spread for a turn to land them on each other) where
    its look is uniform (`ObjectAsset.uniform_look`: no texture, or a MuJoCo texuniform
    pattern, which a turn leaves looking the same), else the identity alone (a label breaks
    them; an object marked symmetric is scored with ADD-S anyway)."""
    if not asset.uniform_look or asset.symmetric:
        return np.eye(4)[None]
    pts = surface_points(asset, 20000)
    return object_symmetries(pts, Box3D(pts.min(axis=0), pts.max(axis=0)))


def reference_views(cfg: EvalConfig, asset, seed: int):  # noqa: ANN001, ANN201
    """(views, record without features) of the episode's registration, as the evaluation
    draws it (stream 1 of the episode seed)."""
    rng = phase_rng(seed, 1, 0)
    views = render_references(asset, cfg.n_refs, rng, size=cfg.ref_size)
    return views, build_record(views, rng, name=asset.name)


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variants", default="rgbd,rgbd-none")
    p.add_argument("--objects", default="procedural", help="procedural, or a folder of objects")
    add_episode_args(p)
    p.add_argument("--depth-noise", type=float, default=0.0, help="DepthNoise.scaled(S); 0: off")
    p.add_argument("--mask-noise", type=float, default=0.0, help="mask boundary error, px")
    p.add_argument("--out", type=Path, default=RESULTS / "rgbd.json")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    check_episode_args(args)
    if not names:
        raise BadArgument("--variants is empty; e.g. rgbd,rgbd-none,boxdreamer+rgbd")
    if not (args.depth_noise >= 0 and args.mask_noise >= 0):
        raise BadArgument("--depth-noise and --mask-noise must be >= 0")
    if args.out.exists() and args.out.is_dir():
        raise BadArgument(f"--out {args.out} is a folder; give a .json file")
    estimators = {n: _make(n) for n in names}
    torch.set_num_threads(1)
    cfg = EvalConfig(
        objects=args.objects, estimators=("oracle",), n_refs=5, episodes=args.episodes,
        seed=args.seed, visible=tuple(args.visible), grasp=False,
        depth_noise=args.depth_noise, mask_noise=args.mask_noise,
    )  # fmt: skip
    noise = DepthNoise.scaled(args.depth_noise) if args.depth_noise > 0 else None
    registered = [n.split("-")[0] for n in names]  # a variant's estimator: "rgbd-none" -> rgbd
    register_features = tuple(f for f in registration_features(registered) if f != "rgbd")
    # The SIFT features of rgbd's keypoint tie-break, where that variant is asked for.
    keypoints = (
        RGBDEstimator(SearchConfig(appearance="keypoints")) if "rgbd-keypoints" in names else None
    )
    rows = {n: {"ms": [], "stages": {}, "err": [], "rot": [], "conf": []} for n in names}
    register_s, visible_fractions, scenes = [], [], []
    for i in range(args.episodes):
        asset, query, T_gt, visible, seed = evaluation_query(cfg, i, noise)
        visible_fractions.append(visible)
        t = time.perf_counter()
        views, record = reference_views(cfg, asset, seed)
        record = record.with_features("rgbd", RGBDEstimator().prepare(views, record))
        register_s.append(time.perf_counter() - t)
        # What the other variants need besides (not timed: not part of rgbd's registration).
        if keypoints:
            with_sift = RGBDEstimator(SearchConfig(appearance="keypoints"))
            record = record.with_features("rgbd", with_sift.prepare(views, record))
        for f in register_features:
            est = make_estimator(f)
            record = record.with_features(est.feature_key, est.prepare(views, record))
        pts, d = asset.model_points, diameter(asset.model_points)
        symmetries = true_symmetries(asset)
        for n, est in estimators.items():
            t = time.perf_counter()
            out = None if query is None else est.estimate(query, record)
            row = rows[n]
            row["ms"].append(1e3 * (time.perf_counter() - t))
            T = None if out is None or not out.ok else out.T_cam_obj
            for stage, ms in ({} if out is None else out.timings_ms).items():
                row["stages"].setdefault(stage, []).append(ms)
            row["err"].append(
                (add(pts, T_gt, T), adds(pts, T_gt, T), d, asset.symmetric,
                 add_up_to(pts, T_gt, T, symmetries))
            )  # fmt: skip
            row["rot"].append(rotation_error_deg(T_gt, T))
            row["conf"].append(0.0 if out is None else float(out.confidence))
        scene_row = {
            "object": asset.name,
            "visible": visible_fractions[-1],
            "symmetric": asset.symmetric,
            "symmetries": len(symmetries),
            # What the estimator was told: the registration's inferred symmetry.
            "inferred_axis": record.symmetry.axis(record.box) is not None,
            "inferred_turns": len(record.symmetry.turns),
        }
        for n, row in rows.items():
            e_add, e_adds, _, sym, e_up = row["err"][-1]
            scene_row[n] = {
                "err_d": _finite((e_adds if sym else e_add) / d),
                "add_err_d": _finite(e_add / d),
                "err_d_up_to_symmetry": _finite((e_adds if sym else e_up) / d),
                "rot": _finite(row["rot"][-1]),
            }
        scenes.append(scene_row)
        print(f"scene {i + 1}/{args.episodes}: {asset.name}, visible {visible_fractions[-1]:.2f}")
    result = {
        "command": " ".join(
            ["python benchmarks/bench_rgbd.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "load_average": list(os.getloadavg()),
        "n_scenes": args.episodes,
        "visible_fraction_median": float(np.median(visible_fractions)),
        "register_with_model_s_median": float(np.median(register_s)),
        "variants": {},
        "scenes": scenes,
    }
    print(
        f"{'variant':<24}{'ADD(S)-0.1d':>12}{'ADD-0.1d':>9}{'up to sym':>10}{'rot med':>9}"
        f"{'median ms':>10}{'p90 ms':>8}{'conf AUROC':>11}  stages"
    )
    for n, row in rows.items():
        err = np.array(row["err"], dtype=float)
        e = add_or_adds(err[:, 0], err[:, 1], err[:, 3].astype(bool))
        score = add_01d(e, err[:, 2])
        score_up = add_01d(add_or_adds(err[:, 4], err[:, 1], err[:, 3].astype(bool)), err[:, 2])
        hit = e < 0.1 * err[:, 2]
        stages = {k: float(np.median(v)) for k, v in row["stages"].items() if k != "total"}
        summary = {
            "ADD(S)-0.1d": float(score),
            # Plain ADD, no symmetry forgiven: what the symmetric scoring of ADD(S) forgives.
            "ADD-0.1d": float(add_01d(err[:, 0], err[:, 2])),
            # The same, where the true pose counts up to the uniform-look objects' symmetries
            # (`true_symmetries`): a plain bar's half turns are one pose to the eye, as in BOP.
            "ADD(S)-0.1d_up_to_symmetry": float(score_up),
            "rot_err_deg_median": float(np.median(row["rot"])),
            # What the 3 degree goal means: non-symmetric objects (ADD) only.
            "rot_err_deg_median_asymmetric": _median(np.array(row["rot"])[~err[:, 3].astype(bool)]),
            "median_ms": float(np.median(row["ms"])),
            "p90_ms": float(np.percentile(row["ms"], 90)),
            "stage_median_ms": stages,
            # Does the confidence mean something: its median over right and wrong poses.
            "confidence_median_right": _median(np.array(row["conf"])[hit]),
            "confidence_median_wrong": _median(np.array(row["conf"])[~hit]),
            "confidence_auroc": _auroc(np.array(row["conf"]), hit),
        }
        result["variants"][n] = summary
        stage_text = ", ".join(f"{k} {v:.1f}" for k, v in stages.items())
        print(
            f"{n:<24}{100 * score:>11.1f}%{100 * summary['ADD-0.1d']:>8.1f}%{100 * score_up:>9.1f}%"
            f"{summary['rot_err_deg_median']:>9.2f}"
            f"{summary['median_ms']:>10.1f}{summary['p90_ms']:>8.1f}"
            f"{_fmt(summary['confidence_auroc']):>11}  {stage_text}"
        )
    print(f"registration with the object model (5 views, render included): "
          f"{result['register_with_model_s_median']:.2f} s median")  # fmt: skip
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
