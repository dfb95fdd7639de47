"""Procedural object library: graspable shape families made deterministically from a seed.

`make_object(family, seed)` always gives the same `ObjectAsset` for the same pair. Each object
is sized for the Panda's parallel gripper (8 cm opening): at least one horizontal width is under
7 cm and the height is 3-20 cm. The visual mesh is closed (watertight once its uv-seam vertices
are welded), centred on its axis-aligned box, and carries a UV-mapped "printed label" texture
(`scenes.textures`) or, for the textureless variant, a flat colour. Collision geometry is the
convex hull for convex families and a hand-made convex decomposition for concave ones (mug, cup,
bowl, L-block), built from the parts the generator knows, so no decomposition tool is needed.

The meshes are built from `scenes.mesh_parts` (surfaces of revolution, prisms, tubes) and
textured with its atlas: a label wrapped around the sides and two tiles for the caps.

Generator seeds are split: `TRAIN_SEEDS` for training data, `TEST_SEEDS` for evaluation.
"""

from __future__ import annotations

import types
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geometry import check_int
from scenes.asset import ObjectAsset, VisualMesh
from scenes.exceptions import InvalidValueError, UnknownNameError
from scenes.mesh_parts import (
    LABEL_BAND,
    Part,
    atlas,
    box_points,
    closed_volume,
    concatenate,
    extrude,
    open_vessel,
    revolve,
    ring_points,
    rotate,
    tube,
    wall_sectors,
)
from scenes.textures import random_rgba

__all__ = [
    "FAMILIES",
    "SYMMETRIC",
    "TRAIN_SEEDS",
    "TEST_SEEDS",
    "SPLITS",
    "DENSITY_RANGE",
    "make_object",
    "sample_object",
]

FAMILIES: tuple[str, ...] = (
    "box",
    "cylinder",
    "bottle",
    "mug",
    "bowl",
    "capsule",
    "lblock",
    "flat",
    "cup",
    "wedge",
)

# Rotational symmetry of the *shape* about its axis (used to pick ADD-S); a printed label
# breaks it visually, the flag follows geometry as the metrics do.
SYMMETRIC: types.MappingProxyType[str, bool] = types.MappingProxyType(
    {
        "box": False,
        "cylinder": True,
        "bottle": True,  # a plain solid of revolution (body, shoulder, neck, cap)
        "mug": False,  # the handle
        "bowl": True,
        "capsule": True,
        "lblock": False,
        "flat": False,  # a stadium-shaped bar: only discrete symmetries
        "cup": True,
        "wedge": False,
    }
)

TRAIN_SEEDS = range(0, 1_000_000)
TEST_SEEDS = range(1_000_000, 2_000_000)
SPLITS: types.MappingProxyType[str, range] = types.MappingProxyType(
    {"train": TRAIN_SEEDS, "test": TEST_SEEDS}
)

DENSITY_RANGE = (300.0, 800.0)  # kg/m^3
TEXTURED_PROBABILITY = 0.8

_CM = 0.01


@dataclass(frozen=True)
class _Shape:
    parts: tuple[Part, ...]
    collision: tuple[np.ndarray, ...]


def make_object(family: str, seed: int, *, textured: bool = True) -> ObjectAsset:
    """The object of `family` made from generator `seed` (any int >= 0), deterministically.

    The textured and textureless variants of one (family, seed) share their geometry and mass.
    Raises UnknownNameError for an unknown family, InvalidValueError for a seed that is not
    an integer >= 0 (Python or numpy).
    """
    if family not in _BUILDERS:
        raise UnknownNameError("family", family, FAMILIES)
    seed = check_int(
        seed,
        "seed",
        0,
        hint=f"train seeds are {TRAIN_SEEDS.start}..{TRAIN_SEEDS.stop - 1}, "
        f"test seeds {TEST_SEEDS.start}..{TEST_SEEDS.stop - 1}",
        error=InvalidValueError,
    )
    root = np.random.SeedSequence([zlib.crc32(family.encode()), seed])
    geom_seq, tex_seq, mass_seq = root.spawn(3)
    shape = _BUILDERS[family](np.random.default_rng(geom_seq))

    vertices, faces, uv = concatenate(shape.parts)
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    vertices = vertices - centre
    collision = tuple(np.asarray(c, dtype=np.float64) - centre for c in shape.collision)

    density = np.random.default_rng(mass_seq).uniform(*DENSITY_RANGE)
    mass = float(density * closed_volume(vertices, faces))

    tex_rng = np.random.default_rng(tex_seq)
    if textured:
        visual = VisualMesh(vertices, faces, uv=uv, texture=atlas(tex_rng))
    else:
        visual = VisualMesh(vertices, faces, rgba=random_rgba(tex_rng))
    return ObjectAsset(
        name=f"{family}_{seed}",
        visual=(visual,),
        collision=collision,
        mass=mass,
        symmetric=SYMMETRIC[family],
        textured=textured,
        source=f"procedural:{family}:{seed}",
        meta={"family": family, "seed": seed, "density": float(density)},
    )


