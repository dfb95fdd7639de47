"""One evaluation episode: a pure function of (EvalConfig, episode index) returning its records.

An episode builds a scene (the target occluded to the requested visible fraction), renders the
scene camera (RGB, segmentation and depth), registers each target from `n_refs` rendered
reference views (once per object and configuration per process: `registration`), makes its
query (`perception.sim_query.camera_query`: the detection by `config.detector`, the truth
segmentation with noise or one found from the record, and the depth, degraded as a real
sensor's when `config.depth_noise` asks; the record's `detection` scores it against the
segmentation),
estimates its pose with each estimator (`estimate(query, record)`), scores the estimate
against the ground truth with the asset's model points, and, with grasping on, grasps the
target from each estimate starting from the same settled state.

Records are JSON-ready dicts, one per (target, estimator), with the keys listed in
`RECORD_KEYS`. Errors that are infinite (a failed estimate) are written as null. Every phase
draws from its own stream of the episode seed (`config.phase_rng`): the scene does not depend
on the estimators, nor the references on the scene's other objects.
"""

from __future__ import annotations

import functools
import re
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from geometry import finite_or_none
from perception.box import Box3D
from perception.estimators.base import (
    Estimator,
)
from perception.metrics import add, adds, diameter, proj2d, rotation_error_deg, translation_error_cm
from perception.record import ObjectRecord
from perception.sim_query import (
    CameraFrame,
    camera_query,
    detection_facts,
    render_frame,
)
from perception.types import Query
from scenes.asset import ObjectAsset
from scenes.builder import CameraConfig, ProceduralObjects, Scene, SceneConfig, build_scene
from scenes.exceptions import PlacementError
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import pixel_counts
from tasks.evaluation.config import (
    LIGHTING,
    EvalConfig,
    episode_seed,
    phase_rng,
    sensor_noise,
)
from tasks.evaluation.estimation import Estimate, estimate_pose
from tasks.evaluation.overlay import box_overlay
from tasks.evaluation.registration import (
    _DETECT,
    _GRASP,
    _SCENE,
    RECORD_CACHE_SIZE,
    _estimator_of,
    episode_detector,
    is_registered,
    registration,
    registration_rngs,
)
from tasks.exceptions import ConfigError

if TYPE_CHECKING:  # imported where grasping is on, so --no-grasp runs never import it
    from tasks.evaluation.grasping import GraspOutcome

__all__ = [
    "EpisodeResult",
    "RECORD_KEYS",
    "run_episode",
    "error_records",
    "scene_config",
    "object_source",
    "registration",
    "registration_rngs",
    "RECORD_CACHE_SIZE",
]

RECORD_KEYS = (
    "episode", "seed", "target", "object", "estimator", "n_refs", "visible_fraction", "detection",
    "add_m", "adds_m", "proj2d_px", "rot_err_deg", "trans_err_cm", "diameter_m", "symmetric",
    "add_01d", "adds_01d", "adds_or_add_01d", "proj2d_5px", "confidence", "grasp_success",
    "grasp_failure", "grasp_info", "failure", "error", "n_records", "T_cam_obj_gt", "T_cam_obj_est",
    "timings", "obj_id",
)  # fmt: skip

_SCENE_ATTEMPTS = 3  # scenes drawn (from streams 0, 1, 2 of the seed) before the episode fails
# Phase streams of the episode seed (registration draws from the run seed: `registration_rngs`).


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    """What one episode gives back: its records, overlay images (file name -> RGB [H, W, 3]
    uint8) and the frames of one grasp (empty when none was recorded); with `config.rerun`,
    the episode's `tasks.evaluation.rerun_log.EpisodeTrace` for the parent process to log."""

    index: int
    seed: int
    records: tuple[dict, ...]
    overlays: dict[str, np.ndarray] = field(default_factory=dict)
    video: tuple[np.ndarray, ...] = ()
    trace: object | None = None  # a rerun_log.EpisodeTrace when config.rerun is set


