"""Depth like a real sensor: a rendered (exact) depth map degraded as an active-stereo or
structured-light camera (Intel RealSense D435 at 640x480, Kinect) degrades it.

`degrade_depth(depth, K, rng, noise)` applies, in this order, to a copy of the map:

1. Invalid pixels where the sensor cannot measure, decided on the exact map:
   - depth discontinuities: where two 4-neighbours differ by more than `edge_jump_rel` of the
     nearer depth, the pixels on both sides (a band `edge_band_px` wide) are dropped. These
     are the "flying pixels" that mix foreground and background in a real sensor, which its
     driver filters out;
   - grazing surfaces: where the angle between the surface normal (from the depth gradient
     of the back-projected points) and the viewing ray exceeds `max_angle_deg`; such surfaces
     return too little of the projected pattern to match (Nguyen et al. 2012: noise grows
     without bound as the angle nears 90 degrees, readings beyond ~70-80 degrees are lost);
   - dropout: a fraction `dropout` of the pixels in small blobs of radius `dropout_blob_px`
     (speckle holes of a stereo matcher on dark, shiny or textureless patches).
2. Lateral noise: each pixel reads the depth of a neighbour offset by round(N(0, lateral_px))
   pixels in u and v (Nguyen et al. 2012 measure sigma_L ~ 0.8 px for a Kinect), which makes
   object boundaries ragged.
3. Axial noise: Gaussian along the ray with standard deviation
       sigma(z, theta) = axial_const_m + axial_quad_per_m * z^2
                         + axial_angle_m / sqrt(z) * theta^2 / (pi/2 - theta)^2,
   z in metres, theta the surface angle to the ray. The z^2 growth is the error of depth by
   triangulation: a disparity error of `s` px gives sigma_z = z^2 s / (f b) (Khoshelham and
   Elberink 2012, "Accuracy and resolution of Kinect depth data for indoor mapping
   applications", Sensors 12(2); Grunnet-Jepsen et al., Intel, "Tuning depth cameras for best
   performance": RMS = z^2 * subpixel / (focal_px * baseline)). The angle term is Nguyen,
   Izadi and Lovell 2012, "Modeling Kinect sensor noise for improved 3D reconstruction and
   tracking" (3DIMPVT), eq. 1.
4. Quantisation to `quantum_m` (the D435 reports depth in 1 mm units by default).

Pixels with no reading in the input (0, or NaN) have none in the output; a reading pushed to
or below 0 by the noise becomes 0. Everything is drawn from the `rng` passed in, in a fixed
order, so the same generator state gives the same map.

The defaults are a D435-like camera at 640x480: focal ~385 px, baseline 50 mm, subpixel
0.08 give 0.08 / (385 * 0.05) ~ 0.004 per metre, i.e. 1.5 mm at 0.6 m and 4 mm at 1 m;
`DepthNoise.scaled(s)` scales every magnitude by one number s (0: off, 1: the defaults) for a
sweep.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from geometry import check_int, check_intrinsics, check_number
from sim.exceptions import InvalidValueError

__all__ = ["DepthNoise", "degrade_depth", "as_depth_noise"]

_MAX_LATERAL_SHIFT_PX = 2  # a lateral offset is clipped to this many pixels
_MAX_SCALED_DROPOUT = 0.5
_MIN_SCALED_ANGLE_DEG = 30.0


@dataclass(frozen=True)
class DepthNoise:
    """How a depth sensor degrades the exact depth (see the module docstring for the model).

    axial_const_m: constant part of the axial standard deviation (metres).
    axial_quad_per_m: coefficient a of a * z^2 (1/metre; the D435 at 640x480 ~ 0.004).
    axial_angle_m: coefficient of Nguyen et al.'s angle term (metres; theirs: 0.0001).
    lateral_px: standard deviation of the lateral offset each pixel reads from (pixels).
    edge_jump_rel: a step between neighbours larger than this fraction of the nearer depth is
        a depth discontinuity.
    edge_band_px: pixels dropped on each side of a discontinuity (0: none dropped).
    max_angle_deg: surfaces seen at a larger angle to the ray are dropped (90: none).
    dropout: fraction of the image's pixels dropped at random (in [0, 1)).
    dropout_blob_px: radius of each dropped blob (0: single pixels).
    quantum_m: depth resolution the output is rounded to (0: none).
    """

    axial_const_m: float = 0.0005
    axial_quad_per_m: float = 0.004
    axial_angle_m: float = 0.0001
    lateral_px: float = 0.5
    edge_jump_rel: float = 0.02
    edge_band_px: int = 1
    max_angle_deg: float = 78.0
    dropout: float = 0.01
    dropout_blob_px: int = 1
    quantum_m: float = 0.001

    def __post_init__(self) -> None:
        for name in ("axial_const_m", "axial_quad_per_m", "axial_angle_m", "lateral_px",
                     "quantum_m"):  # fmt: skip
            _check_number(name, getattr(self, name), 0.0, math.inf)
        _check_number("edge_jump_rel", self.edge_jump_rel, 0.0, math.inf, low_open=True)
        _check_number("max_angle_deg", self.max_angle_deg, 0.0, 90.0, low_open=True)
        _check_number("dropout", self.dropout, 0.0, 1.0, high_open=True)
        for name in ("edge_band_px", "dropout_blob_px"):
            check_int(
                getattr(self, name), f"DepthNoise.{name}", 0, 64, hint="pixels",
                error=InvalidValueError,
            )  # fmt: skip

    @classmethod
    def off(cls) -> DepthNoise:
        """No degradation at all: `degrade_depth` returns a copy of its input."""
        return cls.scaled(0.0)

    @classmethod
    def scaled(cls, s: float, base: DepthNoise | None = None) -> DepthNoise:
        """`base` (default: the D435-like defaults) with every magnitude scaled by s >= 0.

        Standard deviations, lateral noise, dropout (capped at 0.5) and quantisation are
        multiplied by s; the edge band is ceil(s * band) pixels; the grazing limit moves from
        90 degrees by s times the base's margin (90 - 12 s for the defaults, at least 30
        degrees). s = 0 is no noise at all, s = 1 is `base` itself.
        """
        s = check_number(s, "depth noise scale", 0, error=InvalidValueError)
        base = cls() if base is None else base
        if not isinstance(base, DepthNoise):
            raise InvalidValueError(f"base must be a DepthNoise, got {type(base).__name__}")
        s = float(s)
        if s == 1.0:
            return base
        return dataclasses.replace(
            base,
            axial_const_m=base.axial_const_m * s,
            axial_quad_per_m=base.axial_quad_per_m * s,
            axial_angle_m=base.axial_angle_m * s,
            lateral_px=base.lateral_px * s,
            edge_band_px=math.ceil(base.edge_band_px * s - 1e-9),
            max_angle_deg=max(90.0 - (90.0 - base.max_angle_deg) * s, _MIN_SCALED_ANGLE_DEG),
            dropout=min(base.dropout * s, _MAX_SCALED_DROPOUT),
            quantum_m=base.quantum_m * s,
        )

    @property
    def is_off(self) -> bool:
        """True when this leaves every depth map as it is."""
        return (
            self.axial_const_m == 0.0
            and self.axial_quad_per_m == 0.0
            and self.axial_angle_m == 0.0
            and self.lateral_px == 0.0
            and self.edge_band_px == 0
            and self.max_angle_deg >= 90.0
            and self.dropout == 0.0
            and self.quantum_m == 0.0
        )

    def axial_sigma(self, z: np.ndarray, angle_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial standard deviation (metres) at depth z (metres) [...] and surface angle to the
        ray (radians) [...] (Nguyen et al. 2012, eq. 1, with this sensor's coefficients)."""
        z = np.asarray(z, dtype=np.float64)
        theta = np.minimum(np.asarray(angle_rad, dtype=np.float64), np.radians(89.0))
        angle = (
            self.axial_angle_m
            / np.sqrt(np.maximum(z, 1e-6))
            * (theta**2 / (0.5 * np.pi - theta) ** 2)
        )
        return self.axial_const_m + self.axial_quad_per_m * z**2 + angle


