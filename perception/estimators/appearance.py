"""Appearance cues that tell apart poses fitting the depth equally well (a box's half turns,
a can's spin): `perception.estimators.rgbd` breaks its geometric ties with them.

- `colour_agreement`: each pose carries the observed points into the reference crops and
  correlates the colours it finds there with the observed ones;
- `keypoint_matches` / `keypoint_votes`: SIFT matches of the query to the references (the
  `matching` estimator's), counted where a pose projects them onto their query keypoint;
- `visible_texture`: how much texture the target shows, i.e. how far a colour lead is
  evidence rather than shading.
"""

from __future__ import annotations

import cv2
import numpy as np

from perception.estimators.matching import MatchingEstimator
from perception.exceptions import RecordError
from perception.object_model import FEATURE_KEY
from perception.observation import Observation, subsample
from perception.pose_search import apply_poses
from perception.record import ObjectRecord
from perception.types import Query

__all__ = [
    "KEYPOINT_PREFIX",
    "chromaticity",
    "colour_agreement",
    "keypoint_matches",
    "keypoint_votes",
    "visible_texture",
]

KEYPOINT_PREFIX = "kp_"  # prefix of the reference SIFT features in the record's "rgbd" features


def keypoint_matches(
    matcher: MatchingEstimator, query: Query, record: ObjectRecord
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The query's SIFT matches to the references: query keypoints uv [K, 2] (crop pixels),
    their reference points xyz [K, 3] (object frame) and the crop's intrinsics K_crop."""
    arrays = record.features[FEATURE_KEY]
    n = len(KEYPOINT_PREFIX)
    feats = {k[n:]: v for k, v in arrays.items() if k.startswith(KEYPOINT_PREFIX)}
    if not feats:
        raise RecordError(
            f"record {record.name!r} has no reference keypoints for rgbd's appearance check; "
            "register it again with features=(..., 'rgbd')"
        )
    feats = matcher.reference_features(record.with_features(matcher.feature_key, feats))
    uv_q, desc_q, K_crop = matcher.query_keypoints(query)
    if len(uv_q) == 0 or len(feats["descriptors"]) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), K_crop
    qi, ri = matcher.match(desc_q, feats)
    return uv_q[qi], feats["xyz"][ri].astype(np.float64), K_crop


def keypoint_votes(
    uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, A: np.ndarray, b: np.ndarray, px: float
) -> np.ndarray:
    """Votes [H]: the matches (query uv [K, 2], reference points xyz [K, 3]) that each pose
    (A, b) [H] projects to within px of their keypoint (intrinsics K [3, 3])."""
    if len(uv) == 0:
        return np.zeros(len(A))
    R = A.transpose(0, 2, 1)
    t = -(R @ b[:, :, None])[..., 0]
    p = apply_poses(R, t, xyz)  # camera frame [3, H, K]
    z = np.maximum(p[2], 1e-6)
    du = K[0, 0] * p[0] / z + K[0, 2] - uv[:, 0]
    dv = K[1, 1] * p[1] / z + K[1, 2] - uv[:, 1]
    return ((du * du + dv * dv < px * px) & (p[2] > 0)).sum(axis=1).astype(np.float64)