def run_episode(
    config: EvalConfig, index: int, *, on_step: Callable[[str], None] | None = None
) -> EpisodeResult:
    """Episode `index` of `config` (its seed from `episode_seed(config.seed, index)`).

    The phases, each a function returning a frozen value: the scene seen by its camera
    (`_see`: `SceneView`), each target's registration and query (`_query`: `TargetQuery`),
    each estimator's answer (`_estimate_phase`: `Estimate`), its score (`_score_of`) and,
    with grasping on, the grasp from it (`_grasp`: `tasks.evaluation.grasping.GraspOutcome`),
    the three kept together as an `Answer`. From the answers, once every phase has run: the
    overlays, the records (`_record`, the one place a record is made) and, with
    `config.rerun`, the trace (`_episode_trace`).

    on_step: called with a short description after each step (progress display only).
    Estimator failures become records with a `failure` reason and infinite errors; anything
    else that goes wrong raises (the runner records it as an episode error).
    """
    from tasks.bop.eval_link import select_targets  # BOP's ids (tasks.bop imports config)

    step = on_step or (lambda _msg: None)
    seed = episode_seed(config.seed, index)
    t_start = time.perf_counter()
    t = time.perf_counter()
    scene = _build_scene(config, seed)
    scene_s = time.perf_counter() - t
    step("scene built")
    sim = Simulation(scene)
    estimators = {name: _estimator_of(config, name) for name in config.estimators}
    with SceneRenderer(sim, *config.image_size) as renderer:
        view = _see(config, sim, renderer, scene_s)
        step("scene rendered")
        video: tuple[np.ndarray, ...] = ()
        registered: dict[str, tuple[ObjectRecord, float, float]] = {}
        targets: list[TargetQuery] = []
        answers: list[Answer] = []
        for ti, name in enumerate(view.targets):
            target = _query(config, view, renderer, seed, ti, name, registered)
            targets.append(target)
            step(f"registered {name}")
            select_targets(estimators.values(), config, index, scene, name)  # bop: replays
            for ei, (estimator_name, estimator) in enumerate(estimators.items()):
                est = _estimate_phase(estimator_name, estimator, target)
                grasp = None
                if config.grasp:
                    want_frames = config.video and index == 0 and not video
                    grasp = _grasp(
                        config, sim, renderer, name, view.T_world_cam, est.T_cam_obj,
                        target.record, estimator, (seed, ti, ei), want_frames,
                        _depth_of(view, target),
                    )  # fmt: skip
                    if want_frames and grasp.frames:
                        video = grasp.frames
                    step(f"grasped {name} ({estimator_name})")
                answers.append(Answer(target, est, _score_of(view, target, est), grasp))
    overlays: dict[str, np.ndarray] = {}
    if index < config.overlays:
        for a in answers:
            stem = re.sub(r"[^\w.+-]", "_", f"ep{index:04d}_{a.target.name}_{a.estimate.estimator}")
            overlays[f"{stem}.png"] = _overlay(view, a)
    episode_s = time.perf_counter() - t_start
    records = [_record(config, index, seed, view, a, len(answers), episode_s) for a in answers]
    trace = None if config.rerun is None else _episode_trace(view, targets, answers)
    return EpisodeResult(index, seed, tuple(records), overlays, video, trace)


@dataclass(frozen=True, eq=False)
class Answer:
    """Phases 3 to 5 for one (target, estimator): the estimate (`Estimate`, T_cam_obj in the
    scene camera's frame), its score against the truth (`_score`: the record's error fields,
    metres, pixels, degrees, cm; null where infinite) and the grasp from it
    (`tasks.evaluation.grasping.GraspOutcome`, None with grasping off)."""

    target: TargetQuery
    estimate: Estimate
    score: dict
    grasp: GraspOutcome | None


@dataclass(frozen=True, eq=False)
class SceneView:
    """Phase 1: the episode's scene, simulated and seen by its camera.

    frame: the camera's RGB, segmentation, depth and K; targets: the objects to evaluate;
    counts: each target's (visible, alone) pixel counts; scene_s, render_s: seconds spent.
    """

    scene: Scene
    sim: Simulation
    camera: str
    frame: CameraFrame
    T_world_cam: np.ndarray
    targets: tuple[str, ...]
    counts: dict[str, tuple[int, int]]
    scene_s: float
    render_s: float


@dataclass(frozen=True, eq=False)
class TargetQuery:
    """Phase 2: one target, registered from its references and detected in the frame.

    query: None when the detector found nothing; detection: its facts against the truth
    (`perception.sim_query.detection_facts`); T_gt: its true T_cam_obj; register_s: the
    seconds its record took in this episode (about 0 when this process registered the
    object before: `registration`); register_render_s: the seconds of it spent rendering
    the references (0 for a kept record)."""

    index: int
    name: str
    asset: ObjectAsset
    record: ObjectRecord
    register_s: float
    register_render_s: float
    query: Query | None
    detect_ms: float
    T_gt: np.ndarray
    visible_fraction: float
    detection: dict = field(default_factory=dict)


