"""Grasps fitted to surface points, and the points and symmetries of a registered object.

`fit_to_points` centres a candidate's pads on the slice of points between them, sizes the
opening from it and drops a grasp whose pads would close on nothing or whose hand would hit
the points; `fit_candidates` does it to a list. The points are the registration's
(`record_points`: the masked reference depth back-projected with the registered poses) for
the planner, the true mesh's (`surface_points`) for the oracle; this rescues concave shapes
whose box centre is empty (an L-block). `record_symmetries` gives a registered object's
symmetries (those its registration inferred, `perception.symmetry.infer_symmetry`) for
`symmetric_frames`.
"""

from __future__ import annotations

import numpy as np

from perception.record import ObjectRecord
from perception.registration import backproject
from scenes.asset import ObjectAsset
from scenes.panda import GRIPPER_MAX_OPENING
from tasks.grasp_planner.candidates import (
    HAND_BACK_OFFSET,
    HAND_HALF_X,
    HAND_HALF_Y,
    PAD_HALF_LENGTH,
    PAD_HALF_WIDTH,
    GraspCandidate,
    PlannerConfig,
    pregrasp_pose,
)

__all__ = [
    "record_points",
    "record_symmetries",
    "surface_points",
    "fit_to_points",
    "fit_candidates",
]


def record_points(record: ObjectRecord, max_points: int = 6000) -> np.ndarray:
    """Object-frame surface points [M, 3] of a registered object: the masked reference depth
    back-projected with the registered poses (empty for an RGB-only registration), evenly
    thinned to at most `max_points`."""
    clouds = []
    for depth, mask, K, T in zip(
        record.depths, record.masks, record.K_crops, record.T_cam_obj, strict=True
    ):
        xyz = backproject(depth, K, mask)
        if len(xyz):
            T_obj_cam = np.linalg.inv(T)
            clouds.append(xyz @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3])
    if not clouds:
        return np.zeros((0, 3))
    pts = np.concatenate(clouds)
    step = max(1, int(np.ceil(len(pts) / max_points)))
    return pts[::step]


def record_symmetries(record: ObjectRecord) -> np.ndarray:
    """The symmetries T_obj_obj' [S, 4, 4] of a registered object's shape, identity first:
    those its registration inferred from the reference depth and colour and stored in the
    record (`record.symmetry.turns`, `perception.symmetry.infer_symmetry`; the identity alone
    for an RGB-only registration). The shape's, not only the look's: a grasp does not see the
    label. Never the asset's symmetry flag, which is only for scoring."""
    return record.symmetry.turns


def fit_candidates(
    candidates: list[GraspCandidate], points_world: np.ndarray, config: PlannerConfig, rejected
) -> list[GraspCandidate]:
    """The candidates fitted to the points (`fit_to_points`); failures counted in rejected.

    The same tests as `fit_to_points` on `_FIT_CHUNK` candidates at a time, their points in
    the grasp frames computed together (one product per candidate, as there)."""
    out = []
    points_world = np.asarray(points_world, dtype=np.float64)
    max_width = GRIPPER_MAX_OPENING - config.oracle_width_margin_m
    for start in range(0, len(candidates), _FIT_CHUNK):
        chunk = candidates[start : start + _FIT_CHUNK]
        T = np.stack([c.T_world_grasp for c in chunk])  # [C, 4, 4]
        local = np.matmul(points_world[None] - T[:, None, :3, 3], T[:, :3, :3])  # [C, N, 3]
        in_slab = np.abs(local[..., 1]) <= PAD_HALF_WIDTH + 0.002
        swept = in_slab & (local[..., 2] <= PAD_HALF_LENGTH)
        pinched = (in_slab & (np.abs(local[..., 2]) <= PAD_HALF_LENGTH)).any(axis=1)
        x = local[..., 0]
        lo = np.where(swept, x, np.inf).min(axis=1)
        hi = np.where(swept, x, -np.inf).max(axis=1)
        with np.errstate(invalid="ignore"):  # inf - inf where nothing is swept: rejected
            shift = 0.5 * (lo + hi)
        body = (
            (local[..., 2] < -HAND_BACK_OFFSET + 0.004)
            & (np.abs(x - shift[:, None]) <= HAND_HALF_X)
            & (np.abs(local[..., 1]) <= HAND_HALF_Y)
        ).any(axis=1)
        for i, c in enumerate(chunk):
            if not pinched[i]:
                rejected["pads close on nothing (mesh)"] += 1
                continue
            width = float(hi[i]) - float(lo[i])
            if width > max_width:
                rejected[f"mesh slice over {max_width:.3f} m"] += 1
            elif body[i]:
                rejected["hand body would hit the object (mesh)"] += 1
            else:
                out.append(_fitted(c, 0.5 * (float(lo[i]) + float(hi[i])), width, config))
    return out


