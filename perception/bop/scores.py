"""BOP's pose scores over many estimates: recall at BOP's thresholds and the average recall
(AR) of the BOP Challenge 2019 (Hodan et al., ECCVW 2020) and BOP 2024's MSSD at absolute
thresholds (bop_toolkit scripts/eval_bop19_pose.py and eval_bop24_pose.py).

- MSSD (BOP 2019): correct below th x diameter, th = 0.05, 0.10, ..., 0.50.
- MSSD (BOP 2024, absolute): correct below th mm, th = 2, 4, ..., 20.
- MSPD: the error scaled to a 640-pixel-wide image (x 640 / width), correct below
  th px, th = 5, 10, ..., 50.
- VSD (BOP 2019): per misalignment tolerance tau = 0.05, ..., 0.50 of the diameter (delta
  15 mm), correct below th = 0.05, ..., 0.50; AR_VSD averages over every (tau, th).
- Recall at a threshold: the share of the ground-truth instances whose estimate's error is
  strictly below it (a missing or failed estimate is an infinite error); AR of an error: the
  mean recall over its thresholds; `AR` (BOP 2019's): the mean of AR_VSD, AR_MSSD and AR_MSPD
  where VSD was computed (it needs a depth render of the model per estimate);
  `AR_MSSD_MSPD`: the mean of the two others, always.
- Instances visible less than `min_visib` (0.1 in BOP 2019's test targets) are not counted.

One estimate per ground-truth instance: boxgrasp's records are per (target, estimator), so
BOP's greedy matching of several estimates to several instances of one object reduces to
taking the one estimate (the highest-scored one where a results file holds several).
"""

from __future__ import annotations

import numpy as np

from perception.exceptions import InvalidInputError

__all__ = [
    "MSSD_TH_REL",
    "MSSD_TH_MM_BOP24",
    "MSPD_TH_PX",
    "VSD_TAUS",
    "VSD_TH",
    "VSD_DELTA_M",
    "recall_curve",
    "average_recall",
    "bop_scores",
]

MSSD_TH_REL = tuple(round(0.05 * k, 2) for k in range(1, 11))  # x diameter
MSSD_TH_MM_BOP24 = tuple(float(k) for k in range(2, 21, 2))  # mm
MSPD_TH_PX = tuple(float(k) for k in range(5, 51, 5))  # px at 640 wide
VSD_TAUS = MSSD_TH_REL  # x diameter
VSD_TH = MSSD_TH_REL
VSD_DELTA_M = 0.015


def recall_curve(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Recall [T] at each threshold: the share of errors [N] strictly below it. thresholds
    [T] (one set for all) or [N, T] (per error, as MSSD's diameters make them). inf never
    passes; NaN is refused."""
    e = np.asarray(errors, np.float64).reshape(-1)
    th = np.asarray(thresholds, np.float64)
    if len(e) == 0:
        raise InvalidInputError("recall needs at least one error")
    if np.isnan(e).any() or np.isnan(th).any():
        raise InvalidInputError("errors or thresholds hold NaN: mark failures with inf")
    if th.ndim == 1:
        th = np.broadcast_to(th, (len(e), len(th)))
    if th.shape[0] != len(e) or th.ndim != 2:
        raise InvalidInputError(f"thresholds must be [T] or [{len(e)}, T], got {th.shape}")
    return (e[:, None] < th).mean(axis=0)


def average_recall(errors: np.ndarray, thresholds: np.ndarray) -> float:
    """The mean over thresholds of `recall_curve(errors, thresholds)`."""
    return float(recall_curve(errors, thresholds).mean())


def bop_scores(
    mssd_m: np.ndarray,
    mspd_px: np.ndarray,
    diameter_m: np.ndarray,
    image_width: np.ndarray | int,
    visib_fract: np.ndarray | None = None,
    *,
    vsd_errors: np.ndarray | None = None,
    min_visib: float = 0.1,
) -> dict[str, float | int]:
    """BOP's scores of N estimates (module docstring): AR_MSSD, AR_MSPD, AR_MSSD_MSPD (their
    mean), AR_MSSD_bop24 (absolute thresholds) and n (instances counted).

    mssd_m [N] metres, mspd_px [N] pixels (inf: no estimate), diameter_m [N] (or one),
    image_width [N] (or one) pixels, visib_fract [N] or None (count all), vsd_errors
    [N, len(VSD_TAUS)] or None (then no AR_VSD or AR). With no instance left every score is
    NaN and n is 0."""
    e_s = np.asarray(mssd_m, np.float64).reshape(-1)
    e_p = np.asarray(mspd_px, np.float64).reshape(-1)
    n = len(e_s)
    d = np.broadcast_to(np.asarray(diameter_m, np.float64), (n,))
    w = np.broadcast_to(np.asarray(image_width, np.float64), (n,))
    if len(e_p) != n:
        raise InvalidInputError(f"{n} MSSD errors but {len(e_p)} MSPD errors")
    if not (np.isfinite(d).all() and (d > 0).all() and (w > 0).all()):
        raise InvalidInputError("diameters and image widths must be finite and > 0")
    keep = np.ones(n, bool)
    if visib_fract is not None:
        v = np.asarray(visib_fract, np.float64).reshape(-1)
        if len(v) != n:
            raise InvalidInputError(f"{n} errors but {len(v)} visible fractions")
        keep = v >= min_visib
    if not keep.any():
        nan = float("nan")
        return {"AR_MSSD": nan, "AR_MSPD": nan, "AR_MSSD_MSPD": nan, "AR_MSSD_bop24": nan, "n": 0}
    e_s, e_p, d, w = e_s[keep], e_p[keep], d[keep], w[keep]
    out: dict[str, float | int] = {}
    if vsd_errors is not None:
        e_v = np.asarray(vsd_errors, np.float64)
        if e_v.shape != (n, len(VSD_TAUS)):
            raise InvalidInputError(f"vsd_errors must be [{n}, {len(VSD_TAUS)}], got {e_v.shape}")
        e_v = e_v[keep]
        out["AR_VSD"] = float(np.mean([average_recall(e_v[:, k], np.asarray(VSD_TH))
                                       for k in range(len(VSD_TAUS))]))  # fmt: skip
    ar_mssd = average_recall(e_s, d[:, None] * np.asarray(MSSD_TH_REL))
    ar_mspd = average_recall(e_p * 640.0 / w, np.asarray(MSPD_TH_PX))
    ar_24 = average_recall(e_s * 1e3, np.asarray(MSSD_TH_MM_BOP24))
    if "AR_VSD" in out:
        out["AR"] = (out["AR_VSD"] + ar_mssd + ar_mspd) / 3.0
    return {
        "AR_MSSD": ar_mssd,
        "AR_MSPD": ar_mspd,
        "AR_MSSD_MSPD": 0.5 * (ar_mssd + ar_mspd),
        "AR_MSSD_bop24": ar_24,
        **out,
        "n": int(keep.sum()),
    }