def sample_object(
    rng: np.random.Generator,
    split: str = "train",
    families: Sequence[str] = FAMILIES,
    textured: bool | None = None,
) -> ObjectAsset:
    """A random object: family uniform over `families`, seed uniform over the split's seeds.

    split is "train" or "test" (disjoint seed ranges). textured None draws it (80% textured).
    """
    if split not in SPLITS:
        raise UnknownNameError("split", split, tuple(SPLITS))
    families = tuple(families)
    if not families:
        raise UnknownNameError("family", "", FAMILIES)
    for family in families:
        if family not in _BUILDERS:
            raise UnknownNameError("family", family, FAMILIES)
    family = families[int(rng.integers(len(families)))]
    seeds = SPLITS[split]
    seed = int(rng.integers(seeds.start, seeds.stop))
    if textured is None:
        textured = bool(rng.random() < TEXTURED_PROBABILITY)
    return make_object(family, seed, textured=textured)


# --- families -----------------------------------------------------------------------------


def _box(rng: np.random.Generator) -> _Shape:
    grip = rng.uniform(3.5, 6.8) * _CM
    other = rng.uniform(4.0, 14.0) * _CM
    height = rng.uniform(4.0, 18.0) * _CM
    sx, sy = (grip, other) if rng.random() < 0.5 else (other, grip)
    rect = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2
    part = extrude(rect, 0.0, height, axis=2)
    return _Shape((part,), (part.vertices,))


def _cylinder(rng: np.random.Generator) -> _Shape:
    r = rng.uniform(2.0, 3.4) * _CM
    h = rng.uniform(6.0, 16.0) * _CM
    bevel = rng.uniform(0.15, 0.3) * _CM
    profile = [(0, 0), (r - bevel, 0), (r, bevel), (r, h - bevel), (r - bevel, h), (0, h)]
    part = revolve(np.array(profile, dtype=np.float64))
    return _Shape((part,), (part.vertices,))


def _bottle(rng: np.random.Generator) -> _Shape:
    r = rng.uniform(2.3, 3.4) * _CM
    h = rng.uniform(12.0, 20.0) * _CM
    r_neck = rng.uniform(0.9, 1.3) * _CM
    r_cap = r_neck + rng.uniform(0.1, 0.25) * _CM
    h_cap = rng.uniform(1.2, 2.0) * _CM
    h_neck = rng.uniform(1.0, 2.5) * _CM
    h_body = rng.uniform(0.5, 0.68) * h
    h_shoulder = h - h_cap - h_neck
    bevel = 0.25 * _CM
    body = [(0, 0), (r - bevel, 0), (r, bevel), (r, h_body)]
    t = np.linspace(0, 1, 7)[1:]
    shoulder = [
        (r_neck + (r - r_neck) * np.cos(0.5 * np.pi * s), h_body + (h_shoulder - h_body) * s)
        for s in t
    ]
    top = [
        (r_neck, h - h_cap),
        (r_cap, h - h_cap),
        (r_cap, h - 0.15 * _CM),
        (r_cap - 0.15 * _CM, h),
        (0, h),
    ]
    profile = np.array(body + shoulder + top, dtype=np.float64)
    part = revolve(profile)
    lower = ring_points(np.array(body + shoulder, dtype=np.float64))
    upper = ring_points(np.array(shoulder[-1:] + top, dtype=np.float64))
    return _Shape((part,), (lower, upper))


def _mug(rng: np.random.Generator) -> _Shape:
    r = rng.uniform(2.8, 3.4) * _CM
    h = rng.uniform(7.0, 11.0) * _CM
    wall = rng.uniform(0.3, 0.45) * _CM
    floor = rng.uniform(0.5, 0.8) * _CM
    body, body_collision = open_vessel(r, r, h, wall, floor, sectors=8)
    tube_r = rng.uniform(0.4, 0.55) * _CM
    half_span = rng.uniform(0.26, 0.32) * h
    reach = rng.uniform(1.8, 2.8) * _CM
    zc = 0.55 * h
    x_in = r - 0.5 * wall
    phi = np.linspace(0.5 * np.pi, -0.5 * np.pi, 11)
    path = np.concatenate(
        [
            [[x_in, 0.0, zc + half_span]],
            np.stack(
                [
                    r + 0.3 * _CM + reach * np.cos(phi),
                    np.zeros_like(phi),
                    zc + half_span * np.sin(phi),
                ],
                axis=1,
            ),
            [[x_in, 0.0, zc - half_span]],
        ]
    )
    handle, rings = tube(path, tube_r, LABEL_BAND)
    handle_collision = [np.concatenate(rings[i : i + 4]) for i in range(0, len(rings) - 1, 3)]
    return _Shape((body, handle), body_collision + tuple(handle_collision))


def _cup(rng: np.random.Generator) -> _Shape:
    r_top = rng.uniform(2.8, 3.45) * _CM
    r_bottom = r_top * rng.uniform(0.7, 0.9)
    h = rng.uniform(7.0, 13.0) * _CM
    wall = rng.uniform(0.25, 0.4) * _CM
    floor = rng.uniform(0.4, 0.7) * _CM
    part, collision = open_vessel(r_bottom, r_top, h, wall, floor, sectors=8)
    return _Shape((part,), collision)


