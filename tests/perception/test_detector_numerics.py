import numpy as np

from perception.detectors.rgbd import _mask_pixels


def test_mask_pixels_are_nonzero_s_pixels_in_the_same_order():
    rng = np.random.default_rng(0)
    masks = [np.zeros((48, 64), bool), np.ones((48, 64), bool)]
    for share in (0.001, 0.05, 0.5):
        masks.append(rng.random((48, 64)) < share)
    corner = np.zeros((48, 64), bool)
    corner[0, 0] = corner[47, 63] = True  # the box is the whole frame
    masks.append(corner)
    blob = np.zeros((48, 64), bool)
    blob[40:, 50:] = True  # cut by the bottom and right borders
    masks.append(blob)
    for mask in masks:
        v, u = _mask_pixels(mask)
        rv, ru = np.nonzero(mask)
        np.testing.assert_array_equal(v, rv)
        np.testing.assert_array_equal(u, ru)
