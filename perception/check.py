"""`check_estimator`: does an estimator keep the `perception.estimators.Estimator` contract?

As Gymnasium's `check_env` does for envs, it runs the contract on rendered inputs and says
what is wrong in plain words: registration (`prepare` returns named arrays that a record can
hold), `estimate` on rendered queries of a procedural object (a `PoseEstimate` with a rigid
4x4 T_cam_obj, a confidence in [0, 1], timings with a "total", a reason on failure),
`track` where the estimator has one, determinism (the same query twice gives the same
pose), a query without depth (a failed estimate with a reason, or a pose, never an
exception), the refusal of bad queries (not a Query, a box off the image: InvalidInputError),
and the time per estimate. Pose accuracy is reported, not judged: a poor estimator can keep
the contract.

Like `perception.references`, this module renders with `sim`; the estimators do not.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from perception.detection import detection_from_mask
from perception.estimators.base import Estimator, make_estimator
from perception.exceptions import EstimatorCheckError, InvalidInputError, PerceptionError
from perception.metrics import rotation_error_deg, translation_error_cm
from perception.record import ObjectRecord
from perception.references import render_query, render_references
from perception.registration import build_record
from perception.types import Detection, PoseEstimate, Query

__all__ = ["check_estimator", "CheckReport"]


@dataclass
class CheckReport:
    """What `check_estimator` found: problems (each a sentence; empty: the contract holds),
    notes (facts: accuracy, capabilities), timings_ms ("prepare": one registration,
    "estimate": the median over the queries, milliseconds)."""

    estimator: str
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when no check failed."""
        return not self.problems

    def __str__(self) -> str:
        head = f"check_estimator({self.estimator}): " + (
            "the contract holds" if self.ok else f"{len(self.problems)} problem(s)"
        )
        lines = [head, *(f"  problem: {p}" for p in self.problems)]
        lines += [f"  note: {n}" for n in self.notes]
        lines += [f"  time: {k} {v:.1f} ms" for k, v in self.timings_ms.items()]
        return "\n".join(lines)


def check_estimator(
    estimator: Estimator | str,
    *,
    n_queries: int = 3,
    seed: int = 0,
    raise_on_problem: bool = True,
    **kwargs: object,
) -> CheckReport:
    """Run the contract (see the module docstring) on `estimator` (an Estimator, or a name
    for `make_estimator`, built with `kwargs`), on `n_queries` rendered queries of one
    procedural object drawn from `seed`. Returns the CheckReport; raises EstimatorCheckError
    listing the problems when there are any and raise_on_problem is True."""
    if isinstance(estimator, str):
        estimator = make_estimator(estimator, **kwargs)
    name = str(getattr(estimator, "name", type(estimator).__name__))
    report = CheckReport(name)
    if not isinstance(estimator, Estimator):
        report.problems.append(
            f"{type(estimator).__name__} is not a perception.estimators.Estimator subclass"
        )
        return _finish(report, raise_on_problem)
    record, queries, truths = _inputs(estimator, n_queries, seed, report)
    if record is None:
        return _finish(report, raise_on_problem)
    times: list[float] = []
    for i, (q, T_true) in enumerate(zip(queries, truths, strict=True)):
        est = _call(report, f"estimate (query {i})", estimator.estimate, q, record)
        if est is None:
            continue
        times.append(est.timings_ms.get("total", np.nan))
        _check_estimate(report, f"estimate (query {i})", est)
        if est.ok and _rigid(est.T_cam_obj):
            rot = float(rotation_error_deg(T_true, est.T_cam_obj))
            trans = float(translation_error_cm(T_true[:3, 3], est.T_cam_obj[:3, 3]))
            report.notes.append(f"query {i}: rotation error {rot:.1f} deg, {trans:.1f} cm")
        elif not est.ok:
            report.notes.append(f"query {i}: failed ({est.failure})")
    if times:
        report.timings_ms["estimate"] = (
            float(np.nanmedian(times)) if np.isfinite(times).any() else 0.0
        )
    _check_determinism(report, estimator, queries[0], record)
    _check_track(report, estimator, queries[0], record, truths[0])
    _check_without_depth(report, estimator, queries[0], record)
    _check_refusals(report, estimator, queries[0], record)
    return _finish(report, raise_on_problem)


def _finish(report: CheckReport, raise_on_problem: bool) -> CheckReport:
    if raise_on_problem and report.problems:
        raise EstimatorCheckError(str(report))
    return report


def _inputs(estimator: Estimator, n: int, seed: int, report: CheckReport):  # noqa: ANN202
    """The record (features prepared by the estimator) and n queries with their truths."""
    from scenes.procedural import TEST_SEEDS, make_object
    from sim.object_view import ObjectViewRenderer

    rng = np.random.default_rng(seed)
    asset = make_object("lblock", TEST_SEEDS[seed % len(TEST_SEEDS)])
    views = render_references(asset, 5, rng)
    record = build_record(views, rng, name=asset.name)
    # The fused model (for "+rgbd" refinements and any estimator that reads it) as an eval
    # registration caches it, then the estimator's own features.
    record = record.with_features("rgbd", make_estimator("rgbd").prepare(views, record))
    t = time.perf_counter()
    try:
        feats = estimator.prepare(views, record)
    except Exception as exc:  # noqa: BLE001 (the report names it)
        report.problems.append(f"prepare(views, record) raised {type(exc).__name__}: {exc}")
        return None, [], []
    report.timings_ms["prepare"] = 1e3 * (time.perf_counter() - t)
    key = estimator.feature_key
    if not isinstance(feats, dict) or not all(
        isinstance(k, str) and "/" not in k and isinstance(v, np.ndarray) for k, v in feats.items()
    ):
        report.problems.append(
            f"prepare must return a dict of str (no '/') -> numpy array, got {type(feats).__name__}"
        )
        return None, [], []
    if not isinstance(key, str) or not key or "/" in key:
        report.problems.append(f"feature_key must be a non-empty str without '/', got {key!r}")
        return None, [], []
    record = record.with_features(key, feats)
    queries, truths = [], []
    with ObjectViewRenderer(asset, 320, 240) as r:
        for i in range(n):
            v = render_query(r, asset, np.random.default_rng([seed, 1, i]))
            det = detection_from_mask(v.mask)
            queries.append(Query(v.rgb, v.K, det, v.depth, truth=v.T_cam_obj))
            truths.append(v.T_cam_obj)
    return record, queries, truths


