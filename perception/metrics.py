"""Pose-error metrics (pure, vectorised over poses). A failed estimate counts as an infinite
error: pass T_est = None, or a pose holding NaN, and the error is inf.

ADD and ADD-S: Hinterstoisser et al., ACCV 2012. ADD-S uses the closest model point, for
symmetric objects. MSSD and MSPD: Hodan et al., "BOP Challenge 2020 on 6D Object
Localization", ECCVW 2020 (defined for the BOP Challenge 2019), over an object's symmetry
transformations as `perception.bop.models.symmetry_transforms` samples them. VSD: Hodan
et al., ECCVW 2016 and ECCV 2018, in BOP 2019's form (step cost, missing depth counted
visible). Proj2D:
Brachmann et al., CVPR 2016. AUC over 0 to 10 cm: Xiang et al. (PoseCNN), RSS 2018.
Model points are the mesh vertices; the diameter is their maximum pairwise distance, not the
box diagonal.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.distance import pdist

from geometry import check_intrinsics, check_number, rotation_angle_deg
from perception.exceptions import InvalidInputError

__all__ = [
    "add",
    "adds",
    "add_up_to",
    "mssd",
    "mspd",
    "vsd",
    "proj2d",
    "rotation_error_deg",
    "translation_error_cm",
    "diameter",
    "auc",
    "accuracy",
    "add_01d",
    "add_or_adds",
    "proj2d_5px",
]


def _points(pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InvalidInputError(f"model points must be [N>=1, 3], got {pts.shape}")
    if not np.isfinite(pts).all():
        raise InvalidInputError("model points hold NaN or inf")
    return pts


def _broadcast_shape(name_a: str, a: np.ndarray, name_b: str, b: np.ndarray) -> tuple:
    """The shape a and b broadcast to; InvalidInputError naming both where they do not."""
    try:
        return np.broadcast_shapes(a.shape, b.shape)
    except ValueError:
        raise InvalidInputError(
            f"{name_a} {a.shape} and {name_b} {b.shape} do not match: pass one per query "
            "(or one of them for all)"
        ) from None


def _check_rotations(R: np.ndarray, name: str) -> None:
    """Raises unless every R [..., 3, 3] is a rotation (orthonormal within 1e-3, det > 0)."""
    RtR = np.einsum("...ji,...jk->...ik", R, R)
    ortho = float(np.abs(RtR - np.eye(3)).max(initial=0.0))
    if not ortho <= 1e-3 or (np.linalg.det(R) <= 0).any():
        raise InvalidInputError(
            f"{name} must hold rotation matrices (orthonormal, det +1), got max |R^T R - I| = "
            f"{ortho:.3g} and det {np.linalg.det(R).min(initial=np.inf):.3g}"
        )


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
    _broadcast_shape("T_gt", T_gt, "T_est", T_est)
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


def add_up_to(
    pts: np.ndarray, T_gt: np.ndarray, T_est: np.ndarray | None, symmetries: np.ndarray
) -> np.ndarray:
    """ADD [...] (metres) up to the object's discrete symmetries: the least ADD of T_est
    against T_gt @ S over symmetries S = T_obj_obj' [S, 4, 4] (identity among them), as the
    BOP benchmark scores a pose of an object whose shape and appearance are unchanged by S
    (a plain box turned half a turn). With the identity alone it is ADD."""
    S = np.asarray(symmetries, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(S) == 0 or not np.isfinite(S).all():
        raise InvalidInputError(f"symmetries must be finite [S>=1, 4, 4], got {S.shape}")
    _check_rotations(S[:, :3, :3], "symmetries")
    T_gt = np.asarray(T_gt, dtype=np.float64)
    per = [add(pts, T_gt @ s, T_est) for s in S]
    return np.min(np.stack(per), axis=0)


def _symmetries(symmetries: np.ndarray | None) -> np.ndarray:
    """Symmetry transforms [S, 4, 4] checked (None: the identity alone)."""
    if symmetries is None:
        return np.eye(4)[None]
    S = np.asarray(symmetries, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(S) == 0 or not np.isfinite(S).all():
        raise InvalidInputError(f"symmetries must be finite [S>=1, 4, 4], got {S.shape}")
    _check_rotations(S[:, :3, :3], "symmetries")
    return S


def _max_over_points_min_over_symmetries(
    pts: np.ndarray,
    T_gt: np.ndarray,
    T_est: np.ndarray,
    S: np.ndarray,
    to_image,  # noqa: ANN001 (points [..., N, 3] in the camera -> [..., N, k])
) -> np.ndarray:
    """min over S of max over points of |to_image(T_est p) - to_image(T_gt S p)|, [...]."""
    est = to_image(_apply(T_est, pts))[..., None, :, :]  # [..., 1, N, k]
    best = np.full(T_gt.shape[:-2], np.inf)
    for i in range(0, len(S), 64):  # chunks bound the memory of [..., 64, N, k]
        T_sym = T_gt[..., None, :, :] @ S[i : i + 64]  # [..., s, 4, 4]
        gt = to_image(_apply(T_sym, pts))
        e = np.linalg.norm(est - gt, axis=-1).max(axis=-1)
        best = np.minimum(best, e.min(axis=-1))
    return best


def mssd(
    pts: np.ndarray,
    T_gt: np.ndarray,
    T_est: np.ndarray | None,
    symmetries: np.ndarray | None = None,
) -> np.ndarray:
    """MSSD [...] (metres): the Maximum Symmetry-aware Surface Distance, the least over the
    symmetries S = T_obj_obj' [S, 4, 4] (identity among them; None: the identity alone) of
    the largest distance between a model point pts [N, 3] under T_est and under T_gt @ S.
    BOP scores it in mm against 0.05..0.5 of the diameter (2019) or 2..20 mm (2024).
    T_gt, T_est: [..., 4, 4] (broadcast); None or NaN in T_est gives inf."""
    pts = _points(pts)
    S = _symmetries(symmetries)
    T_gt, T_est, failed = _poses(T_gt, T_est)
    e = _max_over_points_min_over_symmetries(pts, T_gt, T_est, S, lambda p: p)
    return np.where(failed, np.inf, e)


def mspd(
    pts: np.ndarray,
    K: np.ndarray,
    T_gt: np.ndarray,
    T_est: np.ndarray | None,
    symmetries: np.ndarray | None = None,
) -> np.ndarray:
    """MSPD [...] (pixels): the Maximum Symmetry-aware Projection Distance, as `mssd` with
    the model points projected by K [3, 3] (distances in the image). BOP normalises it to a
    640-pixel-wide image (`perception.bop.scores`) and scores it against 5..50 px. As in
    bop_toolkit, points behind the camera are projected as they come (no special case)."""
    pts = _points(pts)
    K = check_intrinsics(K, InvalidInputError)
    S = _symmetries(symmetries)
    T_gt, T_est, failed = _poses(T_gt, T_est)

    def uv(p: np.ndarray) -> np.ndarray:
        q = p @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            return q[..., :2] / q[..., 2:3]

    with np.errstate(invalid="ignore"):
        e = _max_over_points_min_over_symmetries(pts, T_gt, T_est, S, uv)
    return np.where(failed | np.isnan(e), np.inf, e)


def _distance_image(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance from the camera centre [H, W] of depth along the optical axis [H, W]."""
    h, w = depth.shape
    u = (np.arange(w) - K[0, 2]) / K[0, 0]
    v = (np.arange(h) - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)


