"""The query of a simulated camera: one function builds what an estimator gets from a scene.

`camera_query(sim, renderer, camera, target, rng, detector=..., record=...)` renders `camera`
as the simulation stands now (RGB, instance segmentation and depth), asks a detector
(`perception.detectors`) for the target's detections in that frame, and returns a
`CameraQuery`: the detections, best first, and the `perception.types.Query` of the best one
with the camera's intrinsics K (None when the detector found nothing: "not detected"), with
the frame it came from. `query_from_camera` is its query alone. The evaluation episode (and
its closed-loop re-estimates), the env wrapper `PoseEstimateObservation` (through
`SceneEnv.perception_view`) and the scene benchmarks all build their queries here. Like
`perception.references`, this thin layer imports `sim`; the estimators and detectors do not,
and take a Query or a Frame from any camera.

`TruthDetector` ("truth" in `perception.detectors.make_detector`) is the simulator's own
answer, the labelled ablation: the target's pixels in the instance segmentation, with box
jitter and mask noise standing for a real detector's errors
(`perception.detection.detection_from_mask`). It reads a `SimFrame`, the frame with its
segmentation, which only a simulated camera has; any other detector (one without
`reads_truth`) gets a plain `perception.detectors.Frame`: RGB, K and depth alone.
`detection_facts` scores a detection against the segmentation for the evaluation's records:
its IoU with the target's visible mask, and which object it overlaps most (a detection of a
neighbour is recorded as such).

Randomness: with the truth detector, every draw that degrades the query (box jitter, then
mask noise, then depth noise) comes from `rng`, in that order, and nothing is drawn for a
target that is not visible; so the same rng state gives the same query. With any other
detector the depth's noise is drawn first (the detector searches the depth the query will
have) and the detector is given no rng. With no noise asked for, `rng` may be None.

Several targets seen in one frame: render it once with `render_frame` and pass it as
`frame=` to each target's `query_from_camera`; the queries share its arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.detection import detection_from_mask, mask_box
from perception.detectors.base import Detector, Frame, make_detector
from perception.exceptions import DepthRequiredError, InvalidInputError
from perception.record import ObjectRecord
from perception.types import Detection, Query
from sim.depth_noise import DepthNoise, degrade_depth
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation

__all__ = [
    "CameraFrame",
    "CameraQuery",
    "SimFrame",
    "TruthDetector",
    "camera_query",
    "detection_facts",
    "detector_for",
    "render_frame",
    "query_from_camera",
]


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera's images of the simulation at one instant (`render_frame`).

    rgb [H, W, 3] uint8; segmentation [H, W] uint16 object ids (`SceneRenderer.segmentation`);
    depth [H, W] float32 metres (0 where nothing is hit) or None; K [3, 3] intrinsics.
    """

    rgb: np.ndarray
    segmentation: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray


@dataclass(frozen=True, eq=False)
class SimFrame(Frame):
    """A detector's Frame from a simulated camera, with what only the simulator knows: the
    instance segmentation [H, W] (object ids), the id of the target asked for, and the stream
    the truth detector draws its stand-in noise from (None: no noise). Other detectors read
    it as the Frame it is."""

    segmentation: np.ndarray | None = None
    target_id: int = -1
    rng: np.random.Generator | None = None


class TruthDetector(Detector):
    """The simulator's segmentation as a detector: the target's visible pixels, score 1, with
    its box jittered by `detection_noise` (standard deviation of each edge, a fraction of the
    box's width or height) and its mask's boundary moved by `mask_noise_px` on average, both
    drawn from the frame's rng (`perception.detection.detection_from_mask`). [] when no pixel
    of the target is visible. It needs a `SimFrame` (a real camera has no segmentation); the
    record and prior are not read.

    reads_truth: `camera_query` gives a detector the SimFrame only where this is True (the
    truth detector, and ablations built on it); every other detector gets a plain Frame, as
    from a real camera, so that no truth reaches it."""

    name = "truth"
    needs_depth = False
    reads_truth = True

    def __init__(self, detection_noise: float = 0.0, mask_noise_px: float = 0.0) -> None:
        self.detection_noise = float(detection_noise)
        self.mask_noise_px = float(mask_noise_px)

    def detect(
        self, frame: Frame, record: ObjectRecord | None, *, prior: np.ndarray | None = None
    ) -> list[Detection]:
        seg = getattr(frame, "segmentation", None)
        if seg is None:
            raise InvalidInputError(
                "the truth detector reads the simulator's segmentation: give it a "
                "perception.sim_query.SimFrame (camera_query builds one), or use a detector "
                "that works on real images (perception.detectors.make_detector)"
            )
        detection = detection_from_mask(
            seg == frame.target_id, frame.rng, box_jitter=self.detection_noise,
            mask_noise_px=self.mask_noise_px,
        )  # fmt: skip
        return [] if detection is None else [detection]