def _see(config: EvalConfig, sim: Simulation, renderer: SceneRenderer, scene_s: float) -> SceneView:
    """Render the scene camera and count the targets' pixels."""
    t = time.perf_counter()
    scene = sim.scene
    frame = render_frame(renderer, scene.camera)
    targets = (scene.target,) if config.targets == "target" else tuple(scene.objects)
    counts = pixel_counts(sim, renderer, scene.camera, list(targets), frame.segmentation)
    return SceneView(
        scene, sim, scene.camera, frame, sim.T_world_cam(scene.camera), targets, counts,
        scene_s, time.perf_counter() - t,
    )  # fmt: skip


def _query(
    config: EvalConfig,
    view: SceneView,
    renderer: SceneRenderer,
    seed: int,
    ti: int,
    name: str,
    registered: dict[str, tuple[ObjectRecord, float, float]],
) -> TargetQuery:
    """Target `name` (the ti-th): its record (`registration`, kept in `registered` for the
    episode's other targets of the asset) and its query in the view's frame."""
    asset = view.scene.assets[name]
    if asset.name not in registered:
        t = time.perf_counter()
        kept = is_registered(asset, config)
        rec = registration(asset, config)
        for estimator in config.estimators:  # each one's per-object set-up, timed here
            _estimator_of(config, estimator).load(rec)
        render_s = 0.0 if kept else 1e-3 * rec.meta.get("timings_ms", {}).get("render", 0.0)
        registered[asset.name] = (rec, time.perf_counter() - t, render_s)
    record, register_s, register_render_s = registered[asset.name]
    t = time.perf_counter()
    visible, alone = view.counts[name]
    cq = camera_query(
        view.sim, renderer, view.camera, name, phase_rng(seed, _DETECT, ti),
        detector=episode_detector(config), record=record, frame=view.frame,
        **sensor_noise(config),
    )  # fmt: skip
    detect_ms = 1e3 * (time.perf_counter() - t)
    return TargetQuery(
        ti, name, asset, record, register_s, register_render_s, cq.query, detect_ms,
        view.sim.T_cam_obj(view.camera, name), visible / alone if alone else 0.0,
        detection_facts(cq, view.sim, name),
    )  # fmt: skip


def _estimate_phase(name: str, estimator: Estimator, target: TargetQuery) -> Estimate:
    """Estimator `name`'s answer to the target's query, timed."""
    t = time.perf_counter()
    T_est, confidence, failure = estimate_pose(estimator, target.query, target.record)
    return Estimate(name, T_est, confidence, failure, 1e3 * (time.perf_counter() - t))


def _record(
    config: EvalConfig,
    index: int,
    seed: int,
    view: SceneView,
    answer: Answer,
    n_records: int,
    episode_s: float,
) -> dict:
    """The record of one answer (`RECORD_KEYS`), the one place an answered query's record is
    made: its score, what it was of, its grasp and its timings (seconds, or ms where the key
    says). n_records: the episode's count of records; episode_s: its wall seconds."""
    from tasks.bop.ids import object_ids  # BOP's obj_id of the target (tasks.bop imports config)

    target, est, grasp = answer.target, answer.estimate, answer.grasp
    asset = target.asset
    timings = {
        "scene_s": view.scene_s,
        "render_s": view.render_s,
        "register_s": target.register_s,
        "register_render_s": target.register_render_s,
        "detect_ms": target.detect_ms,
        "estimate_ms": est.ms,
    }
    if grasp is not None:
        timings["grasp_plan_s"] = grasp.timings_s.get("plan", 0.0)
        timings["grasp_exec_s"] = grasp.timings_s.get("execute", 0.0)
    timings["episode_s"] = episode_s
    return {
        **answer.score,
        "episode": index,
        "seed": seed,
        "target": target.name,
        "object": asset.name,
        "estimator": est.estimator,
        "n_refs": config.n_refs,
        "visible_fraction": target.visible_fraction,
        "detection": dict(target.detection),
        "confidence": float(est.confidence),
        "failure": est.failure,
        "error": None,
        "T_cam_obj_gt": target.T_gt.tolist(),
        "T_cam_obj_est": None if est.T_cam_obj is None else est.T_cam_obj.tolist(),
        "grasp_success": None if grasp is None else bool(grasp.success),
        "grasp_failure": None if grasp is None else grasp.failure,
        "grasp_info": None if grasp is None else grasp.info,
        "timings": timings,
        "n_records": n_records,
        "obj_id": object_ids(config, index, view.scene)[target.name],  # BOP's (tasks.bop.ids)
    }


def _score_of(view: SceneView, target: TargetQuery, est: Estimate) -> dict:
    """The estimate's error fields against the target's true pose (`_score`)."""
    asset = target.asset
    return _score(
        asset.model_points, _diameter(asset), asset.symmetric, view.frame.K, target.T_gt,
        est.T_cam_obj,
    )  # fmt: skip


