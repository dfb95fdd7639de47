"""Procedural "printed label" textures for procedural objects.

Each texture is a square uint8 RGB image drawn from an rng: a background (flat or a gradient),
then a few layers among stripes, blobs, rows of text-like glyphs and noise, coloured from a
random palette. They give RGB pose estimators something to see; none of them is meant to look
like a real product.
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

__all__ = ["random_palette", "random_rgba", "label_texture"]

_GLYPHS = "ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789&%#+-"
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)


def random_palette(rng: np.random.Generator, n: int = 4) -> np.ndarray:
    """`n` colours [n, 3] uint8 RGB around a random base hue (analogous plus a complement)."""
    base = rng.random()
    colours = []
    for i in range(n):
        hue = (base + (0.5 if i == n - 1 else rng.normal(0.0, 0.08))) % 1.0
        sat = rng.uniform(0.35, 1.0)
        val = rng.uniform(0.25, 1.0) if i % 2 else rng.uniform(0.6, 1.0)
        colours.append(colorsys.hsv_to_rgb(hue, sat, val))
    return np.clip(np.round(np.array(colours) * 255.0), 0, 255).astype(np.uint8)


def random_rgba(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A flat, saturated-enough colour (r, g, b, 1) in [0, 1] for textureless objects."""
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.95))
    return (float(r), float(g), float(b), 1.0)


def label_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A random label image [size, size, 3] uint8 RGB; row 0 is the top of the label.

    Layers: a background, 1-2 stripe sets, 2-8 blobs, 2-5 rows of glyphs (partly in black or
    white ink for contrast), smooth noise and grain.
    """
    palette = random_palette(rng, int(rng.integers(3, 6)))
    # Ink: black or white, whichever contrasts with the background, so every label has
    # sharp, high-contrast detail.
    ink = np.array([[20, 20, 20]] if palette[0].mean() > 110 else [[240, 240, 240]], np.uint8)
    inked = np.concatenate([palette, ink, ink])
    img = _background(rng, size, palette)
    for _ in range(int(rng.integers(1, 3))):
        _stripes(rng, img, palette)
    for _ in range(int(rng.integers(2, 9))):
        _blob(rng, img, inked)
    for _ in range(int(rng.integers(2, 6))):
        _glyph_row(rng, img, inked)
    noise = rng.normal(0.0, rng.uniform(2.0, 10.0), size=(size // 8, size // 8, 1))
    noise = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)[..., None]
    grain = rng.normal(0.0, 3.0, size=(size, size, 1))
    return np.clip(img.astype(np.float64) + noise + grain, 0, 255).astype(np.uint8)


def _colour(rng: np.random.Generator, palette: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(c) for c in palette[int(rng.integers(len(palette)))])


def _background(rng: np.random.Generator, size: int, palette: np.ndarray) -> np.ndarray:
    a = palette[0].astype(np.float64)
    if rng.random() < 0.5:
        return np.broadcast_to(a, (size, size, 3)).astype(np.uint8).copy()
    b = palette[1].astype(np.float64)
    t = np.linspace(0.0, 1.0, size)[:, None, None]
    if rng.random() < 0.5:
        t = t.transpose(1, 0, 2)
    grad = a * (1 - t) + b * t
    return np.broadcast_to(grad, (size, size, 3)).astype(np.uint8).copy()


def _stripes(rng: np.random.Generator, img: np.ndarray, palette: np.ndarray) -> None:
    size = img.shape[0]
    n = int(rng.integers(1, 6))
    horizontal = rng.random() < 0.7
    for _ in range(n):
        c0 = int(rng.integers(0, size))
        width = int(rng.integers(3, max(4, size // 6)))
        colour = _colour(rng, palette)
        if horizontal:
            img[c0 : c0 + width, :] = colour
        else:
            img[:, c0 : c0 + width] = colour


def _blob(rng: np.random.Generator, img: np.ndarray, palette: np.ndarray) -> None:
    size = img.shape[0]
    centre = (int(rng.integers(0, size)), int(rng.integers(0, size)))
    axes = (int(rng.integers(size // 20, size // 5)), int(rng.integers(size // 20, size // 5)))
    colour = _colour(rng, palette)
    if rng.random() < 0.7:
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
    else:
        p0 = np.array(centre) - np.array(axes)
        p1 = np.array(centre) + np.array(axes)
        cv2.rectangle(img, tuple(map(int, p0)), tuple(map(int, p1)), colour, -1, cv2.LINE_AA)


def _glyph_row(rng: np.random.Generator, img: np.ndarray, palette: np.ndarray) -> None:
    size = img.shape[0]
    scale = float(rng.uniform(0.5, 1.6)) * size / 256
    thickness = int(rng.integers(1, 4))
    font = _FONTS[int(rng.integers(len(_FONTS)))]
    n = int(rng.integers(3, 12))
    text = "".join(_GLYPHS[int(i)] for i in rng.integers(len(_GLYPHS), size=n))
    if rng.random() < 0.4:
        text = text[: n // 2] + " " + text[n // 2 :]
    x = int(rng.integers(0, size // 3))
    y = int(rng.integers(size // 8, size))
    cv2.putText(img, text, (x, y), font, scale, _colour(rng, palette), thickness, cv2.LINE_AA)