def colour_agreement(
    obs: Observation,
    record: ObjectRecord,
    A: np.ndarray,
    b: np.ndarray,
    tol: float,
    n_points: int = 400,
) -> np.ndarray:
    """Agreement [H] in [-1, 1] of each pose (A, b) [H] with the references' appearance.

    The pose carries the observed points into the reference crops; a point some reference
    sees (its depth within tol metres of the point's: 2 model voxels) takes that reference's
    colour (the mean where several do). The agreement is the correlation of the observed and
    the reference chromaticities (each colour over its brightness, r / (r + g + b) per
    channel) over the seen points, averaged over the channels, and scaled by the share of
    points seen (a pose that puts the observation where no reference looked earns nothing).
    Chromaticity is what the print of a label gives, and what shading does not: a face's
    shading depends on how it faces the light, which differs between each reference and the
    query, so brightness correlates as well with a wrong pose as with the right one (on a plain
    scanned box, -0.84 for the true pose against 0.73 for its half turn, measured).
    """
    sel = subsample(len(obs.points), n_points)
    x = apply_poses(A, b, obs.points[sel])  # object frame [3, H, M]
    H, M = x.shape[1:]
    col = obs.colors[sel]  # [M, 3]
    s = record.crop_size
    total = np.zeros((3, H, M))
    count = np.zeros((H, M))
    for j in range(record.n_views):
        T = record.T_cam_obj[j]
        p = apply_poses(T[None, :3, :3], T[None, :3, 3], x.reshape(3, -1).T)[:, 0].reshape(x.shape)
        K = record.K_crops[j]
        z = np.maximum(p[2], 1e-6)
        u = np.rint(K[0, 0] * p[0] / z + K[0, 2]).astype(np.intp)
        v = np.rint(K[1, 1] * p[1] / z + K[1, 2]).astype(np.intp)
        ok = (u >= 0) & (u < s) & (v >= 0) & (v < s)
        uo, vo = u[ok], v[ok]
        good = record.masks[j][vo, uo] & (np.abs(record.depths[j][vo, uo] - z[ok]) < tol)
        hit = np.zeros_like(ok)
        hit[ok] = good
        total[:, hit] += record.crops[j][vo[good], uo[good]].T
        count[hit] += 1
    seen = count > 0
    n_seen = seen.sum(axis=1)
    ref = chromaticity(total / np.maximum(count, 1), axis=0)  # [3, H, M]
    obs_c = np.broadcast_to(chromaticity(col, axis=1).T[:, None, :], ref.shape)
    w = seen.astype(np.float64)
    mean_r = (ref * w).sum(axis=2, keepdims=True) / np.maximum(n_seen, 1)[None, :, None]
    mean_o = (obs_c * w).sum(axis=2, keepdims=True) / np.maximum(n_seen, 1)[None, :, None]
    dr, do = (ref - mean_r) * w, (obs_c - mean_o) * w
    num = (dr * do).sum(axis=2)
    den = np.sqrt((dr * dr).sum(axis=2) * (do * do).sum(axis=2))
    corr = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0).mean(axis=0)
    return np.where(n_seen >= 10, corr * n_seen / M, -1.0)


def chromaticity(rgb: np.ndarray, axis: int) -> np.ndarray:
    """Colours (channels along `axis`, 0-255) over their brightness: (c + 1) / sum(c + 1), so
    that black stays defined."""
    x = np.asarray(rgb, dtype=np.float64) + 1.0
    return x / x.sum(axis=axis, keepdims=True)


# The median |Laplacian| (grey levels) of the target's pixels at which it counts as plain /
# fully textured: shading alone gives 0-3 on the procedural objects, printed labels 6-20.
PLAIN_LAPLACIAN, TEXTURED_LAPLACIAN = 3.0, 8.0


def visible_texture(query: Query) -> float:
    """How much texture the target shows in the query, in [0, 1]: the median absolute
    Laplacian of its grey image over its mask (eroded by 2 px, away from its outline), from 0
    at PLAIN_LAPLACIAN to 1 at TEXTURED_LAPLACIAN."""
    mask = cv2.erode(query.detection.mask.astype(np.uint8), np.ones((5, 5), np.uint8))
    if not mask.any():
        return 0.0
    x0, y0, x1, y1 = (int(round(v)) for v in query.detection.box_xyxy)
    h, w = mask.shape
    u0, v0, u1, v1 = max(x0 - 2, 0), max(y0 - 2, 0), min(x1 + 3, w), min(y1 + 3, h)
    grey = query.rgb[v0:v1, u0:u1].astype(np.float32).mean(axis=2)
    lap = np.abs(cv2.Laplacian(grey, cv2.CV_32F, ksize=3))[mask[v0:v1, u0:u1] > 0]
    if len(lap) == 0:
        return 0.0
    level = float(np.median(lap))
    return float(np.clip((level - PLAIN_LAPLACIAN) / (TEXTURED_LAPLACIAN - PLAIN_LAPLACIAN), 0, 1))