def as_depth_noise(value: float | DepthNoise | None) -> DepthNoise | None:
    """The DepthNoise an option names: a number is a scale for `DepthNoise.scaled`, a
    DepthNoise is itself; None when it degrades nothing (None, 0, or an all-off DepthNoise).
    Raises InvalidValueError for anything else (a negative or non-finite scale, ...)."""
    if value is None:
        return None
    noise = value if isinstance(value, DepthNoise) else DepthNoise.scaled(value)
    return None if noise.is_off else noise


def degrade_depth(
    depth: np.ndarray, K: np.ndarray, rng: np.random.Generator, noise: DepthNoise
) -> np.ndarray:
    """A new depth map [H, W] float32 (metres, 0: no reading) from exact `depth` [H, W]
    (metres along the optical axis; 0 or NaN: no reading) seen through intrinsics K [3, 3],
    degraded as `noise` says (module docstring). NaN stays NaN, 0 stays 0.

    Raises InvalidValueError for a map that is not [H, W] real numbers, holds negative or
    infinite depths, for K that is not finite pinhole intrinsics, a non-Generator rng or a
    non-DepthNoise `noise`.
    """
    z = _check_depth(depth)
    K = check_intrinsics(K, InvalidValueError)
    if not isinstance(rng, np.random.Generator):
        raise InvalidValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not isinstance(noise, DepthNoise):
        raise InvalidValueError(
            f"noise must be a DepthNoise (DepthNoise.scaled(s)), got {type(noise).__name__}"
        )
    out = z.astype(np.float32, copy=True)
    if noise.is_off:
        return out
    nan = np.isnan(z)
    zero = nan | (z == 0.0)
    valid = ~zero
    z = np.where(valid, z, 0.0)
    h, w = z.shape

    angle = _surface_angle(z, valid, K)
    drop = np.zeros((h, w), bool)
    if noise.edge_band_px > 0:
        drop |= _discontinuity_band(z, valid, noise.edge_jump_rel, noise.edge_band_px)
    if noise.max_angle_deg < 90.0:
        drop |= angle > math.radians(noise.max_angle_deg)

    noisy = z.copy()
    if noise.lateral_px > 0:
        du, dv = (
            np.clip(np.rint(rng.normal(0.0, noise.lateral_px, (h, w))), -_MAX_LATERAL_SHIFT_PX,
                    _MAX_LATERAL_SHIFT_PX).astype(np.intp)
            for _ in range(2)
        )  # fmt: skip
        vv, uu = np.mgrid[0:h, 0:w]
        src_v, src_u = np.clip(vv + dv, 0, h - 1), np.clip(uu + du, 0, w - 1)
        noisy = z[src_v, src_u]
        angle = angle[src_v, src_u]
        drop |= ~valid[src_v, src_u]
    if noise.axial_const_m > 0 or noise.axial_quad_per_m > 0 or noise.axial_angle_m > 0:
        noisy = noisy + noise.axial_sigma(noisy, angle) * rng.standard_normal((h, w))
    if noise.dropout > 0:
        drop |= _dropout_blobs(rng, (h, w), noise.dropout, noise.dropout_blob_px)
    if noise.quantum_m > 0:
        noisy = np.rint(noisy / noise.quantum_m) * noise.quantum_m
    # A pixel that read an empty neighbour laterally, or that noise pushed to or below 0, has
    # no reading; and no reading never becomes one.
    noisy[drop | zero | ~(noisy > 0.0)] = 0.0
    out = noisy.astype(np.float32)
    out[nan] = np.nan
    return out