def _overlay(view: SceneView, answer: Answer) -> np.ndarray:
    """The estimate's box (blue) over the true one (green) on the scene image."""
    target, est, score = answer.target, answer.estimate, answer.score
    label = f"{est.estimator}: " + (
        f"{score['rot_err_deg']:.1f} deg, {score['trans_err_cm']:.1f} cm"
        if est.T_cam_obj is not None
        else "failed"
    )
    asset = target.asset
    return box_overlay(
        view.frame.rgb, view.frame.K, target.T_gt, Box3D(asset.box_min, asset.box_max),
        est.T_cam_obj, target.record.box, label=label,
    )  # fmt: skip


def _depth_of(view: SceneView, target: TargetQuery) -> np.ndarray | None:
    """The scene camera's depth for the obstacles: the query's (degraded as configured), or
    the frame's where the query has none (an RGB-only estimator's)."""
    if target.query is not None and target.query.depth is not None:
        return target.query.depth
    return view.frame.depth


def _episode_trace(view: SceneView, targets: list[TargetQuery], answers: list[Answer]):
    """The episode's rerun_log.EpisodeTrace: the scene camera's image, each target's true
    pose and box (world frame), and each answer's estimate (world frame), the registered box
    and the grasp's motion."""
    from tasks.evaluation.rerun_log import EpisodeTrace, EstimateTrace, TargetTrace

    traced = []
    for target in targets:
        estimates = []
        for a in answers:
            if a.target is not target:
                continue
            T_est = a.estimate.T_cam_obj
            T_world_obj = None if T_est is None else view.T_world_cam @ T_est
            grasp_trace = None if a.grasp is None else a.grasp.trace
            estimates.append(
                EstimateTrace(a.estimate.estimator, T_world_obj, target.record.box, grasp_trace)
            )
        traced.append(
            TargetTrace(
                target.name, target.asset.name, view.T_world_cam @ target.T_gt,
                Box3D(target.asset.box_min, target.asset.box_max), tuple(estimates),
            )
        )  # fmt: skip
    return EpisodeTrace(view.frame.rgb, view.frame.K, view.T_world_cam, tuple(traced))


def error_records(config: EvalConfig, index: int, error: str) -> list[dict]:
    """The records of an episode that crashed: one per estimator, no target, errors infinite,
    `failure` saying what happened and `error` holding it."""
    seed = episode_seed(config.seed, index)
    rows = []
    for name in config.estimators:
        row = _score(None, None, False, None, None, None)
        row.update(
            episode=index, seed=seed, target=None, object=None, estimator=name,
            n_refs=config.n_refs, visible_fraction=None, detection=None, confidence=0.0,
            failure=f"episode error: {error.splitlines()[0] if error else 'unknown'}",
            error=error, T_cam_obj_gt=None, T_cam_obj_est=None,
            grasp_success=False if config.grasp else None, grasp_failure=None, grasp_info=None,
            timings={}, obj_id=None,
            n_records=len(config.estimators),
        )  # fmt: skip
        rows.append(row)
    return rows


def format_exception(exc: BaseException) -> str:
    """`Type: message` and the last frames of the traceback, for an episode's error field."""
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=-4))
    return f"{type(exc).__name__}: {exc}\n{tb}"


# ---------------------------------------------------------------------------------------------
# Scene


def object_source(config: EvalConfig) -> ProceduralObjects | tuple[ObjectAsset, ...]:
    """The scene's object source: procedural test-split objects, or the folder's objects."""
    if config.objects == "procedural":
        return ProceduralObjects(split="test", textured=config.textured)
    assets = _load_folder(str(Path(config.objects).resolve()))
    if config.textured is not None:
        assets = tuple(a for a in assets if a.textured == config.textured)
        if not assets:
            kind = "textured" if config.textured else "textureless"
            raise ConfigError(f"{config.objects} holds no {kind} objects")
    return assets


def _load_folder(folder: str) -> tuple[ObjectAsset, ...]:
    # Not cached here: `load_objects` keeps each object loaded and loads a changed file anew.
    from scenes.importer import load_objects

    return tuple(load_objects(folder))


def scene_config(config: EvalConfig) -> SceneConfig:
    """The SceneConfig an episode of `config` builds: on the worker's shared model for a
    folder of objects (`SceneConfig.shared_model`; an episode's scene lives until the next
    episode builds its own)."""
    w, h = config.image_size
    return SceneConfig(
        n_objects=config.clutter,
        objects=object_source(config),
        camera=CameraConfig(width=w, height=h),
        lights=LIGHTING[config.lighting],
        target_visible=config.visible,
        wrist_camera=config.closed_loop,
        shared_model=True,
    )


