"""MSSD, MSPD (perception.metrics), BOP's symmetry sampling (perception.bop.models) and AR
(perception.bop.scores) against hand-computed cases and a slow loop written from
bop_toolkit's definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from perception.bop.models import model_info, symmetry_transforms
from perception.bop.scores import (
    MSSD_TH_REL,
    VSD_TAUS,
    average_recall,
    bop_scores,
    recall_curve,
)
from perception.exceptions import InvalidInputError
from perception.metrics import mspd, mssd, vsd

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
A, B, C = 0.08, 0.05, 0.03  # a box's extents (m)


def _box_pts() -> np.ndarray:
    return np.array([[sx * A / 2, sy * B / 2, sz * C / 2] for sx in (-1, 1) for sy in (-1, 1)
                     for sz in (-1, 1)])  # fmt: skip


def _T(R: np.ndarray | None = None, t=(0.0, 0.0, 0.6)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R is None else R
    T[:3, 3] = t
    return T


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _cylinder() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.03, height=0.1, sections=48)


def test_a_box_s_half_turn_is_its_diagonal_without_the_symmetry_and_zero_with_it():
    pts = _box_pts()
    T_gt, T_est = _T(), _T(_rz(180.0))
    assert mssd(pts, T_gt, T_est) == pytest.approx(math.hypot(A, B), abs=1e-12)
    # nearest vertices (z = -C/2) move most in the image: 2 f |xy| / (z0 - C/2)
    want_px = 2 * 600.0 * math.hypot(A / 2, B / 2) / (0.6 - C / 2)
    assert mspd(pts, K, T_gt, T_est) == pytest.approx(want_px, abs=1e-9)
    info = model_info(pts, symmetric=False, textured=False)
    S = symmetry_transforms(info)
    assert len(S) == 4 and np.allclose(S[0], np.eye(4))  # identity and three half turns
    assert mssd(pts, T_gt, T_est, S) == pytest.approx(0.0, abs=1e-12)
    assert mspd(pts, K, T_gt, T_est, S) == pytest.approx(0.0, abs=1e-9)


def test_a_textured_box_lists_no_symmetry_and_its_info_is_in_millimetres():
    pts = _box_pts()
    info = model_info(pts, symmetric=False, textured=True)
    assert "symmetries_discrete" not in info and "symmetries_continuous" not in info
    assert info["diameter"] == pytest.approx(1e3 * math.sqrt(A * A + B * B + C * C))
    assert (info["size_x"], info["min_z"]) == (pytest.approx(80.0), pytest.approx(-15.0))
    assert len(symmetry_transforms(info)) == 1


def test_a_can_s_spin_is_scored_to_the_nearest_sampled_turn():
    can = _cylinder()
    pts = np.asarray(can.vertices)
    info = model_info(pts, symmetric=True, textured=False)
    (cont,) = info["symmetries_continuous"]
    assert np.allclose(np.abs(cont["axis"]), [0, 0, 1]) and np.allclose(cont["offset"], 0)
    S = symmetry_transforms(info)
    n = math.ceil(math.pi / 0.01)  # bop_toolkit's steps of max_sym_disc_step 0.01
    assert len(S) == n * (1 + len(info.get("symmetries_discrete", [])))
    spin = 37.0
    step = 360.0 / n
    resid = math.radians(min(abs(spin - k * step) for k in range(n + 1)))
    r = np.linalg.norm(pts[:, :2], axis=1).max()
    T_gt, T_est = _T(), _T(_rz(spin))
    assert mssd(pts, T_gt, T_est, S) == pytest.approx(2 * r * math.sin(resid / 2), abs=1e-9)
    assert mssd(pts, T_gt, T_est) == pytest.approx(2 * r * math.sin(math.radians(spin) / 2))


def test_a_translation_error_is_its_length_and_its_projection():
    pts = _box_pts()
    T_gt, T_est = _T(), _T(t=(0.01, 0.0, 0.6))
    assert mssd(pts, T_gt, T_est) == pytest.approx(0.01, abs=1e-12)
    assert mspd(pts, K, T_gt, T_est) == pytest.approx(600.0 * 0.01 / (0.6 - C / 2), abs=1e-9)


def _bop_mssd_mspd(R_e, t_e, R_g, t_g, pts, syms, K):
    """bop_toolkit's mssd and mspd as it writes them (mm, a dict per symmetry), slowly."""

    def proj(P):
        q = P @ K.T
        return q[:, :2] / q[:, 2:]

    p_e = pts @ R_e.T + t_e
    es, ps = [], []
    for s in syms:
        R_s, t_s = R_g @ s["R"], R_g @ s["t"] + t_g
        p_g = pts @ R_s.T + t_s
        es.append(max(np.linalg.norm(a - b) for a, b in zip(p_e, p_g, strict=True)))
        ps.append(max(np.linalg.norm(a - b) for a, b in zip(proj(p_e), proj(p_g), strict=True)))
    return min(es), min(ps)


