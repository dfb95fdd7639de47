"""Closed loop during a grasp: the target re-estimated on the way in, and when to plan again.

`reestimator` gives `tasks.evaluation.grasping.attempt_grasp` its `reestimate`: a new
T_world_obj from the current view of the closed-loop camera, tracked from the last one.
`TargetWatch` keeps one grasp's re-estimates and says when one moved off the pose the grasp
was planned from (`pose_moved`: a spin about a symmetry axis is no move) and which pose to plan
from then: a target seen moving is planned for where it will be when the fingers close.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from geometry import finite_or_none, invert, rotation_angle_deg
from perception.detectors import Detector
from perception.estimators.base import Estimator
from perception.metrics import add, adds
from perception.record import ObjectRecord
from perception.sim_query import CameraQuery, camera_query, detection_facts, detector_for
from perception.types import Query
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.evaluation.config import EvalConfig, sensor_noise
from tasks.evaluation.estimation import estimate_pose

__all__ = [
    "MOVED_DEG",
    "MOVED_M",
    "GATE_IOU",
    "TargetWatch",
    "gated",
    "pose_moved",
    "reestimator",
    "view_quality",
]

#: A real detector's re-detection counts only where its box overlaps the target's box
#: projected at the last pose by at least this IoU (`gated`): a 3 cm push seen from the wrist
#: keeps about half; a neighbour or the gripper's fingers beside the target keep little.
GATE_IOU = 0.1
#: Closed loop plans again when a re-estimate moved the object more than this (metres) or
#: turned it more than this (degrees) from the pose the current grasp was planned from.
MOVED_M = 0.005
MOVED_DEG = 5.0

# A target seen moving is planned for where it will be when the fingers close: its velocity
# in the table plane from the last two re-estimates (a step under JITTER_M, or a speed under
# MOVING_M_S, is tracking jitter: it stands still), times the simulated seconds to the closing.
# Those were measured on the evaluation's grasps: an approach leg (half the pre-grasp distance)
# about LEG_S, a back-out and the move to a new pre-grasp pose about BACKOUT_S (half that from
# the pre-grasp pose, with nothing to back out of).
LEG_S = 0.45
BACKOUT_S = 0.7
MOVING_M_S = 0.005
# Two re-estimates of a target at rest differ by up to a few millimetres (the wrist's, 3 cm
# push, 100 episodes: 0.4 mm median error, 1.5 mm at the 90th percentile); over an approach leg
# of LEG_S that alone read as 5-7 mm/s. A target sliding at 1 cm/s moves 4.5 mm in a leg.
JITTER_M = 0.003


def pose_moved(T_a: np.ndarray, T_b: np.ndarray, points_obj: np.ndarray | None = None) -> bool:
    """Whether two T_world_obj [4, 4] differ by more than MOVED_M of translation or a turn:
    more than MOVED_DEG, or, given the object's surface points_obj [N, 3], a mean distance
    of more than MOVED_M / 2 from each point under T_b to the nearest under T_a (ADD-S): a
    spin about a symmetry axis, which changes no grasp, is then no move."""
    if float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])) > MOVED_M:
        return True
    if points_obj is None:
        return float(rotation_angle_deg(T_a[:3, :3], T_b[:3, :3])) > MOVED_DEG
    from scipy.spatial import cKDTree

    points_obj = points_obj[:: max(1, len(points_obj) // 300)]  # a few hundred are enough
    a = points_obj @ T_a[:3, :3].T + T_a[:3, 3]
    b = points_obj @ T_b[:3, :3].T + T_b[:3, 3]
    return float(cKDTree(a).query(b)[0].mean()) > 0.5 * MOVED_M


class TargetWatch:
    """One grasp's closed loop memory: the T_world_obj [4, 4] its grasp was planned from
    (`planned_from`) and the re-estimates seen so far, with the simulated time of each.

    points_obj: the object's surface points [N, 3] for `pose_moved` (None: its box only).
    """

    def __init__(self, T_planned_from: np.ndarray, points_obj: np.ndarray | None = None) -> None:
        self.planned_from = np.asarray(T_planned_from, dtype=np.float64)
        self._points = points_obj
        self._seen: list[tuple[float, np.ndarray]] = []  # (simulated time, T_world_obj)

    def replan_pose(self, stage: str, now: float, T_new: np.ndarray) -> np.ndarray | None:
        """The T_world_obj to plan again from, after re-estimate T_new at simulated time `now`
        at waypoint `stage` ("pregrasp" or on the approach); None while the target, moved on
        by its velocity to the fingers' closing, is where the grasp was planned for."""
        ahead, replan_ahead = _leads(stage)
        velocity = self._velocity(now, T_new)
        self._seen.append((now, T_new))
        if not pose_moved(self.planned_from, _ahead(T_new, velocity, ahead), self._points):
            return None
        return _ahead(T_new, velocity, replan_ahead)

    def _velocity(self, now: float, T: np.ndarray) -> np.ndarray | None:
        """The target's velocity [2] (m/s, table plane) since the last re-estimate, or None
        when it stands still or nothing is known."""
        if not self._seen or now - self._seen[-1][0] < 0.05:
            return None
        step = T[:2, 3] - self._seen[-1][1][:2, 3]
        if float(np.linalg.norm(step)) < JITTER_M:
            return None
        v = step / (now - self._seen[-1][0])
        return v if float(np.linalg.norm(v)) > MOVING_M_S else None


