"""Rigid transforms and look-at: inverses, composition, the OpenCV camera axes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry import compose, invert, look_at, make_T, transform


def _random_T(rng: np.random.Generator) -> np.ndarray:
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))


def test_invert_and_compose_give_the_identity_and_map_points_through_frames() -> None:
    rng = np.random.default_rng(0)
    T_a_b, T_b_c = _random_T(rng), _random_T(rng)
    np.testing.assert_allclose(compose(T_a_b, invert(T_a_b)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(compose(invert(T_a_b), T_a_b), np.eye(4), atol=1e-12)
    xyz_c = rng.normal(size=(5, 3))
    via_b = transform(T_a_b, transform(T_b_c, xyz_c))
    np.testing.assert_allclose(transform(compose(T_a_b, T_b_c), xyz_c), via_b, atol=1e-12)
    np.testing.assert_array_equal(compose(), np.eye(4))


def test_look_at_points_z_at_the_target_and_image_up_along_world_up() -> None:
    eye, target = np.array([1.0, -0.5, 0.8]), np.array([0.2, 0.1, 0.0])
    T = look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], (target - eye) / np.linalg.norm(target - eye))
    assert R[:, 1] @ np.array([0.0, 0.0, 1.0]) < 0  # OpenCV y is down: world up is -y
    np.testing.assert_array_equal(T[:3, 3], eye)


def test_look_at_straight_down_the_up_axis_still_gives_a_rotation() -> None:
    T = look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0])
