"""Few-view registration maths: reference viewpoints, the 3D box from depth or silhouettes,
and reference-pose noise. Pure numpy; rendering the views lives in `perception.references`.

The box from depth follows BoxDreamer (Yu et al., ICCV 2025, Sec. 3.1): masked depth is
back-projected into the object frame, points are kept only where they project inside every
reference mask, and the box of the rest is taken. The RGB-only variant carves a voxel grid
with the silhouettes (a visual hull) and takes the box of what survives.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import cv2
import numpy as np

from geometry import check_int, check_number, farthest_point_indices, invert, look_at, project
from perception.box import Box3D
from perception.crop import crop_image, crop_intrinsics, square_crop
from perception.detection import mask_box
from perception.exceptions import InvalidInputError
from perception.heatmap import corner_heatmaps
from perception.record import ObjectRecord
from perception.symmetry import infer_symmetry
from perception.types import FeatureSource, ReferenceView

__all__ = [
    "fps_directions",
    "camera_distance",
    "reference_poses",
    "box_from_depth",
    "box_from_silhouettes",
    "perturb_poses",
    "backproject",
    "build_record",
    "BOX_SOURCES",
]


def fps_directions(
    n: int, rng: np.random.Generator, *, hemisphere: bool = False, pool: int = 4096
) -> np.ndarray:
    """n unit directions [n, 3] spread by farthest-point sampling (object frame).

    The candidates are `pool` random directions on the sphere (or on the upper hemisphere
    z >= 0); the first pick is random, each next one the candidate farthest from those
    picked. Deterministic given rng.
    """
    check_int(n, "number of reference views", 1, 64, error=InvalidInputError)
    if not isinstance(rng, np.random.Generator):
        raise InvalidInputError(
            f"rng must be a np.random.Generator (e.g. np.random.default_rng(seed)), got "
            f"{type(rng).__name__} {rng!r}"
        )
    cand = rng.normal(size=(max(pool, 4 * n), 3))
    cand /= np.linalg.norm(cand, axis=1, keepdims=True)
    if hemisphere:
        cand[:, 2] = np.abs(cand[:, 2])
    return cand[farthest_point_indices(cand, n, start=int(rng.integers(len(cand))))]


def camera_distance(radius_m: float, fovy_deg: float, fill: float = 0.8) -> float:
    """Distance (m) at which a sphere of `radius_m` spans `fill` of the vertical field of view."""
    check_number(radius_m, "radius_m", 0, low_open=True, error=InvalidInputError)
    check_number(
        fovy_deg, "fovy_deg", 0, 180, low_open=True, high_open=True, error=InvalidInputError
    )
    check_number(fill, "fill", 0, 1, low_open=True, error=InvalidInputError)
    return radius_m / math.sin(fill * math.radians(fovy_deg) / 2.0)


def reference_poses(
    n: int,
    rng: np.random.Generator,
    *,
    radius_m: float,
    fovy_deg: float,
    hemisphere: bool = False,
    fill: float = 0.8,
) -> np.ndarray:
    """T_cam_obj [n, 4, 4] of n cameras looking at the object origin from FPS directions.

    radius_m: rough radius of the object (e.g. half its box diagonal), which sets the
    distance so that the object fills `fill` of the view. Object +z appears up in the image.
    """
    d = camera_distance(radius_m, fovy_deg, fill)
    dirs = fps_directions(n, rng, hemisphere=hemisphere)
    return np.stack([invert(look_at(d * u, np.zeros(3), up=(0.0, 0.0, 1.0))) for u in dirs])


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points [M, 3] (m) of the pixels with depth > 0 (and inside `mask`)."""
    valid = depth > 0
    if mask is not None:
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1)


def _check_views(views: list[ReferenceView], need_depth: bool) -> None:
    if len(views) == 0:
        raise InvalidInputError("registration needs at least one reference view, got none")
    for i, v in enumerate(views):
        if v.mask.dtype != np.bool_ or v.mask.ndim != 2:
            raise InvalidInputError(f"view {i}: mask must be [H, W] bool, got {v.mask.shape}")
        if not v.mask.any():
            raise InvalidInputError(f"view {i}: the object mask is empty (object out of view?)")
        if need_depth and not (v.depth[v.mask] > 0).any():
            raise InvalidInputError(
                f"view {i}: no depth inside the mask; use box_source='rgb' for RGB-only views"
            )