def _leads(stage: str) -> tuple[float, float]:
    """Seconds from this waypoint to the fingers closing: going on, and after a re-plan."""
    on = 2 * LEG_S if stage == "pregrasp" else LEG_S
    return on, 2 * LEG_S + (BACKOUT_S if stage != "pregrasp" else 0.5 * BACKOUT_S)


def _ahead(T: np.ndarray, velocity: np.ndarray | None, seconds: float) -> np.ndarray:
    """T_world_obj moved on by `velocity` for `seconds` (T itself without a velocity)."""
    if velocity is None:
        return T
    out = T.copy()
    out[:2, 3] += velocity * seconds
    return out


def reestimator(
    sim: Simulation,
    renderer: SceneRenderer,
    target: str,
    estimator: Estimator,
    record: ObjectRecord,
    config: EvalConfig,
    rng: np.random.Generator,
    T_world_obj: np.ndarray,
    log: list[dict],
    detector: Detector | None = None,
    frames: list | None = None,
) -> Callable[[], np.ndarray | None]:
    """Closed loop: a new T_world_obj estimate [4, 4] from the current view of
    `config.closed_loop_camera` (None when the target is not detected, e.g. hidden by the
    arm, or the estimator fails), tracked from the last one (`Estimator.track`; the first
    from T_world_obj, the open-loop estimate). Each camera's frame is searched by `detector`
    (default: the run's, `config.detector`) with the last pose,
    in that camera, as its prior; of several cameras ("best"), the one whose detection shows
    the target best (`view_quality`: what the detector returned, never the true mask).
    A detector that does not read the truth has its detections gated by the track
    (`gated`: only the one that agrees best with the last pose counts). Each re-estimate
    appends to `log` the camera it used, its detection's facts against the truth
    (`perception.sim_query.detection_facts`), gated_out (whether the detector's best
    detection was left out as far from the track), its ADD(S) and plain ADD errors against
    the truth of that instant (null without a pose), its failure (null on success) and its
    milliseconds. frames: where given, each successful re-estimate appends the frame it came
    from, (depth [H, W] m or None, K [3, 3], T_world_cam [4, 4], the new T_world_obj [4, 4]),
    for the depth obstacles of a re-plan."""
    if detector is None:
        detector = detector_for(config.detector, config.detection_noise, config.mask_noise)
    cameras = {"wrist": ("panda/wrist",), "scene": (sim.scene.camera,)}
    cameras["best"] = cameras["wrist"] + cameras["scene"]
    last = [np.asarray(T_world_obj, dtype=np.float64)]
    asset = sim.asset(target)

    gate = not getattr(detector, "reads_truth", False)

    def reestimate() -> np.ndarray | None:
        t = time.perf_counter()
        views = []
        for camera in cameras[config.closed_loop_camera]:
            prior = invert(sim.T_world_cam(camera)) @ last[0]
            cq = camera_query(
                sim, renderer, camera, target, rng, detector=detector, record=record,
                prior=prior, **sensor_noise(config),
            )  # fmt: skip
            views.append((camera, gated(cq, record, prior) if gate else cq, cq))
        camera, cq, raw = max(views, key=lambda v: view_quality(v[1]))
        T_gt = sim.T_cam_obj(camera, target)
        T_world_cam = sim.T_world_cam(camera)
        T_prev = invert(T_world_cam) @ last[0]
        T, _, failure = estimate_pose(estimator, cq.query, record, T_prev)
        ms = 1000.0 * (time.perf_counter() - t)
        ok = T is not None and failure is None
        error = adds if asset.symmetric else add
        log.append(
            {
                "camera": "scene" if camera == sim.scene.camera else "wrist",
                "add_or_adds_m": finite_or_none(error(asset.model_points, T_gt, T)) if ok else None,
                "add_m": finite_or_none(add(asset.model_points, T_gt, T)) if ok else None,
                "ms": ms,
                "failure": failure,
                "detection": detection_facts(cq, sim, target),
                "gated_out": raw.detection is not None and raw.detection is not cq.detection,
            }
        )
        if not ok:
            return None
        last[0] = T_world_cam @ T
        if frames is not None and cq.query.depth is not None:
            frames.append((cq.query.depth, cq.query.K, T_world_cam, last[0]))
        return last[0]

    return reestimate


