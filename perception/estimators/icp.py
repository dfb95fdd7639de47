"""Optional depth refinement: ICP of the query's masked depth against the registered
reference points, after any RGB estimator.

`Refined(inner)` runs `inner`, back-projects the query depth inside the detection mask, and
aligns those points to the object's reference point cloud (fused from the reference depth
at registration) with trimmed point-to-plane ICP (Chen and Medioni 1992). If ICP has too
few correspondences or ends worse than it started, the inner estimate is returned unchanged.

`estimate(query, record)` as every estimator (`perception.estimators.base`). It needs depth:
a query whose `depth` is None, or holds no valid reading (> 0) inside the detection mask,
gives a failed estimate saying so (before the inner estimator runs), not an exception; a
query without a detection mask raises InvalidInputError.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from scipy.spatial import cKDTree

from perception.estimators.base import (
    Estimator,
    Refinement,
    check_query,
    implausible_pose,
    stopwatch,
)
from perception.exceptions import InvalidInputError, PerceptionError, RecordError
from perception.geometry import invert, project
from perception.record import ObjectRecord
from perception.registration import ReferenceView, backproject
from perception.types import PoseEstimate, Query

__all__ = ["Refined", "icp_point_to_plane", "reference_cloud", "FEATURE_KEY"]

FEATURE_KEY = "icp"


def _voxel_downsample(xyz: np.ndarray, voxel: float) -> np.ndarray:
    keys = np.floor(xyz / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]  # 1-D: fast unique
    _, idx = np.unique(flat, return_index=True)
    return xyz[np.sort(idx)]


def _normals(xyz: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals [N, 3] by PCA of the k nearest neighbours (sign arbitrary)."""
    _, nn = cKDTree(xyz).query(xyz, k=min(k, len(xyz)))
    nb = xyz[nn] - xyz[nn].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


def reference_cloud(views: list[ReferenceView], voxel_m: float) -> dict[str, np.ndarray]:
    """The reference point cloud (object frame): points [N, 3] and normals [N, 3] float32,
    from each view's depth inside its (eroded) mask, voxel-downsampled to `voxel_m`."""
    pts = []
    kernel = np.ones((3, 3), np.uint8)
    for v in views:
        inner = cv2.erode(v.mask.astype(np.uint8), kernel).astype(bool)
        p_cam = backproject(v.depth, v.K, inner)
        T = invert(v.T_cam_obj)
        pts.append(np.einsum("ij,nj->ni", T[:3, :3], p_cam) + T[:3, 3])  # no BLAS threads
    xyz = np.concatenate(pts)
    if len(xyz) < 10:
        raise PerceptionError(
            "ICP refinement needs reference depth; register with box_source='depth'"
        )
    xyz = _voxel_downsample(xyz, voxel_m)
    return {"points": xyz.astype(np.float32), "normals": _normals(xyz).astype(np.float32)}


def icp_point_to_plane(
    src_cam: np.ndarray,
    dst_obj: np.ndarray,
    dst_normals: np.ndarray,
    T_cam_obj: np.ndarray,
    *,
    iterations: int = 30,
    max_dist_m: float = 0.02,
    min_dist_m: float = 0.002,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, float, int]:
    """Refine T_cam_obj [4, 4] so that camera-frame points src_cam [M, 3] lie on the object
    surface dst_obj [N, 3] (with normals [N, 3]). Pairs farther than a threshold that shrinks
    from max_dist_m towards min_dist_m (3 x the median distance) are ignored. Returns
    (T_cam_obj, RMS point-to-plane distance in metres of the final pairs, number of pairs)."""
    tree = cKDTree(dst_obj) if tree is None else tree
    T_obj_cam = invert(T_cam_obj)
    thr, rms, n_pairs = max_dist_m, np.inf, 0
    for _ in range(iterations):
        p = src_cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
        d, j = tree.query(p, k=1, distance_upper_bound=thr)
        ok = np.isfinite(d)
        n_pairs = int(ok.sum())
        if n_pairs < 6:
            return invert(T_obj_cam), np.inf, n_pairs
        p, q, n = p[ok], dst_obj[j[ok]], dst_normals[j[ok]]
        r = ((p - q) * n).sum(axis=1)
        rms = float(np.sqrt(np.mean(r**2)))
        A = np.concatenate([np.cross(p, n), n], axis=1)  # d r / d (omega, t)
        x = np.linalg.lstsq(A, -r, rcond=None)[0]
        dT = np.eye(4)
        dT[:3, :3] = cv2.Rodrigues(x[:3])[0]
        dT[:3, 3] = x[3:]
        T_obj_cam = dT @ T_obj_cam
        thr = float(np.clip(3.0 * np.median(d[ok]), min_dist_m, thr))
        if np.linalg.norm(x) < 1e-6:
            break
    return invert(T_obj_cam), rms, n_pairs


