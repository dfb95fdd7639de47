"""Pose-error metrics (pure, vectorised over poses). A failed estimate counts as an infinite
error: pass T_est = None, or a pose holding NaN, and the error is inf.

ADD and ADD-S: Hinterstoisser et al., ACCV 2012. ADD-S uses the closest model point, for
symmetric objects. Proj2D: Brachmann et al., CVPR 2016. AUC over 0 to 10 cm: Xiang et al.
(PoseCNN), RSS 2018. Model points are the mesh vertices; the diameter is their maximum
pairwise distance, not the box diagonal.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.distance import pdist

from perception.exceptions import InvalidInputError

__all__ = [
    "add",
    "adds",
    "proj2d",
    "rotation_error_deg",
    "translation_error_cm",
    "diameter",
    "auc",
    "accuracy",
    "add_01d",
    "add_or_adds",
    "proj2d_5px",
    "bootstrap_interval",
    "VISIBILITY_BINS",
    "visibility_bin",
]


def _points(pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InvalidInputError(f"model points must be [N>=1, 3], got {pts.shape}")
    if not np.isfinite(pts).all():
        raise InvalidInputError("model points hold NaN or inf")
    return pts


def _poses(T_gt: np.ndarray, T_est: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Broadcast to [..., 4, 4] pairs; `failed` [...] marks estimates that are None or NaN."""
    T_gt = np.asarray(T_gt, dtype=np.float64)
    if T_gt.shape[-2:] != (4, 4) or not np.isfinite(T_gt).all():
        raise InvalidInputError(f"T_gt must be finite [..., 4, 4], got {T_gt.shape}")
    if T_est is None:
        T_est = np.full(T_gt.shape, np.nan)
    T_est = np.asarray(T_est, dtype=np.float64)
    if T_est.shape[-2:] != (4, 4):
        raise InvalidInputError(f"T_est must be [..., 4, 4], got {T_est.shape}")
    T_gt, T_est = np.broadcast_arrays(T_gt, T_est)
    failed = ~np.isfinite(T_est).all(axis=(-2, -1))
    T_est = np.where(failed[..., None, None], np.eye(4), T_est)
    return T_gt, T_est, failed


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points [N, 3] under poses [..., 4, 4] -> [..., N, 3]."""
    return pts @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def add(pts: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray | None) -> np.ndarray:
    """ADD [...] (metres): mean distance of model points pts [N, 3] under T_gt vs T_est.

    T_gt, T_est: [..., 4, 4] (broadcast); None or NaN in T_est gives inf.
    """
    pts = _points(pts)
    T_gt, T_est, failed = _poses(T_gt, T_est)
    d = np.linalg.norm(_apply(T_gt, pts) - _apply(T_est, pts), axis=-1).mean(axis=-1)
    return np.where(failed, np.inf, d)


def adds(
    pts: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray | None, tree: cKDTree | None = None
) -> np.ndarray:
    """ADD-S [...] (metres): mean over points of the distance to the closest estimated point.

    Evaluated in the estimated object frame, so one KD-tree on pts [N, 3] serves every pose
    (pass `tree=cKDTree(pts)` to reuse it across calls). None or NaN in T_est gives inf.
    """
    pts = _points(pts)
    T_gt, T_est, failed = _poses(T_gt, T_est)
    tree = cKDTree(pts) if tree is None else tree
    R_est = T_est[..., :3, :3]
    # q = R_est^T (T_gt p - t_est): ground-truth points seen from the estimated object frame.
    q = (_apply(T_gt, pts) - T_est[..., None, :3, 3]) @ R_est
    d, _ = tree.query(q.reshape(-1, 3), k=1)
    d = d.reshape(q.shape[:-1]).mean(axis=-1)
    return np.where(failed, np.inf, d)


def proj2d(
    pts: np.ndarray, K: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray | None
) -> np.ndarray:
    """Proj2D [...] (pixels): mean image distance of the model points projected with K [3, 3]
    under T_gt and T_est. Points behind the camera under T_est make the error inf."""
    pts = _points(pts)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InvalidInputError(f"K must be [3, 3], got {K.shape}")
    T_gt, T_est, failed = _poses(T_gt, T_est)

    def uv(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = _apply(T, pts) @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return p[..., :2] / p[..., 2:3], (p[..., 2] > 0).all(axis=-1)

    (uv_gt, _), (uv_est, front) = uv(T_gt), uv(T_est)
    d = np.linalg.norm(uv_gt - uv_est, axis=-1).mean(axis=-1)
    return np.where(failed | ~front, np.inf, d)


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray | None) -> np.ndarray:
    """Geodesic rotation error [...] (degrees) between rotations [..., 3, 3] (or the
    rotation blocks of [..., 4, 4] poses). None or NaN gives inf."""
    R_gt = np.asarray(R_gt, dtype=np.float64)[..., :3, :3]
    if R_est is None:
        R_est = np.full(R_gt.shape, np.nan)
    R_est = np.asarray(R_est, dtype=np.float64)[..., :3, :3]
    failed = ~np.isfinite(R_est).all(axis=(-2, -1))
    cos = (np.einsum("...ij,...ij->...", R_gt, np.nan_to_num(R_est)) - 1.0) / 2.0
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where(failed, np.inf, angle)


def translation_error_cm(t_gt: np.ndarray, t_est: np.ndarray | None) -> np.ndarray:
    """Translation error [...] (centimetres) between translations [..., 3] in metres.
    None or NaN gives inf."""
    t_gt = np.asarray(t_gt, dtype=np.float64)
    if t_est is None:
        t_est = np.full(t_gt.shape, np.nan)
    d = 100.0 * np.linalg.norm(t_gt - np.asarray(t_est, dtype=np.float64), axis=-1)
    return np.where(np.isfinite(d), d, np.inf)


def diameter(pts: np.ndarray) -> float:
    """Maximum pairwise distance (metres) of points pts [N, 3].

    The farthest pair lies on the convex hull, so only its vertices are compared.
    """
    pts = _points(pts)
    if len(pts) < 2:
        return 0.0
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        pass  # flat or degenerate: compare every point
    if len(pts) <= 4096:
        return float(pdist(pts).max())
    return max(  # chunks keep memory bounded for large flat point sets
        float(np.linalg.norm(pts[i : i + 1024, None] - pts[None], axis=-1).max())
        for i in range(0, len(pts), 1024)
    )


def auc(errors_m: np.ndarray, max_m: float = 0.1) -> float:
    """Area under the accuracy-threshold curve for thresholds 0..max_m, normalised to [0, 1].

    Exact integral of the step curve: each error e contributes max(0, 1 - e / max_m); inf
    (a failure) contributes 0. errors_m: [N] metres.
    """
    e = np.asarray(errors_m, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        raise InvalidInputError("auc needs at least one error")
    if np.isnan(e).any():
        raise InvalidInputError("errors hold NaN: mark failures with inf")
    return float(np.clip(1.0 - e / max_m, 0.0, 1.0).mean())


def accuracy(errors: np.ndarray, threshold: float | np.ndarray) -> float:
    """Fraction of errors [N] strictly below `threshold` (scalar or [N]); inf never passes."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        raise InvalidInputError("accuracy needs at least one error")
    return float((e < np.asarray(threshold, dtype=np.float64)).mean())


