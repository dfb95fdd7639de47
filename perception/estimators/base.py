"""The one interface every pose estimator implements, and the registry that builds them.

`estimate(query, record) -> PoseEstimate`: a `perception.types.Query` (the full RGB image
[H, W, 3] uint8, its intrinsics K [3, 3], the target's Detection: 2D box, maybe a mask, and
the depth [H, W] in metres or None for an RGB-only camera) and the target's ObjectRecord. The
query crop is made from the detection's box, never from a true pose. An estimator that needs
depth and gets a query without it (or with no valid reading inside the detection mask)
returns a failed estimate saying so; it does not raise. `perception.sim_query.
query_from_camera` builds the query of a simulated camera. An estimator that needs
per-object features computes them once in `prepare(views, record)`, and registration caches
the result in `record.features[estimator.feature_key]` (the estimator's name unless it
shares features with others).
"""

from __future__ import annotations

import json
import os
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np

from perception.exceptions import InvalidInputError, PluginError, UnknownEstimatorError
from perception.plugins import ENTRY_FORMAT, build, entry_points, is_entry, load_entry
from perception.record import ObjectRecord
from perception.types import Detection, PoseEstimate, Query, ReferenceView

__all__ = [
    "Estimator",
    "Refinement",
    "make_estimator",
    "estimator_names",
    "register_estimator",
    "register_prefix",
    "resolve_estimator",
    "ENTRY_POINT_GROUP",
    "PREFIXES",
    "split_refinements",
    "registration_features",
    "valid_names",
    "REFINEMENTS",
    "check_query",
    "implausible_pose",
    "stopwatch",
    "MIN_BOX_PX",
    "MAX_BOX_IMAGES",
    "MAX_DEPTH_FACTOR",
]

# A detection box narrower or lower than this (pixels) holds nothing to estimate from. One
# pixel, not more: a one-pixel mask (a target all but hidden) gives a 1 px box, and the env
# wrapper (tasks/wrappers.py) passes such detections on.
MIN_BOX_PX = 1.0
# A detection box more than this many times the image's width or height is not a detection.
MAX_BOX_IMAGES = 4.0
# An estimate is implausible when its box centre lies farther than this many times the depth
# at which the whole box would look as big as the detection (see `implausible_pose`).
MAX_DEPTH_FACTOR = 10.0

# name -> "module:Class"; imported on demand so that numpy-only users never import torch.
_BUILTINS = {
    "oracle": "perception.estimators.oracle:OracleEstimator",
    "matching": "perception.estimators.matching:MatchingEstimator",
    "boxdreamer": "perception.estimators.boxdreamer:BoxDreamerEstimator",
    "rgbd": "perception.estimators.rgbd:RGBDEstimator",
}
_REGISTRY = dict(_BUILTINS)  # and what `register_estimator` adds in this process
# Installed packages declare estimators here: [project.entry-points."boxgrasp.estimators"].
ENTRY_POINT_GROUP = "boxgrasp.estimators"
# Where `register_estimator` leaves its names for the processes this one spawns (JSON).
REGISTRY_ENV = "BOXGRASP_ESTIMATORS"
# URL-like name schemes: a name starting with a prefix is built by the class at its entry,
# given the whole name ("ws://127.0.0.1:8000") and the settings. Another scheme ("bop:") is
# one more line here, or `register_prefix`.
PREFIXES = {
    "ws://": "perception.remote.client:RemoteEstimator",
    "wss://": "perception.remote.client:RemoteEstimator",
    "tcp://": "perception.remote.client:RemoteEstimator",  # the same protocol on plain TCP
    "bop:": "perception.bop.replay:ResultsEstimator",  # a BOP results file's poses, replayed
}
_NAME_HINT = (
    f"or {ENTRY_FORMAT} (a class on PYTHONPATH), ws://HOST:PORT (a served estimator: "
    "`boxgrasp serve`), or an installed package's name (entry-point group boxgrasp.estimators)"
)
# suffix -> "module:Class" of a refinement wrapping the estimator named before it: "+sift"
# matches SIFT keypoints guided by the pose, "+rgbd" seeds the RGB-D hypothesis search with
# the pose (a query without depth fails).
REFINEMENTS = {
    "+sift": "perception.estimators.guided:Guided",
    "+rgbd": "perception.estimators.rgbd:Seeded",
}


