"""Pose from 2D-3D correspondences: PnP on the 8 box corners, PnP-RANSAC on many matches.

Every result is checked before it is returned: finite, all used points in front of the camera,
reprojection error within bounds. A pose that fails a check is reported as a failure with a
reason, never returned. Intrinsics may be a crop's (`perception.crop.crop_intrinsics`): the
camera frame is the same, so the pose is valid in the full image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geometry import check_int, check_intrinsics, check_number, make_T
from perception.exceptions import InvalidInputError

__all__ = ["PnPResult", "solve_pnp", "solve_pnp_ransac", "MIN_DEPTH_M"]

MIN_DEPTH_M = 1e-3  # a point closer than this to the camera plane counts as behind it
_REL_REPROJ = 0.25  # default bound on the mean reprojection error / 2D point spread


@dataclass(frozen=True, eq=False)
class PnPResult:
    """Outcome of PnP: a valid `T_cam_obj` [4, 4], or None with a `failure` reason.

    reproj_error_px: mean reprojection error over the inliers (inf on failure);
    inliers: indices [M] of the correspondences the pose explains (all of them for plain PnP).
    """

    T_cam_obj: np.ndarray | None
    reproj_error_px: float
    inliers: np.ndarray
    failure: str | None = None

    @property
    def ok(self) -> bool:
        """True when a valid pose was found."""
        return self.failure is None

    @classmethod
    def failed(cls, reason: str) -> PnPResult:
        """A failure with `reason`."""
        return cls(None, float("inf"), np.zeros(0, dtype=np.int64), reason)


def _check_inputs(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, min_points: int) -> tuple:
    xyz = np.asarray(xyz, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InvalidInputError(f"xyz must be [N, 3] object points, got {xyz.shape}")
    if uv.shape != (len(xyz), 2):
        raise InvalidInputError(f"uv must be [{len(xyz)}, 2] pixels to match xyz, got {uv.shape}")
    K = check_intrinsics(K, InvalidInputError)
    for name, a in (("xyz", xyz), ("uv", uv)):
        if not np.isfinite(a).all():
            raise InvalidInputError(f"{name} holds NaN or inf; drop those correspondences first")
    if len(xyz) < min_points:
        raise InvalidInputError(f"PnP needs at least {min_points} correspondences, got {len(xyz)}")
    return xyz, uv, K


def _reprojection(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple:
    """Per-point reprojection error [N] (px) and depths [N] (m) under pose T."""
    p = xyz @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    proj = p @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - uv, axis=1)
    return np.where(z > MIN_DEPTH_M, err, np.inf), z


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


def _validate(
    xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, T: np.ndarray, max_reproj_px: float
) -> tuple[float, str | None]:
    if not np.isfinite(T).all():
        return float("inf"), "PnP gave a non-finite pose"
    err, z = _reprojection(xyz, uv, K, T)
    if (z <= MIN_DEPTH_M).any():
        return float("inf"), f"{int((z <= MIN_DEPTH_M).sum())} points behind the camera"
    mean_err = float(err.mean())
    if not mean_err <= max_reproj_px:
        return mean_err, f"reprojection error {mean_err:.2f} px above {max_reproj_px:.2f} px"
    return mean_err, None


def _default_bound(uv: np.ndarray) -> float:
    spread = float(np.sqrt(((uv - uv.mean(axis=0)) ** 2).sum(axis=1).mean()))
    return max(_REL_REPROJ * spread, 1.0)


def solve_pnp(
    xyz: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    *,
    refine: bool = True,
    max_reproj_px: float | None = None,
) -> PnPResult:
    """Pose T_cam_obj from N >= 4 correspondences xyz [N, 3] (m) <-> uv [N, 2] (px), e.g. the
    8 box corners.

    Runs SQPNP and ITERATIVE (from EPnP), refines each with Levenberg-Marquardt and keeps the
    one with the smaller reprojection error. max_reproj_px bounds the mean reprojection error
    of a valid pose (default: a quarter of the RMS spread of uv about its mean, at least 1 px).
    Raises InvalidInputError on NaN/inf, wrong shapes, K that is not pinhole intrinsics, or a
    max_reproj_px that is not > 0.
    """
    xyz, uv, K = _check_inputs(xyz, uv, K, min_points=4)
    if max_reproj_px is not None and not max_reproj_px > 0:  # also refuses NaN
        raise InvalidInputError(
            f"max_reproj_px must be > 0 pixels (or None for the default), got {max_reproj_px}"
        )
    bound = _default_bound(uv) if max_reproj_px is None else float(max_reproj_px)
    if np.ptp(uv, axis=0).max() < 1e-6:
        return PnPResult.failed("all 2D points coincide")
    best, best_err, reasons = None, float("inf"), []
    for flag in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_ITERATIVE):
        try:
            ok, rvec, tvec = cv2.solvePnP(xyz, uv, K, None, flags=flag)
            if ok and refine:
                rvec, tvec = cv2.solvePnPRefineLM(xyz, uv, K, None, rvec, tvec)
        except cv2.error as exc:
            reasons.append(f"cv2: {str(exc).strip().splitlines()[-1]}")
            continue
        if not ok:
            reasons.append("cv2.solvePnP found no solution")
            continue
        T = _pose(rvec, tvec)
        err, reason = _validate(xyz, uv, K, T, bound)
        if reason is not None:
            reasons.append(reason)
        elif err < best_err:
            best, best_err = T, err
    if best is None:
        return PnPResult.failed("; ".join(dict.fromkeys(reasons)) or "no solution")
    return PnPResult(best, best_err, np.arange(len(xyz)))


def _local_optimisation(
    xyz: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    rvec: np.ndarray,
    tvec: np.ndarray,
    inl: np.ndarray,
    thr: float,
    rounds: int = 5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refit on the inliers and re-collect them while the MSAC score improves (LO-RANSAC,
    Chum et al. 2003; MSAC: Torr and Zisserman 2000). A minimal-sample pose is noisy, and
    with near-planar points a pose that counts as many inliers can still be the wrong one of
    the two planar solutions; scoring by truncated squared error and trying a global SQPNP
    solve on the inliers beside the local Levenberg-Marquardt refinement avoids both."""

    def score(r: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray]:
        err, _ = _reprojection(xyz, uv, K, _pose(r, t))
        return float(np.minimum(err, thr) ** 2 @ np.ones(len(err))), np.flatnonzero(err < thr)

    best_score, _ = score(rvec, tvec)
    best = (rvec, tvec, inl)
    for _ in range(rounds):
        rvec, tvec, inl = best
        if len(inl) < 4:
            break
        candidates = []
        try:
            candidates.append(
                cv2.solvePnPRefineLM(xyz[inl], uv[inl], K, None, rvec.copy(), tvec.copy())
            )
            ok, r2, t2 = cv2.solvePnP(xyz[inl], uv[inl], K, None, flags=cv2.SOLVEPNP_SQPNP)
            if ok:
                candidates.append(cv2.solvePnPRefineLM(xyz[inl], uv[inl], K, None, r2, t2))
        except cv2.error:
            pass  # degenerate inlier set (e.g. all points nearly equal): keep what we have
        improved = False
        for r, t in candidates:
            sc, new = score(r, t)
            if sc < best_score - 1e-9:
                best_score, best, improved = sc, (r, t, new), True
        if not improved:
            break
    return best


