import numpy as np
import pytest

from geometry import invert, look_at, project
from perception.box import Box3D
from perception.crop import Crop, crop_image, crop_intrinsics, square_crop
from perception.exceptions import InvalidInputError

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def test_crop_is_square_with_side_1_1_of_longest_box_edge():
    crop = square_crop([100.0, 50.0, 200.0, 250.0], size=224)
    assert crop.side == pytest.approx(1.1 * 200.0)
    # Its centre lies on the box centre.
    np.testing.assert_allclose(crop.to_image([111.5, 111.5]), [150.0, 150.0])


def test_crop_intrinsics_keep_projections_consistent():
    rng = np.random.default_rng(1)
    box = Box3D([-0.04, -0.03, -0.05], [0.04, 0.03, 0.05])
    for _ in range(20):
        eye = rng.normal(size=3)
        eye *= rng.uniform(0.3, 0.8) / np.linalg.norm(eye)
        T = invert(look_at(eye, rng.normal(0, 0.02, 3)))
        uv = project(K, T, box.corners())
        crop = square_crop([*uv.min(0), *uv.max(0)], size=int(rng.integers(64, 256)))
        uv_crop = project(crop_intrinsics(K, crop), T, box.corners())
        np.testing.assert_allclose(uv_crop, crop.to_crop(uv), atol=1e-9)
        np.testing.assert_allclose(crop.to_image(uv_crop), uv, atol=1e-9)
        assert (uv_crop > -1).all() and (uv_crop < crop.size).all()


def test_crop_image_samples_the_pixel_the_affine_names():
    image = np.zeros((480, 640), np.float32)
    image[200, 300] = 1.0
    # Scale 1 and an integer offset: no resampling.
    crop = square_crop([250.5, 150.5, 350.5, 250.5], size=110)
    out = crop_image(image, crop, interpolation=0)
    v, u = np.unravel_index(out.argmax(), out.shape)
    np.testing.assert_allclose(crop.to_image([u, v]), [300, 200], atol=1e-6)


def test_crop_image_keeps_dtype_and_fills_outside():
    rgb = np.full((100, 100, 3), 200, np.uint8)
    out = crop_image(rgb, square_crop([-50.0, -50.0, 50.0, 50.0], size=64))
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8
    assert out[0, 0].tolist() == [0, 0, 0] and out[-1, -1].tolist() == [200, 200, 200]
    mask = np.ones((100, 100), bool)
    assert crop_image(mask, square_crop([0.0, 0.0, 10.0, 10.0], 32), 0).dtype == np.bool_


def test_square_crop_rejects_empty_box():
    with pytest.raises(InvalidInputError, match="u_max > u_min"):
        square_crop([10.0, 10.0, 10.0, 20.0], size=64)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scale": float("nan")}, "scale"),
        ({"scale": 0.0}, "scale"),
        ({"scale": float("inf")}, "scale"),
        ({"size": 0}, "size"),
        ({"size": 100_000}, "size"),
        ({"size": 64.5}, "size"),
        ({"x0": float("nan")}, "origin"),
    ],
)
def test_crop_refuses_a_scale_size_or_origin_out_of_range(kwargs, match):
    with pytest.raises(InvalidInputError, match=match):
        Crop(**{"x0": 0.0, "y0": 0.0, "scale": 1.0, "size": 64, **kwargs})
    if "size" in kwargs:
        with pytest.raises(InvalidInputError, match="size"):
            square_crop([0.0, 0.0, 10.0, 10.0], size=kwargs["size"])


@pytest.mark.parametrize("dtype", [np.int64, np.float16, np.complex64, object])
def test_crop_image_refuses_dtypes_cv2_cannot_warp(dtype):
    with pytest.raises(InvalidInputError, match="dtype"):
        crop_image(np.zeros((20, 20), dtype), square_crop([0.0, 0.0, 10.0, 10.0], 16))


def test_crop_image_refuses_a_crop_far_larger_than_the_image_at_once():
    crop = square_crop([-1e9, -1e9, 1e9, 1e9], size=96)  # blurring this took seconds, then failed
    with pytest.raises(InvalidInputError, match="16x"):
        crop_image(np.zeros((240, 320, 3), np.uint8), crop)
    with pytest.raises(InvalidInputError, match="pinhole"):
        crop_intrinsics(np.zeros((3, 3)), crop)
