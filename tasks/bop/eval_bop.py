"""`eval_bop`: boxgrasp's estimators on a BOP dataset's test images, pose only (no grasp: there
is no scene to simulate), scored with ADD(S), MSSD, MSPD and BOP's AR.

For each target of the dataset (test_targets_bop19.json, or every annotated instance):
1. the object is registered once, from its onboarding views where the dataset has them
   (`onboarding_static/obj_ID_up|down`, known poses: BOP 2024's model-free setting, and what
   `export-bop` writes), else from `n_refs` renders of its model at the references'
   viewpoints (the same registration as in the sim, `perception.references`);
2. its query is the image's RGB, depth and K with the detection from its `mask_visib`, or
   from a BOP detections JSON (the best-scored detection of that object in that image);
3. each estimator answers (`bop:RESULTS.csv` replays a results file instead:
   `perception.bop.replay`), and the answer is scored against the ground truth with the
   model's vertices and models_info's symmetries (`perception.bop.models`).

Records are JSON-ready dicts (`RECORD_KEYS`), one per (target, estimator); `summarize` gives
per estimator (and per object) the ADD(S)-0.1d rate, AR_MSSD, AR_MSPD, their mean and BOP
2024's MSSD AR, with the median time per estimate. `write_bop_results` writes each
estimator's estimates as a BOP results file bop_toolkit can grade.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from geometry import finite_or_none
from perception.bop import formats as bf
from perception.bop.dataset import BopDataset
from perception.bop.formats import BopFormatError
from perception.bop.models import symmetry_transforms
from perception.bop.replay import ResultsReplay
from perception.bop.scores import bop_scores
from perception.detection import detection_from_mask
from perception.estimators.base import make_estimator, registration_features
from perception.metrics import add, adds, mspd, mssd, proj2d, vsd
from perception.record import ObjectRecord
from perception.types import Detection, Query
from tasks.evaluation.estimation import estimate_pose
from tasks.exceptions import ConfigError

__all__ = ["RECORD_KEYS", "eval_bop", "summarize", "write_bop_results", "method_name"]

RECORD_KEYS = (
    "scene_id", "im_id", "obj_id", "object", "estimator", "visib_fract", "symmetric",
    "diameter_m", "add_m", "adds_m", "mssd_m", "mspd_px", "proj2d_px", "adds_or_add_01d",
    "confidence", "failure", "estimate_ms", "image_width", "T_cam_obj_gt", "T_cam_obj_est",
)  # fmt: skip

REPLAY_PREFIX = "bop:"


def method_name(estimator: str) -> str:
    """An estimator's name as a BOP results file's METHOD: no "_" or "-", which
    bop_toolkit splits file names on ("boxdreamer+rgbd" stays, "my_net" becomes "mynet")."""
    return estimator.replace("_", "").replace("-", "").replace(":", "").replace("/", "")


class _Object:
    """One object of the dataset as the scoring needs it: points (m), diameter, symmetries,
    symmetric flag, name."""

    def __init__(self, ds: BopDataset, obj_id: int) -> None:
        if obj_id not in ds.models_info:
            raise BopFormatError(f"{ds.root}/models/models_info.json: no object {obj_id}")
        info = ds.models_info[obj_id]
        self.points = ds.model_points(obj_id)
        # BOP's thresholds use models_info's diameter (mm), not one recomputed here
        self.diameter = float(info["diameter"]) * 1e-3
        self.S = symmetry_transforms(info)
        extra = ds.info.get("objects", {}).get(str(obj_id), {}) if ds.info else {}
        self.symmetric = bool(extra.get("symmetric", len(self.S) > 1))
        self.name = str(extra.get("name", f"obj_{obj_id:06d}"))


def _register(
    ds: BopDataset, obj_id: int, obj: _Object, estimators: Sequence[str], *, n_refs: int,
    ref_size: int, box_source: str, seed: int,
) -> ObjectRecord:  # fmt: skip
    """The object's record: from its onboarding views, else from renders of its model."""
    from perception.registration import build_record

    rng = np.random.default_rng([seed, obj_id])
    views = ds.onboarding_views(obj_id)
    source = "onboarding" if views is not None else "model"
    if views is None:
        from perception.references import render_references

        views = render_references(_asset(ds, obj_id, obj), n_refs, rng, size=ref_size)
    names = [n for n in estimators if not n.startswith(REPLAY_PREFIX)]
    true_box = (obj.points.min(axis=0), obj.points.max(axis=0))
    return build_record(
        views, rng, name=obj.name, box_source=box_source,
        features=tuple(make_estimator(n) for n in registration_features(names)),
        true_box=true_box if box_source == "true" else None,
        meta={"source": f"bop:{ds.name}:{obj_id}", "from": source},
    )  # fmt: skip