def _surface_angle(z: np.ndarray, valid: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Angle (radians) [H, W] between the surface normal and the viewing ray at each valid
    pixel; 0 where it cannot be told (no valid neighbour along u or v).

    With the ray r = ((u - cx) / fx, (v - cy) / fy, 1) and P = z r, the tangents are
    dP/du = z_u r + z e_x / fx and dP/dv = z_v r + z e_y / fy, their cross product n has
    n . r = z^2 / (fx fy), and cos(angle) = |n . r| / (|n| |r|).
    """
    h, w = z.shape
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    z = z.astype(np.float32)
    rx = ((np.arange(w, dtype=np.float32) - cx) / fx)[None, :]
    ry = ((np.arange(h, dtype=np.float32) - cy) / fy)[:, None]
    z_u = _derivative(z, valid, axis=1)
    z_v = _derivative(z, valid, axis=0)
    a = (z_u * rx + z / fx, z_u * ry, z_u)
    b = (z_v * rx, z_v * ry + z / fy, z_v)
    n = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    n_norm = np.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
    r_norm = np.sqrt(rx**2 + ry**2 + 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (z * z / (fx * fy)) / (n_norm * r_norm)
    ok = valid & np.isfinite(cos)
    return np.where(ok, np.arccos(np.clip(np.where(ok, cos, 1.0), 0.0, 1.0)), 0.0)


def _derivative(z: np.ndarray, valid: np.ndarray, axis: int) -> np.ndarray:
    """dz along `axis` per pixel [H, W]: of the forward and backward differences to valid
    neighbours, the smaller in magnitude (the side on the same surface at an edge); NaN
    where neither neighbour is valid."""
    fwd = np.full(z.shape, np.inf, np.float32)
    bwd = np.full(z.shape, np.inf, np.float32)
    if axis == 1:
        diff = np.where(valid[:, 1:] & valid[:, :-1], z[:, 1:] - z[:, :-1], np.inf)
        fwd[:, :-1], bwd[:, 1:] = diff, diff
    else:
        diff = np.where(valid[1:] & valid[:-1], z[1:] - z[:-1], np.inf)
        fwd[:-1], bwd[1:] = diff, diff
    out = np.where(np.abs(fwd) <= np.abs(bwd), fwd, bwd)
    out[np.isinf(out)] = np.nan
    return out


def _discontinuity_band(z: np.ndarray, valid: np.ndarray, rel: float, band: int) -> np.ndarray:
    """Pixels [H, W] bool within `band` pixels of a step between valid 4-neighbours larger
    than `rel` of the nearer depth (both sides of the step)."""
    edge = np.zeros(z.shape, bool)
    for a, b in ((np.s_[:, 1:], np.s_[:, :-1]), (np.s_[1:], np.s_[:-1])):
        za, zb = z[a], z[b]
        jump = valid[a] & valid[b] & (np.abs(za - zb) > rel * np.minimum(za, zb))
        edge[a] |= jump
        edge[b] |= jump
    if band > 1:
        kernel = np.ones((2 * band - 1, 2 * band - 1), np.uint8)
        edge = cv2.dilate(edge.astype(np.uint8), kernel).astype(bool)
    return edge & valid


def _dropout_blobs(
    rng: np.random.Generator, shape: tuple[int, int], fraction: float, radius: int
) -> np.ndarray:
    """A random mask [H, W] bool covering about `fraction` of the pixels with discs of
    `radius`: seeds are a Bernoulli field of rate q with 1 - exp(-q A) = fraction (A the
    disc's area), so overlapping discs still cover the asked fraction on average."""
    if radius == 0:
        return rng.random(shape) < fraction
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    rate = -math.log1p(-fraction) / float(kernel.sum())
    seeds = (rng.random(shape) < rate).astype(np.uint8)
    return cv2.dilate(seeds, kernel).astype(bool)


def _check_depth(depth: np.ndarray) -> np.ndarray:
    try:
        z = np.asarray(depth)
    except (TypeError, ValueError) as exc:
        raise InvalidValueError(f"depth must be an [H, W] array of metres: {exc}") from exc
    if z.ndim != 2 or min(z.shape, default=0) < 1:
        raise InvalidValueError(f"depth must be an [H, W] map of metres, got shape {z.shape}")
    if not (np.issubdtype(z.dtype, np.floating) or np.issubdtype(z.dtype, np.integer)):
        raise InvalidValueError(f"depth must hold real numbers (metres), got dtype {z.dtype}")
    z = z.astype(np.float64)
    if np.isinf(z).any():
        raise InvalidValueError("depth holds infinite values; use 0 (or NaN) for no reading")
    if (z < 0).any():
        raise InvalidValueError(
            f"depth holds negative values (min {np.nanmin(z):.4g} m); depth is metres along "
            "the optical axis, 0 for no reading"
        )
    return z


def _check_number(
    name: str,
    value: float,
    lo: float,
    hi: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    check_number(
        value, f"DepthNoise.{name}", lo, hi, low_open=low_open, high_open=high_open,
        error=InvalidValueError,
    )  # fmt: skip