def add_01d(errors_m: np.ndarray, diameter_m: float | np.ndarray) -> float:
    """ADD-0.1d (or ADD-S-0.1d with ADD-S errors): fraction of errors below 10 % of the
    diameter. errors_m [N]; diameter_m scalar or [N] (one per error's object)."""
    return accuracy(errors_m, 0.1 * np.asarray(diameter_m, dtype=np.float64))


def add_or_adds(
    add_errors_m: np.ndarray, adds_errors_m: np.ndarray, symmetric: bool | np.ndarray
) -> np.ndarray:
    """ADD(-S) errors [N]: ADD-S where the object is flagged symmetric, else ADD."""
    return np.where(np.asarray(symmetric, dtype=bool), adds_errors_m, add_errors_m)


def proj2d_5px(errors_px: np.ndarray) -> float:
    """Proj2D@5px: fraction of Proj2D errors [N] below 5 pixels."""
    return accuracy(errors_px, 5.0)


def bootstrap_interval(
    values: np.ndarray,
    groups: np.ndarray | None = None,
    *,
    level: float = 0.95,
    reps: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) of the mean of values [N] (0/1 successes, or
    per-query differences between two estimators for a paired comparison).

    groups [N]: a cluster label per value (the object, the episode). Whole clusters are
    resampled with replacement, because the queries of one object or one scene are not
    independent; None treats every value as its own cluster. Seeded: the same call gives
    the same interval.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(v) == 0:
        raise InvalidInputError("bootstrap_interval needs at least one value")
    if not np.isfinite(v).all():
        raise InvalidInputError("values hold NaN or inf: score failures as 0, not inf")
    if not 0.0 < level < 1.0:
        raise InvalidInputError(f"level must be in (0, 1), got {level}")
    if reps < 1:
        raise InvalidInputError(f"reps must be >= 1, got {reps}")
    g = np.arange(len(v)) if groups is None else np.asarray(groups).reshape(-1)
    if len(g) != len(v):
        raise InvalidInputError(f"groups has {len(g)} labels for {len(v)} values")
    _, label = np.unique(g, return_inverse=True)
    sums = np.bincount(label, weights=v)
    counts = np.bincount(label).astype(np.float64)
    pick = np.random.default_rng(seed).integers(0, len(sums), size=(reps, len(sums)))
    means = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


# Visible-fraction bins of the evaluation protocol (DESIGN.md): [lo, hi), the last one closed.
VISIBILITY_BINS: tuple[tuple[str, float, float], ...] = (
    ("0.0-0.3", 0.0, 0.3),
    ("0.3-0.5", 0.3, 0.5),
    ("0.5-0.7", 0.5, 0.7),
    ("0.7-0.9", 0.7, 0.9),
    ("0.9-1.0", 0.9, 1.0),
)


def visibility_bin(fraction: float | None) -> str | None:
    """Name of the visibility bin of `fraction` ([lo, hi), the last closed); None outside."""
    if fraction is None:
        return None
    for name, lo, hi in VISIBILITY_BINS:
        if lo <= fraction < hi or (hi == VISIBILITY_BINS[-1][2] and fraction == hi):
            return name
    return None
