"""Optional RGB refinement: SIFT matching guided by another estimator's pose ("NAME+sift").

`Guided(inner)` runs `inner` (typically `boxdreamer`, whose coarse poses are often close but
rarely within ADD-0.1d), then matches the query's SIFT keypoints to the registered reference
keypoints (the `matching` estimator's features: descriptors lifted to the object frame) only
where the pose says they should be: a reference keypoint is a candidate for a query keypoint
when, under the pose, it projects within a radius of it and was seen from the query's side
of the object. Lowe's ratio test and the mutual check run among the candidates, so a
repeated texture elsewhere on the object cannot win, and PnP-RANSAC on the accepted matches
gives the pose. Rounds with shrinking radii, each about the last round's pose, collect the
matches a wide gate loses among its many candidates; the last round's inliers decide.

The corners of a box do not tell its faces apart under a half turn about one of its axes,
and a corner network often returns such a turned pose; SIFT does tell them apart. So the
inner pose and its three half turns about the box's axes (through the box centre) are each
refined, and so is the pose of plain (unguided) matching where it finds one; the one with
most inliers wins, if it moved no further than a refinement should. With fewer than
`min_inliers` for all of them, or where the inner estimator failed, plain matching's own
pose is returned where it found one (it is more often right than a coarse pose that no
texture confirms), else the inner estimate unchanged: the refinement never turns an
estimate into a failure. Settings chosen on episodes that are not the model card's (seeds
31 and 32; see the card). Needs the record's `matching` features (register with
features=(..., "matching")). `estimate(query, record)` as every estimator
(`perception.estimators.base`); the whole query, depth included, goes to `inner`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from geometry import invert, make_T, project
from perception.estimators.base import (
    Estimator,
    Refinement,
    check_query,
    implausible_pose,
    stopwatch,
)
from perception.estimators.matching import _PNP_METHODS, MatchingEstimator
from perception.exceptions import InvalidInputError
from perception.metrics import rotation_error_deg
from perception.pnp import solve_pnp_ransac
from perception.record import ObjectRecord
from perception.types import PoseEstimate, Query, ReferenceView

__all__ = ["Guided", "guided_matches", "box_half_turns"]

_MIN_ROUND = 6  # matches (and PnP-RANSAC inliers) a round needs to go on to the next


def box_half_turns(box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """The identity and the half turns about the box's three axes through its centre, as
    object-frame transforms [4, 4, 4]: each maps the box's corners onto themselves."""
    c = 0.5 * (np.asarray(box_min, np.float64) + np.asarray(box_max, np.float64))
    out = []
    for flip in (np.ones(3), [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]):
        R = np.diag(flip)
        out.append(make_T(R, c - R @ c))
    return np.stack(out)


