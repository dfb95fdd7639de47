import numpy as np
import pytest

from perception.detection import detection_from_mask, noisy_mask
from perception.exceptions import InvalidInputError


def test_detection_box_is_the_mask_extent():
    seg = np.zeros((60, 80), np.int32)
    seg[10:20, 30:50] = 3
    seg[40:45, 5:9] = 7
    det = detection_from_mask(seg == 3)
    np.testing.assert_allclose(det.box_xyxy, [29.5, 9.5, 49.5, 19.5])
    assert det.mask.sum() == 200
    assert detection_from_mask(seg == 9) is None  # an id with no pixels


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


def _disc(radius: int, size: int = 200, centre: tuple[int, int] = (100, 100)) -> np.ndarray:
    import cv2

    img = np.zeros((size, size), np.uint8)
    cv2.circle(img, centre, radius, 1, -1)
    return img.astype(bool)


def test_mask_noise_moves_the_boundary_by_about_the_asked_pixels():
    mask = _disc(40)
    perimeter = 2 * np.pi * 40
    for px in (1.0, 2.0, 4.0):
        moved = [
            (noisy_mask(mask, np.random.default_rng(s), px) ^ mask).sum() / perimeter
            for s in range(12)
        ]
        assert np.mean(moved) == pytest.approx(px, rel=0.25), px


def test_mask_noise_both_erodes_and_dilates_and_keeps_the_interior():
    import cv2

    mask = _disc(40)
    px = 2.0
    reach = int(np.ceil(3 * px * np.sqrt(np.pi / 2))) + 1
    for seed in range(5):
        out = noisy_mask(mask, np.random.default_rng(seed), px)
        assert (out & ~mask).any() and (mask & ~out).any()
        core = cv2.erode(mask.astype(np.uint8), np.ones((2 * reach + 1,) * 2, np.uint8))
        far = ~cv2.dilate(mask.astype(np.uint8), np.ones((2 * reach + 1,) * 2, np.uint8)).astype(
            bool
        )
        assert out[core.astype(bool)].all() and not out[far].any()


def test_mask_noise_errs_coherently_along_the_boundary():
    mask = _disc(60)
    out = noisy_mask(mask, np.random.default_rng(3), 3.0)
    # The boundary's radial offset at 360 angles (about 1 px apart on the circle): a bulge or
    # a bite spans many neighbouring angles, unlike pixel-wise noise.
    phi = np.radians(np.arange(360))
    r = np.arange(0.0, 95.0, 0.25)
    u = np.rint(100 + r[None] * np.cos(phi)[:, None]).astype(int)
    v = np.rint(100 + r[None] * np.sin(phi)[:, None]).astype(int)
    inside = out[v, u]
    offset = r[inside.shape[1] - 1 - np.argmax(inside[:, ::-1], axis=1)] - 60
    assert np.std(offset) > 1.0
    lag1 = np.corrcoef(offset, np.roll(offset, 1))[0, 1]
    lag90 = np.corrcoef(offset, np.roll(offset, 90))[0, 1]
    assert lag1 > 0.8 and abs(lag90) < 0.5


def test_mask_noise_bleeds_onto_a_touching_neighbour():
    seg = np.zeros((120, 160), np.int32)
    seg[30:90, 20:80] = 1
    seg[30:90, 80:140] = 2  # touches object 1 along column 80
    bled = [
        (detection_from_mask(seg == 1, np.random.default_rng(s), mask_noise_px=3.0).mask
         & (seg == 2)).sum()
        for s in range(5)
    ]  # fmt: skip
    assert max(bled) > 0


def test_zero_mask_noise_is_the_old_detection_and_draws_nothing():
    mask = np.zeros((100, 100), bool)
    mask[20:80, 30:70] = True
    old = detection_from_mask(mask, np.random.default_rng(5), box_jitter=0.1)
    rng = np.random.default_rng(5)
    new = detection_from_mask(mask, rng, box_jitter=0.1, mask_noise_px=0.0)
    np.testing.assert_array_equal(new.box_xyxy, old.box_xyxy)
    np.testing.assert_array_equal(new.mask, mask)
    after = np.random.default_rng(5)
    after.normal(0.0, 0.1, 4)
    assert rng.bit_generator.state == after.bit_generator.state
    state = rng.bit_generator.state
    assert detection_from_mask(mask, rng, mask_noise_px=0.0).mask is mask
    assert rng.bit_generator.state == state


def test_mask_noise_leaves_the_box_to_box_jitter():
    mask = _disc(30)
    plain = detection_from_mask(mask, np.random.default_rng(6), box_jitter=0.05)
    noisy = detection_from_mask(mask, np.random.default_rng(6), box_jitter=0.05, mask_noise_px=4)
    np.testing.assert_array_equal(noisy.box_xyxy, plain.box_xyxy)
    assert not np.array_equal(noisy.mask, mask)
    again = detection_from_mask(mask, np.random.default_rng(6), box_jitter=0.05, mask_noise_px=4)
    np.testing.assert_array_equal(again.mask, noisy.mask)


def test_mask_noise_never_empties_a_mask():
    for size in (1, 2, 3):
        mask = np.zeros((40, 40), bool)
        mask[20 : 20 + size, 20 : 20 + size] = True
        for seed in range(20):
            out = noisy_mask(mask, np.random.default_rng(seed), 8.0)
            assert out.any() and out.shape == mask.shape and out.dtype == np.bool_
    edge = np.zeros((30, 30), bool)
    edge[0:4, 0:4] = True  # at the image corner: the crop is clipped there
    assert noisy_mask(edge, np.random.default_rng(0), 5.0).any()


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_bad_mask_noise_is_refused(value):
    with pytest.raises(InvalidInputError, match="mask_noise_px"):
        detection_from_mask(np.ones((4, 4), bool), np.random.default_rng(0), mask_noise_px=value)


def test_mask_noise_needs_an_rng():
    with pytest.raises(InvalidInputError, match="rng"):
        detection_from_mask(np.ones((4, 4), bool), mask_noise_px=1.0)
