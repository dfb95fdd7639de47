import numpy as np
import pytest

from geometry import invert, look_at, project
from perception.box import Box3D
from perception.exceptions import InvalidInputError
from perception.metrics import add, rotation_error_deg
from perception.pnp import solve_pnp, solve_pnp_ransac

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
BOX = Box3D([-0.04, -0.03, -0.06], [0.04, 0.03, 0.06])


def _random_pose(rng):
    eye = rng.normal(size=3)
    eye *= rng.uniform(0.4, 0.9) / np.linalg.norm(eye)
    return invert(look_at(eye, rng.normal(0, 0.03, 3), up=rng.normal(size=3)))


def test_pnp_recovers_exact_pose_from_exact_corners():
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = _random_pose(rng)
        res = solve_pnp(BOX.corners(), project(K, T, BOX.corners()), K)
        assert res.ok, res.failure
        np.testing.assert_allclose(res.T_cam_obj, T, atol=1e-6)
        assert res.reproj_error_px < 1e-6


def test_pnp_degrades_gracefully_with_pixel_noise():
    rng = np.random.default_rng(1)
    median_add = []
    for sigma in (0.5, 1.0, 2.0, 4.0):
        errs = []
        for _ in range(60):
            T = _random_pose(rng)
            uv = project(K, T, BOX.corners()) + rng.normal(0, sigma, (8, 2))
            res = solve_pnp(BOX.corners(), uv, K)
            assert res.ok, res.failure  # small noise never makes PnP fail
            errs.append(add(BOX.corners(), T, res.T_cam_obj))
        median_add.append(np.median(errs))
    # Error grows with noise, roughly in proportion, and stays bounded.
    assert all(a < b for a, b in zip(median_add, median_add[1:], strict=False))
    assert median_add[-1] < 8 * median_add[0] * 1.5
    assert median_add[0] < 0.005


def test_pnp_reports_failure_instead_of_a_garbage_pose():
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 640, (8, 2))  # corners that fit no box pose
    res = solve_pnp(BOX.corners(), uv, K, max_reproj_px=5.0)
    assert not res.ok and res.T_cam_obj is None and "reprojection" in res.failure
    res = solve_pnp(BOX.corners(), np.full((8, 2), 100.0), K)
    assert not res.ok and "coincide" in res.failure


def test_pnp_rejects_nan_input():
    uv = project(K, _random_pose(np.random.default_rng(3)), BOX.corners())
    uv[4, 1] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        solve_pnp(BOX.corners(), uv, K)
    with pytest.raises(InvalidInputError, match=r"\[8, 2\]"):
        solve_pnp(BOX.corners(), uv[:5], K)


def test_ransac_pnp_ignores_outliers():
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-0.05, 0.05, (300, 3))
    T = _random_pose(rng)
    uv = project(K, T, xyz) + rng.normal(0, 0.5, (300, 2))
    outliers = rng.random(300) < 0.4
    uv[outliers] = rng.uniform(0, 640, (int(outliers.sum()), 2))
    res = solve_pnp_ransac(xyz, uv, K, reproj_px=3.0)
    assert res.ok, res.failure
    assert rotation_error_deg(T[:3, :3], res.T_cam_obj[:3, :3]) < 1.0
    assert np.isin(np.flatnonzero(outliers), res.inliers).mean() < 0.05
    assert np.isin(np.flatnonzero(~outliers), res.inliers).mean() > 0.95
    assert solve_pnp_ransac(xyz[:5], uv[:5], K).failure is not None


def _K_with(i, j, value):
    bad = K.copy()
    bad[i, j] = value
    return bad


@pytest.mark.parametrize(
    "bad_K", [_K_with(2, 2, 0.0), _K_with(2, 0, 1e-3), _K_with(0, 0, -600.0), _K_with(1, 1, 0.0)]
)
def test_pnp_rejects_intrinsics_that_are_not_a_pinhole_camera(bad_K):
    uv = project(K, _random_pose(np.random.default_rng(5)), BOX.corners())
    with pytest.raises(InvalidInputError, match="pinhole intrinsics"):
        solve_pnp(BOX.corners(), uv, bad_K)
    with pytest.raises(InvalidInputError, match="pinhole intrinsics"):
        solve_pnp_ransac(BOX.corners(), uv, bad_K)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"confidence": 2.0}, "confidence"),
        ({"confidence": float("nan")}, "confidence"),
        ({"reproj_px": -1.0}, "reproj_px"),
        ({"reproj_px": float("nan")}, "reproj_px"),
        ({"iterations": 0}, "iterations"),
        ({"iterations": 2.5}, "iterations"),
    ],
)
def test_ransac_pnp_rejects_settings_out_of_range(kwargs, match):
    uv = project(K, _random_pose(np.random.default_rng(6)), BOX.corners())
    with pytest.raises(InvalidInputError, match=match):
        solve_pnp_ransac(BOX.corners(), uv, K, **kwargs)


@pytest.mark.parametrize("bound", [float("nan"), 0.0, -1.0])
def test_pnp_rejects_a_reprojection_bound_that_is_not_positive(bound):
    uv = project(K, _random_pose(np.random.default_rng(7)), BOX.corners())
    with pytest.raises(InvalidInputError, match="max_reproj_px"):
        solve_pnp(BOX.corners(), uv, K, max_reproj_px=bound)