def vsd(
    depth_test: np.ndarray,
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    K: np.ndarray,
    diameter_m: float,
    taus: np.ndarray,
    delta_m: float = 0.015,
) -> np.ndarray:
    """VSD [T] (in [0, 1], one per tolerance tau): the share of the union of the object's
    visible surfaces under the estimate and the truth where they disagree.

    depth_test [H, W]: the test image's depth (metres, 0: no reading); depth_est, depth_gt
    [H, W]: the model rendered alone at the estimated and the true pose (0: not the
    object); K [3, 3]. A pixel of a render is visible where it lies at most delta_m behind
    the test depth or the test has no reading there (BOP 2019's visibility); the estimate is
    also visible where the truth is. Per tau (a share of the diameter): the intersection's
    pixels whose distances differ by tau x diameter or more, plus the pixels in one visible
    surface only, over the union; 1 where the union is empty."""
    K = check_intrinsics(K, InvalidInputError)
    d_test, d_est, d_gt = (np.asarray(d, np.float64) for d in (depth_test, depth_est, depth_gt))
    if not (d_test.ndim == 2 and d_test.shape == d_est.shape == d_gt.shape):
        raise InvalidInputError(
            f"depths must be three [H, W] of one size, got {d_test.shape}, {d_est.shape}, "
            f"{d_gt.shape}"
        )
    check_number(diameter_m, "diameter_m", 0, low_open=True, error=InvalidInputError)
    taus = np.asarray(taus, np.float64).reshape(-1)
    t, e, g = (_distance_image(np.nan_to_num(d), K) for d in (d_test, d_est, d_gt))
    visib_gt = ((g - t <= delta_m) | (t == 0)) & (g > 0)
    visib_est = (((e - t <= delta_m) | (t == 0)) & (e > 0)) | (visib_gt & (e > 0))
    inter = visib_gt & visib_est
    union = int((visib_gt | visib_est).sum())
    if union == 0:
        return np.ones(len(taus))
    comp = union - int(inter.sum())
    dists = np.abs(g[inter] - e[inter]) / diameter_m
    return np.array([(int((dists >= tau).sum()) + comp) / union for tau in taus])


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
    under T_gt and T_est. Points behind the camera under T_est make the error inf, and so do
    points behind it under T_gt (their projection is undefined); T_gt with every point behind
    the camera raises InvalidInputError (poses use OpenCV axes: z forward)."""
    pts = _points(pts)
    K = check_intrinsics(K, InvalidInputError)
    T_gt, T_est, failed = _poses(T_gt, T_est)

    def uv(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = _apply(T, pts) @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            front = p[..., 2] > 0
            return p[..., :2] / p[..., 2:3], front.all(axis=-1), front.any(axis=-1)

    (uv_gt, gt_front, gt_any), (uv_est, front, _) = uv(T_gt), uv(T_est)
    if not gt_any.all():
        raise InvalidInputError(
            "T_gt puts every model point behind the camera; poses must be T_cam_obj in OpenCV "
            "axes (x right, y down, z forward), not OpenGL's (z backward)"
        )
    d = np.linalg.norm(uv_gt - uv_est, axis=-1).mean(axis=-1)
    return np.where(failed | ~front | ~gt_front, np.inf, d)


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray | None) -> np.ndarray:
    """Geodesic rotation error [...] (degrees) between rotations [..., 3, 3], or between the
    rotation blocks of poses [..., 4, 4] (both of one kind). None or NaN in R_est gives inf;
    a matrix that is no rotation raises InvalidInputError."""
    R_gt = np.asarray(R_gt, dtype=np.float64)
    R_est = np.full(R_gt.shape, np.nan) if R_est is None else np.asarray(R_est, dtype=np.float64)
    if R_gt.shape[-2:] not in ((3, 3), (4, 4)) or R_est.shape[-2:] != R_gt.shape[-2:]:
        raise InvalidInputError(
            "rotation_error_deg needs two rotations [..., 3, 3] or two poses [..., 4, 4], got "
            f"{R_gt.shape} and {R_est.shape}"
        )
    _broadcast_shape("R_gt", R_gt, "R_est", R_est)
    R_gt, R_est = R_gt[..., :3, :3], R_est[..., :3, :3]
    if not np.isfinite(R_gt).all():
        raise InvalidInputError("R_gt holds NaN or inf")
    _check_rotations(R_gt, "R_gt")
    failed = ~np.isfinite(R_est).all(axis=(-2, -1))
    R_est = np.where(failed[..., None, None], np.eye(3), R_est)
    _check_rotations(R_est, "R_est")
    return np.where(failed, np.inf, rotation_angle_deg(R_gt, R_est))


def translation_error_cm(t_gt: np.ndarray, t_est: np.ndarray | None) -> np.ndarray:
    """Translation error [...] (centimetres) between translations [..., 3] in metres.
    None or NaN in t_est gives inf."""
    t_gt = np.asarray(t_gt, dtype=np.float64)
    t_est = np.full(t_gt.shape, np.nan) if t_est is None else np.asarray(t_est, dtype=np.float64)
    if t_gt.shape[-1:] != (3,) or t_est.shape[-1:] != (3,):
        raise InvalidInputError(
            f"translations must be [..., 3] metres, got {t_gt.shape} and {t_est.shape}"
        )
    _broadcast_shape("t_gt", t_gt, "t_est", t_est)
    if not np.isfinite(t_gt).all():
        raise InvalidInputError("t_gt holds NaN or inf")
    d = 100.0 * np.linalg.norm(t_gt - t_est, axis=-1)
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


def _errors(errors: np.ndarray, what: str) -> np.ndarray:
    """errors [N] as float64: at least one, no NaN (a failure is inf)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if len(e) == 0:
        raise InvalidInputError(f"{what} needs at least one error")
    if np.isnan(e).any():
        raise InvalidInputError("errors hold NaN: mark failures with inf")
    return e