def _build_scene(config: EvalConfig, seed: int) -> Scene:
    cfg = scene_config(config)
    for attempt in range(_SCENE_ATTEMPTS):
        try:
            return build_scene(cfg, phase_rng(seed, _SCENE, attempt))
        except PlacementError:
            if attempt == _SCENE_ATTEMPTS - 1:
                raise
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------------------------
# Registration, estimation, scoring


def _diameter(asset: ObjectAsset) -> float:
    return _diameter_of(asset.name, asset.model_points.tobytes())


@functools.lru_cache(maxsize=256)
def _diameter_of(name: str, points: bytes) -> float:
    return diameter(np.frombuffer(points, dtype=np.float64).reshape(-1, 3))


def _score(
    pts: np.ndarray | None,
    diam: float | None,
    symmetric: bool,
    K: np.ndarray | None,
    T_gt: np.ndarray | None,
    T_est: np.ndarray | None,
) -> dict:
    """Errors (null when infinite) and thresholded flags of one estimate."""
    if pts is None or T_gt is None:
        e_add = e_adds = e_proj = e_rot = e_trans = np.inf
    else:
        e_add = float(add(pts, T_gt, T_est))
        e_adds = float(adds(pts, T_gt, T_est))
        e_proj = float(proj2d(pts, K, T_gt, T_est))
        e_rot = float(rotation_error_deg(T_gt, T_est))
        e_trans = float(translation_error_cm(T_gt[:3, 3], None if T_est is None else T_est[:3, 3]))
    thr = np.inf if diam is None else 0.1 * diam
    e_adds_or_add = e_adds if symmetric else e_add
    return {
        "add_m": finite_or_none(e_add),
        "adds_m": finite_or_none(e_adds),
        "proj2d_px": finite_or_none(e_proj),
        "rot_err_deg": finite_or_none(e_rot),
        "trans_err_cm": finite_or_none(e_trans),
        "diameter_m": diam,
        "symmetric": bool(symmetric),
        "add_01d": bool(e_add < thr),
        "adds_01d": bool(e_adds < thr),
        "adds_or_add_01d": bool(e_adds_or_add < thr),
        "proj2d_5px": bool(e_proj < 5.0),
    }


# ---------------------------------------------------------------------------------------------
# Grasping


def _grasp(
    config: EvalConfig,
    sim: Simulation,
    renderer: SceneRenderer,
    target: str,
    T_world_cam: np.ndarray,
    T_cam_obj_est: np.ndarray | None,
    record: ObjectRecord,
    estimator: Estimator,
    stream: tuple[int, int, int],
    record_frames: bool,
    depth: np.ndarray | None = None,
) -> GraspOutcome:
    """Grasp `target` from the estimate, starting from the scene's settled state; with
    `config.obstacles` "depth", the clearance check tests what `depth` (the scene camera's,
    the frame the estimate came from) showed."""
    from tasks.evaluation.closed_loop import reestimator
    from tasks.evaluation.grasping import GraspOutcome, attempt_grasp

    if T_cam_obj_est is None:
        return GraspOutcome(False, "no pose estimate")
    seed, ti, ei = stream
    rng = phase_rng(seed, _GRASP, ti, ei)
    reestimate, log = None, []
    seen = frames = None
    if config.obstacles == "depth":
        if depth is None:  # nothing to see the obstacles in: a failure that says so
            return GraspOutcome(
                False, "no depth to see the obstacles in (--obstacles depth needs the scene "
                "camera's depth; --obstacles truth is the ablation)",
            )  # fmt: skip
        seen, frames = (depth, renderer.K(sim.scene.camera), T_world_cam), []
    if config.closed_loop:
        reestimate = reestimator(
            sim, renderer, target, estimator, record, config, rng, T_world_cam @ T_cam_obj_est,
            log, episode_detector(config), frames,
        )  # fmt: skip
    outcome = attempt_grasp(
        sim,
        target,
        T_world_cam @ T_cam_obj_est,
        record,
        rng,
        reestimate=reestimate,
        perturb_m=config.perturb,
        slide_speed=config.slide_speed,
        renderer=renderer,
        record_frames=record_frames,
        trace=config.rerun is not None,
        seen=seen,
        reestimate_frames=frames,
    )
    # What the grasp was put through, so records group by it without their run's config.
    outcome.info["loop"] = f"closed-{config.closed_loop_camera}" if config.closed_loop else "open"
    outcome.info.update(
        push_m=config.perturb, slide_speed=config.slide_speed, obstacles=config.obstacles
    )
    if log:
        outcome.info["reestimate_log"] = log
    return outcome
