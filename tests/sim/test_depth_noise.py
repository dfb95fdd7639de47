"""`sim.depth_noise`: the degraded depth follows the sensor model it documents."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.depth_noise import DepthNoise, as_depth_noise, degrade_depth
from sim.exceptions import InvalidValueError

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
H, W = 480, 640
# A narrow view (64 x 64 px, 6 degrees) in which a steep plane stays at finite depth.
K_SMALL = np.array([[600.0, 0.0, 31.5], [0.0, 600.0, 31.5], [0.0, 0.0, 1.0]])

# Only one effect at a time: every other magnitude off.
_NONE = dataclasses.replace(
    DepthNoise.off(), edge_band_px=0, max_angle_deg=90.0, dropout=0.0, dropout_blob_px=0
)


def _only(**fields: object) -> DepthNoise:
    return dataclasses.replace(_NONE, **fields)


def _plane(z: float) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def _tilted_plane(angle_deg: float, K_: np.ndarray, h: int, w: int) -> np.ndarray:
    """Depth of a plane through (0, 0, 1) m whose normal is `angle_deg` from the optical axis
    (about the camera's y axis): at the image centre the surface meets the ray at that angle."""
    th = math.radians(angle_deg)
    rx = (np.arange(w) - K_[0, 2]) / K_[0, 0]
    z = -math.cos(th) / (math.sin(th) * rx - math.cos(th))
    return np.repeat(z[None, :], h, axis=0).astype(np.float32)


def test_axial_noise_grows_with_the_square_of_the_distance():
    noise = _only(axial_quad_per_m=0.004)
    centre = np.s_[180:300, 240:400]  # rays within ~8 degrees of the axis
    stds = {}
    for z in (0.5, 1.0):
        out = degrade_depth(_plane(z), K, np.random.default_rng(0), noise)
        stds[z] = float(np.std(out[centre].astype(np.float64) - z))
        assert stds[z] == pytest.approx(0.004 * z**2, rel=0.05)
    assert stds[1.0] / stds[0.5] == pytest.approx(4.0, rel=0.08)


def test_default_noise_matches_its_documented_sigma():
    noise = DepthNoise()
    flat = dataclasses.replace(noise, edge_band_px=0, dropout=0.0, quantum_m=0.0)
    for z in (0.4, 0.8, 1.2):
        out = degrade_depth(_plane(z), K, np.random.default_rng(1), flat)
        measured = np.std(out[200:280, 280:360].astype(np.float64) - z)
        assert measured == pytest.approx(float(noise.axial_sigma(z)), rel=0.08)


def test_noise_grows_with_the_surface_angle():
    noise = _only(axial_angle_m=0.0001)
    spread = np.zeros(2)
    for i, angle in enumerate((20.0, 70.0)):
        depth = _tilted_plane(angle, K_SMALL, 64, 64)
        out = degrade_depth(depth, K_SMALL, np.random.default_rng(2), noise)
        spread[i] = np.std(out - depth)
    assert spread[1] > 10 * spread[0]


def test_pixels_on_both_sides_of_a_depth_step_are_dropped():
    depth = _plane(0.8)
    depth[:, 320:] = 0.6  # a step of 20 cm between columns 319 and 320
    for band in (1, 2):
        out = degrade_depth(depth, K, np.random.default_rng(3), _only(edge_band_px=band))
        lost = np.flatnonzero((out == 0).all(axis=0))
        np.testing.assert_array_equal(lost, np.arange(320 - band, 320 + band))
        assert (out[:, : 320 - band] == 0.8).all() and (out[:, 320 + band :] == 0.6).all()


def test_a_smooth_slope_is_no_depth_step():
    # 60 degrees to the ray: each pixel's step is well under 2 % of the depth.
    depth = _tilted_plane(60.0, K_SMALL, 64, 64)
    out = degrade_depth(depth, K_SMALL, np.random.default_rng(4), _only(edge_band_px=1))
    np.testing.assert_array_equal(out, depth)


def test_grazing_surfaces_are_dropped():
    noise = _only(max_angle_deg=78.0)
    for angle, lost in ((85.0, 1.0), (60.0, 0.0)):
        depth = _tilted_plane(angle, K_SMALL, 64, 64)
        out = degrade_depth(depth, K_SMALL, np.random.default_rng(5), noise)
        assert np.mean(out == 0) == pytest.approx(lost, abs=0.02), angle


def test_dropout_drops_about_the_asked_fraction_in_blobs():
    for radius in (0, 2):
        noise = _only(dropout=0.05, dropout_blob_px=radius)
        out = degrade_depth(_plane(0.7), K, np.random.default_rng(6), noise)
        assert np.mean(out == 0) == pytest.approx(0.05, rel=0.1)
    # Blobs: a dropped pixel's neighbours are mostly dropped too.
    holes = out == 0
    assert np.mean(holes[1:-1, 2:][holes[1:-1, 1:-1]]) > 0.6


def test_no_reading_stays_no_reading():
    depth = _plane(0.9)
    depth[100:200, 100:300] = 0.0
    depth[300:320, 400:500] = np.nan
    out = degrade_depth(depth, K, np.random.default_rng(7), DepthNoise.scaled(2.0))
    assert (out[100:200, 100:300] == 0).all()
    assert np.isnan(out[300:320, 400:500]).all()
    assert np.isnan(out).sum() == 20 * 100
    assert (out[~np.isnan(out)] >= 0).all() and out.dtype == np.float32


def test_zero_scale_returns_the_input_unchanged_without_drawing():
    depth = _plane(0.8)
    depth[:, 320:] = 0.5
    rng = np.random.default_rng(8)
    state = rng.bit_generator.state
    out = degrade_depth(depth, K, rng, DepthNoise.scaled(0.0))
    np.testing.assert_array_equal(out, depth)
    assert out is not depth and rng.bit_generator.state == state
    assert DepthNoise.scaled(0.0).is_off and not DepthNoise().is_off


def test_the_same_seed_gives_the_same_map():
    depth = _plane(0.8)
    depth[200:260, 300:380] = 0.7
    a = degrade_depth(depth, K, np.random.default_rng(9), DepthNoise())
    b = degrade_depth(depth, K, np.random.default_rng(9), DepthNoise())
    c = degrade_depth(depth, K, np.random.default_rng(10), DepthNoise())
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_scaling_is_one_number_from_off_to_worse():
    assert DepthNoise.scaled(1.0) == DepthNoise()
    depth = _plane(0.8)
    depth[150:330, 200:440] = 0.65
    lost, spread = [], []
    for s in (0.5, 1.0, 2.0, 4.0):
        out = degrade_depth(depth, K, np.random.default_rng(11), DepthNoise.scaled(s))
        lost.append(np.mean(out == 0))
        patch = out[20:120, 20:180]
        spread.append(np.std(patch[patch > 0]))
    assert lost == sorted(lost) and spread == sorted(spread)
    assert lost[1] < 0.05  # the D435-like default keeps most of a simple scene
    assert DepthNoise.scaled(4.0).max_angle_deg == pytest.approx(42.0)


@pytest.mark.parametrize(
    "depth, match",
    [
        (np.zeros((4, 4, 1), np.float32), "H, W"),
        (np.zeros(5, np.float32), "H, W"),
        (np.full((4, 4), -0.1, np.float32), "negative"),
        (np.full((4, 4), np.inf, np.float32), "infinite"),
        (np.full((4, 4), "a"), "real numbers"),
    ],
)
def test_bad_depth_is_refused(depth, match):
    with pytest.raises(InvalidValueError, match=match):
        degrade_depth(depth, K, np.random.default_rng(0), DepthNoise())


def test_bad_arguments_are_refused():
    depth = _plane(0.5)
    bad_K = K.copy()
    bad_K[0, 0] = np.nan
    with pytest.raises(InvalidValueError, match="K must be"):
        degrade_depth(depth, bad_K, np.random.default_rng(0), DepthNoise())
    with pytest.raises(InvalidValueError, match="Generator"):
        degrade_depth(depth, K, 0, DepthNoise())
    with pytest.raises(InvalidValueError, match="DepthNoise"):
        degrade_depth(depth, K, np.random.default_rng(0), 1.0)


@pytest.mark.parametrize(
    "fields",
    [
        {"axial_quad_per_m": float("nan")},
        {"axial_const_m": -0.001},
        {"lateral_px": float("inf")},
        {"dropout": 1.0},
        {"max_angle_deg": 0.0},
        {"edge_band_px": 1.5},
        {"edge_jump_rel": 0.0},
    ],
)
def test_bad_noise_parameters_are_refused(fields):
    with pytest.raises(InvalidValueError, match=f"DepthNoise.{next(iter(fields))}"):
        DepthNoise(**fields)


@pytest.mark.parametrize("s", [-1.0, float("nan"), float("inf"), True, "1"])
def test_a_bad_scale_is_refused(s):
    with pytest.raises(InvalidValueError, match="scale"):
        DepthNoise.scaled(s)


def test_an_option_is_a_scale_or_a_depth_noise_and_off_is_none():
    assert as_depth_noise(None) is None and as_depth_noise(0.0) is None
    assert as_depth_noise(DepthNoise.off()) is None
    assert as_depth_noise(1) == DepthNoise() and as_depth_noise(2.0) == DepthNoise.scaled(2.0)
    custom = DepthNoise(dropout=0.1)
    assert as_depth_noise(custom) is custom
    with pytest.raises(InvalidValueError, match="scale"):
        as_depth_noise(-1.0)