def test_mssd_and_mspd_equal_bop_toolkit_s_definitions_on_random_poses():
    rng = np.random.default_rng(0)
    pts = np.asarray(_cylinder().vertices)
    info = model_info(pts, symmetric=True, textured=False)
    S = symmetry_transforms(info, max_sym_disc_step=0.1)
    syms = [{"R": s[:3, :3], "t": s[:3, 3] * 1e3} for s in S]
    for _ in range(3):
        R_g, R_e = Rotation.random(2, random_state=rng).as_matrix()
        t_g = rng.uniform([-0.1, -0.1, 0.5], [0.1, 0.1, 0.9])
        t_e = t_g + rng.normal(0, 0.02, 3)
        want_mm, want_px = _bop_mssd_mspd(R_e, t_e * 1e3, R_g, t_g * 1e3, pts * 1e3, syms, K)
        T_g, T_e = _T(R_g, t_g), _T(R_e, t_e)
        assert 1e3 * mssd(pts, T_g, T_e, S) == pytest.approx(want_mm, abs=1e-6)
        assert mspd(pts, K, T_g, T_e, S) == pytest.approx(want_px, abs=1e-6)
    # batched over poses: the same as one at a time
    T_gs = np.stack([_T(R, (0, 0, 0.7)) for R in Rotation.random(4, random_state=rng).as_matrix()])
    T_es = T_gs.copy()
    T_es[:, 0, 3] += 0.005
    one_by_one = [mssd(pts, a, b, S) for a, b in zip(T_gs, T_es, strict=True)]
    assert np.allclose(mssd(pts, T_gs, T_es, S), one_by_one)


def test_a_failed_estimate_is_an_infinite_error_and_bad_symmetries_are_refused():
    pts = _box_pts()
    assert mssd(pts, _T(), None) == np.inf and mspd(pts, K, _T(), None) == np.inf
    nan = np.full((4, 4), np.nan)
    assert mssd(pts, _T(), nan) == np.inf
    with pytest.raises(InvalidInputError, match="symmetries"):
        mssd(pts, _T(), _T(), np.eye(3)[None])
    with pytest.raises(InvalidInputError, match="rotation"):
        mssd(pts, _T(), _T(), (2 * np.eye(4))[None])


def test_recall_and_ar_at_bop_s_thresholds_by_hand():
    d = 0.1
    # 0.012 m = 0.12 d passes 0.15 .. 0.50 d: 8 of 10 thresholds; a failure passes none
    assert average_recall([0.012], d * np.asarray(MSSD_TH_REL)) == pytest.approx(0.8)
    assert average_recall([np.inf], d * np.asarray(MSSD_TH_REL)) == 0.0
    assert list(recall_curve([1.0, 3.0], [2.0, 4.0])) == [0.5, 1.0]
    assert average_recall([5.0], [5.0]) == 0.0  # strictly below, as bop_toolkit matches
    s = bop_scores(
        mssd_m=[0.012, np.inf, 0.001],
        mspd_px=[12.0, np.inf, 1.0],
        diameter_m=d,
        image_width=[640, 640, 320],
        visib_fract=[0.5, 0.5, 0.05],  # the third is under BOP 2019's 0.1: not counted
    )
    assert s["n"] == 2
    assert s["AR_MSSD"] == pytest.approx(0.4)
    assert s["AR_MSPD"] == pytest.approx(0.4)  # 12 px passes 15 .. 50: 8 of 10, then / 2
    assert s["AR_MSSD_bop24"] == pytest.approx(0.2)  # 12 mm passes 14 .. 20 mm: 4 / 10, / 2
    assert s["AR_MSSD_MSPD"] == pytest.approx(0.4)
    # an MSPD on a 320-wide image counts double
    assert bop_scores([0.0], [4.0], d, 320)["AR_MSPD"] == pytest.approx(0.9)
    with pytest.raises(InvalidInputError, match="NaN"):
        recall_curve([np.nan], [1.0])


def _plate(z: float, u0: int, size: int = 10, hw=(48, 64)) -> np.ndarray:
    d = np.zeros(hw)
    d[19 : 19 + size, u0 : u0 + size] = z
    return d


K_SMALL = np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]])


def test_vsd_of_a_plate_pushed_back_by_a_tenth_of_its_diameter_by_hand():
    gt = _plate(0.5, 27)
    est = _plate(0.51, 27)  # 10 mm behind: still visible (delta 15 mm)
    taus = np.asarray(VSD_TAUS)
    e = vsd(gt, est, gt, K_SMALL, 0.1, taus)
    # distances differ by 0.01 m x (ray factor >= 1) = 0.1+ diameters: wrong for tau <= 0.1
    assert list(e) == [1.0, 1.0] + [0.0] * 8
    assert list(vsd(gt, gt, gt, K_SMALL, 0.1, taus)) == [0.0] * 10


def test_vsd_of_a_plate_moved_half_its_width_sideways_by_hand():
    gt = _plate(0.5, 27)
    est = _plate(0.5, 32)  # half of the 10 columns overlap
    e = vsd(gt, est, gt, K_SMALL, 0.1, [0.5])
    # union 15 x 10 px, intersection 5 x 10: (0 + 100) / 150
    assert e[0] == pytest.approx(100 / 150)
    # where the scene's depth hides the estimate (an occluder 5 cm in front) it is not seen
    scene = gt.copy()
    scene[19:29, 37:42] = 0.45
    assert vsd(scene, est, gt, K_SMALL, 0.1, [0.5])[0] == pytest.approx(50 / 100)
    assert vsd(gt, np.zeros_like(gt), np.zeros_like(gt), K_SMALL, 0.1, [0.5])[0] == 1.0


def test_ar_over_vsd_mssd_and_mspd():
    s = bop_scores([0.0], [0.0], 0.1, 640, vsd_errors=[[0.2] * 10])
    # 0.2 passes th 0.25 .. 0.5: 6 of 10, for every tau
    assert s["AR_VSD"] == pytest.approx(0.6)
    assert s["AR"] == pytest.approx((0.6 + 1.0 + 1.0) / 3)
    assert "AR" not in bop_scores([0.0], [0.0], 0.1, 640)
