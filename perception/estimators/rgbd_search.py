"""The stages of `rgbd`'s hypothesis search, as functions, and their settings (`SearchConfig`).

`perception.estimators.rgbd.RGBDEstimator.search` runs them in this order (docs/rgbd.md tells
the algorithm): `hypotheses`, `coarse_stage`, `fine_candidates`, `fine_stage` (each pose's
cost: `pose_cost`), then `try_free_turns`, which picks the winner and its margin
(`choose_winner`) once the free turns (the turns the depth leaves free) have been tried.
Appearance enters through `judge_appearance`. Poses travel as (A [H, 3, 3], b [H, 3]):
T_obj_cam, x_obj = A x_cam + b (`perception.pose_search`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from geometry import check_int, check_number, rotation_angle_deg
from perception.estimators.appearance import (
    colour_agreement,
    keypoint_matches,
    keypoint_votes,
    visible_texture,
)
from perception.estimators.matching import MatchingEstimator
from perception.exceptions import InvalidInputError, RecordError
from perception.object_model import FEATURE_KEY, ObjectModel
from perception.observation import Observation, subsample
from perception.pose_search import (
    ModelIndex,
    ObservationRows,
    apply_poses,
    distinct_poses,
    free_space_share,
    gauss_newton_step,
    half_turns,
    nearest_points,
    stack_observations,
    turn_between,
    turned_poses,
)
from perception.record import ObjectRecord
from perception.rotations import rotation_to
from perception.types import Query

__all__ = [
    "SearchConfig",
    "Appearance",
    "FinePoses",
    "model_index",
    "hypotheses",
    "coarse_stage",
    "coarse_stage_many",
    "judge_appearance",
    "fine_candidates",
    "fine_stage",
    "fine_stage_many",
    "stage_points",
    "pose_cost",
    "choose_winner",
    "spins",
    "try_free_turns",
    "elsewhere",
    "MARGIN_LEADS",
]

APPEARANCE = ("keypoints", "colour", "none")


@dataclass(frozen=True)
class SearchConfig:
    """Settings of the hypothesis search (lengths in metres, angles in degrees). The defaults
    are the measured ones (docs/rgbd.md; the record of their choice: docs/experiments/rgbd.md).

    Attributes:
        subdivisions: Subdivisions of the icosphere of viewpoints (1: 42, 2: 162).
        inplane: In-plane angles about the optical axis per viewpoint (42 x 12 = 504
            rotation hypotheses).
        rounds: The coarse stage's successive halving: per round (hypotheses kept, observed
            points, Gauss-Newton steps) against the model's nearest-point grid. The first
            round's count is the rotation grid's size: it takes every hypothesis, the
            seeds' beside the grid's (nothing has been scored yet to choose by).
        keep: Fine poses: the distinct coarse survivors refined by the fine stage (besides
            the box half turns of the best two).
        min_separation_deg: The least rotation between two fine poses; also the least turn a
            tied fine pose must show for the free turns to be tried.
        fine_points: Observed points the fine stage's ICP uses.
        fine_iterations: ICP steps of the fine stage (the pairing distance shrinking from
            max(0.1 d, 4 voxels) to half a voxel).
        fine_exact_iterations: The last of those steps, paired through the KD-tree instead
            of the grid.
        trim: The share of the observed points whose mean distance to the model is the fit
            (the best-fitting ones).
        unexplained_voxels: In the fine stage, an observed point farther than this many
            voxels from the model, where the references saw empty space, is unexplained.
        unexplained_weight: The fine cost adds this many voxels x the unexplained share (the
            trim must not let a part of the target go unexplained: a mug's handle).
        free_space_tol_m: Camera-facing model surface more than this in front of the observed
            depth, on the detection mask, is in free space.
        free_space_weight_m: The cost adds this x the share of model samples in free space.
        free_space_push: Pull model surface out of free space during the steps (after the
            coarse stage's first round).
        silhouette_tol_m: As free_space_tol_m, off the detection mask (the model sticking out
            of the silhouette), and behind the support plane.
        model_samples: Camera-facing model points projected for the free-space test.
        tie_ratio: Fine poses costing within max(tie_ratio x best, best + tie_m) are tied:
            appearance may tell them apart.
        coarse_tie_ratio: The same among the coarse survivors, when choosing the fine poses.
        tie_m: The absolute part of the tie (metres of cost).
        free_turn_deg: The free turns: where a fine pose tied with the winner is turned from
            it by min_separation_deg to 90 degrees (a turn the depth leaves free: a mug with
            its handle hidden), the winner turned along that turn by each of these angles is
            refined, and joins the fine poses where appearance then prefers a new winner to
            the old by more than it must to overrule the depth. () turns them off.
        free_turn_rounds: Rounds of free turns at most, each from the new winner.
        mask_erosion_px: The query's mask is eroded by this before its depth is read.
        appearance: What tells tied poses apart: "colour" (chromaticity agreement with the
            reference crops), "keypoints" (SIFT matches gated by each pose) or "none".
        colour_margin: The least colour lead, times the target's visible texture, that
            overrules the depth.
        keypoint_px: A keypoint match counts for a pose that projects it within this many
            pixels.
        facing_cos: A pair whose model normal turns away from the camera (cosine under this)
            is dropped: the far side of a thin wall. None: no check.
        smooth_above_m: Depth noisier than this (a sensor's, not a render's) is averaged over
            5 x 5 neighbours on the target. None: never.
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
    free_turn_deg: tuple[float, ...] = (-20.0, -10.0, 10.0, 20.0)
    free_turn_rounds: int = 2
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
            "free_turn_rounds": (0, 10),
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
        if not isinstance(self.free_turn_deg, tuple):
            raise InvalidInputError(
                f"SearchConfig.free_turn_deg must be a tuple of angles, got {self.free_turn_deg!r}"
            )
        for angle in self.free_turn_deg:
            check_number(angle, "SearchConfig.free_turn_deg", -180, 180, error=InvalidInputError)
        if not self.rounds or any(len(r) != 3 or min(r) < 1 for r in self.rounds):
            raise InvalidInputError(
                f"SearchConfig.rounds must be (kept, points, steps) triples >= 1, got {self.rounds}"
            )


class Appearance(NamedTuple):
    """How the search judges appearance (`judge_appearance`).

    Attributes:
        score: Poses (A [H, 3, 3], b [H, 3]) -> how well each explains the query's
            appearance [H], higher is better.
        least: The least score difference that counts.
        evidence: How far a lead in score is evidence, in [0, 1] (the target's visible
            texture, for colour: on a plain surface a colour lead is shading).
    """

    score: Callable[[np.ndarray, np.ndarray], np.ndarray]
    least: float
    evidence: float


class FinePoses(NamedTuple):
    """The fine stage's poses [H] with their cost, fit (trimmed mean distance of the observed
    points to the model, metres) and free-space share (`pose_cost`)."""

    A: np.ndarray
    b: np.ndarray
    cost: np.ndarray
    fit: np.ndarray
    free: np.ndarray

    def joined(self, other: FinePoses) -> FinePoses:
        """These poses followed by `other`'s."""
        return FinePoses(*(np.concatenate(pair) for pair in zip(self, other, strict=True)))


def model_index(record: ObjectRecord, viewpoints: np.ndarray, n_samples: int) -> ModelIndex:
    """The record's object model indexed for the search: its KD-tree, `n_samples` model points
    spread evenly for the free-space test, and the centroid of the surface facing each of the
    `viewpoints` [V, 3] (unit vectors, object frame)."""
    arrays = record.features.get(FEATURE_KEY)
    if arrays is None:
        raise RecordError(
            f"record {record.name!r} has no object model; register it with "
            "features=(..., 'rgbd') (`boxgrasp register` caches it unless --box rgb)"
        )
    model = ObjectModel.from_arrays(arrays)
    pts, nrm = model.points.astype(np.float64), model.normals.astype(np.float64)
    sample = subsample(len(pts), n_samples)
    facing = nrm @ viewpoints.T > 0.3  # [N, V]
    counts = np.maximum(facing.sum(axis=0), 1)
    centroids = (facing.T.astype(np.float64) @ pts) / counts[:, None]
    return ModelIndex(
        record, model, cKDTree(pts), pts, nrm, sample, centroids,
        np.ascontiguousarray(pts.T), np.ascontiguousarray(nrm.T),
    )  # fmt: skip


def hypotheses(
    obs: Observation,
    index: ModelIndex,
    rotations: np.ndarray,
    viewpoint: np.ndarray,
    seeds: np.ndarray | None,
    grid: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """The hypotheses as (A [H, 3, 3], b [H, 3]). With `grid`, the rotation grid `rotations`
    [G, 3, 3] (R_cam_obj about the optical axis; `viewpoint` [G]: each one's icosphere
    viewpoint), turned onto the ray to the observed points, each with the translation that
    puts its facing surface's centroid on the observed points' centroid; seeds T_cam_obj
    [S, 4, 4] come with their own translation and with that one."""
    centre = obs.points.mean(axis=0)
    Rs, ts = [], []
    if grid:
        R = rotation_to(centre / np.linalg.norm(centre)) @ rotations  # R_cam_obj
        Rs.append(R)
        ts.append(centre - np.einsum("hij,hj->hi", R, index.facing_centroids[viewpoint]))
    if seeds is not None and len(seeds):
        S = np.asarray(seeds, dtype=np.float64).reshape(-1, 4, 4)
        R = S[:, :3, :3]
        # The seed's own direction to the camera picks its facing surface.
        toward = -np.einsum("hji,hj->hi", R, S[:, :3, 3])
        toward /= np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
        facing = index.normals @ toward.T > 0.3  # [N, S]
        c = (facing.T.astype(np.float64) @ index.points) / np.maximum(facing.sum(0), 1)[:, None]
        Rs += [R, R]
        ts += [S[:, :3, 3], centre - np.einsum("hij,hj->hi", R, c)]
    R, t = np.concatenate(Rs), np.concatenate(ts)
    A = R.transpose(0, 2, 1)
    return A, -np.einsum("hij,hj->hi", A, t)


def coarse_stage(
    obs: Observation, index: ModelIndex, A: np.ndarray, b: np.ndarray, config: SearchConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Successive halving: each round keeps its best hypotheses and refines them with more
    points (`config.rounds`). Returns the survivors and their costs."""
    cfg = config
    diag = index.record.box.diagonal
    cost = np.zeros(len(A))
    for round_index, (n_keep, n_points, steps) in enumerate(cfg.rounds):
        push = obs if cfg.free_space_push and round_index > 0 else None
        if round_index > 0 and len(A) > n_keep:  # the first round has no costs to cut by
            order = np.argsort(cost, kind="stable")[:n_keep]
            A, b = A[order], b[order]
        q = obs.points[subsample(len(obs.points), n_points)]
        thr = max(0.1 * diag, 4 * index.model.voxel_m)
        for _ in range(steps):
            A, b = gauss_newton_step(
                A, b, q, index, thr, grid=True, obs=push,
                free_space_tol=(cfg.free_space_tol_m, cfg.silhouette_tol_m),
                facing_cos=cfg.facing_cos,
            )  # fmt: skip
        cost, _, _ = pose_cost(obs, index, A, b, q, cfg, grid=True, unexplained=False)
    return A, b, cost


def stage_points(obs: Observation, config: SearchConfig) -> tuple[int, ...]:
    """How many observed points each coarse round and the fine stage use on `obs` (all
    where it has fewer): observations alike in these can be searched together
    (`coarse_stage_many`, `fine_stage_many`)."""
    n = len(obs.points)
    return tuple(min(n, m) for m in (*(r[1] for r in config.rounds), config.fine_points))


def _stacked_points(observations: list[Observation], n_points: int) -> np.ndarray:
    """Each observation's `subsample` of n_points observed points, stacked [P, M, 3] (the
    observations alike in `stage_points`)."""
    return np.stack([o.points[subsample(len(o.points), n_points)] for o in observations])


def coarse_stage_many(
    observations: list[Observation],
    index: ModelIndex,
    A: np.ndarray,
    b: np.ndarray,
    piece: np.ndarray,
    config: SearchConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`coarse_stage` of several observations of one frame at once (alike in `stage_points`):
    hypothesis h (A, b) [H] belongs to observations[piece[h]] ([H] int, each observation's
    rows together) and keeps it; each Gauss-Newton step is one set of array operations for
    all of them. Returns the survivors, their costs and their `piece`, each observation's
    the same as its own `coarse_stage`'s."""
    cfg = config
    diag = index.record.box.diagonal
    cost = np.zeros(len(A))
    for round_index, (n_keep, n_points, steps) in enumerate(cfg.rounds):
        keep = [
            rows[np.argsort(cost[rows], kind="stable")[:n_keep]]
            if round_index > 0 and len(rows) > n_keep  # the first round: every hypothesis
            else rows
            for rows in _rows_of(piece, len(observations))
        ]
        keep = np.concatenate(keep)
        A, b, piece = A[keep], b[keep], piece[keep]
        rows_obs = stack_observations(observations, piece)
        push = rows_obs if cfg.free_space_push and round_index > 0 else None
        q = _stacked_points(observations, n_points)[piece]
        thr = max(0.1 * diag, 4 * index.model.voxel_m)
        for _ in range(steps):
            A, b = gauss_newton_step(
                A, b, q, index, thr, grid=True, obs=push,
                free_space_tol=(cfg.free_space_tol_m, cfg.silhouette_tol_m),
                facing_cos=cfg.facing_cos,
            )  # fmt: skip
        cost, _, _ = pose_cost(rows_obs, index, A, b, q, cfg, grid=True, unexplained=False)
    return A, b, cost, piece


def _rows_of(piece: np.ndarray, count: int) -> list[np.ndarray]:
    """The rows [n] of each of `count` observations, in order, from `piece` [H]."""
    return [np.flatnonzero(piece == i) for i in range(count)]


def judge_appearance(
    query: Query,
    obs: Observation,
    index: ModelIndex,
    config: SearchConfig,
    matcher: MatchingEstimator,
) -> Appearance | None:
    """How the search judges the query's appearance; None for appearance "none".

    "colour": `colour_agreement`, whose lead is evidence as far as the visible target has
    texture (`visible_texture`): on a plain surface it measures shading, which the
    references' light does not share. "keypoints": SIFT matches of the query to the
    references (`matcher`'s features and ratio test, computed once per query) that each pose
    carries to within keypoint_px of their query keypoint: votes that survive lighting and
    shading, and that an object without texture simply does not cast."""
    cfg = config
    if cfg.appearance == "none":
        return None
    if cfg.appearance == "colour":
        tol = 2.0 * index.model.voxel_m
        return Appearance(
            lambda A, b: colour_agreement(obs, index.record, A, b, tol),
            cfg.colour_margin,
            visible_texture(query),
        )
    uv, xyz, K_crop = keypoint_matches(matcher, query, index.record)
    return Appearance(lambda A, b: keypoint_votes(uv, xyz, K_crop, A, b, cfg.keypoint_px), 3.0, 1.0)


def fine_candidates(
    record: ObjectRecord,
    A: np.ndarray,
    b: np.ndarray,
    cost: np.ndarray,
    appearance: Appearance | None,
    config: SearchConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The poses the fine stage refines: `keep` distinct coarse survivors, taken in turn from
    the geometric order and, among those geometrically tied with the best, from the
    appearance order (a pose that fits the depth as well as the best and looks right must not
    be crowded out by its mirror images); and the box half turns of the first two."""
    cfg = config
    by_cost = np.argsort(cost, kind="stable")
    limit = max(cfg.coarse_tie_ratio * cost[by_cost[0]], cost[by_cost[0]] + cfg.tie_m)
    tied = by_cost[cost[by_cost] <= limit][: 4 * cfg.keep]
    order = by_cost
    if len(tied) > 1 and appearance is not None:
        score = appearance.score(A[tied], b[tied])
        by_look = tied[np.argsort(-score, kind="stable")]
        order = np.concatenate([np.stack([tied, by_look], axis=1).ravel(), by_cost])
    A, b = distinct_poses(A, b, order, cfg.keep, cfg.min_separation_deg)
    At, bt = half_turns(A[:2], b[:2], record.box.center)
    return np.concatenate([A, At]), np.concatenate([b, bt])


def fine_stage(
    obs: Observation, index: ModelIndex, A: np.ndarray, b: np.ndarray, config: SearchConfig
) -> FinePoses:
    """Trimmed point-to-plane ICP of each pose (A, b) against the exact nearest points, the
    correspondence distance shrinking from max(0.1 d, 4 voxels) to half a voxel, and the
    refined poses' cost (`pose_cost`, the unexplained share included)."""
    q = obs.points[subsample(len(obs.points), config.fine_points)]
    return _fine_icp(obs, index, A, b, q, config)


def _fine_icp(
    obs: Observation | ObservationRows,
    index: ModelIndex,
    A: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    config: SearchConfig,
) -> FinePoses:
    """The fine stage's ICP of poses (A, b) on the observed points q (one observation's
    [N, 3], or one set per pose [H, N, 3] with `obs` its rows), and their cost."""
    cfg = config
    voxel = index.model.voxel_m
    hi = max(0.1 * index.record.box.diagonal, 4 * voxel)
    schedule = np.geomspace(hi, 0.5 * voxel, cfg.fine_iterations)
    for i, thr in enumerate(schedule):
        exact = i >= len(schedule) - cfg.fine_exact_iterations
        A, b = gauss_newton_step(
            A, b, q, index, thr, grid=not exact, obs=obs if cfg.free_space_push else None,
            free_space_tol=(cfg.free_space_tol_m, cfg.silhouette_tol_m),
            facing_cos=cfg.facing_cos,
        )  # fmt: skip
    cost, fit, free = pose_cost(obs, index, A, b, q, cfg, grid=False)
    return FinePoses(A, b, cost, fit, free)


def fine_stage_many(
    observations: list[Observation],
    index: ModelIndex,
    A: np.ndarray,
    b: np.ndarray,
    piece: np.ndarray,
    config: SearchConfig,
) -> FinePoses:
    """`fine_stage` of several observations of one frame at once, pose h (A, b) [H] on
    observations[piece[h]] (as `coarse_stage_many`); each pose's result is the same as its
    own observation's `fine_stage`'s."""
    q = _stacked_points(observations, config.fine_points)[piece]
    return _fine_icp(stack_observations(observations, piece), index, A, b, q, config)


def pose_cost(
    obs: Observation,
    index: ModelIndex,
    A: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    config: SearchConfig,
    *,
    grid: bool,
    unexplained: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cost, fit, free-space share) [H] of poses (A, b) for the observed points q [M, 3]:
    fit = the trimmed mean distance of q to the model surface (capped at d / 4), free = the
    share of camera-facing model samples that stand more than free_space_tol_m in front of
    the observed depth; cost = fit + free_space_weight_m x free (+ where `unexplained`,
    unexplained_weight voxels x the share of q farther than unexplained_voxels voxels from
    the model in space the references saw empty)."""
    cfg = config
    x = apply_poses(A, b, q)
    cap = 0.25 * index.record.box.diagonal
    _, _, dist = nearest_points(x, index, grid, bound=cap)
    dist = np.minimum(dist, cap)
    k = max(1, int(cfg.trim * dist.shape[1]))
    fit = np.partition(dist, k - 1, axis=1)[:, :k].mean(axis=1)
    free = free_space_share(obs, index, A, b, cfg.free_space_tol_m, cfg.silhouette_tol_m)
    cost = fit + cfg.free_space_weight_m * free
    if unexplained:
        # An observed point far from the model counts where the references saw empty space
        # (a handle turned where there is none), not where they saw nothing (an unseen face).
        voxel = index.model.voxel_m
        far = dist > cfg.unexplained_voxels * voxel
        share = (far & index.model.free_planes(x)).mean(axis=1)
        cost = cost + cfg.unexplained_weight * voxel * share
    return cost, fit, free


def try_free_turns(
    obs: Observation,
    index: ModelIndex,
    poses: FinePoses,
    appearance: Appearance | None,
    config: SearchConfig,
) -> tuple[FinePoses, int, float]:
    """The fine poses, the winner among them and its margin (`choose_winner`), once the free
    turns have been tried (the poses grown by those that joined).

    A mug seen with its handle hidden fits the depth alike at any turn about its axis over a
    range; the grid samples that turn some 30 degrees apart and ICP does not move along it,
    so the pose that looks right may be missing from the fine poses. A fine pose tied with
    the winner and turned from it by `min_separation_deg` to 90 degrees shows such a turn
    (`turn_between`): the winner turned about its axis by each of `free_turn_deg` is refined
    like the fine poses, and they join the fine poses where the winner among them all is one
    appearance prefers to the old winner by more than its least difference that counts
    (weighed by the visible texture, as when it overrules the depth): the turn is for
    appearance to judge, and a new winner by a hair is the best of more draws, not the turn
    found. Up to `free_turn_rounds` rounds, each from the new winner. Not for a record whose
    shape has an axis (`spins`: its turns are one pose) nor without appearance."""
    cfg = config
    best, margin = choose_winner(index, poses.A, poses.b, poses.cost, appearance, cfg)
    if appearance is None or not cfg.free_turn_deg or _index_spins(index):
        return poses, best, margin
    for _ in range(cfg.free_turn_rounds):
        A, b, cost = poses.A, poses.b, poses.cost
        limit = max(cfg.tie_ratio * cost[best], cost[best] + cfg.tie_m)
        R = A.transpose(0, 2, 1)
        angle = np.array([rotation_angle_deg(R[best], Ri) for Ri in R])
        turned = (cost <= limit) & (angle >= cfg.min_separation_deg) & (angle < 90.0)
        if not turned.any():
            break
        to = int(np.flatnonzero(turned)[np.argmin(angle[turned])])
        axis, pivot = turn_between(A[best], b[best], A[to], b[to], index.record.box.center)
        At, bt = turned_poses(A[[best]], b[[best]], pivot, np.array(cfg.free_turn_deg), axis[None])
        grown = poses.joined(fine_stage(obs, index, At, bt, cfg))
        winner, winner_margin = choose_winner(index, grown.A, grown.b, grown.cost, appearance, cfg)
        look = appearance.score(grown.A[[winner, best]], grown.b[[winner, best]])
        if winner == best or appearance.evidence * (look[0] - look[1]) <= appearance.least:
            break
        poses, best, margin = grown, winner, winner_margin
    return poses, best, margin


# An appearance lead of this many least differences that count makes a margin of 1.
MARGIN_LEADS = 5.0


def choose_winner(
    index: ModelIndex,
    A: np.ndarray,
    b: np.ndarray,
    cost: np.ndarray,
    appearance: Appearance | None,
    config: SearchConfig,
) -> tuple[int, float]:
    """The winner among poses (A, b) with their costs, and its margin in [0.5, 1] over the
    best rival: among poses geometrically tied with the cheapest, the one appearance prefers,
    where it prefers one by more than its least difference that counts, weighed by how far
    the visible target has texture to judge by (else the cheapest: on a plain surface the
    depth decides).

    A rival is a pose that puts the object somewhere else (`elsewhere`: not the same pose up
    to the object's symmetry); the margin is the larger of its relative cost gap and, where
    appearance judged the tie, the winner's appearance lead over the tied rivals (one full
    unit at `MARGIN_LEADS` x the least difference that counts). A pose with no rival that
    fits nearly as well, or that looks clearly better than its twins, gets a margin near 1;
    the wrong one of two twins that neither depth nor appearance tells apart, 0.5."""
    cfg = config
    best = int(np.argmin(cost))
    limit = max(cfg.tie_ratio * cost[best], cost[best] + cfg.tie_m)
    tied = np.flatnonzero(cost <= limit)
    score = None
    if len(tied) > 1 and appearance is not None:
        score = appearance.score(A[tied], b[tied])
        top = int(np.argmax(score))
        # A lead counts as far as the target shows texture to judge by.
        if appearance.evidence * (score[top] - score[list(tied).index(best)]) > appearance.least:
            best = int(tied[top])
    rivals = elsewhere(index, A, b, best)
    if not rivals.any():
        return best, 1.0
    rival = float(cost[rivals].min())
    margin = float(np.clip((rival - cost[best]) / max(rival, 1e-9), 0.0, 1.0))
    tied_rivals = rivals[tied]
    if score is not None and tied_rivals.any():
        lead = score[list(tied).index(best)] - score[tied_rivals].max()
        share = float(np.clip(lead / (MARGIN_LEADS * appearance.least), 0, 1))
        margin = max(margin, appearance.evidence * share)
    return best, 0.5 + 0.5 * margin


def spins(record: ObjectRecord) -> bool:
    """Whether the shape registration inferred has a continuous axis (a can, a bowl): its
    turns about it are one pose to the depth and to a grasp (`perception.symmetry.Symmetry`;
    the record's inference, never the asset's flag, which is only for scoring)."""
    return record.symmetry.axis(record.box) is not None


def _index_spins(index: ModelIndex) -> bool:
    """`spins` of the index's record, worked out once per index (it tests the record's
    symmetries, and the search asks for every query)."""
    if index.spins is None:
        index.spins = spins(index.record)
    return index.spins


def elsewhere(index: ModelIndex, A: np.ndarray, b: np.ndarray, best: int) -> np.ndarray:
    """[H] bool: the poses (A, b) that put the object somewhere else than pose `best` does,
    a mean distance of the model samples (ADD; ADD-S where the record's shape has an axis,
    `spins`) over a tenth of the box diagonal."""
    x = index.sample_points
    R = A.transpose(0, 2, 1)
    t = -(R @ b[:, :, None])[..., 0]
    p = apply_poses(R, t, x)  # camera frame [3, H, S]
    ref = p[:, best]  # [3, S]
    if _index_spins(index):
        tree = cKDTree(ref.T)
        flat = np.stack([p[0].ravel(), p[1].ravel(), p[2].ravel()], 1)
        dist = tree.query(flat, k=1)[0].reshape(p.shape[1:])
    else:
        d = p - ref[:, None, :]
        dist = np.sqrt((d * d).sum(axis=0))
    return dist.mean(axis=1) > 0.1 * index.record.box.diagonal