def _asset(ds: BopDataset, obj_id: int, obj: _Object):  # noqa: ANN202 (scenes.asset.ObjectAsset)
    """An ObjectAsset of a BOP model (flat grey: the PLY's colours are not read)."""
    from scenes.asset import ObjectAsset, VisualMesh

    _, faces = bf.read_ply(ds.root / "models" / f"obj_{obj_id:06d}.ply")
    mesh = VisualMesh(obj.points, faces.astype(np.int32))
    return ObjectAsset(obj.name, (mesh,), (obj.points,), 0.1, symmetric=obj.symmetric)


def _detections(path: str | os.PathLike | None) -> dict[tuple[int, int, int], Detection]:
    if path is None:
        return {}
    best: dict[tuple[int, int, int], bf.DetectionRow] = {}
    for d in bf.read_detections(path):
        key = (d.scene_id, d.im_id, d.obj_id)
        if key not in best or d.score > best[key].score:
            best[key] = d
    return {
        k: Detection(d.box_xyxy, d.mask, float(np.clip(d.score, 0, 1))) for k, d in best.items()
    }


def _check_name(path: Path, ds: BopDataset) -> None:
    parsed = bf.parse_result_name(path)
    if parsed is not None and parsed[1] != ds.name:
        raise ConfigError(
            f"{path.name}: results for dataset {parsed[1]!r}, but {ds.root} is {ds.name!r}: "
            "the file was made on another dataset (or on other scenes: another --seed, "
            "--objects, --visible, ... of export-bop)"
        )


def eval_bop(
    dataset: str | os.PathLike,
    estimators: Sequence[str],
    *,
    split: str = "test",
    targets: str = "bop19",
    detections: str | os.PathLike | None = None,
    detector: str | None = None,
    detections_out: str | os.PathLike | None = None,
    n_refs: int = 5,
    ref_size: int = 256,
    box_source: str = "depth",
    max_targets: int | None = None,
    vsd: bool = False,
    seed: int = 0,
    on_step: Callable[[str], None] | None = None,
) -> list[dict]:
    """The records of `estimators` (names, or "bop:RESULTS.csv") on the dataset's targets
    (module docstring). detections: a BOP detections JSON to take the queries' detections
    from; detector: a detector name (`perception.detectors.make_detector`) to find them with
    instead (the best it answers); neither: each instance's mask_visib. detections_out: write
    the detections used as a BOP detections JSON. max_targets: the first so many targets
    only. vsd: compute VSD too (depth renders of the model, `_VsdRenders`).
    seed: the rng of model renders where an object has no onboarding views."""
    step = on_step or (lambda _m: None)
    ds = BopDataset(dataset, split)
    every = ds.targets(targets)
    want = every if max_targets is None else every[:max_targets]
    if not want:
        raise BopFormatError(f"{ds.root}: no targets to evaluate")
    runners: dict[str, object] = {}
    for name in estimators:
        if name.startswith(REPLAY_PREFIX):
            path = Path(name[len(REPLAY_PREFIX) :])
            _check_name(path, ds)
            runners[name] = ResultsReplay(path, every)  # a file for all of them is right
        else:
            runners[name] = make_estimator(name)
    if detections is not None and detector is not None:
        raise ConfigError("give detections (a file) or a detector, not both")
    dets = _detections(detections)
    find = None
    if detector is not None:
        from perception.detectors import Frame, make_detector

        find = make_detector(detector)
    used_dets: list[dict] = []
    objects: dict[int, _Object] = {}
    records_of: dict[int, ObjectRecord] = {}
    rows: list[dict] = []
    by_image: dict[tuple[int, int], list[int]] = {}
    for s, i, o in want:
        by_image.setdefault((s, i), []).append(o)
    renders = _VsdRenders(ds) if vsd else None
    try:
        for (s, i), obj_ids in by_image.items():
            im = ds.image(s, i)
            used: set[int] = set()
            for o in obj_ids:
                inst = next(
                    (x for x in im.instances if x.obj_id == o and x.gt_id not in used), None
                )
                if inst is None:
                    raise BopFormatError(
                        f"scene {s} image {i}: target obj_id {o} has no ground truth"
                    )
                used.add(inst.gt_id)
                if o not in objects:
                    objects[o] = _Object(ds, o)
                    records_of[o] = _register(
                        ds, o, objects[o], estimators, n_refs=n_refs, ref_size=ref_size,
                        box_source=box_source, seed=seed,
                    )  # fmt: skip
                obj, record = objects[o], records_of[o]
                t_det = time.perf_counter()
                det = dets.get((s, i, o)) if detections is not None else None
                if find is not None:
                    found = find.detect(Frame(im.rgb, im.K, im.depth), record)
                    det = found[0] if found else None
                elif detections is None and inst.mask_visib is not None:
                    det = detection_from_mask(inst.mask_visib)
                if det is not None:
                    used_dets.append({
                        "scene_id": s, "im_id": i, "obj_id": o, "score": det.score,
                        "box_xyxy": det.box_xyxy, "mask": det.mask,
                        "time": time.perf_counter() - t_det,
                    })  # fmt: skip
                query = (
                    None
                    if det is None
                    else Query(im.rgb, im.K, det, im.depth, truth=inst.T_cam_obj)
                )
                for name, runner in runners.items():
                    t = time.perf_counter()
                    if isinstance(runner, ResultsReplay):
                        T_est, conf, failure, time_s = runner.pose(s, i, o)
                        ms = 1e3 * time_s if time_s >= 0 else float("nan")
                    else:
                        T_est, conf, failure = estimate_pose(runner, query, record)
                        ms = 1e3 * (time.perf_counter() - t)
                    row = _row(s, i, o, obj, inst, im, name, T_est, conf, failure, ms)
                    if renders is not None:
                        row["vsd"] = renders.errors(o, obj, im, inst.gt_id, inst.T_cam_obj, T_est)
                    rows.append(row)
            step(f"scene {s} image {i}: {len(obj_ids)} targets")
    finally:
        if renders is not None:
            renders.close()
    if detections_out is not None:
        bf.write_detections(detections_out, used_dets)
    return rows


