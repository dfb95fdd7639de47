import numpy as np
import pytest

from perception.exceptions import InvalidInputError
from perception.types import Detection, Query

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])


def _rgb() -> np.ndarray:
    return np.zeros((H, W, 3), np.uint8)


def _detection(mask: bool = True) -> Detection:
    m = np.zeros((H, W), bool)
    m[10:20, 20:40] = True
    return Detection(np.array([19.5, 9.5, 39.5, 19.5]), m if mask else None)


def test_a_query_keeps_its_fields_and_turns_nan_depth_into_no_reading():
    depth = np.full((H, W), 0.8, np.float64)
    depth[0, :5] = np.nan
    q = Query(_rgb(), K, _detection(), depth)
    assert q.image_size == (W, H)
    assert q.depth.dtype == np.float32 and q.depth.shape == (H, W)
    assert (q.depth[0, :5] == 0).all() and np.isfinite(q.depth).all()
    np.testing.assert_array_equal(q.K, K)
    assert Query(_rgb(), K, _detection()).depth is None  # an RGB-only camera
    zeros = Query(_rgb(), K, _detection(), np.zeros((H, W), np.float32))  # valid input
    assert not zeros.depth.any()


@pytest.mark.parametrize(
    ("depth", "match"),
    [
        (np.ones((W, H), np.float32), r"depth must be \[H, W\]"),  # transposed
        (np.ones((H, W, 1), np.float32), r"depth must be \[H, W\]"),
        (np.ones((H // 2, W // 2), np.float32), r"depth must be \[H, W\]"),
        (np.ones((H, W), bool), r"depth must be \[H, W\]"),
        (np.full((H, W), -0.5, np.float32), "negative"),
        (np.full((H, W), np.nan, np.float32), "NaN everywhere"),
        (np.full((H, W), np.inf, np.float32), "infinite"),
    ],
)
def test_a_query_refuses_depth_of_the_wrong_shape_negative_or_all_nan(depth, match):
    with pytest.raises(InvalidInputError, match=match):
        Query(_rgb(), K, _detection(), depth)


def test_a_query_refuses_a_single_negative_reading():
    depth = np.full((H, W), 0.8, np.float32)
    depth[5, 5] = -1e-3
    with pytest.raises(InvalidInputError, match="negative"):
        Query(_rgb(), K, _detection(), depth)


def test_a_query_refuses_a_bad_image_intrinsics_detection_or_mask():
    bad_K = K.copy()
    bad_K[2, 2] = 0.0
    with pytest.raises(InvalidInputError, match="uint8"):
        Query(_rgb().astype(np.float32), K, _detection())
    with pytest.raises(InvalidInputError, match="uint8"):
        Query(np.zeros((H, W), np.uint8), K, _detection())
    with pytest.raises(InvalidInputError, match="K"):
        Query(_rgb(), np.full((3, 3), np.nan), _detection())
    with pytest.raises(InvalidInputError, match="pinhole intrinsics"):
        Query(_rgb(), bad_K, _detection())
    with pytest.raises(InvalidInputError, match="must be a Detection"):
        Query(_rgb(), K, np.array([19.5, 9.5, 39.5, 19.5]))
    with pytest.raises(InvalidInputError, match="does not match the image"):
        Query(np.zeros((H + 1, W, 3), np.uint8), K, _detection())
