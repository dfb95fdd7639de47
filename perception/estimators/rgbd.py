"""`rgbd`: a model-free RGB-D pose estimator by global hypothesis search.

After FoundationPose (Wen et al., CVPR 2024) in its model-free setting, with its networks
replaced by geometry: the object model is fused from the registered reference depth
(`perception.object_model`), and the pose in the query is found by

1. hypotheses: an icosphere of viewpoints x in-plane angles (504 rotations by default), each
   rotation about the ray through the observed points, with the translation that puts the
   model surface facing the camera onto the observed points' centroid;
2. a coarse stage vectorised over all hypotheses: point-to-plane Gauss-Newton steps (Chen and
   Medioni 1992) against the model's nearest-point grid, with successive halving (the worse
   half of the hypotheses dropped between rounds, the survivors given more points);
3. scoring by how well a pose explains the observation: the trimmed mean distance of the
   observed points to the model surface; in the fine stage, plus the share of them it leaves
   unexplained, farther than three voxels from the model where the references saw empty space
   (the trim must not hide a mug's handle; a face no reference saw is no evidence either way;
   the coarse stage's poses are too rough to judge by it); plus a
   free-space penalty for model surface that would stand in front of what the camera saw
   (behind it is allowed: clutter hides it), which is also a silhouette check, since model
   surface outside the mask lies in front of background, or behind the support plane
   (`pose_search.support_plane`: the plane most of the depth around the target lies on, the
   table, behind which is solid, not hidden, space);
4. a fine stage: the best few hypotheses, at least `min_separation_deg` apart, refined by
   trimmed point-to-plane ICP against a KD-tree, coarse to fine, and scored again;
5. a tie-break among geometrically equivalent poses (a box's half turns, a can's spin) by
   appearance: each candidate pose carries the observed points into the reference views,
   where the points a reference sees (its depth agrees) take that reference's colour, and the
   candidate whose reference chromaticities correlate best with the observed ones wins, where
   its lead, weighed by how much texture the target shows, is enough (shading is no
   evidence: it changes with how each face meets the light). Where the depth leaves a turn
   free (a fine pose tied with the winner is turned from it by less than 90 degrees: a mug
   with its handle hidden), the winner's neighbours along that turn are refined and judged
   too, since the grid samples the turn only some 30 degrees apart.

The observed points are the query's depth on the eroded detection mask; depth as noisy as a
real sensor's (its noise estimated from the query, `pose_search.depth_noise_m`, over
`smooth_above_m`) is first averaged over 5 x 5 neighbours on the target, which a render's
exact depth never is.

Every Gauss-Newton step drops the pairs whose model normal turns away from the camera: an
observed point lies on surface that faces the camera, so its partner cannot be the far side
of a thin wall (a mug's or a bowl's), which otherwise pulls the pose off by a wall's width.

Confidence: how well the winner fits (its surface distance against the model voxel and its
free-space share), times its margin over its best rival, a pose that puts the object
elsewhere (not the same up to its symmetry): the rival's relative cost gap, or where the two
fit the depth alike, the winner's appearance lead, counted as far as the visible target has
texture to judge by (`visible_texture`). A box's half turn that neither depth nor colour
tells apart scores half of a pose without rivals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from geometry import check_int, check_number, project, rotation_angle_deg
from perception.estimators.appearance import (
    KEYPOINT_PREFIX,
    colour_agreement,
    keypoint_matches,
    keypoint_votes,
    visible_texture,
)
from perception.estimators.base import (
    Estimator,
    Refinement,
    check_query,
    implausible_pose,
    stopwatch,
)
from perception.estimators.matching import MatchingEstimator
from perception.exceptions import InvalidInputError, RecordError
from perception.object_model import FEATURE_KEY, ObjectModel, fuse_object_model
from perception.pose_search import (
    Observation,
    Prepared,
    apply_poses,
    distinct_poses,
    free_space_share,
    gauss_newton_step,
    half_turns,
    nearest_points,
    observe,
    screw_axis,
    subsample,
    to_T_cam_obj,
    turns,
)
from perception.record import ObjectRecord
from perception.rotations import icosphere, rotation_grid, rotation_to
from perception.types import PoseEstimate, Query, ReferenceView

__all__ = ["RGBDEstimator", "Seeded", "SearchConfig", "rotation_grid", "icosphere"]


APPEARANCE = ("keypoints", "colour", "none")
# A tracked pose with a lower confidence is a lost track (a fit of about 3 voxels, or a fit
# of 1 voxel with a third of the model in free space).
TRACK_MIN_CONFIDENCE = 0.5


@dataclass(frozen=True)
class SearchConfig:
    """Settings of the hypothesis search (lengths in metres, angles in degrees).

    Hypotheses: `subdivisions` of the icosphere of viewpoints (1: 42, 2: 162) x `inplane`
    angles about the optical axis.
    Coarse: `rounds` of (hypotheses kept, observed points, Gauss-Newton steps), successive
    halving against the model's nearest-point grid; `free_space_push` pulls model surface out
    of free space in the steps after the first round.
    Fine: `keep` poses at least `min_separation_deg` apart (and the box half turns of the
    best two), `fine_iterations` ICP steps on `fine_points` observed points, the last
    `fine_exact_iterations` against the KD-tree.
    Cost: the mean distance of the best-fitting `trim` share of the observed points to the
    model, plus `free_space_weight_m` x the share of `model_samples` camera-facing model
    points standing in front of the observed depth by more than `free_space_tol_m` on the
    detection mask, or `silhouette_tol_m` off it; in the fine stage, plus
    `unexplained_weight` voxels x the share of observed points farther than
    `unexplained_voxels` voxels from the model in space the references saw empty
    (`ObjectModel.free_planes`: the trim must not let a part of the target go unexplained,
    a mug's handle).
    Pairs: a pair of an observed point and a model point whose normal turns away from the
    camera (cosine under `facing_cos`; None: no check) is dropped (the far side of a thin
    wall).
    Polish: where a fine pose tied with the winner is turned from it by `min_separation_deg`
    to 90 degrees (a turn the depth leaves free), the winner turned along that turn by each of
    `polish_deg` is refined, and joins the fine poses where appearance then prefers a new
    winner to the old by more than it must to overrule the depth; up to `polish_rounds`
    rounds.
    Ties: poses whose cost is within max(`tie_ratio` x best, best + `tie_m`) (coarse
    survivors: `coarse_tie_ratio`) are told apart by `appearance`: "colour" (agreement with the
    reference crops; its lead over the geometric best's, times the target's visible texture,
    must exceed `colour_margin` to overrule it),
    "keypoints" (SIFT matches gated by each pose, `keypoint_px`) or "none".
    The query's mask is eroded by `mask_erosion_px` before its depth is read, and depth
    noisier than `smooth_above_m` (a sensor's, not a render's; None: never) is averaged over
    5 x 5 neighbours on the target.
    """

    subdivisions: int = 1
    inplane: int = 12
    rounds: tuple[tuple[int, int, int], ...] = ((504, 64, 3), (96, 256, 4))
    keep: int = 12
    min_separation_deg: float = 10.0
    fine_points: int = 500
    fine_iterations: int = 10
    fine_exact_iterations: int = 2
    trim: float = 0.8
    unexplained_voxels: float = 3.0
    unexplained_weight: float = 5.0
    free_space_tol_m: float = 0.01
    free_space_weight_m: float = 0.05
    free_space_push: bool = True
    silhouette_tol_m: float = 0.003
    model_samples: int = 200
    tie_ratio: float = 1.25
    coarse_tie_ratio: float = 1.5
    tie_m: float = 0.0005
    polish_deg: tuple[float, ...] = (-20.0, -10.0, 10.0, 20.0)
    polish_rounds: int = 2
    mask_erosion_px: int = 1
    appearance: str = "colour"
    colour_margin: float = 0.05
    keypoint_px: float = 6.0
    facing_cos: float | None = -0.2
    smooth_above_m: float | None = 0.001

    def __post_init__(self) -> None:
        ints = {
            "subdivisions": (0, 3),
            "inplane": (1, 72),
            "keep": (1, 64),
            "fine_points": (10, 100_000),
            "fine_iterations": (0, 100),
            "fine_exact_iterations": (0, 100),
            "model_samples": (10, 10_000),
            "mask_erosion_px": (0, 10),
            "polish_rounds": (0, 10),
        }
        for key, (lo, hi) in ints.items():
            check_int(getattr(self, key), f"SearchConfig.{key}", lo, hi, error=InvalidInputError)
        for key in (
            "colour_margin",
            "min_separation_deg",
            "free_space_tol_m",
            "silhouette_tol_m",
            "free_space_weight_m",
            "tie_m",
            "unexplained_voxels",
            "unexplained_weight",
        ):
            check_number(getattr(self, key), f"SearchConfig.{key}", 0, error=InvalidInputError)
        if self.smooth_above_m is not None:
            check_number(
                self.smooth_above_m, "SearchConfig.smooth_above_m", 0, error=InvalidInputError
            )
        check_number(self.trim, "SearchConfig.trim", 0.1, 1.0, error=InvalidInputError)
        for key in ("tie_ratio", "coarse_tie_ratio"):
            check_number(getattr(self, key), f"SearchConfig.{key}", 1.0, error=InvalidInputError)
        if self.facing_cos is not None:
            check_number(self.facing_cos, "SearchConfig.facing_cos", -1, 1, error=InvalidInputError)
        if self.appearance not in APPEARANCE:
            raise InvalidInputError(
                f"SearchConfig.appearance must be one of {APPEARANCE}, got {self.appearance!r}"
            )
        if not isinstance(self.polish_deg, tuple):
            raise InvalidInputError(
                f"SearchConfig.polish_deg must be a tuple of angles, got {self.polish_deg!r}"
            )
        for angle in self.polish_deg:
            check_number(angle, "SearchConfig.polish_deg", -180, 180, error=InvalidInputError)
        if not self.rounds or any(len(r) != 3 or min(r) < 1 for r in self.rounds):
            raise InvalidInputError(
                f"SearchConfig.rounds must be (kept, points, steps) triples >= 1, got {self.rounds}"
            )


# ---------------------------------------------------------------------------------------------
# The search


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
        self._prepared: Prepared | None = None
        self._matcher = MatchingEstimator()

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """The fused object model (`perception.object_model`), cached under "rgbd", with the
        references' SIFT features (prefixed "kp_") where appearance is "keypoints"."""
        arrays = fuse_object_model(views, record.box).to_arrays()
        if self.config.appearance == "keypoints":
            feats = self._matcher.prepare(views, record)
            arrays.update({KEYPOINT_PREFIX + k: v for k, v in feats.items()})
        return arrays

    def _state(self, record: ObjectRecord) -> Prepared:
        if self._prepared is not None and self._prepared.record is record:
            return self._prepared
        arrays = record.features.get(FEATURE_KEY)
        if arrays is None:
            raise RecordError(
                f"record {record.name!r} has no object model; register it with "
                "features=(..., 'rgbd') (`boxgrasp register` caches it unless --box rgb)"
            )
        model = ObjectModel.from_arrays(arrays)
        pts, nrm = model.points.astype(np.float64), model.normals.astype(np.float64)
        sample = subsample(len(pts), self.config.model_samples)
        facing = nrm @ self._views.T > 0.3  # [N, V]
        counts = np.maximum(facing.sum(axis=0), 1)
        centroids = (facing.T.astype(np.float64) @ pts) / counts[:, None]
        self._prepared = Prepared(
            record, model, cKDTree(pts), pts, nrm, sample, centroids,
            np.ascontiguousarray(pts.T), np.ascontiguousarray(nrm.T),
        )  # fmt: skip
        return self._prepared

    # -- the steps ---------------------------------------------------------------------------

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
    ) -> PoseEstimate:
        """The search from the rotation grid (unless grid=False) and from `seeds`: poses
        T_cam_obj [S, 4, 4] (e.g. another estimator's), each entered with its own
        translation and with the facing-surface one. `timings` (stage -> ms) are added to."""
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
            with stopwatch(timings, "prepare"):
                state = self._state(record)
                cfg = self.config
                obs = observe(query, record, cfg.mask_erosion_px, cfg.smooth_above_m)
            if isinstance(obs, str):
                return _failed(obs, timings, t_before)
            with stopwatch(timings, "hypotheses"):
                A, b = self._hypotheses(obs, state, seeds, grid)
            with stopwatch(timings, "coarse"):
                A, b, cost = self._coarse(obs, state, A, b)
            with stopwatch(timings, "fine"):
                appearance = self._appearance(query, obs, state)
                A, b = self._select(record, A, b, cost, appearance)
                A, b, cost, fit, free = self._fine(obs, state, A, b)
            with stopwatch(timings, "scoring"):
                poses, best, margin = self._decide(obs, state, (A, b, cost, fit, free), appearance)
                A, b, cost, fit, free = poses
        timings["total"] += t_before
        return self._result(
            query, record, state, A[best], b[best], fit[best], free[best], margin, timings
        )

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
            state = self._state(record)
            obs = observe(query, record, self.config.mask_erosion_px, self.config.smooth_above_m)
            if isinstance(obs, str):
                return PoseEstimate.failed(obs, {"total": 0.0})
            A = T_prev[:3, :3].T[None]
            b = (-T_prev[:3, :3].T @ T_prev[:3, 3])[None]
            A, b, _, fit, free = self._fine(obs, state, A, b)
        timings["total"] = timings["track"]
        tracked = self._result(query, record, state, A[0], b[0], fit[0], free[0], 1.0, timings)
        if tracked.ok and tracked.confidence >= min_confidence:
            return tracked
        return self.search(query, record, T_prev[None], timings=timings)

    def _result(
        self,
        query: Query,
        record: ObjectRecord,
        state: Prepared,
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
        fit_q = float(np.exp(-float(fit) / (2.0 * state.model.voxel_m)))
        confidence = fit_q * (1.0 - float(free)) * margin
        corners = project(query.K, T, record.box.corners())
        return PoseEstimate(T, float(np.clip(confidence, 0.0, 1.0)), corners, timings)

    def _hypotheses(
        self, obs: Observation, state: Prepared, seeds: np.ndarray | None, grid: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """T_obj_cam of the hypotheses as (A [H, 3, 3], b [H, 3]): x_obj = A x_cam + b. Grid
        rotations get the translation that puts their facing surface's centroid on the
        observed points' centroid; seeds come with theirs and with that one."""
        centre = obs.points.mean(axis=0)
        Rs, ts = [], []
        if grid:
            R = rotation_to(centre / np.linalg.norm(centre)) @ self._rotations  # R_cam_obj
            Rs.append(R)
            ts.append(centre - np.einsum("hij,hj->hi", R, state.facing_centroids[self._viewpoint]))
        if seeds is not None and len(seeds):
            S = np.asarray(seeds, dtype=np.float64).reshape(-1, 4, 4)
            R = S[:, :3, :3]
            # The seed's own direction to the camera picks its facing surface.
            toward = -np.einsum("hji,hj->hi", R, S[:, :3, 3])
            toward /= np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
            facing = state.normals @ toward.T > 0.3  # [N, S]
            c = (facing.T.astype(np.float64) @ state.points) / np.maximum(facing.sum(0), 1)[:, None]
            Rs += [R, R]
            ts += [S[:, :3, 3], centre - np.einsum("hij,hj->hi", R, c)]
        R, t = np.concatenate(Rs), np.concatenate(ts)
        A = R.transpose(0, 2, 1)
        return A, -np.einsum("hij,hj->hi", A, t)

    def _coarse(
        self, obs: Observation, state: Prepared, A: np.ndarray, b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Successive halving: each round keeps its best hypotheses and refines them with
        more points. Returns the survivors and their costs."""
        cfg = self.config
        diag = state.record.box.diagonal
        cost = np.zeros(len(A))
        for round_index, (n_keep, n_points, steps) in enumerate(cfg.rounds):
            push = obs if cfg.free_space_push and round_index > 0 else None
            if len(A) > n_keep:
                order = np.argsort(cost, kind="stable")[:n_keep]
                A, b = A[order], b[order]
            q = obs.points[subsample(len(obs.points), n_points)]
            thr = max(0.1 * diag, 4 * state.model.voxel_m)
            for _ in range(steps):
                A, b = gauss_newton_step(
                    A,
                    b,
                    q,
                    state,
                    thr,
                    grid=True,
                    obs=push,
                    free_space_tol=(cfg.free_space_tol_m, cfg.silhouette_tol_m),
                    facing_cos=cfg.facing_cos,
                )
            cost, _, _ = self._cost(obs, state, A, b, q, grid=True, unexplained=False)
        return A, b, cost

    def _appearance(self, query: Query, obs: Observation, state: Prepared):  # noqa: ANN202
        """A scorer of how well poses (A, b) [H] explain the query's appearance ([H], higher
        is better), the least score difference that counts, and how far a lead in it is
        evidence (in [0, 1]); None for appearance "none".

        "keypoints": SIFT matches of the query to the references (the `matching` estimator's
        features and ratio test, computed once per query) that each pose carries to within
        keypoint_px of their query keypoint: votes that survive lighting and shading, and that
        an object without texture simply does not cast. "colour": `colour_agreement`, whose
        lead is evidence as far as the visible target has texture (`visible_texture`): on a
        plain surface it measures shading, which the references' light does not share."""
        cfg = self.config
        if cfg.appearance == "none":
            return None
        if cfg.appearance == "colour":
            tol = 2.0 * state.model.voxel_m
            return (
                lambda A, b: colour_agreement(obs, state.record, A, b, tol),
                cfg.colour_margin,
                visible_texture(query),
            )
        uv, xyz, K_crop = keypoint_matches(self._matcher, query, state.record)
        return (lambda A, b: keypoint_votes(uv, xyz, K_crop, A, b, cfg.keypoint_px)), 3.0, 1.0

    def _select(
        self,
        record: ObjectRecord,
        A: np.ndarray,
        b: np.ndarray,
        cost: np.ndarray,
        appearance,  # noqa: ANN001
    ) -> tuple[np.ndarray, np.ndarray]:
        """The poses the fine stage refines: `keep` distinct coarse survivors, taken in turn
        from the geometric order and, among those geometrically tied with the best, from the
        appearance order (a pose that fits the depth as well as the best and looks right must
        not be crowded out by its mirror images); and the box half turns of the first two."""
        cfg = self.config
        by_cost = np.argsort(cost, kind="stable")
        limit = max(cfg.coarse_tie_ratio * cost[by_cost[0]], cost[by_cost[0]] + cfg.tie_m)
        tied = by_cost[cost[by_cost] <= limit][: 4 * cfg.keep]
        order = by_cost
        if len(tied) > 1 and appearance is not None:
            score = appearance[0](A[tied], b[tied])
            by_look = tied[np.argsort(-score, kind="stable")]
            order = np.concatenate([np.stack([tied, by_look], axis=1).ravel(), by_cost])
        A, b = distinct_poses(A, b, order, cfg.keep, cfg.min_separation_deg)
        At, bt = half_turns(A[:2], b[:2], record.box.center)
        return np.concatenate([A, At]), np.concatenate([b, bt])

    def _fine(
        self, obs: Observation, state: Prepared, A: np.ndarray, b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Trimmed point-to-plane ICP of each kept pose against the exact nearest points,
        the correspondence distance shrinking from max(0.1 d, 4 voxels) to half a voxel."""
        cfg = self.config
        q = obs.points[subsample(len(obs.points), cfg.fine_points)]
        voxel = state.model.voxel_m
        hi = max(0.1 * state.record.box.diagonal, 4 * voxel)
        schedule = np.geomspace(hi, 0.5 * voxel, cfg.fine_iterations)
        for i, thr in enumerate(schedule):
            exact = i >= len(schedule) - cfg.fine_exact_iterations
            A, b = gauss_newton_step(
                A, b, q, state, thr, grid=not exact, obs=obs if cfg.free_space_push else None,
                free_space_tol=(cfg.free_space_tol_m, cfg.silhouette_tol_m),
                facing_cos=cfg.facing_cos,
            )  # fmt: skip
        cost, fit, free = self._cost(obs, state, A, b, q, grid=False)
        return A, b, cost, fit, free

    def _decide(
        self,
        obs: Observation,
        state: Prepared,
        poses: tuple[np.ndarray, ...],
        appearance,  # noqa: ANN001
    ) -> tuple[tuple[np.ndarray, ...], int, float]:
        """The fine poses (A, b, cost, fit, free), the winner among them and its margin
        (`_choose`), once the turns the depth leaves free have been tried.

        A mug seen with its handle hidden fits the depth alike at any turn about its axis
        over a range; the grid samples that turn some 30 degrees apart and ICP does not move
        along it, so the pose that looks right may be missing from the fine poses. A fine pose
        tied with the winner and turned from it by `min_separation_deg` to 90 degrees shows
        such a turn: the winner turned about its axis by each of `polish_deg` is refined like
        the fine poses, and they join the fine poses where the winner among them all is one
        appearance prefers to the old winner by more than its least difference that counts
        (weighed by the visible texture, as when it overrules the depth): the turn is for
        appearance to judge, and a new winner by a hair is the best of more draws, not the
        turn found. Up to `polish_rounds` rounds, each from the new winner. Not for a
        record whose shape has an axis (`_spins`: its turns are one pose) nor without
        appearance."""
        cfg = self.config
        best, margin = self._choose(state, *poses[:3], appearance)
        if appearance is None or not cfg.polish_deg or _spins(state.record):
            return poses, best, margin
        scorer, least, evidence = appearance
        for _ in range(cfg.polish_rounds):
            A, b, cost = poses[:3]
            limit = max(cfg.tie_ratio * cost[best], cost[best] + cfg.tie_m)
            R = A.transpose(0, 2, 1)
            angle = np.array([rotation_angle_deg(R[best], Ri) for Ri in R])
            turned = (cost <= limit) & (angle >= cfg.min_separation_deg) & (angle < 90.0)
            if not turned.any():
                break
            to = int(np.flatnonzero(turned)[np.argmin(angle[turned])])
            axis, pivot = screw_axis(A[best], b[best], A[to], b[to], state.record.box.center)
            At, bt = turns(A[[best]], b[[best]], pivot, np.array(cfg.polish_deg), axis[None])
            new = self._fine(obs, state, At, bt)
            grown = tuple(np.concatenate(pair) for pair in zip(poses, new, strict=True))
            winner, winner_margin = self._choose(state, *grown[:3], appearance)
            look = scorer(grown[0][[winner, best]], grown[1][[winner, best]])
            if winner == best or evidence * (look[0] - look[1]) <= least:
                break
            poses, best, margin = grown, winner, winner_margin
        return poses, best, margin

    def _cost(
        self,
        obs: Observation,
        state: Prepared,
        A: np.ndarray,
        b: np.ndarray,
        q: np.ndarray,
        *,
        grid: bool,
        unexplained: bool = True,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(cost, fit, free-space share) [H] of poses (A, b) for the observed points q [M, 3]:
        fit = the trimmed mean distance of q to the model surface (capped at d / 4), free =
        the share of camera-facing model samples that stand more than free_space_tol_m in
        front of the observed depth; cost = fit + free_space_weight_m x free (+ where
        `unexplained`, unexplained_weight voxels x the share of q farther than
        unexplained_voxels voxels from the model in space the references saw empty)."""
        cfg = self.config
        x = apply_poses(A, b, q)
        cap = 0.25 * state.record.box.diagonal
        _, _, dist = nearest_points(x, state, grid, bound=cap)
        dist = np.minimum(dist, cap)
        k = max(1, int(cfg.trim * dist.shape[1]))
        fit = np.partition(dist, k - 1, axis=1)[:, :k].mean(axis=1)
        free = free_space_share(obs, state, A, b, cfg.free_space_tol_m, cfg.silhouette_tol_m)
        cost = fit + cfg.free_space_weight_m * free
        if unexplained:
            # An observed point far from the model counts where the references saw empty space
            # (a handle turned where there is none), not where they saw nothing (an unseen face).
            voxel = state.model.voxel_m
            far = dist > cfg.unexplained_voxels * voxel
            share = (far & state.model.free_planes(x)).mean(axis=1)
            cost = cost + cfg.unexplained_weight * voxel * share
        return cost, fit, free

    def _choose(
        self,
        state: Prepared,
        A: np.ndarray,
        b: np.ndarray,
        cost: np.ndarray,
        appearance,  # noqa: ANN001
    ) -> tuple[int, float]:
        """The winner among the fine poses, and its margin in [0.5, 1] over the best rival:
        among poses geometrically tied with the cheapest, the one appearance prefers, where it
        prefers one by more than its least difference that counts, weighed by how far the
        visible target has texture to judge by (else the cheapest: on a plain surface the
        depth decides).

        A rival is a pose that puts the object somewhere else (`_elsewhere`: not the same pose
        up to the object's symmetry); the margin is the larger of its relative cost gap and,
        where appearance judged the tie, the winner's appearance lead over the tied rivals (one
        full unit at `MARGIN_LEADS` x the least difference that counts). A pose with no rival
        that fits nearly as well, or that looks clearly better than its twins, gets a margin
        near 1; the wrong one of two twins that neither depth nor appearance tells apart, 0.5.
        """
        cfg = self.config
        best = int(np.argmin(cost))
        limit = max(cfg.tie_ratio * cost[best], cost[best] + cfg.tie_m)
        tied = np.flatnonzero(cost <= limit)
        score = None
        if len(tied) > 1 and appearance is not None:
            scorer, least, evidence = appearance
            score = scorer(A[tied], b[tied])
            top = int(np.argmax(score))
            # A lead counts as far as the target shows texture to judge by.
            if evidence * (score[top] - score[list(tied).index(best)]) > least:
                best = int(tied[top])
        rivals = _elsewhere(state, A, b, best)
        if not rivals.any():
            return best, 1.0
        rival = float(cost[rivals].min())
        margin = float(np.clip((rival - cost[best]) / max(rival, 1e-9), 0.0, 1.0))
        tied_rivals = rivals[tied]
        if score is not None and tied_rivals.any():
            lead = score[list(tied).index(best)] - score[tied_rivals].max()
            margin = max(margin, evidence * float(np.clip(lead / (MARGIN_LEADS * least), 0, 1)))
        return best, 0.5 + 0.5 * margin


# An appearance lead of this many least differences that count makes a margin of 1.
MARGIN_LEADS = 5.0


def _elsewhere(state: Prepared, A: np.ndarray, b: np.ndarray, best: int) -> np.ndarray:
    """[H] bool: the poses (A, b) that put the object somewhere else than pose `best` does,
    a mean distance of the model samples (ADD; ADD-S where the record's shape has an axis,
    `_spins`) over a tenth of the box diagonal."""
    x = state.points[state.sample]
    R = A.transpose(0, 2, 1)
    t = -(R @ b[:, :, None])[..., 0]
    p = apply_poses(R, t, x)  # camera frame [3, H, S]
    ref = p[:, best]  # [3, S]
    if _spins(state.record):
        tree = cKDTree(ref.T)
        flat = np.stack([p[0].ravel(), p[1].ravel(), p[2].ravel()], 1)
        dist = tree.query(flat, k=1)[0].reshape(p.shape[1:])
    else:
        d = p - ref[:, None, :]
        dist = np.sqrt((d * d).sum(axis=0))
    return dist.mean(axis=1) > 0.1 * state.record.box.diagonal


def _spins(record: ObjectRecord) -> bool:
    """Whether the shape registration inferred has a continuous axis (a can, a bowl): its
    turns about it are one pose to the depth and to a grasp (`perception.symmetry.Symmetry`;
    the record's inference, never the asset's flag)."""
    return record.symmetry.axis(record.box) is not None


def _failed(reason: str, timings: dict[str, float], t_before: float) -> PoseEstimate:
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
        A, b = T[:3, :3].T[None], (-T[:3, :3].T @ T[:3, 3])[None]
        At, bt = half_turns(A, b, record.box.center)
        seeds = np.stack(
            [
                to_T_cam_obj(a, c)
                for a, c in zip(np.concatenate([A, At]), np.concatenate([b, bt]), strict=True)
            ]
        )
        return self.search.search(query, record, seeds, grid=self.grid, timings=timings)
