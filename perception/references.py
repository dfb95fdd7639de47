"""Rendering reference views of an `ObjectAsset` and registering it: the thin layer of
perception that imports `sim` and `scenes`. The maths is in `perception.registration`.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np

from geometry import check_number, invert, look_at
from perception.box import Box3D
from perception.estimators.base import make_estimator
from perception.exceptions import InvalidInputError
from perception.record import ObjectRecord
from perception.registration import (
    ReferenceView,
    box_from_depth,
    box_from_silhouettes,
    build_record,
    camera_distance,
    reference_poses,
)
from perception.types import FeatureSource
from scenes.asset import ObjectAsset
from scenes.textures import label_texture
from sim.camera import fovy_from_intrinsics
from sim.object_view import ObjectViewRenderer

__all__ = [
    "render_references",
    "register",
    "noisy_box",
    "render_query",
    "random_background",
    "BACKGROUNDS",
]

BACKGROUNDS = ("random", "plain", "textured", "black")


def random_background(rng: np.random.Generator, height: int, width: int, kind: str) -> np.ndarray:
    """A background [H, W, 3] uint8: "plain" (one random colour), "textured" (a random label
    texture or smooth colour noise), "random" (either, half and half), "black"."""
    if kind not in BACKGROUNDS:
        raise InvalidInputError(f"background must be one of {BACKGROUNDS}, got {kind!r}")
    if kind == "black":
        return np.zeros((height, width, 3), np.uint8)
    if kind == "random":
        kind = "plain" if rng.random() < 0.5 else "textured"
    if kind == "plain":
        img = np.empty((height, width, 3), np.uint8)
        img[:] = rng.integers(0, 256, 3)
        return img
    if rng.random() < 0.5:
        return cv2.resize(label_texture(rng, 128), (width, height), interpolation=cv2.INTER_LINEAR)
    low = rng.integers(0, 256, (4, 4, 3)).astype(np.uint8)
    img = cv2.resize(low, (width, height), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    return np.clip(img + rng.normal(0, rng.uniform(2, 20), img.shape), 0, 255).astype(np.uint8)


def render_references(
    asset: ObjectAsset,
    n_views: int,
    rng: np.random.Generator,
    *,
    size: int = 256,
    fovy_deg: float = 30.0,
    background: str = "random",
    hemisphere: bool = False,
    fill: float = 0.8,
    renderer: ObjectViewRenderer | None = None,
) -> list[ReferenceView]:
    """n_views reference views of `asset` alone, from farthest-point sampled viewpoints.

    Images are size x size; the camera distance makes the object's bounding sphere span
    `fill` of the field of view. Each view has its own background (see `random_background`).
    Pass `renderer` (size x size, same fovy) to reuse one across objects of the same asset.
    """
    radius = 0.5 * float(np.linalg.norm(asset.extents))
    centre = 0.5 * (asset.box_min + asset.box_max)
    poses = reference_poses(
        n_views, rng, radius_m=radius, fovy_deg=fovy_deg, hemisphere=hemisphere, fill=fill
    )
    # Aim at the box centre (the object origin need not be inside the object).
    poses[:, :3, 3] -= poses[:, :3, :3] @ centre
    own = renderer is None
    renderer = renderer or ObjectViewRenderer(asset, size, size, fovy_deg)
    try:
        views = []
        for T in poses:
            bg = random_background(rng, size, size, background)
            v = renderer.render(T, bg)
            views.append(ReferenceView(v.rgb, v.depth, v.mask, v.K, v.T_cam_obj))
    finally:
        if own:
            renderer.close()
    return views


def register(
    asset: ObjectAsset,
    n_views: int,
    rng: np.random.Generator,
    *,
    box_source: str = "depth",
    crop_size: int = 128,
    render_size: int = 256,
    fovy_deg: float = 30.0,
    background: str = "random",
    hemisphere: bool = False,
    pose_noise: tuple[float, float] = (0.0, 0.0),
    features: tuple[str | FeatureSource, ...] = ("matching",),
    box_noise: float = 0.0,
    box_rng: np.random.Generator | None = None,
) -> ObjectRecord:
    """Register `asset` from n_views rendered reference views: the record estimators use.

    box_source: "depth" (masked depth, BoxDreamer's way), "rgb" (silhouette carving, no
    depth), or "true" (the mesh's box: an upper bound). pose_noise: (rotation degrees,
    translation metres) standard deviations added to the reference poses the registration
    believes. features: estimators (names, or estimators already built) whose reference
    features are cached in the record.
    box_noise: standard deviation of each bound of that box, a fraction of its extent on that
    axis (`noisy_box`), drawn from `box_rng` (a stream of its own, so the views do not change
    with it); 0: the box as found. The record's meta holds the time of each step
    ("timings_ms").
    """
    t0 = time.perf_counter()
    views = render_references(
        asset,
        n_views,
        rng,
        size=render_size,
        fovy_deg=fovy_deg,
        background=background,
        hemisphere=hemisphere,
    )
    t_render = time.perf_counter()
    true_box = (asset.box_min, asset.box_max) if box_source == "true" else None
    meta = {"source": asset.source, "render_size": render_size, "fovy_deg": fovy_deg}
    source = box_source
    if box_noise:
        check_number(
            box_noise, "box_noise", 0, low_open=True, what="a fraction", error=InvalidInputError
        )
        if box_rng is None:
            raise InvalidInputError(
                f"box_noise {box_noise!r} needs a box_rng (np.random.Generator), got none"
            )
        found = {"depth": box_from_depth, "rgb": box_from_silhouettes}
        box = found[box_source](views) if box_source in found else Box3D(*true_box)
        noisy = noisy_box(box, box_noise, box_rng)
        true_box, source = (noisy.min, noisy.max), "true"  # the noisy box, taken as given
        meta.update(box_noise=box_noise, box_from=box_source)
    record = build_record(
        views,
        rng,
        name=asset.name,
        box_source=source,
        crop_size=crop_size,
        pose_noise=pose_noise,
        features=tuple(make_estimator(f) if isinstance(f, str) else f for f in features),
        true_box=true_box,
        meta=meta,
    )
    timings = dict(record.meta["timings_ms"])
    timings["render"] = 1e3 * (t_render - t0)
    timings["total"] = 1e3 * (time.perf_counter() - t0)
    return dataclasses.replace(record, meta={**record.meta, "timings_ms": timings})


def render_query(
    renderer: ObjectViewRenderer,
    asset: ObjectAsset,
    rng: np.random.Generator,
    *,
    fill_range: tuple[float, float] = (0.3, 0.7),
    background: str = "random",
) -> ReferenceView:
    """A random view of `asset` alone, for testing estimators: a random viewing direction,
    roll and distance (the bounding sphere spans `fill_range` of the view), aimed within the
    central half of the image, on a random background. `renderer` must render `asset`."""
    radius = 0.5 * float(np.linalg.norm(asset.extents))
    centre = 0.5 * (asset.box_min + asset.box_max)
    fovy = fovy_from_intrinsics(renderer.K, renderer.height)
    d = camera_distance(radius, fovy, float(rng.uniform(*fill_range)))
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    T_cam_obj = invert(look_at(centre + d * direction, centre, up=rng.normal(size=3)))
    # Shift the object off-centre by up to a quarter of the view.
    half_width = d * np.tan(np.radians(fovy) / 2.0)
    T_cam_obj[:2, 3] += rng.uniform(-0.25, 0.25, 2) * half_width
    bg = random_background(rng, renderer.height, renderer.width, background)
    v = renderer.render(T_cam_obj, bg)
    return ReferenceView(v.rgb, v.depth, v.mask, v.K, v.T_cam_obj)


def noisy_box(box: Box3D, sigma: float, rng: np.random.Generator) -> Box3D:
    """`box` with each of its 6 bounds moved by N(0, sigma * extent on that axis) (metres);
    the result keeps at least 10 % of each extent."""
    ext = box.extents
    lo = box.min + rng.normal(0.0, sigma, 3) * ext
    hi = box.max + rng.normal(0.0, sigma, 3) * ext
    mid = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo), 0.05 * ext)
    return Box3D(mid - half, mid + half)