class _VsdRenders:
    """Depth renders of models for VSD: one MuJoCo renderer per object, the last few kept
    (building one, its GL context and model upload, costs more than its renders), and the
    true pose's render once per target."""

    KEEP = 3

    def __init__(self, ds: BopDataset) -> None:
        self.ds = ds
        self.renderers: dict[tuple, object] = {}
        self.gt_key: tuple | None = None
        self.gt_depth: np.ndarray | None = None

    def _renderer(self, obj_id: int, obj: _Object, w: int, h: int, K: np.ndarray):  # noqa: ANN202
        from sim.object_view import ObjectViewRenderer

        key = (obj_id, w, h, tuple(np.asarray(K, float).reshape(-1)))
        if key not in self.renderers:
            if len(self.renderers) >= self.KEEP:
                self.renderers.pop(next(iter(self.renderers))).close()
            # the image's own intrinsics (any fx, fy, principal point: MuJoCo's intrinsic camera)
            self.renderers[key] = ObjectViewRenderer(
                _asset(self.ds, obj_id, obj), w, h, light_dir=None, multisamples=0, K=K
            )
        return self.renderers[key]

    def errors(self, obj_id: int, obj: _Object, im, gt_id: int, T_gt, T_est) -> list[float] | None:  # noqa: ANN001
        """VSD errors [len(VSD_TAUS)] of one estimate (1.0 each for a failed one); None where
        the image has no depth. The model is rendered with the image's K, whatever its focal
        lengths and principal point."""
        from perception.bop.scores import VSD_DELTA_M, VSD_TAUS

        if T_est is None:
            return [1.0] * len(VSD_TAUS)
        h, w = im.rgb.shape[:2]
        K = im.K
        if im.depth is None:
            return None
        r = self._renderer(obj_id, obj, w, h, K)
        key = (im.scene_id, im.im_id, gt_id)
        if self.gt_key != key:
            self.gt_key, self.gt_depth = key, r.render(T_gt).depth
        d_est = r.render(np.asarray(T_est)).depth
        e = vsd(im.depth, d_est, self.gt_depth, K, obj.diameter, VSD_TAUS, VSD_DELTA_M)
        return [float(x) for x in e]

    def close(self) -> None:
        for r in self.renderers.values():
            r.close()
        self.renderers.clear()