class Refined(Refinement):
    """`inner` followed by ICP on the query depth (see the module docstring)."""

    feature_key = FEATURE_KEY

    def __init__(
        self,
        inner: Estimator,
        *,
        iterations: int = 30,
        max_dist_m: float = 0.02,
        max_points: int = 3000,
        mask_erosion_px: int = 2,
    ) -> None:
        self.inner = inner
        self.name = f"{inner.name}+icp"
        self.iterations, self.max_dist_m = iterations, max_dist_m
        self.max_points, self.mask_erosion_px = max_points, mask_erosion_px
        self._trees: dict[int, tuple[ObjectRecord, cKDTree]] = {}

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """The reference cloud (voxel: 1/100 of the box diagonal), cached under "icp"; the
        inner estimator's features are cached separately, under its own key."""
        return reference_cloud(views, voxel_m=max(record.box.diagonal / 100.0, 1e-4))

    def _cloud(self, record: ObjectRecord) -> tuple[np.ndarray, np.ndarray, cKDTree]:
        feats = record.features.get(FEATURE_KEY)
        again = f"register it with features=(..., {self.name!r})"
        if feats is None:
            raise RecordError(f"record {record.name!r} has no ICP reference cloud; {again}")
        shapes = [np.shape(feats.get(k)) for k in ("points", "normals")]
        if len(shapes[0]) != 2 or shapes[0][1:] != (3,) or shapes[1] != shapes[0]:
            raise RecordError(
                f"record {record.name!r} has a damaged ICP reference cloud (points, normals "
                f"{shapes}, expected [N, 3] each); {again}"
            )
        cached = self._trees.get(id(record))
        if cached is None or cached[0] is not record:
            self._trees = {id(record): (record, cKDTree(feats["points"].astype(np.float64)))}
        return (
            feats["points"].astype(np.float64),
            feats["normals"].astype(np.float64),
            (self._trees[id(record)][1]),
        )

    def _missing_depth(self, query: Query) -> str | None:
        """Why the query's depth cannot be refined against, or None."""
        if query.depth is None:
            return (
                f"{self.name} needs depth: the query has none (depth=None, an RGB-only "
                "camera); give the Query a depth [H, W] in metres"
            )
        if not (query.depth[query.detection.mask] > 0).any():
            return f"{self.name} needs depth: no valid reading (> 0 m) inside the detection mask"
        return None

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The inner estimate, refined by ICP of the query depth inside the detection mask;
        a failed estimate where the query has no depth there (see the module docstring)."""
        check_query(query, record)
        detection, depth, K = query.detection, query.depth, query.K
        if detection.mask is None:
            raise InvalidInputError(f"{self.name} needs a detection mask to select the depth")
        checked: dict[str, float] = {}
        with stopwatch(checked, "total"):
            missing = self._missing_depth(query)
        if missing is not None:
            return PoseEstimate.failed(missing, checked)
        estimate = self.inner.estimate(query, record)
        if not estimate.ok:
            return estimate
        timings = dict(estimate.timings_ms)
        with stopwatch(timings, "icp"):
            points, normals, tree = self._cloud(record)
            mask = detection.mask
            if self.mask_erosion_px > 0:
                k = 2 * self.mask_erosion_px + 1
                mask = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
            src = backproject(depth, K, mask)
            if len(src) > self.max_points:
                src = src[:: len(src) // self.max_points + 1]
            T, rms, n_pairs = icp_point_to_plane(
                src,
                points,
                normals,
                estimate.T_cam_obj,
                iterations=self.iterations,
                max_dist_m=self.max_dist_m,
                tree=tree,
            )
        timings["total"] = timings.get("total", 0.0) + timings["icp"]
        if (
            not np.isfinite(rms)
            or n_pairs < 0.3 * max(len(src), 1)
            or implausible_pose(T, K, detection, record) is not None
        ):
            return dataclasses.replace(estimate, timings_ms=timings)
        corners = project(K, T, record.box.corners())
        return PoseEstimate(T, estimate.confidence, corners, timings)
