"""`rgbd`: a model-free RGB-D pose estimator by global hypothesis search.

After FoundationPose (Wen et al., CVPR 2024) in its model-free setting, with its networks
replaced by geometry: registration fuses the reference depth into an object model
(`perception.object_model`); a query's pose is searched over 504 rotation hypotheses, refined
by batched point-to-plane Gauss-Newton steps, scored by how well each explains the observed
depth, free space and colour, and the winner's confidence is its fit times its margin over a
rival that puts the object elsewhere. docs/rgbd.md tells the algorithm; its stages are the
functions of `perception.estimators.rgbd_search` (their settings: `SearchConfig`), built
from `perception.observation` and `perception.pose_search`.

- `RGBDEstimator`: the search from the rotation grid (`estimate`), from seeds (`search`; of
  several pieces of one frame at once, `search_many`), or from a previous pose (`track`);
- `Seeded` ("NAME+rgbd"): NAME's pose and its box half turns seed the search.
"""

from __future__ import annotations

import numpy as np

from geometry import project
from perception.estimators.appearance import KEYPOINT_PREFIX
from perception.estimators.base import (
    Estimator,
    Refinement,
    check_query,
    implausible_pose,
    stopwatch,
)
from perception.estimators.matching import MatchingEstimator
from perception.estimators.rgbd_search import (
    FinePoses,
    SearchConfig,
    coarse_stage,
    coarse_stage_many,
    fine_candidates,
    fine_stage,
    fine_stage_many,
    hypotheses,
    judge_appearance,
    model_index,
    stage_points,
    try_free_turns,
)
from perception.exceptions import InvalidInputError
from perception.object_model import FEATURE_KEY, fuse_object_model
from perception.observation import Observation, observe
from perception.pose_search import ModelIndex, from_T_cam_obj, half_turns, to_T_cam_obj
from perception.record import ObjectRecord
from perception.rotations import icosphere, rotation_grid
from perception.types import PoseEstimate, Query, ReferenceView

__all__ = ["RGBDEstimator", "Seeded", "SearchConfig", "rotation_grid", "icosphere"]


# A tracked pose with a lower confidence is a lost track (a fit of about 3 voxels, or a fit
# of 1 voxel with a third of the model in free space).
TRACK_MIN_CONFIDENCE = 0.5