# Candidates fitted together in `fit_candidates` (their points in the grasp frames: C x N x 3).
_FIT_CHUNK = 32


def _fitted(c: GraspCandidate, shift: float, width: float, config: PlannerConfig) -> GraspCandidate:
    """c with its pads centred `shift` metres along its closing axis and its opening sized to
    a slice `width` metres wide."""
    T = c.T_world_grasp
    T_new = T.copy()
    T_new[:3, 3] += shift * T[:3, 0]
    return GraspCandidate(
        T_world_grasp=T_new,
        T_world_pregrasp=pregrasp_pose(T_new, config.pregrasp_m),
        opening_m=float(min(GRIPPER_MAX_OPENING, width + 2 * config.finger_clearance_m)),
        width_m=width,
        approach=c.approach,
        face=c.face,
        closing_axis=c.closing_axis,
        roll_rad=c.roll_rad,
        pitch_rad=c.pitch_rad,
        terms={**c.terms, "width": float(1.0 - width / GRIPPER_MAX_OPENING)},
    )


def fit_to_points(
    c: GraspCandidate, points_world: np.ndarray, config: PlannerConfig
) -> GraspCandidate | str:
    """The candidate with its pads centred on the mesh slice between them and its opening
    sized to it, or the reason it fails (nothing to close on, too wide, hand body hits)."""
    T = c.T_world_grasp
    local = (points_world - T[:3, 3]) @ T[:3, :3]  # [N, 3] in the grasp frame
    in_slab = np.abs(local[:, 1]) <= PAD_HALF_WIDTH + 0.002
    swept = in_slab & (local[:, 2] <= PAD_HALF_LENGTH)  # what the fingers pass on the way in
    pinched = in_slab & (np.abs(local[:, 2]) <= PAD_HALF_LENGTH)
    if not pinched.any():
        return "pads close on nothing (mesh)"
    x = local[swept, 0]
    lo, hi = float(x.min()), float(x.max())
    width = hi - lo
    max_width = GRIPPER_MAX_OPENING - config.oracle_width_margin_m
    if width > max_width:
        return f"mesh slice over {max_width:.3f} m"
    shift = 0.5 * (lo + hi)
    body = (
        (local[:, 2] < -HAND_BACK_OFFSET + 0.004)
        & (np.abs(local[:, 0] - shift) <= HAND_HALF_X)
        & (np.abs(local[:, 1]) <= HAND_HALF_Y)
    )
    if body.any():
        return "hand body would hit the object (mesh)"
    return _fitted(c, shift, width, config)


def surface_points(asset: ObjectAsset, n: int = 6000) -> np.ndarray:
    """Points [n + V, 3] spread evenly (by area) over the visual meshes of `asset`, plus its
    vertices, object frame. Deterministic: the same asset gives the same points."""
    key = id(asset)
    cached = _SURFACE_CACHE.get(key)
    if cached is not None and cached[0] is asset:
        return cached[1]
    tris = np.concatenate([m.vertices[m.faces] for m in asset.visual])  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    rng = np.random.default_rng(0)
    face = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tris[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    out = np.concatenate([pts, asset.model_points]).astype(np.float64)
    out.setflags(write=False)
    if len(_SURFACE_CACHE) > 64:
        _SURFACE_CACHE.clear()
    _SURFACE_CACHE[key] = (asset, out)
    return out


_SURFACE_CACHE: dict[int, tuple[ObjectAsset, np.ndarray]] = {}