class Estimator(ABC):
    """A 6D pose estimator for registered objects (see the module docstring)."""

    name: str = "estimator"

    @property
    def feature_key(self) -> str:
        """Where registration caches what `prepare` returns: record.features[feature_key]
        (the estimator's name unless it shares features with others)."""
        return self.name

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """Per-object reference features to cache in `record.features[self.feature_key]` (default
        none). `views` are the full reference views with the poses the record holds."""
        return {}

    @abstractmethod
    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """Pose of the query's detected object in its camera (see the module docstring)."""

    def load(self, record: ObjectRecord) -> None:
        """Do the per-object work of a first estimate of `record` now (default none; the
        corner network encodes the record's references). The evaluation calls it when it
        registers an object, inside the registration's time, so that an estimate's time is
        the steady state's and not a first use's."""
        return None

    def track(self, query: Query, record: ObjectRecord, T_prev: np.ndarray) -> PoseEstimate:
        """The pose of the query's target given its pose in the previous frame, T_prev [4, 4]
        (T_cam_obj in this query's camera): an estimator with a tracker refines T_prev
        (`rgbd`: its fine stage, falling back to its search when the track is lost); this
        default estimates from scratch."""
        return self.estimate(query, record)


class Refinement(Estimator):
    """An estimator that runs `self.inner` and refines its pose (the "+sift" and "+rgbd"
    suffixes). Attributes it does not have are the inner estimator's (e.g. the oracle's
    `set_ground_truth`, so "oracle+rgbd" takes a pose as "oracle" does)."""

    inner: Estimator

    def __getattr__(self, name: str):  # noqa: ANN204
        if name == "inner":  # not set yet (unpickling, or __init__ not run)
            raise AttributeError(name)
        return getattr(self.inner, name)

    def load(self, record: ObjectRecord) -> None:
        """The inner estimator's per-object work (see `Estimator.load`)."""
        self.inner.load(record)


def check_query(query: Query, record: ObjectRecord) -> Query:
    """The query, checked against what an estimator needs beyond what a Query checks itself
    (image, intrinsics, detection and depth are checked when it is made): raises
    InvalidInputError when `query` is not a Query or `record` not an ObjectRecord, or the
    detection box is under MIN_BOX_PX on a side, misses the image, or is more than
    MAX_BOX_IMAGES times its size."""
    if not isinstance(query, Query):
        raise InvalidInputError(
            f"query must be a perception.types.Query(rgb, K, detection, depth=None), got "
            f"{type(query).__name__}"
        )
    if not isinstance(record, ObjectRecord):
        raise InvalidInputError(
            f"record must be an ObjectRecord (from perception.references.register or "
            f"ObjectRecord.load), got {type(record).__name__}"
        )
    w, h = query.image_size
    box = query.detection.box_xyxy.tolist()  # floats: cheaper than numpy scalars
    u0, v0, u1, v1 = box
    where = "boxes are (u_min, v_min, u_max, v_max) in pixels of this image"
    if min(u1 - u0, v1 - v0) < MIN_BOX_PX:
        raise InvalidInputError(
            f"detection box {box} is {u1 - u0:.3g} x {v1 - v0:.3g} px, under {MIN_BOX_PX:g} px "
            f"on a side: too small to estimate a pose from ({where})"
        )
    # The image spans -0.5 .. w - 0.5 (pixel-centre convention, as the box does).
    if u1 <= -0.5 or v1 <= -0.5 or u0 >= w - 0.5 or v0 >= h - 0.5:
        raise InvalidInputError(
            f"detection box {box} does not overlap the {w} x {h} image; {where}"
        )
    if u1 - u0 > MAX_BOX_IMAGES * w or v1 - v0 > MAX_BOX_IMAGES * h:
        raise InvalidInputError(
            f"detection box {box} is more than {MAX_BOX_IMAGES:g}x the {w} x {h} image; {where}"
        )
    return query