def solve_pnp_ransac(
    xyz: np.ndarray,
    uv: np.ndarray,
    K: np.ndarray,
    *,
    reproj_px: float = 4.0,
    iterations: int = 1000,
    confidence: float = 0.999,
    min_inliers: int = 8,
    method: int = cv2.SOLVEPNP_SQPNP,
    refine: bool = True,
) -> PnPResult:
    """Robust pose from many noisy correspondences xyz [N, 3] <-> uv [N, 2] (N >= 4).

    cv2.solvePnPRansac with inlier threshold `reproj_px`, then Levenberg-Marquardt on the
    inliers with local optimisation (refit, re-collect inliers, repeat). Fails when fewer
    than `min_inliers` agree. Raises InvalidInputError on NaN/inf, wrong shapes, or settings
    out of range (reproj_px finite > 0, iterations >= 1, confidence in (0, 1)).
    """
    xyz, uv, K = _check_inputs(xyz, uv, K, min_points=4)
    check_number(
        reproj_px, "reproj_px", 0, low_open=True, what="a threshold (px)", error=InvalidInputError
    )
    check_int(iterations, "iterations", 1, error=InvalidInputError)
    check_number(
        confidence, "confidence", 0, 1, low_open=True, high_open=True, error=InvalidInputError
    )
    if len(xyz) < min_inliers:
        return PnPResult.failed(f"{len(xyz)} correspondences, fewer than {min_inliers} needed")
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            xyz,
            uv,
            K,
            None,
            iterationsCount=int(iterations),
            reprojectionError=float(reproj_px),
            confidence=float(confidence),
            flags=method,
        )
    except cv2.error as exc:
        return PnPResult.failed(f"cv2: {str(exc).strip().splitlines()[-1]}")
    if not ok or inl is None or len(inl) < min_inliers:
        n = 0 if inl is None else len(inl)
        return PnPResult.failed(f"RANSAC found {n} inliers, fewer than {min_inliers} needed")
    inl = inl.reshape(-1)
    if refine:
        rvec, tvec, inl = _local_optimisation(xyz, uv, K, rvec, tvec, inl, float(reproj_px))
        if len(inl) < min_inliers:
            return PnPResult.failed(f"{len(inl)} inliers after refinement, below {min_inliers}")
    T = _pose(rvec, tvec)
    err, reason = _validate(xyz[inl], uv[inl], K, T, float(reproj_px))
    if reason is not None:
        return PnPResult.failed(reason)
    return PnPResult(T, err, inl.astype(np.int64))