def _rigid(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Points xyz [M, 3] mapped by the rigid transform T [4, 4].

    einsum, not `@`: multi-threaded BLAS on a (M, 3) x (3, 3) product is 10-50x slower than
    this when the cores are shared (its threads spin-wait on each other).
    """
    return np.einsum("ij,nj->ni", T[:3, :3], xyz) + T[:3, 3]


def _inside_all(xyz: np.ndarray, views: list[ReferenceView], masks: list[np.ndarray]) -> np.ndarray:
    """Bool [M]: object-frame points xyz [M, 3] project inside every mask (and in front)."""
    keep = np.ones(len(xyz), dtype=bool)
    for view, mask in zip(views, masks, strict=True):
        idx = np.flatnonzero(keep)
        if len(idx) == 0:
            break
        p = _rigid(view.T_cam_obj, xyz[idx])
        z = p[:, 2]
        front = z > 1e-6
        zs = np.where(front, z, 1.0)
        K = view.K
        u = np.rint(K[0, 0] * p[:, 0] / zs + K[0, 2]).astype(np.int64)
        w = np.rint(K[1, 1] * p[:, 1] / zs + K[1, 2]).astype(np.int64)
        h_img, w_img = mask.shape
        ok = front & (u >= 0) & (u < w_img) & (w >= 0) & (w < h_img)
        ok[ok] = mask[w[ok], u[ok]]
        keep[idx[~ok]] = False
    return keep


def _dilate(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def box_from_depth(
    views: list[ReferenceView], *, tolerance_px: int = 1, max_points_per_view: int = 2000
) -> Box3D:
    """The object's box (object frame) from masked depth of reference views with known poses.

    Each view's masked depth is back-projected into the object frame; points that project
    outside any reference mask (dilated by `tolerance_px` for rasterisation and small pose
    errors) are dropped; the box of the rest is returned. Each view keeps every pixel of
    its silhouette's rim (where the image-plane extremes are) and every k-th interior pixel,
    about `max_points_per_view` in all (deterministic).
    """
    _check_views(views, need_depth=True)
    pts = []
    kernel = np.ones((3, 3), np.uint8)
    for v in views:
        interior = cv2.erode(v.mask.astype(np.uint8), kernel).astype(bool)
        rim = backproject(v.depth, v.K, v.mask & ~interior)
        inner = backproject(v.depth, v.K, interior)
        step = max(1, len(inner) // max(max_points_per_view - len(rim), 1))
        pts.append(_rigid(invert(v.T_cam_obj), np.concatenate([rim, inner[::step]])))
    xyz = np.concatenate(pts)
    masks = [_dilate(v.mask, tolerance_px) for v in views]
    keep = _inside_all(xyz, views, masks)
    if not keep.any():
        raise InvalidInputError(
            "no depth point projects inside every reference mask: the reference poses "
            "disagree with the images (pose noise too large?)"
        )
    return Box3D.from_points(xyz[keep])


def _initial_extent(views: list[ReferenceView]) -> float:
    """Half-side (m) of a cube about the origin that holds the whole object, from the masks."""
    r = 0.0
    for v in views:
        z = float(v.T_cam_obj[2, 3])  # depth of the object origin in this camera
        vv, uu = np.nonzero(v.mask)
        du = np.abs(uu - v.K[0, 2]).max() * z / v.K[0, 0]
        dv = np.abs(vv - v.K[1, 2]).max() * z / v.K[1, 1]
        r = max(r, math.hypot(du, dv))
    return 1.5 * r


def box_from_silhouettes(
    views: list[ReferenceView], *, resolution: int = 48, levels: int = 2
) -> Box3D:
    """The object's box (object frame) from silhouettes and known poses only (no depth).

    Carves a voxel grid (`resolution`^3 centres) with every mask and takes the box of the
    surviving voxels; `levels` - 1 finer passes re-carve inside that box plus a voxel of
    margin. The visual hull contains the object, so the box errs large where no view sees a
    side edge-on (thin objects, few views). Pushing faces in while the box's projection
    still covers every silhouette was tried and gained nothing: that constraint is weak.
    """
    _check_views(views, need_depth=False)
    masks = [v.mask for v in views]
    r = _initial_extent(views)
    lo, hi = np.full(3, -r), np.full(3, r)
    for _ in range(max(levels, 1)):
        axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
        step = (hi - lo) / (resolution - 1)
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        keep = _inside_all(grid, views, masks)
        if not keep.any():
            raise InvalidInputError(
                "silhouette carving left no voxel: the masks and poses disagree, or the "
                "object is thinner than a voxel (raise resolution)"
            )
        kept = grid[keep]
        lo, hi = kept.min(axis=0) - step, kept.max(axis=0) + step
    return Box3D(lo + 0.5 * step, hi - 0.5 * step)


def _check_pose_noise(rot_deg: float, trans_m: float) -> tuple[float, float]:
    """(rot_deg, trans_m) as floats; InvalidInputError unless both are finite and >= 0."""
    rot_deg = check_number(
        rot_deg, "pose noise rot_deg", 0, what="a standard deviation (degrees)",
        error=InvalidInputError,
    )  # fmt: skip
    trans_m = check_number(
        trans_m, "pose noise trans_m", 0, what="a standard deviation (metres)",
        error=InvalidInputError,
    )  # fmt: skip
    return rot_deg, trans_m


def perturb_poses(
    T_cam_obj: np.ndarray, rng: np.random.Generator, *, rot_deg: float, trans_m: float
) -> np.ndarray:
    """Noisy copies [N, 4, 4] of reference poses T_cam_obj [N, 4, 4], standing for a
    reconstruction (e.g. DUSt3R): each camera is rotated about a random axis by an angle drawn
    from N(0, rot_deg) and shifted by N(0, trans_m) per axis (camera frame)."""
    rot_deg, trans_m = _check_pose_noise(rot_deg, trans_m)
    T = np.array(T_cam_obj, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InvalidInputError(f"T_cam_obj must be [N, 4, 4], got {T.shape}")
    for i in range(len(T)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = math.radians(rng.normal(0.0, rot_deg)) if rot_deg > 0 else 0.0
        R = cv2.Rodrigues(axis * angle)[0]
        T[i, :3, :3] = R @ T[i, :3, :3]
        T[i, :3, 3] = R @ T[i, :3, 3] + (rng.normal(0.0, trans_m, 3) if trans_m > 0 else 0.0)
    return T


BOX_SOURCES = ("depth", "rgb", "true")


def build_record(
    views: list[ReferenceView],
    rng: np.random.Generator,
    *,
    name: str,
    box_source: str = "depth",
    crop_size: int = 128,
    pose_noise: tuple[float, float] = (0.0, 0.0),
    features: Sequence[FeatureSource] = (),
    true_box: tuple[np.ndarray, np.ndarray] | None = None,
    meta: dict | None = None,
) -> ObjectRecord:
    """An ObjectRecord from reference views with known poses (rendered or real).

    box_source: "depth", "rgb" (silhouettes only; depth is not kept) or "true" (then
    `true_box` = (min, max) is used). pose_noise: (rotation deg, translation m) standard
    deviations added to the view poses first, as a reconstruction would err. features: the
    estimators (`perception.types.FeatureSource`, e.g. from `make_estimator`) whose `prepare`
    results are cached, given the views as this registration sees them (poses with their
    noise, no depth for an RGB-only box). The record's symmetries are inferred from its
    reference depth and colour (`perception.symmetry.infer_symmetry`; the identity without
    depth). meta["timings_ms"] gets the time of each step.
    """
    if box_source not in BOX_SOURCES:
        raise InvalidInputError(f"box_source must be one of {BOX_SOURCES}, got {box_source!r}")
    t0 = time.perf_counter()
    rot_deg, trans_m = _check_pose_noise(*pose_noise)
    if rot_deg > 0 or trans_m > 0:
        noisy = perturb_poses(
            np.stack([v.T_cam_obj for v in views]), rng, rot_deg=rot_deg, trans_m=trans_m
        )
        views = [dataclasses.replace(v, T_cam_obj=T) for v, T in zip(views, noisy, strict=True)]
    if box_source == "depth":
        box = box_from_depth(views)
    elif box_source == "rgb":
        box = box_from_silhouettes(views)
        views = [dataclasses.replace(v, depth=np.zeros_like(v.depth)) for v in views]
    else:
        if true_box is None:
            raise InvalidInputError("box_source='true' needs true_box=(min, max)")
        box = Box3D(*true_box)
    t_box = time.perf_counter()
    crops, Ks, masks, depths, heat = [], [], [], [], []
    for v in views:
        _check_views([v], need_depth=False)
        crop = square_crop(mask_box(v.mask), crop_size)
        K_crop = crop_intrinsics(v.K, crop)
        crops.append(crop_image(v.rgb, crop))
        masks.append(crop_image(v.mask, crop, cv2.INTER_NEAREST))
        depths.append(crop_image(v.depth.astype(np.float32), crop, cv2.INTER_NEAREST))
        Ks.append(K_crop)
        heat.append(corner_heatmaps(project(K_crop, v.T_cam_obj, box.corners()), crop_size))
    record = ObjectRecord(
        name=name,
        box=box,
        crops=np.stack(crops),
        K_crops=np.stack(Ks),
        T_cam_obj=np.stack([v.T_cam_obj for v in views]).astype(np.float64),
        masks=np.stack(masks),
        depths=np.stack(depths),
        heatmaps=np.stack(heat),
        meta={
            **(meta or {}),
            "box_source": box_source,
            "n_views": len(views),
            "pose_noise": [float(rot_deg), float(trans_m)],
        },
    )
    t_crops = time.perf_counter()
    record = dataclasses.replace(record, symmetry=infer_symmetry(record))
    t_sym = time.perf_counter()
    timings = {
        "box": 1e3 * (t_box - t0),
        "crops": 1e3 * (t_crops - t_box),
        "symmetry": 1e3 * (t_sym - t_crops),
    }
    for estimator in features:
        t = time.perf_counter()
        record = record.with_features(estimator.feature_key, estimator.prepare(views, record))
        timings[f"features/{estimator.name}"] = 1e3 * (time.perf_counter() - t)
    return dataclasses.replace(record, meta={**record.meta, "timings_ms": timings})