class RGBDEstimator(Estimator):
    """Model-free RGB-D pose by hypothesis search (see the module docstring). Needs the
    query's depth and detection mask, and the record's object model (registration with
    features=("rgbd",) fuses it)."""

    name = "rgbd"
    feature_key = FEATURE_KEY

    def __init__(self, config: SearchConfig | None = None) -> None:
        self.config = config or SearchConfig()
        if not isinstance(self.config, SearchConfig):
            raise InvalidInputError(f"config must be a SearchConfig, got {type(config).__name__}")
        self._rotations, self._viewpoint = rotation_grid(
            self.config.subdivisions, self.config.inplane
        )
        self._views = icosphere(self.config.subdivisions)
        self._index: ModelIndex | None = None
        self._matcher = MatchingEstimator()

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """The fused object model (`perception.object_model`), cached under "rgbd", with the
        references' SIFT features (prefixed "kp_") where appearance is "keypoints"."""
        arrays = fuse_object_model(views, record.box).to_arrays()
        if self.config.appearance == "keypoints":
            feats = self._matcher.prepare(views, record)
            arrays.update({KEYPOINT_PREFIX + k: v for k, v in feats.items()})
        return arrays

    def model_index(self, record: ObjectRecord) -> ModelIndex:
        """The record's object model indexed for the search (`rgbd_search.model_index`),
        kept for the last record asked about."""
        if self._index is not None and self._index.record is record:
            return self._index
        self._index = model_index(record, self._views, self.config.model_samples)
        return self._index

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The pose of the query's target (see the module docstring)."""
        return self.search(query, record)

    def search(
        self,
        query: Query,
        record: ObjectRecord,
        seeds: np.ndarray | None = None,
        *,
        grid: bool = True,
        timings: dict[str, float] | None = None,
        observation: Observation | None = None,
    ) -> PoseEstimate:
        """The search from the rotation grid (unless grid=False) and from `seeds`: poses
        T_cam_obj [S, 4, 4] (e.g. another estimator's), each entered with its own
        translation and with the facing-surface one. `timings` (stage -> ms) are added to.
        `observation`: the query's `observe(query, record, mask_erosion_px,
        smooth_above_m)` where the caller has it already (a detector that reads the same
        observation again), else it is made here."""
        check_query(query, record)
        timings = dict(timings or {})
        t_before = timings.get("total", 0.0)
        timings["total"] = 0.0
        with stopwatch(timings, "total"):
            if query.depth is None:
                return _failed(
                    "rgbd needs depth: the query has none (RGB-only camera)", timings, t_before
                )
            if query.detection.mask is None:
                return _failed("rgbd needs a detection mask to select the depth", timings, t_before)
            cfg = self.config
            with stopwatch(timings, "prepare"):
                index = self.model_index(record)
                obs = observation
                if obs is None:
                    obs = observe(query, record, cfg.mask_erosion_px, cfg.smooth_above_m)
            if isinstance(obs, str):
                return _failed(obs, timings, t_before)
            with stopwatch(timings, "hypotheses"):
                A, b = hypotheses(obs, index, self._rotations, self._viewpoint, seeds, grid)
            with stopwatch(timings, "coarse"):
                A, b, cost = coarse_stage(obs, index, A, b, cfg)
            with stopwatch(timings, "fine"):
                appearance = judge_appearance(query, obs, index, cfg, self._matcher)
                A, b = fine_candidates(record, A, b, cost, appearance, cfg)
                poses = fine_stage(obs, index, A, b, cfg)
            with stopwatch(timings, "scoring"):
                poses, best, margin = try_free_turns(obs, index, poses, appearance, cfg)
        timings["total"] += t_before
        return self._result(
            query, record, index, poses.A[best], poses.b[best], poses.fit[best],
            poses.free[best], margin, timings,
        )  # fmt: skip

    def search_many(
        self,
        queries: list[Query],
        record: ObjectRecord,
        seeds: np.ndarray | None = None,
        *,
        grid: bool = True,
        observations: list[Observation | str | None] | None = None,
    ) -> list[PoseEstimate]:
        """`search` of each query (pieces of one frame: one K, e.g. a detector's candidates),
        each estimate the same as its own `search`'s, with the searches of the queries whose
        observations are alike (`stage_points`) run together: their hypotheses in one array,
        each keeping its query's observation, so that each Gauss-Newton step is one set of
        array operations for all of them (a step is bound by the count of those, not by the
        arithmetic). `seeds` [S, 4, 4] seed every query; `observations`: each query's
        `observe` where the caller has it (None: made here). The estimates' timings are the
        whole call's (their stages shared), "total" included."""
        obs_in = observations if observations is not None else [None] * len(queries)
        if len(obs_in) != len(queries):
            raise InvalidInputError(
                f"observations must be one per query: {len(obs_in)} for {len(queries)} queries"
            )
        out: list[PoseEstimate | None] = [None] * len(queries)
        groups: dict[tuple[int, ...], list[int]] = {}
        found: list[Observation | None] = [None] * len(queries)
        timings: dict[str, float] = {"total": 0.0}
        cfg = self.config
        with stopwatch(timings, "total"):
            with stopwatch(timings, "prepare"):
                index = self.model_index(record)
                for i, (query, obs) in enumerate(zip(queries, obs_in, strict=True)):
                    check_query(query, record)
                    if query.depth is None or query.detection.mask is None:
                        out[i] = self.search(query, record, seeds, grid=grid)  # its failure
                        continue
                    if obs is None:
                        obs = observe(query, record, cfg.mask_erosion_px, cfg.smooth_above_m)
                    if isinstance(obs, str):
                        out[i] = PoseEstimate.failed(obs, {"total": 0.0})
                        continue
                    found[i] = obs
                    groups.setdefault(stage_points(obs, cfg), []).append(i)
            picked: dict[int, tuple] = {}
            for members in groups.values():
                picked.update(
                    self._search_group(queries, found, members, index, seeds, grid, timings)
                )
        for i, chosen in picked.items():
            out[i] = self._result(queries[i], record, index, *chosen, dict(timings))
        return out  # type: ignore[return-value]

    def _search_group(
        self,
        queries: list[Query],
        found: list[Observation | None],
        members: list[int],
        index: ModelIndex,
        seeds: np.ndarray | None,
        grid: bool,
        timings: dict[str, float],
    ) -> dict[int, tuple]:
        """`search_many`'s stages for the queries `members` (observations alike): query i ->
        its winner's (A, b, fit, free, margin)."""
        cfg = self.config
        obs = [found[i] for i in members]
        with stopwatch(timings, "hypotheses"):
            made = [
                hypotheses(o, index, self._rotations, self._viewpoint, seeds, grid) for o in obs
            ]
            A = np.concatenate([m[0] for m in made])
            b = np.concatenate([m[1] for m in made])
            piece = np.repeat(np.arange(len(obs)), [len(m[0]) for m in made])
        with stopwatch(timings, "coarse"):
            A, b, cost, piece = coarse_stage_many(obs, index, A, b, piece, cfg)
        with stopwatch(timings, "fine"):
            looks, fine_A, fine_b = [], [], []
            for k, i in enumerate(members):
                rows = np.flatnonzero(piece == k)
                looks.append(judge_appearance(queries[i], obs[k], index, cfg, self._matcher))
                Ak, bk = fine_candidates(index.record, A[rows], b[rows], cost[rows], looks[-1], cfg)
                fine_A.append(Ak)
                fine_b.append(bk)
            piece = np.repeat(np.arange(len(obs)), [len(x) for x in fine_A])
            poses = fine_stage_many(
                obs, index, np.concatenate(fine_A), np.concatenate(fine_b), piece, cfg
            )
        chosen = {}
        with stopwatch(timings, "scoring"):
            for k, i in enumerate(members):
                rows = np.flatnonzero(piece == k)
                own = FinePoses(*(x[rows] for x in poses))
                own, best, margin = try_free_turns(obs[k], index, own, looks[k], cfg)
                chosen[i] = (own.A[best], own.b[best], own.fit[best], own.free[best], margin)
        return chosen

    def track(
        self,
        query: Query,
        record: ObjectRecord,
        T_prev: np.ndarray,
        *,
        min_confidence: float = TRACK_MIN_CONFIDENCE,
    ) -> PoseEstimate:
        """The pose of the query's target refined from its previous pose T_prev [4, 4]: the
        fine stage alone, seeded by T_prev (for a target that moved a few centimetres or
        degrees since). Where that fit is poor (confidence under min_confidence: the target
        moved too far, or T_prev was wrong), the track is lost and the global search answers,
        seeded by T_prev too; its stages are then in timings_ms beside "track"."""
        check_query(query, record)
        T_prev = np.asarray(T_prev, dtype=np.float64)
        if T_prev.shape != (4, 4) or not np.isfinite(T_prev).all():
            raise InvalidInputError(f"T_prev must be a finite [4, 4] pose, got {T_prev.shape}")
        timings: dict[str, float] = {}
        with stopwatch(timings, "track"):
            if query.depth is None or query.detection.mask is None:
                what = "depth" if query.depth is None else "a detection mask"
                return PoseEstimate.failed(f"rgbd tracking needs {what}", {"total": 0.0})
            index = self.model_index(record)
            obs = observe(query, record, self.config.mask_erosion_px, self.config.smooth_above_m)
            if isinstance(obs, str):
                return PoseEstimate.failed(obs, {"total": 0.0})
            A = T_prev[:3, :3].T[None]
            b = (-T_prev[:3, :3].T @ T_prev[:3, 3])[None]
            fine = fine_stage(obs, index, A, b, self.config)
        timings["total"] = timings["track"]
        tracked = self._result(
            query, record, index, fine.A[0], fine.b[0], fine.fit[0], fine.free[0], 1.0, timings
        )
        if tracked.ok and tracked.confidence >= min_confidence:
            return tracked
        return self.search(query, record, T_prev[None], timings=timings)

    def _result(
        self,
        query: Query,
        record: ObjectRecord,
        index: ModelIndex,
        A: np.ndarray,
        b: np.ndarray,
        fit: float,
        free: float,
        margin: float,
        timings: dict[str, float],
    ) -> PoseEstimate:
        """The estimate of the chosen pose (A, b): failed where it is implausible; its
        confidence is exp(-fit / 2 voxels) x (1 - free-space share) x margin."""
        T = to_T_cam_obj(A, b)
        why = implausible_pose(T, query.K, query.detection, record)
        if why is not None:
            return PoseEstimate.failed(why, timings)
        fit_q = float(np.exp(-float(fit) / (2.0 * index.model.voxel_m)))
        confidence = fit_q * (1.0 - float(free)) * margin
        corners = project(query.K, T, record.box.corners())
        return PoseEstimate(T, float(np.clip(confidence, 0.0, 1.0)), corners, timings)