def guided_matches(
    uv_q: np.ndarray,
    d2: np.ndarray,
    xyz: np.ndarray,
    seen_from: np.ndarray,
    K: np.ndarray,
    T_cam_obj: np.ndarray,
    *,
    radius_px: float,
    ratio: float,
    max_angle_deg: float = 90.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Matches (query [N], reference [N] indices) accepted among the reference keypoints that
    the pose T_cam_obj projects (intrinsics K) within radius_px of each query keypoint.

    uv_q [Q, 2] query keypoints; d2 [Q, M] squared descriptor distances; xyz [M, 3]
    reference keypoints (object frame); seen_from [M, 3] unit direction from each keypoint
    towards the camera that saw it (object frame): a keypoint seen more than max_angle_deg
    away from the query camera's direction is on the far side and never a candidate. Among
    a query keypoint's candidates the best must pass Lowe's ratio against the second best
    (a single candidate passes) and be mutual (no other query keypoint prefers it)."""
    p = xyz @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    front = p[:, 2] > 1e-3
    uv = (p[:, :2] / np.where(front, p[:, 2], 1.0)[:, None]) * [K[0, 0], K[1, 1]] + K[:2, 2]
    eye = -T_cam_obj[:3, :3].T @ T_cam_obj[:3, 3]  # the query camera in the object frame
    to_eye = eye - xyz
    to_eye /= np.maximum(np.linalg.norm(to_eye, axis=1, keepdims=True), 1e-9)
    facing = (to_eye * seen_from).sum(1) > np.cos(np.radians(max_angle_deg))
    du, dv = uv_q[:, :1] - uv[None, :, 0], uv_q[:, 1:] - uv[None, :, 1]  # [Q, M] each
    near = du * du + dv * dv < radius_px**2
    gated = np.where(near & (front & facing)[None], d2, np.inf)
    if gated.shape[1] == 0:
        return np.zeros(0, int), np.zeros(0, int)
    rows = np.arange(len(uv_q))
    best = gated.argmin(axis=1)
    a = gated[rows, best]
    gated[rows, best] = np.inf
    b = gated.min(axis=1)
    gated[rows, best] = a
    ok = np.isfinite(a) & (~np.isfinite(b) | (a < ratio**2 * b))
    ok &= gated.argmin(axis=0)[best] == rows
    return rows[ok], best[ok]


class Guided(Refinement):
    """`inner` followed by pose-guided SIFT matching (see the module docstring).

    radii_px: the gate of each round (crop pixels of the matching crop, 256 by default),
    each round about the pose of the one before; ratio: Lowe's ratio among the candidates;
    min_inliers: PnP-RANSAC inliers of the last round needed to replace the inner pose;
    half_turns: also try the box's three half turns of the inner pose; unguided: also
    refine the matching estimator's own pose (from unguided matches), so that the texture
    can win where the inner pose is far off; max_change_deg, max_shift: how far (degrees,
    and multiples of the box diagonal) a refined pose may move from where it started (a
    pose that moves further matched a repeated texture elsewhere, and is dropped);
    max_angle_deg: see `guided_matches`; fallback: where no refined hypothesis has
    min_inliers, or the inner estimator failed, return plain matching's pose if it found one
    (as the matching estimator would), instead of the inner estimate."""

    def __init__(
        self,
        inner: Estimator,
        *,
        radii_px: tuple[float, ...] = (40.0, 16.0, 6.0),
        ratio: float = 0.9,
        min_inliers: int = 12,
        half_turns: bool = True,
        unguided: bool = True,
        max_angle_deg: float = 90.0,
        max_change_deg: float = 30.0,
        max_shift: float = 0.5,
        fallback: bool = True,
    ) -> None:
        if not (radii_px and min(radii_px) > 0 and 0 < ratio <= 1 and min_inliers >= _MIN_ROUND):
            raise InvalidInputError(
                f"radii_px must be one or more radii > 0, ratio in (0, 1], min_inliers >= "
                f"{_MIN_ROUND}; got {radii_px}, {ratio}, {min_inliers}"
            )
        self.inner = inner
        self.name = f"{inner.name}+sift"
        self.matcher = MatchingEstimator()
        self.radii_px = tuple(float(r) for r in radii_px)
        self.ratio, self.min_inliers = float(ratio), int(min_inliers)
        self.half_turns, self.max_angle_deg = bool(half_turns), float(max_angle_deg)
        self.unguided, self.fallback = bool(unguided), bool(fallback)
        # plain matching itself as the inner estimator: its failure is plain matching's
        self._inner_is_plain = (
            isinstance(inner, MatchingEstimator) and inner.config == self.matcher.config
        )
        self.max_change_deg, self.max_shift = float(max_change_deg), float(max_shift)

    @property
    def feature_key(self) -> str:
        """The matching estimator's features, shared with it."""
        return self.matcher.feature_key

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """The matching features (SIFT keypoints lifted to the object frame), the same the
        matching estimator caches; the inner estimator's features are cached under its own
        key."""
        return self.matcher.prepare(views, record)

    def _near(self, start: np.ndarray, T: np.ndarray, diagonal: float) -> bool:
        """Whether T is within max_change_deg and max_shift (x the box diagonal) of start."""
        turn = rotation_error_deg(start[:3, :3], T[:3, :3])
        shift = np.linalg.norm(start[:3, 3] - T[:3, 3])
        return bool(turn <= self.max_change_deg and shift <= self.max_shift * diagonal)

    @staticmethod
    def _seen_from(feats: dict[str, np.ndarray], record: ObjectRecord) -> np.ndarray:
        """Unit directions [M, 3] from each reference keypoint to the camera that saw it."""
        eyes = np.stack([invert(T)[:3, 3] for T in record.T_cam_obj])  # cameras, object frame
        d = eyes[feats["view"]] - feats["xyz"].astype(np.float64)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The inner estimate, refined by SIFT matches gated by it (and its half turns)."""
        check_query(query, record)
        estimate = self.inner.estimate(query, record)
        timings = dict(estimate.timings_ms)
        if not estimate.ok:
            if not self.fallback or self._inner_is_plain:
                return estimate
            with stopwatch(timings, "sift"):
                plain = self.matcher.estimate(query, record)
            timings["total"] = timings.get("total", 0.0) + timings["sift"]
            return dataclasses.replace(plain if plain.ok else estimate, timings_ms=timings)
        with stopwatch(timings, "sift"):
            best = self._refine(query, record, estimate.T_cam_obj)
        timings["total"] = timings.get("total", 0.0) + timings["sift"]
        K = query.K
        if best is None or implausible_pose(best[0], K, query.detection, record) is not None:
            return dataclasses.replace(estimate, timings_ms=timings)
        T, n_inliers = best
        corners = project(K, T, record.box.corners())
        return PoseEstimate(T, min(1.0, n_inliers / 50.0), corners, timings)

    def _refine(
        self, query: Query, record: ObjectRecord, T0: np.ndarray
    ) -> tuple[np.ndarray, int] | None:
        """(pose, inliers) of the best refined hypothesis; where none has enough, plain
        matching's (with `fallback`), or None."""
        feats = self.matcher.reference_features(record)
        seen_from = self._seen_from(feats, record)  # O(M): cheaper to derive than to cache
        uv_q, desc_q, K_crop = self.matcher.query_keypoints(query)
        c = self.matcher.config
        if len(uv_q) < min(self.min_inliers, c.min_inliers):
            return None
        xyz = feats["xyz"].astype(np.float64)
        plain: tuple[np.ndarray, int] | None = None  # the matching estimator's own answer
        if self.unguided or self.fallback:
            qi, ri = self.matcher.match(desc_q, feats)
            if len(qi) >= c.min_inliers:
                res = self.matcher.solve(xyz[ri], uv_q[qi], K_crop)
                if res.ok:
                    plain = (res.T_cam_obj, len(res.inliers))
        fallback = plain if self.fallback else None
        if len(uv_q) < self.min_inliers:
            return fallback
        ref = feats["descriptors"]
        d2 = (desc_q * desc_q).sum(1)[:, None] + (ref * ref).sum(1)[None] - 2.0 * desc_q @ ref.T
        np.maximum(d2, 0.0, out=d2)
        turns = box_half_turns(record.box.min, record.box.max)
        hypotheses = [T0 @ S for S in (turns if self.half_turns else turns[:1])]
        if self.unguided and plain is not None:  # refined like the others
            hypotheses.append(plain[0])
        best: tuple[np.ndarray, int] | None = None
        for start in hypotheses:
            T = start
            for radius in self.radii_px:
                qi, ri = guided_matches(
                    uv_q, d2, xyz, seen_from, K_crop, T, radius_px=radius, ratio=self.ratio,
                    max_angle_deg=self.max_angle_deg,
                )  # fmt: skip
                res = None
                if len(qi) < _MIN_ROUND:
                    break
                res = solve_pnp_ransac(
                    xyz[ri], uv_q[qi], K_crop, reproj_px=self.matcher.config.reproj_px,
                    iterations=2000, min_inliers=_MIN_ROUND,
                    method=_PNP_METHODS[self.matcher.config.pnp],
                )  # fmt: skip
                if not res.ok:
                    break
                T = res.T_cam_obj
            if res is None or not res.ok or len(res.inliers) < self.min_inliers:
                continue
            if not self._near(start, T, record.box.diagonal):
                continue  # a refinement, not a jump: repeated textures match elsewhere too
            if best is None or len(res.inliers) > best[1]:
                best = (T, len(res.inliers))
        return best if best is not None else fallback
