"""The matching paradigm the paper compares with: SIFT on the reference views, lifted to 3D
with the reference depth and poses, matched to the query crop, PnP-RANSAC.

Reference keypoints are found in square crops of the reference views (the object's scale
normalised, as the query's is) inside the object mask; each is lifted to the object frame
with its depth and the registered pose. Query keypoints are matched to each reference view
separately (Lowe's ratio test within a view, so the same surface point seen in two views does
not fail the test, and a mutual nearest-neighbour check), all matches are pooled, and
PnP-RANSAC followed by Levenberg-Marquardt on the inliers gives the pose. Defaults were tuned
on training-seed objects (benchmarks/bench_matching.py --tune). `estimate(query, record)` as
every estimator (`perception.estimators.base`); RGB only: the query's depth is not used.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from geometry import invert, project
from perception.crop import crop_image, crop_intrinsics, square_crop
from perception.detection import mask_box
from perception.estimators.base import Estimator, check_query, implausible_pose, stopwatch
from perception.exceptions import InvalidInputError, PerceptionError, RecordError
from perception.pnp import PnPResult, solve_pnp_ransac
from perception.record import ObjectRecord
from perception.types import PoseEstimate, Query, ReferenceView

__all__ = ["MatchingConfig", "MatchingEstimator"]

_PNP_METHODS = {"ap3p": cv2.SOLVEPNP_AP3P, "epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP}


@dataclass(frozen=True)
class MatchingConfig:
    """Settings of the matching baseline. Pixels are crop pixels.

    crop_size: side of the square crops (query and references) SIFT runs on.
    n_features: SIFT keypoints kept per image (0: all); contrast_threshold: SIFT's.
    ratio: Lowe's ratio (best / second best within one reference view); mutual: keep only
    mutual nearest neighbours. reproj_px, ransac_iterations, min_inliers, pnp: PnP-RANSAC.
    mask_dilate_px: the query's keypoints are kept inside its detection mask grown by this
    (no mask: the whole crop). root_sift: compare descriptors in the Hellinger metric
    (RootSIFT, Arandjelovic and Zisserman 2012).

    Tuned on training seeds (benchmarks/bench_matching.py --tune): a low contrast threshold
    and no keypoint cap matter most (these textures have few strong corners). Also tried
    and dropped: SIFT on CIELAB channels besides grey (-6 points ADD-0.1d, 2x slower) and
    ASIFT-style simulated tilts of the references (-1 point in an early check, 2x slower).
    """

    crop_size: int = 256
    n_features: int = 0
    contrast_threshold: float = 0.005
    ratio: float = 0.8
    mutual: bool = True
    reproj_px: float = 4.0
    ransac_iterations: int = 2000
    min_inliers: int = 8
    pnp: str = "ap3p"
    mask_dilate_px: int = 4
    root_sift: bool = True

    def __post_init__(self) -> None:
        if self.pnp not in _PNP_METHODS:
            raise PerceptionError(f"pnp must be one of {tuple(_PNP_METHODS)}, got {self.pnp!r}")


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


class MatchingEstimator(Estimator):
    """SIFT + PnP-RANSAC against the record's cached reference features."""

    name = "matching"

    def __init__(self, config: MatchingConfig | None = None, **overrides: object) -> None:
        valid = [f.name for f in dataclasses.fields(MatchingConfig)]
        unknown = sorted(set(overrides) - set(valid))
        if unknown:
            raise InvalidInputError(
                f"unknown MatchingConfig setting(s) {unknown}; valid: {', '.join(valid)}"
            )
        if config is not None and not isinstance(config, MatchingConfig):
            raise InvalidInputError(f"config must be a MatchingConfig, got {type(config).__name__}")
        self.config = MatchingConfig(**{**asdict(config or MatchingConfig()), **overrides})
        self._sift = cv2.SIFT_create(
            nfeatures=self.config.n_features, contrastThreshold=self.config.contrast_threshold
        )

    def _detect(self, rgb: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints uv [M, 2] (pixels of rgb) and descriptors [M, 128] float32."""
        m = None if mask is None else mask.astype(np.uint8) * 255
        kps, desc = self._sift.detectAndCompute(_gray(rgb), m)
        if desc is None or len(kps) == 0:
            return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
        desc = desc.astype(np.float32)
        if self.config.root_sift:
            desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-7))
        return np.array([k.pt for k in kps], dtype=np.float64), desc

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """SIFT keypoints of each reference view with their object-frame points.

        Returns descriptors [M, 128] float32, xyz [M, 3] float32 (object frame, metres),
        view [M] int32, and the settings that made them (crop_size, n_features,
        contrast_threshold, root_sift), so that features made otherwise are not misused.
        """
        size = self.config.crop_size
        desc_all, xyz_all, view_all = [], [], []
        for i, v in enumerate(views):
            if not (v.depth[v.mask] > 0).any():
                raise PerceptionError(
                    "matching needs reference depth to lift keypoints to 3D; register with "
                    "box_source='depth' (or without the matching features)"
                )
            crop = square_crop(mask_box(v.mask), size)
            cmask = crop_image(v.mask, crop, cv2.INTER_NEAREST)
            uv_crop, desc = self._detect(crop_image(v.rgb, crop), cmask)
            uv = crop.to_image(uv_crop)
            # Depth from the nearest pixel, only well inside the mask (no edge mixing).
            inner = cv2.erode(v.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            ui = np.clip(np.rint(uv[:, 0]).astype(int), 0, v.mask.shape[1] - 1)
            vi = np.clip(np.rint(uv[:, 1]).astype(int), 0, v.mask.shape[0] - 1)
            z = v.depth[vi, ui].astype(np.float64)
            ok = inner[vi, ui] & (z > 0)
            K = v.K
            p_cam = np.stack(
                [(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z], 1
            )[ok]
            T_obj_cam = invert(v.T_cam_obj)
            xyz_all.append(p_cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3])
            desc_all.append(desc[ok])
            view_all.append(np.full(int(ok.sum()), i, np.int32))
        return {
            "descriptors": np.concatenate(desc_all).astype(np.float32),
            "xyz": np.concatenate(xyz_all).astype(np.float32),
            "view": np.concatenate(view_all),
            "settings": self._settings(),
        }

    def _settings(self) -> np.ndarray:
        c = self.config
        return np.array([c.crop_size, c.n_features, c.contrast_threshold, c.root_sift], float)

    def query_keypoints(self, query: Query) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """SIFT keypoints uv [M, 2] and descriptors [M, 128] of the query's square crop about
        the detection box (inside its mask grown by mask_dilate_px, if it has one), and the
        crop's intrinsics K_crop [3, 3] (uv are crop pixels)."""
        c = self.config
        detection = query.detection
        crop = square_crop(detection.box_xyxy, c.crop_size)
        image = crop_image(query.rgb, crop)
        cmask = None
        if detection.mask is not None:
            cmask = crop_image(detection.mask, crop, cv2.INTER_NEAREST)
            if c.mask_dilate_px > 0:
                k = 2 * c.mask_dilate_px + 1
                cmask = cv2.dilate(cmask.astype(np.uint8), np.ones((k, k), np.uint8))
        uv_q, desc_q = self._detect(image, cmask)
        return uv_q, desc_q, crop_intrinsics(query.K, crop)

    def reference_features(self, record: ObjectRecord) -> dict[str, np.ndarray]:
        """The record's cached reference features (`prepare`); raises RecordError when it has
        none or they are incomplete, PerceptionError when they were made with other
        settings."""
        feats = record.features.get(self.feature_key)
        again = "register it again with features=('matching',)"
        if feats is None:
            raise RecordError(f"record {record.name!r} has no matching features; {again}")
        missing = [k for k in ("descriptors", "xyz", "view", "settings") if k not in feats]
        if missing:
            raise RecordError(f"record {record.name!r} lacks matching features {missing}; {again}")
        desc, xyz, view = feats["descriptors"], feats["xyz"], feats["view"]
        m = len(desc)
        if (
            desc.shape != (m, 128)
            or xyz.shape != (m, 3)
            or view.shape != (m,)
            or not np.issubdtype(view.dtype, np.integer)
            or (m and not 0 <= view[0] <= view[-1] < record.n_views)
        ):
            raise RecordError(
                f"record {record.name!r} has damaged matching features: descriptors "
                f"{desc.shape}, xyz {xyz.shape}, view {view.shape} {view.dtype}, expected [M, "
                f"128], [M, 3], [M] ints in 0..{record.n_views - 1}; {again}"
            )
        expected, got = self._settings(), feats["settings"]
        if got.shape != expected.shape or not np.allclose(got, expected):
            raise PerceptionError(
                f"record {record.name!r} has matching features made with (crop_size, "
                f"n_features, contrast_threshold, root_sift) = {got.tolist()}, "
                f"this estimator uses {expected.tolist()}; register again with these settings"
            )
        return feats

    def match(self, q: np.ndarray, feats: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Indices (query [K], reference [K]) of the matches of query descriptors q [Q, 128]
        to the reference features that pass the ratio test within a view (and the mutual
        check)."""
        ref, views = feats["descriptors"], feats["view"]
        # Squared L2 distances, all query x all reference descriptors, in one product.
        d2 = (q * q).sum(1)[:, None] + (ref * ref).sum(1)[None] - 2.0 * q @ ref.T
        np.maximum(d2, 0.0, out=d2)
        qi_all, ri_all = [], []
        bounds = np.flatnonzero(np.diff(np.r_[-1, views, -2])).tolist()
        for s, e in zip(bounds[:-1], bounds[1:], strict=True):
            d = d2[:, s:e]
            if d.shape[1] < 2:
                continue
            two = np.argpartition(d, 1, axis=1)[:, :2]
            rows = np.arange(len(q))
            a, b = d[rows, two[:, 0]], d[rows, two[:, 1]]
            best = np.where(a <= b, two[:, 0], two[:, 1])
            ok = np.minimum(a, b) < (self.config.ratio**2) * np.maximum(a, b)
            if self.config.mutual:
                ok &= d.argmin(axis=0)[best] == rows
            qi_all.append(rows[ok])
            ri_all.append(best[ok] + s)
        if not qi_all:
            return np.zeros(0, int), np.zeros(0, int)
        return np.concatenate(qi_all), np.concatenate(ri_all)

    def solve(self, xyz: np.ndarray, uv: np.ndarray, K_crop: np.ndarray) -> PnPResult:
        """PnP-RANSAC with this config on matched reference points xyz [K, 3] (object frame)
        and query keypoints uv [K, 2] (crop pixels, intrinsics K_crop)."""
        c = self.config
        return solve_pnp_ransac(
            xyz, uv, K_crop, reproj_px=c.reproj_px, iterations=c.ransac_iterations,
            min_inliers=c.min_inliers, method=_PNP_METHODS[c.pnp],
        )  # fmt: skip

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """Pose from SIFT matches to the reference views (see the module docstring)."""
        timings: dict[str, float] = {}
        with stopwatch(timings, "total"):
            estimate = self._estimate(query, record, timings)
        return dataclasses.replace(estimate, timings_ms=timings)

    def _estimate(
        self, query: Query, record: ObjectRecord, timings: dict[str, float]
    ) -> PoseEstimate:
        c = self.config
        check_query(query, record)
        feats = self.reference_features(record)
        with stopwatch(timings, "features"):
            uv_q, desc_q, K_crop = self.query_keypoints(query)
        if len(uv_q) < c.min_inliers:
            return PoseEstimate.failed(f"{len(uv_q)} SIFT keypoints in the query")
        with stopwatch(timings, "match"):
            qi, ri = self.match(desc_q, feats)
        if len(qi) < c.min_inliers:
            return PoseEstimate.failed(f"{len(qi)} matches after the ratio test")
        with stopwatch(timings, "pnp"):
            res = self.solve(feats["xyz"][ri].astype(np.float64), uv_q[qi], K_crop)
        if not res.ok:
            return PoseEstimate.failed(f"PnP-RANSAC: {res.failure}")
        reason = implausible_pose(res.T_cam_obj, query.K, query.detection, record)
        if reason is not None:
            return PoseEstimate.failed(reason)
        confidence = min(1.0, len(res.inliers) / 50.0)
        corners = project(query.K, res.T_cam_obj, record.box.corners())
        return PoseEstimate(res.T_cam_obj, confidence, corners)
