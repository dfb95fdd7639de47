"""Square crops around a 2D box, resized to a fixed size, with the intrinsics that go with them.

A crop is a scale-and-shift of the image plane: crop pixel u' = s (u - x0), v' = s (v - y0),
where (x0, y0) is the full-image position of the centre of crop pixel (0, 0) and s = size /
side. The camera frame does not change, so a pose found with `crop_intrinsics(K, crop)` on crop
pixels is the pose in the full image. Pixel convention: the centre of the top-left pixel is
(0, 0) in both images.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geometry import check_int, check_intrinsics, check_number
from perception.exceptions import InvalidInputError

__all__ = [
    "Crop",
    "square_crop",
    "crop_intrinsics",
    "crop_image",
    "CROP_SCALE",
    "MAX_CROP_SIZE",
    "MAX_CROP_IMAGES",
]

CROP_SCALE = 1.1  # side of the square crop over max(w, h) of the 2D box (BoxDreamer)
MAX_CROP_SIZE = 4096  # output side, pixels: far above any crop a network or SIFT takes
# A crop's side may be at most this many times the image's larger side (a crop of any box the
# estimators accept, up to 4x the image, fits); a larger one would blur for seconds.
MAX_CROP_IMAGES = 16.0
_DTYPES = (np.uint8, np.uint16, np.float32, np.float64, np.bool_)


@dataclass(frozen=True)
class Crop:
    """A square crop: full-image position (x0, y0) of crop pixel (0, 0), scale s, output size.

    `side` (= size / s) is the side of the cropped square in full-image pixels.
    """

    x0: float
    y0: float
    scale: float
    size: int

    def __post_init__(self) -> None:
        check_number(self.x0, "crop origin x0", what="a position (px)", error=InvalidInputError)
        check_number(self.y0, "crop origin y0", what="a position (px)", error=InvalidInputError)
        check_number(self.scale, "crop scale", 0, low_open=True, error=InvalidInputError)
        check_int(self.size, "crop size", 1, MAX_CROP_SIZE, hint="pixels", error=InvalidInputError)

    @property
    def side(self) -> float:
        """Side of the cropped square in full-image pixels."""
        return self.size / self.scale

    @property
    def affine(self) -> np.ndarray:
        """Affine [2, 3] mapping full-image pixels to crop pixels (for cv2.warpAffine)."""
        s = self.scale
        return np.array([[s, 0.0, -s * self.x0], [0.0, s, -s * self.y0]])

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """Full-image pixels uv [..., 2] to crop pixels [..., 2]."""
        uv = np.asarray(uv, dtype=np.float64)
        return (uv - np.array([self.x0, self.y0])) * self.scale

    def to_image(self, uv_crop: np.ndarray) -> np.ndarray:
        """Crop pixels [..., 2] back to full-image pixels [..., 2]."""
        uv_crop = np.asarray(uv_crop, dtype=np.float64)
        return uv_crop / self.scale + np.array([self.x0, self.y0])


def square_crop(box_xyxy: np.ndarray, size: int, scale: float = CROP_SCALE) -> Crop:
    """The square crop of side `scale` x max(w, h) centred on a 2D box, resized to `size`.

    box_xyxy [4]: (u_min, v_min, u_max, v_max), full-image pixels, the continuous extent of
    the object (a mask's extent is u_min - 0.5 .. u_max + 0.5 in the pixel-centre convention).
    """
    box = np.asarray(box_xyxy, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not np.isfinite(box).all():
        raise InvalidInputError(f"box_xyxy must be 4 finite numbers, got {box}")
    w, h = box[2] - box[0], box[3] - box[1]
    if w <= 0 or h <= 0:
        raise InvalidInputError(f"box_xyxy must have u_max > u_min and v_max > v_min, got {box}")
    check_int(size, "crop size", 2, MAX_CROP_SIZE, hint="pixels", error=InvalidInputError)
    check_number(scale, "crop scale", 0, low_open=True, error=InvalidInputError)
    side = scale * max(w, h)
    s = size / side
    cu, cv = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
    # Crop pixel j covers [j - 0.5, j + 0.5]: its centre is at side-fraction (j + 0.5) / size.
    x0 = cu - 0.5 * side + 0.5 / s
    y0 = cv - 0.5 * side + 0.5 / s
    return Crop(x0=float(x0), y0=float(y0), scale=float(s), size=int(size))


def crop_intrinsics(K: np.ndarray, crop: Crop) -> np.ndarray:
    """Intrinsics [3, 3] of the crop: fx' = s fx, cx' = s (cx - x0) (and the same for y)."""
    K = check_intrinsics(K, InvalidInputError)
    A = np.vstack([crop.affine, [0.0, 0.0, 1.0]])
    return A @ K


def crop_image(
    image: np.ndarray, crop: Crop, interpolation: int = cv2.INTER_LINEAR, border_value: float = 0
) -> np.ndarray:
    """Cut `crop` out of image [H, W] or [H, W, C] into [size, size(, C)], same dtype.

    Parts outside the image are filled with `border_value`. Use cv2.INTER_NEAREST for masks,
    segmentation and depth. When shrinking by more than 2x, linear interpolation is applied to
    a Gaussian-smoothed image so that fine texture does not alias. Raises InvalidInputError
    for an image of another dtype than uint8, uint16, float32, float64 or bool, or a crop more
    than MAX_CROP_IMAGES times the image.
    """
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[0] == 0 or image.shape[1] == 0:
        raise InvalidInputError(f"image must be [H, W] or [H, W, C], got {image.shape}")
    if image.dtype not in _DTYPES:
        raise InvalidInputError(
            f"image dtype must be one of uint8, uint16, float32, float64, bool, got "
            f"{image.dtype}; convert it first (e.g. depth.astype(np.float32))"
        )
    if not isinstance(crop, Crop):
        raise InvalidInputError(f"crop must be a Crop (see square_crop), got {type(crop).__name__}")
    if crop.side > MAX_CROP_IMAGES * max(image.shape[:2]):
        raise InvalidInputError(
            f"crop side {crop.side:.4g} px is more than {MAX_CROP_IMAGES:g}x the "
            f"{image.shape[1]} x {image.shape[0]} image; is the box in pixels of this image?"
        )
    is_bool = image.dtype == np.bool_
    src = image.astype(np.uint8) if is_bool else image
    if crop.scale < 0.5 and interpolation != cv2.INTER_NEAREST:
        # Blur only the region that is cropped, so a small crop of a big image stays cheap.
        sigma = 0.5 / crop.scale
        pad = int(np.ceil(3 * sigma))
        h, w = src.shape[:2]
        u0 = max(int(np.floor(crop.x0 - 0.5 / crop.scale)) - pad, 0)
        v0 = max(int(np.floor(crop.y0 - 0.5 / crop.scale)) - pad, 0)
        u1 = min(int(np.ceil(crop.x0 + crop.side)) + pad, w)
        v1 = min(int(np.ceil(crop.y0 + crop.side)) + pad, h)
        if u1 > u0 and v1 > v0:
            region = cv2.GaussianBlur(src[v0:v1, u0:u1], (0, 0), sigma)
            crop = Crop(crop.x0 - u0, crop.y0 - v0, crop.scale, crop.size)
            src = region
    out = cv2.warpAffine(
        src,
        crop.affine,
        (crop.size, crop.size),
        flags=interpolation,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=border_value,
    )
    if out.ndim == 2 and image.ndim == 3:
        out = out[..., None]
    return out.astype(bool) if is_bool else out