def _failed(reason: str, timings: dict[str, float], t_before: float) -> PoseEstimate:
    """A failed estimate, its timings added to those of a stage run before (`t_before`)."""
    timings["total"] = timings.get("total", 0.0) + t_before
    return PoseEstimate.failed(reason, timings)


class Seeded(Refinement):
    """ "NAME+rgbd": NAME's pose and its box half turns (which 8 corners cannot tell apart)
    seed the `rgbd` search beside its rotation grid (grid=False: the seeds alone, a faster
    search that stands or falls with NAME). Where NAME fails, the grid alone answers."""

    feature_key = FEATURE_KEY

    def __init__(
        self, inner: Estimator, *, grid: bool = True, config: SearchConfig | None = None
    ) -> None:
        self.inner = inner
        self.name = f"{inner.name}+rgbd"
        self.grid = grid
        self.search = RGBDEstimator(config)

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """The fused object model, as `rgbd` caches it (the inner estimator's features are
        cached under its own key)."""
        return self.search.prepare(views, record)

    def track(self, query: Query, record: ObjectRecord, T_prev: np.ndarray) -> PoseEstimate:
        """`RGBDEstimator.track`: the previous pose seeds the fine stage (the inner estimator
        is not run)."""
        return self.search.track(query, record, T_prev)

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The search seeded by the inner estimate (see the class docstring)."""
        check_query(query, record)
        first = self.inner.estimate(query, record)
        timings = {f"{self.inner.name}/{k}": v for k, v in first.timings_ms.items() if k != "total"}
        timings["total"] = first.timings_ms.get("total", 0.0)
        if not first.ok:
            return self.search.search(query, record, timings=timings)
        T = np.asarray(first.T_cam_obj, dtype=np.float64)
        A, b = (x[None] for x in from_T_cam_obj(T))
        At, bt = half_turns(A, b, record.box.center)
        seeds = np.stack(
            [
                to_T_cam_obj(a, c)
                for a, c in zip(np.concatenate([A, At]), np.concatenate([b, bt]), strict=True)
            ]
        )
        return self.search.search(query, record, seeds, grid=self.grid, timings=timings)
