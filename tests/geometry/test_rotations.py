"""Quaternions in MuJoCo's order, axis-angle, and the geodesic angle."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry import (
    matrix_from_quat,
    quat_from_matrix,
    rodrigues,
    rotation_angle,
    rotation_angle_deg,
)


def test_quaternions_are_wxyz_and_round_trip_through_matrices() -> None:
    rot = Rotation.random(20, random_state=1)
    for R, xyzw in zip(rot.as_matrix(), rot.as_quat(), strict=True):
        q = quat_from_matrix(R)
        wxyz = np.roll(xyzw, 1)
        np.testing.assert_allclose(q * np.sign(q[0]), wxyz * np.sign(wxyz[0]), atol=1e-12)
        np.testing.assert_allclose(matrix_from_quat(q), R, atol=1e-12)


def test_rotation_angle_is_the_axis_angle_norm_and_symmetric() -> None:
    rng = np.random.default_rng(2)
    w = rng.normal(size=(50, 3))
    w *= (rng.uniform(0, np.pi, 50) / np.linalg.norm(w, axis=1))[:, None]
    Ra = Rotation.random(50, random_state=3).as_matrix()
    Rb = Ra @ rodrigues(w)
    np.testing.assert_allclose(rotation_angle(Ra, Rb), np.linalg.norm(w, axis=1), atol=1e-6)
    np.testing.assert_array_equal(rotation_angle(Ra, Rb), rotation_angle(Rb, Ra))
    np.testing.assert_allclose(rodrigues(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    assert rotation_angle_deg(np.eye(3), np.diag([1.0, -1.0, -1.0])) == pytest.approx(180.0)