def _call(report: CheckReport, what: str, fn, *args):  # noqa: ANN001, ANN202
    try:
        out = fn(*args)
    except PerceptionError as exc:
        report.problems.append(
            f"{what} raised {type(exc).__name__}: {exc} (a valid query that gives no pose is a "
            "failed PoseEstimate with a reason, not an exception)"
        )
        return None
    except Exception as exc:  # noqa: BLE001 (the report names it)
        report.problems.append(f"{what} raised {type(exc).__name__}: {exc}")
        return None
    if not isinstance(out, PoseEstimate):
        report.problems.append(f"{what} returned a {type(out).__name__}, not a PoseEstimate")
        return None
    return out


def _rigid(T: object) -> bool:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(T[3], [0, 0, 0, 1])
        and np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        and np.linalg.det(R) > 0
    )


def _check_estimate(report: CheckReport, what: str, est: PoseEstimate) -> None:
    if est.ok and not _rigid(est.T_cam_obj):
        report.problems.append(
            f"{what}: T_cam_obj is not a rigid transform (a rotation with det +1, last row "
            f"0 0 0 1): {np.asarray(est.T_cam_obj).round(3).tolist()}"
        )
    if not isinstance(est.confidence, (int, float)) or not 0.0 <= float(est.confidence) <= 1.0:
        report.problems.append(f"{what}: confidence {est.confidence!r} is not in [0, 1]")
    if not est.ok and (not isinstance(est.failure, str) or not est.failure.strip()):
        report.problems.append(f"{what}: a failed estimate must say why (failure is empty)")
    total = est.timings_ms.get("total")
    if not isinstance(total, (int, float)) or not np.isfinite(total) or total < 0:
        report.problems.append(
            f"{what}: timings_ms needs a 'total' in milliseconds >= 0, got {est.timings_ms}"
        )
    if est.corners_uv is not None:
        c = np.asarray(est.corners_uv)
        if c.shape != (8, 2):
            report.problems.append(f"{what}: corners_uv must be [8, 2] or None, got {c.shape}")


def _check_determinism(report: CheckReport, est: Estimator, q: Query, record: ObjectRecord) -> None:
    a = _call(report, "estimate (again)", est.estimate, q, record)
    b = _call(report, "estimate (a third time)", est.estimate, q, record)
    if a is None or b is None:
        return
    same = a.ok == b.ok and (
        not a.ok or np.array_equal(np.asarray(a.T_cam_obj), np.asarray(b.T_cam_obj))
    )
    if not same:
        report.problems.append(
            "the same query twice gave different answers: an estimator must be deterministic "
            "(draw from a seeded np.random.Generator, not global randomness)"
        )


def _check_track(
    report: CheckReport, est: Estimator, q: Query, record: ObjectRecord, T_true: np.ndarray
) -> None:
    own = type(est).track is not Estimator.track
    report.notes.append("tracks from a previous pose" if own else "no tracker (track estimates)")
    T_prev = T_true.copy()
    T_prev[:3, 3] += (0.005, -0.005, 0.01)
    out = _call(report, "track(query, record, T_prev)", est.track, q, record, T_prev)
    if out is not None:
        _check_estimate(report, "track", out)


def _check_without_depth(
    report: CheckReport, est: Estimator, q: Query, record: ObjectRecord
) -> None:
    rgb_only = dataclasses.replace(q, depth=None)
    try:
        out = est.estimate(rgb_only, record)
    except Exception as exc:  # noqa: BLE001 (the report names it)
        report.problems.append(
            f"a query without depth (an RGB-only camera) raised {type(exc).__name__}: {exc}; "
            "an estimator that needs depth returns PoseEstimate.failed('... needs depth')"
        )
        return
    if not isinstance(out, PoseEstimate):
        report.problems.append(f"a query without depth returned a {type(out).__name__}")
        return
    _check_estimate(report, "estimate without depth", out)
    report.notes.append(
        "without depth: " + ("a pose" if out.ok else f"fails with a reason ({out.failure})")
    )


def _check_refusals(report: CheckReport, est: Estimator, q: Query, record: ObjectRecord) -> None:
    w, h = q.image_size
    off_image = dataclasses.replace(
        q, detection=Detection(np.array([w + 10.0, h + 10.0, w + 50.0, h + 50.0]))
    )
    bad = {
        "a tuple instead of a Query": ((q.rgb, q.K, q.detection), record),
        "a detection box off the image": (off_image, record),
        "a record that is no ObjectRecord": (q, {"box": None}),
    }
    for what, args in bad.items():
        try:
            est.estimate(*args)
        except InvalidInputError:
            continue
        except Exception as exc:  # noqa: BLE001 (the report names it)
            report.problems.append(
                f"{what} raised {type(exc).__name__}: {exc}; refuse it with InvalidInputError "
                "(perception.estimators.base.check_query does it)"
            )
            continue
        report.problems.append(
            f"{what} was accepted; refuse it with InvalidInputError (call "
            "perception.estimators.base.check_query(query, record) first)"
        )
