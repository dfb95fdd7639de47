import numpy as np
import pytest

from perception.box import Box3D
from perception.exceptions import InvalidInputError


def test_corners_follow_design_order():
    box = Box3D([-1.0, -2.0, -3.0], [1.0, 2.0, 3.0])
    signs = np.sign(box.corners())
    expected = [
        [-1, -1, -1], [-1, 1, -1], [1, 1, -1], [1, -1, -1],
        [-1, -1, 1], [-1, 1, 1], [1, 1, 1], [1, -1, 1],
    ]  # fmt: skip
    np.testing.assert_array_equal(signs, expected)


def test_from_points_is_tight_and_contains_every_point():
    pts = np.random.default_rng(0).normal(size=(200, 3))
    box = Box3D.from_points(pts)
    assert (pts >= box.min).all() and (pts <= box.max).all()
    np.testing.assert_allclose(box.extents, np.ptp(pts, axis=0))


def test_box_rejects_inverted_or_nan_bounds():
    with pytest.raises(InvalidInputError, match="max >= min"):
        Box3D([0.0, 0.0, 1.0], [1.0, 1.0, 0.0])
    with pytest.raises(InvalidInputError, match="finite"):
        Box3D([np.nan, 0.0, 0.0], [1.0, 1.0, 1.0])