def gated(cq: CameraQuery, record: ObjectRecord, prior: np.ndarray) -> CameraQuery:
    """`cq` with its query made from the detection that agrees best with the track: of its
    detections, the one whose box overlaps most (IoU, at least `GATE_IOU`) the box of
    `record.box` projected at `prior` (T_cam_obj [4, 4], the last pose in this camera) and
    clipped to the image; none agreeing: no query ("not detected"). A detection away from
    where the target was a moment ago is of something else (a neighbour, the gripper's own
    fingers in the wrist view); the truth detector's are of the target by construction and
    are not gated. With the box behind the camera nothing is gated."""
    if cq.query is None:
        return cq
    corners = record.box.corners() @ prior[:3, :3].T + prior[:3, 3]  # [8, 3] camera frame
    if (corners[:, 2] <= 1e-6).any():
        return cq
    K = cq.query.K
    uv = corners[:, :2] / corners[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    h, w = cq.query.rgb.shape[:2]
    track = np.concatenate([np.clip(uv.min(0), 0, (w, h)), np.clip(uv.max(0), 0, (w, h))])
    overlap = [_box_iou(d.box_xyxy, track) for d in cq.detections]
    best = int(np.argmax(overlap))
    if overlap[best] < GATE_IOU:
        return dataclasses.replace(cq, query=None, detections=())
    if best == 0:
        return cq
    det = cq.detections[best]
    rest = tuple(d for i, d in enumerate(cq.detections) if i != best)
    query = dataclasses.replace(cq.query, detection=det)
    return dataclasses.replace(cq, query=query, detections=(det, *rest))


def _box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boxes [4] (u_min, v_min, u_max, v_max)."""
    du = min(a[2], b[2]) - max(a[0], b[0])
    dv = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(du, 0.0) * max(dv, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def view_quality(view: CameraQuery | Query | None) -> float:
    """How well a camera's query shows its target, from what its detector returned alone:
    the detection's score times its mask's pixels (its box's area without a mask), halved
    where it touches the image border (the object is cut off); -1 for no detection."""
    query = view.query if isinstance(view, CameraQuery) else view
    if query is None:
        return -1.0
    det = query.detection
    mask = det.mask
    if mask is None:
        h, w = query.rgb.shape[:2]
        u0, v0, u1, v1 = det.box_xyxy
        border = u0 <= 0.0 or v0 <= 0.0 or u1 >= w or v1 >= h
        return float(det.score) * float((u1 - u0) * (v1 - v0)) * (0.5 if border else 1.0)
    border = mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
    return float(det.score) * float(mask.sum()) * (0.5 if border else 1.0)