@dataclass(frozen=True, eq=False)
class CameraQuery:
    """One camera's answer for one target (`camera_query`).

    query: the Query of the best detection, or None when there is none ("not detected");
    detections: every detection the detector returned, best first; frame: the camera frame
    (with its segmentation) they were found in; detector: the detector's name.
    """

    query: Query | None
    detections: tuple[Detection, ...]
    frame: CameraFrame
    detector: str

    @property
    def detection(self) -> Detection | None:
        """The best detection (the query's), or None."""
        return self.detections[0] if self.detections else None


def render_frame(
    renderer: SceneRenderer, camera: str | int, *, with_depth: bool = True
) -> CameraFrame:
    """RGB, segmentation, depth (unless with_depth=False) and K of `camera` now; the
    segmentation and the depth from one draw (`SceneRenderer.segmentation_and_depth`)."""
    rgb = renderer.rgb(camera)
    if with_depth:
        segmentation, depth = renderer.segmentation_and_depth(camera)
    else:
        segmentation, depth = renderer.segmentation(camera), None
    return CameraFrame(rgb=rgb, segmentation=segmentation, depth=depth, K=renderer.K(camera))


def camera_query(
    sim: Simulation,
    renderer: SceneRenderer,
    camera: str | int,
    target: str,
    rng: np.random.Generator | None,
    *,
    detector: Detector | None = None,
    record: ObjectRecord | None = None,
    prior: np.ndarray | None = None,
    detection_noise: float = 0.0,
    with_depth: bool = True,
    frame: CameraFrame | None = None,
    depth_noise: DepthNoise | None = None,
    mask_noise_px: float = 0.0,
) -> CameraQuery:
    """Object `target` seen by `camera` of `sim` now: `detector`'s detections and the query
    of the best one (see `CameraQuery`).

    renderer: a SceneRenderer of `sim` (its image size is the query's). rng: the stream the
    query's noise is drawn from (None only without noise). detector: what finds the target
    (None: `TruthDetector(detection_noise, mask_noise_px)`; with a detector given, those two
    must be 0: a TruthDetector carries its own). record: the target's
    ObjectRecord, which a detector searches for (the truth detector needs none). prior: where
    the caller believes the target is, T_cam_obj [4, 4] in this camera (a tracker's last
    pose), for the detector. with_depth: give the query (and the detector) the rendered
    depth (metres), else None, as an RGB-only camera would; a detector that needs depth then
    raises DepthRequiredError. frame: `render_frame(renderer, camera)` of this instant, to
    reuse for several targets (default: render now). depth_noise: degrade the query's depth
    as a real sensor would (`sim.depth_noise.degrade_depth`; None: the exact render).
    Draws from `rng`: the truth detector's box jitter and mask noise, then the depth's; no
    noise asked for draws nothing. A shared `frame` is never changed: a degraded depth is a
    new array. The query's `truth` is the target's true pose in the camera, for the oracle.
    """
    if renderer.sim is not sim:
        raise InvalidInputError("renderer must be a SceneRenderer of this sim (renderer.sim)")
    if detector is None:
        detector = TruthDetector(detection_noise, mask_noise_px)
    elif not isinstance(detector, Detector):
        raise InvalidInputError(
            f"detector must be a perception.detectors.Detector, got {type(detector).__name__}"
        )
    elif detection_noise or mask_noise_px:
        raise InvalidInputError(
            "detection_noise and mask_noise_px make the default truth detector's stand-in "
            f"noise; a detector given ({detector.name!r}) has its own (TruthDetector's "
            "arguments, or none)"
        )
    if frame is None:
        frame = render_frame(renderer, camera, with_depth=with_depth)
    depth = frame.depth if with_depth else None
    if depth is None and detector.needs_depth:
        raise DepthRequiredError(
            f"detector {detector.name!r} needs depth and this camera gives none (RGB only); "
            "use an RGB-D camera or the truth detector"
        )
    truth = isinstance(detector, TruthDetector)
    noisy = depth is not None and depth_noise is not None and not depth_noise.is_off
    if noisy and not truth:  # a real detector sees the depth the query will have
        depth = _degraded(depth, frame.K, rng, depth_noise)
    if truth or getattr(detector, "reads_truth", False):
        seen = SimFrame(
            frame.rgb, frame.K, depth, segmentation=frame.segmentation,
            target_id=sim.object_id(target), rng=rng if truth else None,
        )  # fmt: skip
    else:  # no truth in the loop: a real detector gets what a real camera gives
        seen = Frame(frame.rgb, frame.K, depth)
    detections = tuple(detector.detect(seen, record, prior=prior))
    for d in detections:
        if not isinstance(d, Detection):
            raise InvalidInputError(
                f"detector {detector.name!r} returned a {type(d).__name__}, not a Detection"
            )
    if not detections:
        return CameraQuery(None, (), frame, detector.name)
    if noisy and truth:  # drawn after the truth detector's box and mask, as always
        depth = _degraded(depth, frame.K, rng, depth_noise)
    query = Query(frame.rgb, frame.K, detections[0], depth, truth=sim.T_cam_obj(camera, target))
    return CameraQuery(query, detections, frame, detector.name)