def implausible_pose(
    T_cam_obj: np.ndarray, K: np.ndarray, detection: Detection, record: ObjectRecord
) -> str | None:
    """Why the pose T_cam_obj [4, 4] of the detected object cannot be right, or None.

    A pose must put the record's box centre in front of the camera, and not farther than
    MAX_DEPTH_FACTOR x f d / s, where d is the box diagonal (m), f = max(fx, fy) and s the
    detection box's longer side (px): farther, the whole box would look smaller than the
    detection shows. Occlusion and truncation only make the detection smaller, which raises
    the bound, so a right pose passes however little of the object is seen; the factor
    leaves room for a detection box larger than the object and for perspective.
    """
    box = record.box
    z = float(T_cam_obj[2, :3] @ box.center + T_cam_obj[2, 3])
    size_px = float(max(detection.box_xyxy[2:] - detection.box_xyxy[:2]))
    z_max = MAX_DEPTH_FACTOR * max(K[0, 0], K[1, 1]) * box.diagonal / size_px
    if not 0.0 < z <= z_max:
        return (
            f"implausible pose: box centre at depth {z:.3g} m, outside (0, {z_max:.3g}] m "
            f"for a {box.diagonal:.3g} m box seen {size_px:.3g} px wide"
        )
    return None


@contextmanager
def stopwatch(timings_ms: dict[str, float], key: str) -> Iterator[None]:
    """Adds the milliseconds spent in the `with` block to timings_ms[key]."""
    t = time.perf_counter()
    try:
        yield
    finally:
        timings_ms[key] = timings_ms.get(key, 0.0) + 1e3 * (time.perf_counter() - t)


def estimator_names() -> tuple[str, ...]:
    """Every estimator name: the built-ins, those `register_estimator` added (in this process
    or the one that spawned it) and those installed packages declare in the entry-point group
    `boxgrasp.estimators`. Each also exists with refinements (`REFINEMENTS`); besides these,
    "pkg.module:Class" and the `PREFIXES` ("ws://HOST:PORT") name estimators too."""
    return tuple(_registry())


def register_estimator(name: str, entry: str) -> None:
    """Make `make_estimator(name)` build the class at `entry` ("pkg.module:Class"), as
    Gymnasium's `register` does for envs. The class is imported when an estimator is made,
    in whichever process makes it; the registration reaches the processes this one spawns
    later (local `--workers`, a local Ray started after it) through the environment variable
    BOXGRASP_ESTIMATORS. On a Ray cluster give the "pkg.module:Class" string itself, or
    install the package with an entry point. InvalidInputError for a name that is taken by a
    built-in, ends in a refinement suffix or starts with a prefix, or an entry not of the form
    "pkg.module:Class"."""
    if not isinstance(name, str) or not name.strip() or name != name.strip():
        raise InvalidInputError(f"register_estimator needs a non-empty name, got {name!r}")
    if name in _BUILTINS:
        raise InvalidInputError(f"estimator {name!r} is built in; register under another name")
    if split_refinements(name)[1] or name.startswith(tuple(PREFIXES)) or "," in name:
        raise InvalidInputError(
            f"estimator name {name!r} must not contain ',' or end in a refinement suffix "
            f"({', '.join(REFINEMENTS)}) or start with a prefix ({', '.join(PREFIXES)})"
        )
    if not is_entry(entry):
        raise InvalidInputError(
            f"register_estimator({name!r}, ...) needs a {ENTRY_FORMAT!r} string, got {entry!r}"
        )
    _REGISTRY[name] = entry
    mine = {k: v for k, v in _REGISTRY.items() if k not in _BUILTINS}
    os.environ[REGISTRY_ENV] = json.dumps({**_inherited(), **mine}, sort_keys=True)


def register_prefix(prefix: str, entry: str) -> None:
    """Make every name that starts with `prefix` (e.g. "ws://", "bop:") an estimator: the class
    (or factory) at `entry` ("pkg.module:Class") is called with the whole name as its first
    argument and the estimator's settings as keywords. Put the line beside `PREFIXES` for a
    built-in scheme; this function is for a plug-in's."""
    if not isinstance(prefix, str) or not prefix or not is_entry(entry):
        raise InvalidInputError(
            f"register_prefix needs a prefix and a {ENTRY_FORMAT!r} entry, got {prefix!r}, "
            f"{entry!r}"
        )
    PREFIXES[prefix] = entry