def _bowl(rng: np.random.Generator) -> _Shape:
    r_rim = rng.uniform(2.9, 3.45) * _CM
    r_foot = r_rim * rng.uniform(0.45, 0.6)
    h = rng.uniform(3.0, 5.0) * _CM
    wall = rng.uniform(0.3, 0.4) * _CM
    floor = rng.uniform(0.4, 0.6) * _CM

    def r_out(z: np.ndarray) -> np.ndarray:
        return r_foot + (r_rim - r_foot) * np.sqrt(np.clip(z / h, 0.0, 1.0))

    z_out = h * np.linspace(0, 1, 10) ** 2
    z_in = floor + (h - floor) * np.linspace(1, 0, 10) ** 2
    profile = (
        [(0.0, 0.0)]
        + [(float(r_out(z)), float(z)) for z in z_out]
        + [(float(r_out(z) - wall), float(z)) for z in z_in]
        + [(0.0, floor)]
    )
    part = revolve(np.array(profile))
    bottom = ring_points(
        np.array(
            [(0.0, 0.0)]
            + [(float(r_out(z)), float(z)) for z in np.linspace(0, floor, 4)]
            + [(0.0, floor)]
        )
    )
    collision = [bottom]
    bands = (floor, floor + 0.45 * (h - floor), h)
    sectors = 7
    for z0, z1 in zip(bands[:-1], bands[1:], strict=True):
        z = np.linspace(z0, z1, 4)
        section = np.concatenate(
            [np.stack([r_out(z), z], axis=1), np.stack([r_out(z) - wall, z], axis=1)]
        )
        collision += wall_sectors(section, sectors)
    return _Shape((part,), tuple(collision))


def _capsule(rng: np.random.Generator) -> _Shape:
    radius = rng.uniform(1.5, 3.2) * _CM
    length = rng.uniform(max(7.0 * _CM, 2.6 * radius), 16.0 * _CM)
    half = 0.5 * length - radius
    a = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 17)
    bottom = [(radius * np.cos(t), -half + radius * np.sin(t)) for t in a[:9]]
    top = [(radius * np.cos(t), half + radius * np.sin(t)) for t in a[8:]]
    profile = np.array(bottom + top)
    profile[[0, -1], 0] = 0.0
    part = revolve(profile)
    # Lying along x: it rests stably on its side and is grasped across its diameter.
    part = rotate(part, np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]))
    return _Shape((part,), (part.vertices,))


def _lblock(rng: np.random.Generator) -> _Shape:
    width = rng.uniform(3.0, 6.5) * _CM
    length = rng.uniform(8.0, 14.0) * _CM
    base_h = rng.uniform(2.5, 4.0) * _CM
    post_w = rng.uniform(2.5, 4.0) * _CM
    height = rng.uniform(6.0, 12.0) * _CM
    # The L in the (x, z) plane; vertex 0 is the outer corner, so a fan from it is valid.
    outline = np.array(
        [[0, 0], [length, 0], [length, base_h], [post_w, base_h], [post_w, height], [0, height]]
    )
    part = extrude(outline, -0.5 * width, 0.5 * width, axis=1)
    y = (-0.5 * width, 0.5 * width)
    base = box_points((0, length), y, (0, base_h))
    post = box_points((0, post_w), y, (0, height))
    return _Shape((part,), (base, post))


def _flat(rng: np.random.Generator) -> _Shape:
    width = rng.uniform(4.0, 6.8) * _CM
    length = rng.uniform(max(8.0 * _CM, 1.2 * width), 14.0 * _CM)
    height = rng.uniform(3.0, 4.0) * _CM
    r = 0.5 * width
    cx = 0.5 * length - r
    a = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 13)
    right = np.stack([cx + r * np.cos(a), r * np.sin(a)], axis=1)
    outline = np.concatenate([right, -right])
    part = extrude(outline, 0.0, height, axis=2)
    return _Shape((part,), (part.vertices,))


def _wedge(rng: np.random.Generator) -> _Shape:
    width = rng.uniform(3.0, 6.5) * _CM
    base = rng.uniform(6.0, 12.0) * _CM
    height = rng.uniform(4.0, 9.0) * _CM
    apex = rng.uniform(0.0, 0.4) * base
    outline = np.array([[0.0, 0.0], [base, 0.0], [apex, height]])
    part = extrude(outline, -0.5 * width, 0.5 * width, axis=1)
    return _Shape((part,), (part.vertices,))


_BUILDERS = {
    "box": _box,
    "cylinder": _cylinder,
    "bottle": _bottle,
    "mug": _mug,
    "bowl": _bowl,
    "capsule": _capsule,
    "lblock": _lblock,
    "flat": _flat,
    "cup": _cup,
    "wedge": _wedge,
}
assert tuple(_BUILDERS) == FAMILIES