def query_from_camera(
    sim: Simulation,
    renderer: SceneRenderer,
    camera: str | int,
    target: str,
    rng: np.random.Generator | None,
    *,
    detection_noise: float = 0.0,
    with_depth: bool = True,
    frame: CameraFrame | None = None,
    depth_noise: DepthNoise | None = None,
    mask_noise_px: float = 0.0,
    detector: Detector | None = None,
    record: ObjectRecord | None = None,
    prior: np.ndarray | None = None,
) -> Query | None:
    """The query of object `target` seen by `camera` of `sim` now; None when the detector
    finds it nothing (with the default truth detector: no pixel of it is visible).
    `camera_query(...).query`: see there for the arguments."""
    return camera_query(
        sim, renderer, camera, target, rng, detector=detector, record=record, prior=prior,
        detection_noise=detection_noise, with_depth=with_depth, frame=frame,
        depth_noise=depth_noise, mask_noise_px=mask_noise_px,
    ).query  # fmt: skip


def detector_for(name: str, detection_noise: float = 0.0, mask_noise_px: float = 0.0) -> Detector:
    """The detector called `name` (`perception.detectors.make_detector`: "truth", "rgbd" or
    "pkg.module:Class"), the truth detector with its stand-in noise; any other detector
    refuses noise (InvalidInputError): it makes its own errors."""
    if name == "truth":
        return TruthDetector(detection_noise, mask_noise_px)
    if detection_noise or mask_noise_px:
        raise InvalidInputError(
            f"detection noise and mask noise stand for a detector's errors in the truth "
            f"detector alone; detector {name!r} makes its own (set them to 0)"
        )
    return make_detector(name)


def _degraded(depth, K, rng, depth_noise):
    if rng is None:
        raise InvalidInputError("depth_noise needs an rng (np.random.Generator)")
    return degrade_depth(depth, K, rng, depth_noise)


def detection_facts(cq: CameraQuery, sim: Simulation, target: str) -> dict:
    """JSON-able facts of `cq`'s best detection against the truth of its frame: detector,
    found (any detection), n (how many), box [4] and score (null when none), iou with the
    target's visible mask (the detection's mask, or its box against the mask's box where it
    has no mask; 0 where the target is not visible; null when none), overlaps: the object
    whose visible pixels the detection covers most (null: only background; the target's name
    for a detection of it, a neighbour's for a detection of a neighbour), and target_px: the
    target's visible pixels in this frame."""
    seg = cq.frame.segmentation
    target_mask = seg == sim.object_id(target)
    out = {
        "detector": cq.detector, "found": bool(cq.detections), "n": len(cq.detections),
        "box": None, "score": None, "iou": None, "overlaps": None,
        "target_px": int(target_mask.sum()),
    }  # fmt: skip
    det = cq.detection
    if det is None:
        return out
    region = det.mask if det.mask is not None else _box_mask(det.box_xyxy, seg.shape)
    out.update(box=[float(x) for x in det.box_xyxy], score=float(det.score))
    if det.mask is not None:
        out["iou"] = _iou(det.mask, target_mask)
    else:
        tb = mask_box(target_mask)
        out["iou"] = 0.0 if tb is None else _box_iou(det.box_xyxy, tb)
    ids, counts = np.unique(seg[region], return_counts=True)
    names = {sim.object_id(n): n for n in sim.objects}
    best = [(c, names[i]) for i, c in zip(ids.tolist(), counts.tolist(), strict=True) if i in names]
    out["overlaps"] = max(best)[1] if best else None
    return out


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int(np.logical_or(a, b).sum())
    return float(np.logical_and(a, b).sum()) / union if union else 0.0


def _box_iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def _box_mask(box: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The pixels whose centres lie in box [4] (u_min, v_min, u_max, v_max)."""
    h, w = shape
    u0, v0 = max(0, int(np.ceil(box[0] - 0.5))), max(0, int(np.ceil(box[1] - 0.5)))
    u1, v1 = min(w, int(np.floor(box[2] - 0.5)) + 1), min(h, int(np.floor(box[3] - 0.5)) + 1)
    out = np.zeros((h, w), bool)
    out[v0:v1, u0:u1] = True
    return out