def resolve_estimator(name: str) -> tuple[str, bool]:
    """Where the base estimator `name` (no refinement suffix) comes from: ("pkg.module:Class",
    takes_name), takes_name True for a prefix scheme, whose class gets the name as its first
    argument. Looked up in this order: the registry (built-ins, `register_estimator`, the
    entry points), the prefixes, then `name` itself as "pkg.module:Class".
    UnknownEstimatorError (listing the valid names) when none applies."""
    registry = _registry()
    if name in registry:
        return registry[name], False
    for prefix, entry in PREFIXES.items():
        if name.startswith(prefix):
            return entry, True
    if is_entry(name):
        return name, False
    raise UnknownEstimatorError(name, valid_names(), hint=_NAME_HINT)


def split_refinements(name: str) -> tuple[str, tuple[str, ...]]:
    """A name's base estimator and its refinement suffixes, innermost first:
    "boxdreamer+sift+rgbd" -> ("boxdreamer", ("+sift", "+rgbd"))."""
    suffixes: list[str] = []
    while True:
        suffix = next((s for s in REFINEMENTS if name.endswith(s) and len(name) > len(s)), None)
        if suffix is None:
            return name, tuple(reversed(suffixes))
        suffixes.append(suffix)
        name = name[: -len(suffix)]


def registration_features(names: Sequence[str]) -> tuple[str, ...]:
    """What registration must cache for the estimators `names`: each base estimator's own
    features, the matching features where any refines with guided SIFT ("+sift"), and the
    fused object model where any seeds the RGB-D search ("+rgbd"), each once."""
    out: list[str] = []
    for name in names:
        base, suffixes = split_refinements(name)
        needs = (
            base,
            "matching" if "+sift" in suffixes else "oracle",
            "rgbd" if "+rgbd" in suffixes else "oracle",
        )
        for need in needs:
            if need != "oracle" and need not in out:
                out.append(need)
    return tuple(out)


def valid_names() -> list[str]:
    """Every base name and each with one refinement suffix (what an error lists)."""
    names = _registry()
    return [*names, *(n + s for s in REFINEMENTS for n in names)]


def make_estimator(name: str, **kwargs: object) -> Estimator:
    """The estimator called `name`, built with `kwargs` (given to the base estimator).

    `name` is a registered name (`estimator_names`), "pkg.module:Class" (imported now: a
    subclass of Estimator), or a prefixed name (`PREFIXES`: "ws://HOST:PORT" is a served
    estimator). "NAME+sift" wraps NAME in the pose-guided SIFT matching
    `perception.estimators.guided.Guided`, "NAME+rgbd" in the seeded RGB-D search
    `perception.estimators.rgbd.Seeded`; they chain ("boxdreamer+sift+rgbd"). Unknown names
    raise UnknownEstimatorError listing the valid ones; a plug-in that cannot be imported, is
    no Estimator or whose constructor raises is a PluginError; settings it does not take,
    InvalidInputError."""
    if not isinstance(name, str):
        raise InvalidInputError(
            f"estimator name must be a str, got {type(name).__name__} {name!r}; valid: "
            f"{', '.join(sorted(valid_names()))}"
        )
    base, suffixes = split_refinements(name)
    if suffixes:
        wrapper = load_entry(REFINEMENTS[suffixes[-1]], Estimator, "refinement")
        return wrapper(make_estimator(name[: -len(suffixes[-1])], **kwargs))
    entry, takes_name = resolve_estimator(base)
    cls = load_entry(entry, Estimator, "estimator")
    estimator = build(cls, name, kwargs, "estimator", (name,) if takes_name else ())
    if not isinstance(estimator, Estimator):
        raise PluginError(f"estimator {name!r}: {entry} made a {type(estimator).__name__}")
    if type(estimator).name == Estimator.name and "name" not in vars(estimator):
        estimator.name = name  # a plug-in that names itself not: records and features use this
    return estimator


def _inherited() -> dict[str, str]:
    """The registrations of the process that spawned this one (BOXGRASP_ESTIMATORS)."""
    text = os.environ.get(REGISTRY_ENV, "")
    try:
        found = json.loads(text) if text else {}
    except ValueError:
        return {}
    if not isinstance(found, dict):
        return {}
    return {k: v for k, v in found.items() if isinstance(k, str) and is_entry(v)}


def _registry() -> dict[str, str]:
    """name -> "pkg.module:Class": entry points, then inherited registrations, then this
    process's (built-ins last: an installed package cannot shadow one)."""
    return {
        **entry_points(ENTRY_POINT_GROUP),
        **_inherited(),
        **{k: v for k, v in _REGISTRY.items() if k not in _BUILTINS},
        **_BUILTINS,
    }