def auc(errors_m: np.ndarray, max_m: float = 0.1) -> float:
    """Area under the accuracy-threshold curve for thresholds 0..max_m, normalised to [0, 1].

    Exact integral of the step curve: each error e contributes max(0, 1 - e / max_m); inf
    (a failure) contributes 0. errors_m: [N] metres; max_m finite > 0.
    """
    e = _errors(errors_m, "auc")
    check_number(max_m, "max_m", 0, low_open=True, what="a threshold (m)", error=InvalidInputError)
    return float(np.clip(1.0 - e / max_m, 0.0, 1.0).mean())


def accuracy(errors: np.ndarray, threshold: float | np.ndarray) -> float:
    """Fraction of errors [N] strictly below `threshold` (scalar or [N]); inf never passes,
    NaN is refused (mark failures with inf)."""
    e = _errors(errors, "accuracy")
    thr = np.asarray(threshold, dtype=np.float64)
    if thr.shape not in ((), (1,), (len(e),)):
        raise InvalidInputError(
            f"threshold must be a scalar or one per error ({len(e)}), got shape {thr.shape}"
        )
    if np.isnan(thr).any():
        raise InvalidInputError("threshold holds NaN")
    return float((e < thr).mean())


def add_01d(errors_m: np.ndarray, diameter_m: float | np.ndarray) -> float:
    """ADD-0.1d (or ADD-S-0.1d with ADD-S errors): fraction of errors below 10 % of the
    diameter. errors_m [N]; diameter_m scalar or [N] (one per error's object), finite and
    >= 0 (0 where the object is unknown: its errors never pass)."""
    d = np.asarray(diameter_m, dtype=np.float64)
    if not (np.isfinite(d) & (d >= 0)).all():
        raise InvalidInputError(f"diameters must be finite and >= 0 metres, got {d}")
    return accuracy(errors_m, 0.1 * d)


def add_or_adds(
    add_errors_m: np.ndarray, adds_errors_m: np.ndarray, symmetric: bool | np.ndarray
) -> np.ndarray:
    """ADD(-S) errors [N]: ADD-S where the object is flagged symmetric, else ADD.
    symmetric: one flag, or one per error [N]."""
    e_add, e_adds = np.asarray(add_errors_m), np.asarray(adds_errors_m)
    sym = np.asarray(symmetric, dtype=bool)
    if e_add.shape != e_adds.shape or sym.shape not in ((), e_add.shape):
        raise InvalidInputError(
            f"ADD errors {e_add.shape}, ADD-S errors {e_adds.shape} and symmetric flags "
            f"{sym.shape} must match (one per query; one flag may serve all)"
        )
    return np.where(sym, e_adds, e_add)


def proj2d_5px(errors_px: np.ndarray) -> float:
    """Proj2D@5px: fraction of Proj2D errors [N] below 5 pixels."""
    return accuracy(errors_px, 5.0)
