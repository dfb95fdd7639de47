"""The `rgbd` detector on the evaluation's scenes: recall, false detections, time, and poses.

    python benchmarks/bench_detection.py                               # 30 scenes, visible >= 0.9
    python benchmarks/bench_detection.py --visible 0.1 0.5 --clutter 6 # heavy occlusion
    python benchmarks/bench_detection.py --objects ../shared/assets/objects_dev --scenes 100
    python benchmarks/bench_detection.py --prior --scenes 30 --seed 26 --out ...  # re-detection

Scenes as `boxgrasp eval` builds them (same config fields, same episode seeds; 640 x 480, 5
references): the target of each scene is registered from its 5 rendered RGB-D views (with
the object model, as `boxgrasp register` caches it), the scene camera is rendered once and
the detector searches the frame from the record alone, on one thread. The target's visible
mask (from the segmentation) only scores it: recall is the share of frames whose best
detection has IoU >= 0.5 with it, by the target's visible fraction (>= 0.9, 0.5-0.9,
0.1-0.5, below 0.1); mean IoU of the best detection (0 where none). False detections: the
same scene with the target moved out of view (under the table), where any detection is
false. Time: milliseconds per frame, median and 90th percentile, and each stage's median
(`timings_ms`), wall clock; and the detector's CPU time on its thread (what the wall clock
reads on an idle core, where a shared machine's load inflates the wall clock). End to
end: ADD(S)-0.1d of `rgbd` poses from the best detection against from the truth mask (the
eval's `truth` detection with no noise), same scenes, by bin; a frame without a detection
counts as a wrong pose. Writes benchmarks/results/bench_detection.json.

`--prior`: closed loop's re-detection instead. The hand at the pre-grasp pose of the
target's oracle grasp (as `bench_wrist_camera`), the target pushed `--push` (3 cm) as
`stress perturb` pushes it; the wrist and the scene camera are each searched with the prior
the tracker would hold (the target's pose before the push, in that camera) and without one.
Prints per camera and prior the share of frames whose best detection has IoU >= 0.5, the
share with none, and the CPU milliseconds.
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread, as in an eval worker (tasks.evaluation.worker.WORKER_ENV): set
# before numpy loads OpenBLAS, whose idle threads otherwise spin beside the detector.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from _cli import BadArgument, Parser, at_least, user_errors, write_result
from bench_rgbd import _scene, reference_views

from perception.detection import detection_from_mask
from perception.detectors import Frame, make_detector
from perception.estimators import make_estimator
from perception.estimators.rgbd import RGBDEstimator
from perception.metrics import add, add_01d, add_or_adds, adds, diameter
from perception.sim_query import render_frame
from perception.types import Detection, Query
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import pixel_counts
from tasks.evaluation.config import EvalConfig, episode_seed

RESULTS = Path(__file__).parent / "results"
BINS = (("visible >= 0.9", 0.9, 1.01), ("0.5-0.9", 0.5, 0.9), ("0.1-0.5", 0.1, 0.5),
        ("< 0.1", 0.0, 0.1))  # fmt: skip


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _err_d(asset, T_gt: np.ndarray, T: np.ndarray | None) -> float:  # noqa: ANN001
    """ADD(S) error over the diameter (inf without a pose)."""
    if T is None:
        return float("inf")
    pts = asset.model_points
    e = add_or_adds(add(pts, T_gt, T), adds(pts, T_gt, T), asset.symmetric)
    return float(e) / diameter(pts)


def _pose(estimator, frame, detection: Detection | None, record):  # noqa: ANN001, ANN202
    if detection is None:
        return None
    out = estimator.estimate(Query(frame.rgb, frame.K, detection, frame.depth), record)
    return out.T_cam_obj if out.ok else None


def _scene_row(cfg: EvalConfig, index: int, detector, estimator, with_pose: bool) -> dict:  # noqa: ANN001
    seed = episode_seed(cfg.seed, index)
    scene = _scene(cfg, seed)
    sim = Simulation(scene)
    target = scene.target
    asset = scene.assets[target]
    views, record = reference_views(cfg, asset, seed)
    record = record.with_features("rgbd", RGBDEstimator().prepare(views, record))
    row: dict = {"seed": seed, "object": asset.name}
    with SceneRenderer(sim, *cfg.image_size) as renderer:
        f = render_frame(renderer, scene.camera)
        visible, alone = pixel_counts(sim, renderer, scene.camera, [target])[target]
        row["visible"] = visible / max(alone, 1)
        truth = f.segmentation == sim.object_id(target)
        frame = Frame(f.rgb, f.K, f.depth)
        t, c = time.perf_counter(), time.thread_time()
        dets = detector.detect(frame, record)
        row["ms"] = 1e3 * (time.perf_counter() - t)
        row["cpu_ms"] = 1e3 * (time.thread_time() - c)
        row["stages_ms"] = dict(detector.timings_ms)
        row["detections"] = len(dets)
        best = dets[0] if dets else None
        row["score"] = None if best is None else float(best.score)
        row["iou"] = 0.0 if best is None else _iou(best.mask, truth)
        if best is not None:
            # The object the best detection overlaps most (a neighbour taken for the target).
            ids = np.bincount(f.segmentation[best.mask].ravel(), minlength=len(sim.objects) + 1)
            ids[0] = 0
            top = int(ids.argmax())
            row["overlaps_most"] = "target" if top == sim.object_id(target) else (
                "none" if ids[top] == 0 else "other"
            )  # fmt: skip
        if with_pose:
            T_gt = sim.T_cam_obj(scene.camera, target)
            row["err_d_rgbd_detection"] = _err_d(asset, T_gt, _pose(estimator, frame, best, record))
            row["err_d_truth_mask"] = _err_d(
                asset, T_gt, _pose(estimator, frame, detection_from_mask(truth), record)
            )
        # The same scene with the target out of view: any detection is a false one.
        adr = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.body_id(target)]]
        sim.data.qpos[adr : adr + 3] = (0.0, 0.0, -5.0)
        sim.forward()
        f2 = render_frame(renderer, scene.camera)
        assert not (f2.segmentation == sim.object_id(target)).any()
        t = time.perf_counter()
        row["false_detections"] = len(detector.detect(Frame(f2.rgb, f2.K, f2.depth), record))
        row["ms_absent"] = 1e3 * (time.perf_counter() - t)
    return row


def _prior_rows(cfg: EvalConfig, index: int, detector, push_m: float) -> list[dict]:  # noqa: ANN001
    """Closed loop's re-detection, episode `index`: the hand at the pre-grasp pose of the
    target's oracle grasp (as `bench_wrist_camera`), the target pushed `push_m` in a random
    direction (`push_object`, as `stress perturb` does); each camera (wrist, scene) searched
    with the prior the tracker would give it (the target's pose before the push, in that
    camera) and without one. [] where no grasp is reachable."""
    from sim.arm import ArmController
    from tasks.evaluation.grasping import push_object
    from tasks.exceptions import PlanningError
    from tasks.grasp_planner import OracleGraspPlanner

    seed = episode_seed(cfg.seed, index)
    scene = _scene(cfg, seed)
    sim = Simulation(scene)
    target = scene.target
    arm = ArmController(sim.model, sim.data)
    try:
        grasp = OracleGraspPlanner(sim, arm).plan_object(target)[0]
    except PlanningError:
        return []
    T_pre = grasp.T_world_grasp.copy()
    T_pre[:3, 3] -= 0.10 * T_pre[:3, 2]
    arm.open_gripper(grasp.opening_m)
    if not arm.move_to(T_pre).arrived:
        return []
    asset = scene.assets[target]
    views, record = reference_views(cfg, asset, seed)
    record = record.with_features("rgbd", RGBDEstimator().prepare(views, record))
    cameras = {"wrist": "panda/wrist", "scene": scene.camera}
    priors = {c: sim.T_cam_obj(cam, target) for c, cam in cameras.items()}
    if push_m > 0:
        push_object(sim, target, push_m, np.random.default_rng(seed))
        arm.sync()
    rows = []
    with SceneRenderer(sim, *cfg.image_size) as renderer:
        for name, cam in cameras.items():
            f = render_frame(renderer, cam)
            truth = f.segmentation == sim.object_id(target)
            frame = Frame(f.rgb, f.K, f.depth)
            for with_prior in (True, False):
                c = time.thread_time()
                dets = detector.detect(frame, record, prior=priors[name] if with_prior else None)
                ious = [_iou(d.mask, truth) for d in dets]
                rows.append(
                    {"seed": seed, "object": asset.name, "camera": name, "prior": with_prior,
                     "pixels": int(truth.sum()), "detections": len(dets),
                     "iou": ious[0] if ious else 0.0, "best_iou_any": max(ious, default=0.0),
                     "cpu_ms": 1e3 * (time.thread_time() - c)}
                )  # fmt: skip
    return rows


def _prior_main(args, detector) -> None:  # noqa: ANN001
    """`--prior`: re-detection at the pre-grasp pose, pushed, with and without the prior."""
    cfg = EvalConfig(
        objects=args.objects, estimators=("rgbd",), episodes=args.scenes, seed=args.seed,
        clutter=args.clutter, closed_loop=True,
    )  # fmt: skip
    rows = []
    for i in range(args.scenes):
        got = _prior_rows(cfg, i, detector, args.push)
        rows += got
        line = "  ".join(
            f"{r['camera']}{'+prior' if r['prior'] else ''} {r['iou']:.2f}" for r in got
        )
        print(f"scene {i + 1}/{args.scenes}: {line or 'no reachable pre-grasp pose'}", flush=True)
    summary: dict = {}
    for cam in ("wrist", "scene"):
        for with_prior in (True, False):
            sel = [r for r in rows if r["camera"] == cam and r["prior"] == with_prior]
            if not sel:
                continue
            key = f"{cam}{'+prior' if with_prior else ''}"
            summary[key] = {
                "n": len(sel),
                "found_iou50": float(np.mean([r["iou"] >= 0.5 for r in sel])),
                "none": float(np.mean([r["detections"] == 0 for r in sel])),
                "cpu_ms_median": float(np.median([r["cpu_ms"] for r in sel])),
            }
            s = summary[key]
            print(
                f"{key:<14} n {s['n']:>3}  best detection IoU >= 0.5: "
                f"{100 * s['found_iou50']:5.1f}%  none: {100 * s['none']:5.1f}%  "
                f"CPU ms median {s['cpu_ms_median']:.0f}"
            )
    result = {
        "command": " ".join(["python benchmarks/bench_detection.py", *sys.argv[1:]]),
        "load_average": list(os.getloadavg()),
        "summary": summary,
        "scenes": rows,
    }
    write_result(args.out, result)


def _bin_of(visible: float) -> str:
    return next(name for name, lo, hi in BINS if lo <= visible < hi)


def summarise(rows: list[dict]) -> dict:
    """Recall, mean IoU and end-to-end ADD(S)-0.1d by bin, false detections, time."""
    out: dict = {"bins": {}}
    for name, lo, hi in BINS:
        sel = [r for r in rows if lo <= r["visible"] < hi]
        if not sel:
            continue
        b = {
            "n": len(sel),
            "recall_iou50": float(np.mean([r["iou"] >= 0.5 for r in sel])),
            "mean_iou": float(np.mean([r["iou"] for r in sel])),
            "wrong_object": int(sum(r.get("overlaps_most") == "other" for r in sel)),
        }
        if "err_d_truth_mask" in sel[0]:
            for key in ("rgbd_detection", "truth_mask"):
                e = np.array([r[f"err_d_{key}"] for r in sel])
                b[f"ADD(S)-0.1d_{key}"] = float(add_01d(e, np.ones(len(e))))
        out["bins"][name] = b
    out["n"] = len(rows)
    out["recall_iou50"] = float(np.mean([r["iou"] >= 0.5 for r in rows]))
    out["false_detection_rate"] = float(np.mean([r["false_detections"] > 0 for r in rows]))
    ms = np.array([r["ms"] for r in rows])
    out["ms_median"], out["ms_p90"] = float(np.median(ms)), float(np.percentile(ms, 90))
    out["ms_absent_median"] = float(np.median([r["ms_absent"] for r in rows]))
    # The detector's own CPU time (this thread): what the wall clock reads on an idle core.
    cpu = np.array([r["cpu_ms"] for r in rows])
    out["cpu_ms_median"], out["cpu_ms_p90"] = float(np.median(cpu)), float(np.percentile(cpu, 90))
    stages = {k for r in rows for k in r["stages_ms"]}
    out["stage_median_ms"] = {
        k: float(np.median([r["stages_ms"].get(k, 0.0) for r in rows])) for k in sorted(stages)
    }
    return out


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", default="procedural", help="procedural, or a folder of objects")
    p.add_argument("--scenes", type=int, default=30, help="scenes (30)")
    p.add_argument("--seed", type=int, default=21, help="run seed (21)")
    p.add_argument(
        "--visible", type=float, nargs=2, default=(0.9, 1.0), metavar=("MIN", "MAX"),
        help="occlude the target to a visible fraction in [MIN, MAX] (0.9 1.0)",
    )  # fmt: skip
    p.add_argument("--clutter", type=int, default=5, help="objects on the table (5)")
    p.add_argument("--detector", default="rgbd", help="a registered detector name (rgbd)")
    p.add_argument("--no-pose", action="store_true", help="skip the end-to-end poses")
    p.add_argument(
        "--prior", action="store_true",
        help="closed loop's re-detection instead: the hand at the pre-grasp pose, the target "
        "pushed by --push, wrist and scene camera, with the tracker's prior and without",
    )  # fmt: skip
    p.add_argument("--push", type=float, default=0.03, help="with --prior: push, m (0.03)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_detection.json")
    args = p.parse_args(argv)
    at_least(1, scenes=args.scenes, clutter=args.clutter)
    at_least(0, seed=args.seed)
    if args.out.exists() and args.out.is_dir():
        raise BadArgument(f"--out {args.out} is a folder; give a .json file")
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    if args.prior:
        if not args.push >= 0:
            raise BadArgument("--push must be >= 0")
        _prior_main(args, make_detector(args.detector))
        return
    cfg = EvalConfig(
        objects=args.objects, estimators=("rgbd",), n_refs=5, episodes=args.scenes,
        seed=args.seed, visible=tuple(args.visible), clutter=args.clutter, grasp=False,
    )  # fmt: skip
    detector = make_detector(args.detector)
    estimator = make_estimator("rgbd")
    rows = []
    for i in range(args.scenes):
        row = _scene_row(cfg, i, detector, estimator, not args.no_pose)
        rows.append(row)
        print(
            f"scene {i + 1}/{args.scenes}: {row['object']}, visible {row['visible']:.2f}, "
            f"IoU {row['iou']:.2f}, score {row['score'] or 0:.2f}, "
            f"false {row['false_detections']}, {row['ms']:.0f} ms"
            + (
                f", err_d {row['err_d_rgbd_detection']:.3f} / truth {row['err_d_truth_mask']:.3f}"
                if "err_d_truth_mask" in row
                else ""
            ),
            flush=True,
        )
    summary = summarise(rows)
    result = {
        "command": " ".join(
            ["python benchmarks/bench_detection.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "load_average": list(os.getloadavg()),
        "summary": summary,
        "scenes": rows,
    }
    print(f"\n{'visible bin':<16}{'n':>5}{'recall@0.5':>12}{'mean IoU':>10}{'wrong obj':>10}"
          f"{'ADD(S) det':>12}{'ADD(S) truth':>13}")  # fmt: skip
    for name, b in summary["bins"].items():
        e2e = f"{'-':>12}{'-':>13}"
        if "ADD(S)-0.1d_truth_mask" in b:
            det, tru = b["ADD(S)-0.1d_rgbd_detection"], b["ADD(S)-0.1d_truth_mask"]
            e2e = f"{100 * det:>11.1f}%{100 * tru:>12.1f}%"
        print(
            f"{name:<16}{b['n']:>5}{100 * b['recall_iou50']:>11.1f}%{b['mean_iou']:>10.2f}"
            f"{b['wrong_object']:>10}{e2e}"
        )
    stages = ", ".join(f"{k} {v:.1f}" for k, v in summary["stage_median_ms"].items())
    print(
        f"all {summary['n']} scenes: recall {100 * summary['recall_iou50']:.1f}%, false "
        f"detections with the target out of view {100 * summary['false_detection_rate']:.1f}% "
        f"of frames; ms per frame median {summary['ms_median']:.1f}, p90 "
        f"{summary['ms_p90']:.1f} (target absent {summary['ms_absent_median']:.1f}), CPU "
        f"median {summary['cpu_ms_median']:.1f}, p90 {summary['cpu_ms_p90']:.1f}; "
        f"stages: {stages}"
    )
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
