import numpy as np
import pytest

from perception.detection import detection_from_mask, detections_from_segmentation
from perception.exceptions import InvalidInputError


def test_detection_box_is_the_mask_extent():
    seg = np.zeros((60, 80), np.int32)
    seg[10:20, 30:50] = 3
    seg[40:45, 5:9] = 7
    dets = detections_from_segmentation(seg, [3, 7, 9])
    assert sorted(dets) == [3, 7]
    np.testing.assert_allclose(dets[3].box_xyxy, [29.5, 9.5, 49.5, 19.5])
    assert dets[3].mask.sum() == 200


def test_detection_noise_is_seeded_and_bounded():
    mask = np.zeros((100, 100), bool)
    mask[20:80, 30:70] = True
    a = detection_from_mask(mask, np.random.default_rng(5), box_jitter=0.1, mask_erosion_px=3)
    b = detection_from_mask(mask, np.random.default_rng(5), box_jitter=0.1, mask_erosion_px=3)
    np.testing.assert_array_equal(a.box_xyxy, b.box_xyxy)
    assert not np.allclose(a.box_xyxy, [29.5, 19.5, 69.5, 79.5])
    assert a.mask.sum() < mask.sum() and (a.mask <= mask).all()


def test_detection_rejects_bad_input():
    with pytest.raises(InvalidInputError, match="bool"):
        detection_from_mask(np.zeros((4, 4), np.uint8))
    with pytest.raises(InvalidInputError, match="rng"):
        detection_from_mask(np.ones((4, 4), bool), box_jitter=0.1)