def _row(s, i, o, obj: _Object, inst, im, name, T_est, conf, failure, ms) -> dict:  # noqa: ANN001
    T_gt = inst.T_cam_obj
    e_add = float(add(obj.points, T_gt, T_est))
    e_adds = float(adds(obj.points, T_gt, T_est))
    e = e_adds if obj.symmetric else e_add
    return {
        "scene_id": s, "im_id": i, "obj_id": o, "object": obj.name, "estimator": name,
        "visib_fract": inst.visib_fract, "symmetric": obj.symmetric, "diameter_m": obj.diameter,
        "add_m": finite_or_none(e_add), "adds_m": finite_or_none(e_adds),
        "mssd_m": finite_or_none(float(mssd(obj.points, T_gt, T_est, obj.S))),
        "mspd_px": finite_or_none(float(mspd(obj.points, im.K, T_gt, T_est, obj.S))),
        "proj2d_px": finite_or_none(float(proj2d(obj.points, im.K, T_gt, T_est))),
        "adds_or_add_01d": bool(e < 0.1 * obj.diameter), "confidence": float(conf),
        "failure": failure, "estimate_ms": ms if np.isfinite(ms) else None,
        "image_width": int(im.rgb.shape[1]), "T_cam_obj_gt": T_gt.tolist(),
        "T_cam_obj_est": None if T_est is None else np.asarray(T_est).tolist(),
    }  # fmt: skip


def _inf(v: float | None) -> float:
    return np.inf if v is None else float(v)


def _group_scores(rows: list[dict]) -> dict:
    visib = [1.0 if r["visib_fract"] is None else r["visib_fract"] for r in rows]
    with_vsd = all(r.get("vsd") is not None for r in rows)
    s = bop_scores(
        [_inf(r["mssd_m"]) for r in rows], [_inf(r["mspd_px"]) for r in rows],
        [r["diameter_m"] for r in rows], [r["image_width"] for r in rows], visib,
        vsd_errors=[r["vsd"] for r in rows] if with_vsd else None,
    )  # fmt: skip
    ms = [r["estimate_ms"] for r in rows if r["estimate_ms"] is not None]
    return {
        "n": len(rows),
        "adds_or_add_01d": float(np.mean([r["adds_or_add_01d"] for r in rows])),
        **{k: v for k, v in s.items() if k != "n"},
        "n_bop": s["n"],
        "failed": sum(r["T_cam_obj_est"] is None for r in rows),
        "median_ms": float(np.median(ms)) if ms else None,
    }


def summarize(rows: list[dict]) -> dict:
    """{estimator: {"all": scores, "objects": {obj_id: scores}}} of eval_bop's records
    (scores: n, adds_or_add_01d, AR_MSSD, AR_MSPD, AR_MSSD_MSPD, AR_MSSD_bop24, AR_VSD and AR
    where every record has VSD, n_bop (the instances BOP counts: visible at least 0.1),
    failed, median_ms)."""
    out: dict[str, dict] = {}
    for name in dict.fromkeys(r["estimator"] for r in rows):
        mine = [r for r in rows if r["estimator"] == name]
        per = {}
        for o in sorted({r["obj_id"] for r in mine}):
            per[str(o)] = _group_scores([r for r in mine if r["obj_id"] == o])
        out[name] = {"all": _group_scores(mine), "objects": per}
    return out


def write_bop_results(
    rows: list[dict], folder: str | os.PathLike, dataset: str, split: str = "test"
) -> list[Path]:
    """Each estimator's estimates as folder/METHOD_DATASET-SPLIT.csv (BOP 2019 results;
    failed estimates have no row, as bop_toolkit expects). Returns the files written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in dict.fromkeys(r["estimator"] for r in rows):
        mine = [r for r in rows if r["estimator"] == name and r["T_cam_obj_est"] is not None]
        p = folder / f"{method_name(name)}_{dataset}-{split}.csv"
        bf.write_results(
            p,
            (
                {"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": r["obj_id"],
                 "score": r["confidence"], "T_cam_obj": r["T_cam_obj_est"],
                 "time": -1.0 if r["estimate_ms"] is None else 1e-3 * r["estimate_ms"]}
                for r in mine
            ),
        )  # fmt: skip
        paths.append(p)
    return paths
