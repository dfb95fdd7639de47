"""Procedural object library: graspable shape families made deterministically from a seed.

`make_object(family, seed)` always gives the same `ObjectAsset` for the same pair. Each object
is sized for the Panda's parallel gripper (8 cm opening): at least one horizontal width is under
7 cm and the height is 3-20 cm. The visual mesh is closed (watertight once its uv-seam vertices
are welded), centred on its axis-aligned box, and carries a UV-mapped "printed label" texture
(`scenes.textures`) or, for the textureless variant, a flat colour. Collision geometry is the
convex hull for convex families and a hand-made convex decomposition for concave ones (mug, cup,
bowl, L-block), built from the parts the generator knows, so no decomposition tool is needed.

Texture atlas [1.5 S, S, 3] (uv in OBJ convention, v up): an S x S label at the top, wrapped
around the sides without stretching (a band of it where the side is long and low), and two
S/2 x S/2 tiles below it for the top and bottom caps.

Generator seeds are split: `TRAIN_SEEDS` for training data, `TEST_SEEDS` for evaluation.
"""

from __future__ import annotations

import types
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from scenes.asset import ObjectAsset, VisualMesh
from scenes.exceptions import InvalidValueError, UnknownNameError
from scenes.textures import label_texture, random_rgba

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
TEXTURE_SIZE = 256  # the label is TEXTURE_SIZE square; the atlas is 1.5 times as tall
TEXTURED_PROBABILITY = 0.8

_SEGMENTS = 48  # columns of a surface of revolution
_LABEL = (0.0, 1.0 / 3.0, 1.0, 1.0)  # uv region (u0, v0, u1, v1), a square of the atlas
_CAP_TOP = (0.0, 0.0, 0.5, 1.0 / 3.0)
_CAP_BOTTOM = (0.5, 0.0, 1.0, 1.0 / 3.0)
_MISC = (0.0, 0.5, 1.0, 2.0 / 3.0)  # a band of the label, for small parts (mug handle)
_CM = 0.01


@dataclass(frozen=True)
class _Part:
    """A closed piece of the visual surface: vertices [V, 3], faces [F, 3], uv [V, 2]."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


@dataclass(frozen=True)
class _Shape:
    parts: tuple[_Part, ...]
    collision: tuple[np.ndarray, ...]


def make_object(family: str, seed: int, *, textured: bool = True) -> ObjectAsset:
    """The object of `family` made from generator `seed` (any int >= 0), deterministically.

    The textured and textureless variants of one (family, seed) share their geometry and mass.
    Raises UnknownNameError for an unknown family, InvalidValueError for a seed that is not
    an integer >= 0 (Python or numpy).
    """
    if family not in _BUILDERS:
        raise UnknownNameError("family", family, FAMILIES)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidValueError(
            f"seed must be an integer >= 0 (train seeds are {TRAIN_SEEDS.start}.."
            f"{TRAIN_SEEDS.stop - 1}, test seeds {TEST_SEEDS.start}..{TEST_SEEDS.stop - 1}), "
            f"got {seed!r}"
        )
    seed = int(seed)
    root = np.random.SeedSequence([zlib.crc32(family.encode()), seed])
    geom_seq, tex_seq, mass_seq = root.spawn(3)
    shape = _BUILDERS[family](np.random.default_rng(geom_seq))

    vertices, faces, uv = _concatenate(shape.parts)
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    vertices = vertices - centre
    collision = tuple(np.asarray(c, dtype=np.float64) - centre for c in shape.collision)

    density = np.random.default_rng(mass_seq).uniform(*DENSITY_RANGE)
    mass = float(density * _closed_volume(vertices, faces))

    tex_rng = np.random.default_rng(tex_seq)
    if textured:
        visual = VisualMesh(vertices, faces, uv=uv, texture=_atlas(tex_rng))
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
    part = _extrude(rect, 0.0, height, axis=2)
    return _Shape((part,), (part.vertices,))


def _cylinder(rng: np.random.Generator) -> _Shape:
    r = rng.uniform(2.0, 3.4) * _CM
    h = rng.uniform(6.0, 16.0) * _CM
    bevel = rng.uniform(0.15, 0.3) * _CM
    profile = [(0, 0), (r - bevel, 0), (r, bevel), (r, h - bevel), (r - bevel, h), (0, h)]
    part = _revolve(np.array(profile, dtype=np.float64))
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
    part = _revolve(profile)
    lower = _ring_points(np.array(body + shoulder, dtype=np.float64))
    upper = _ring_points(np.array(shoulder[-1:] + top, dtype=np.float64))
    return _Shape((part,), (lower, upper))


def _mug(rng: np.random.Generator) -> _Shape:
    r = rng.uniform(2.8, 3.4) * _CM
    h = rng.uniform(7.0, 11.0) * _CM
    wall = rng.uniform(0.3, 0.45) * _CM
    floor = rng.uniform(0.5, 0.8) * _CM
    body, body_collision = _open_vessel(r, r, h, wall, floor, sectors=8)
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
    handle, rings = _tube(path, tube_r, _MISC)
    handle_collision = [np.concatenate(rings[i : i + 4]) for i in range(0, len(rings) - 1, 3)]
    return _Shape((body, handle), body_collision + tuple(handle_collision))


def _cup(rng: np.random.Generator) -> _Shape:
    r_top = rng.uniform(2.8, 3.45) * _CM
    r_bottom = r_top * rng.uniform(0.7, 0.9)
    h = rng.uniform(7.0, 13.0) * _CM
    wall = rng.uniform(0.25, 0.4) * _CM
    floor = rng.uniform(0.4, 0.7) * _CM
    part, collision = _open_vessel(r_bottom, r_top, h, wall, floor, sectors=8)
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
    part = _revolve(np.array(profile))
    bottom = _ring_points(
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
        collision += _sectors(section, sectors)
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
    part = _revolve(profile)
    # Lying along x: it rests stably on its side and is grasped across its diameter.
    part = _rotate(part, np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]))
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
    part = _extrude(outline, -0.5 * width, 0.5 * width, axis=1)
    y = (-0.5 * width, 0.5 * width)
    base = _box_points((0, length), y, (0, base_h))
    post = _box_points((0, post_w), y, (0, height))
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
    part = _extrude(outline, 0.0, height, axis=2)
    return _Shape((part,), (part.vertices,))


def _wedge(rng: np.random.Generator) -> _Shape:
    width = rng.uniform(3.0, 6.5) * _CM
    base = rng.uniform(6.0, 12.0) * _CM
    height = rng.uniform(4.0, 9.0) * _CM
    apex = rng.uniform(0.0, 0.4) * base
    outline = np.array([[0.0, 0.0], [base, 0.0], [apex, height]])
    part = _extrude(outline, -0.5 * width, 0.5 * width, axis=1)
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


# --- mesh builders --------------------------------------------------------------------------


def _open_vessel(
    r_bottom: float, r_top: float, h: float, wall: float, floor: float, sectors: int
) -> tuple[_Part, tuple[np.ndarray, ...]]:
    """A straight-walled open vessel (mug body, cup) and its convex decomposition:
    `sectors` wall pieces plus the floor disk."""
    bevel = min(0.2 * _CM, 0.5 * wall)

    def r_at(z: float) -> float:
        return r_bottom + (r_top - r_bottom) * z / h

    profile = np.array(
        [
            (0.0, 0.0),
            (r_bottom - bevel, 0.0),
            (r_at(bevel), bevel),
            (r_top, h),
            (r_top - wall, h),
            (r_at(floor) - wall, floor),
            (0.0, floor),
        ]
    )
    part = _revolve(profile)
    floor_disk = _ring_points(profile[[0, 1, 2]].tolist() + [(r_at(floor), floor), (0.0, floor)])
    section = np.array(
        [(r_at(floor), floor), (r_top, h), (r_top - wall, h), (r_at(floor) - wall, floor)]
    )
    return part, (floor_disk, *_sectors(section, sectors))


def _revolve(profile: np.ndarray) -> _Part:
    """Surface of revolution about z of a closed profile [K, 2] of (r, z) that starts and ends
    on the axis (r = 0). Mostly-horizontal runs of the profile get planar cap uv, the rest the
    wrapped label; each run has its own vertices so uv can jump between runs."""
    profile = np.asarray(profile, dtype=np.float64)
    d = np.diff(profile, axis=0)
    is_cap = np.abs(d[:, 1]) < 0.35 * np.abs(d[:, 0])
    z_mid = 0.5 * (profile[:, 1].min() + profile[:, 1].max())
    n = _SEGMENTS
    theta = 2 * np.pi * (np.arange(n + 1) % n) / n
    u = np.arange(n + 1) / n
    parts = []
    start = 0
    for i in range(1, len(d) + 1):
        if i < len(d) and is_cap[i] == is_cap[start]:
            continue
        rows = profile[start : i + 1]
        ring = np.stack(
            [
                rows[:, :1] * np.cos(theta)[None],
                rows[:, :1] * np.sin(theta)[None],
                np.broadcast_to(rows[:, 1:2], (len(rows), n + 1)),
            ],
            axis=-1,
        )  # [R, n + 1, 3]
        if is_cap[start]:
            region = _CAP_TOP if rows[:, 1].mean() > z_mid else _CAP_BOTTOM
            r_max = max(rows[:, 0].max(), 1e-9)
            uv = _in_region(
                region, 0.5 + 0.5 * ring[..., 0] / r_max, 0.5 + 0.5 * ring[..., 1] / r_max
            )
        else:
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(rows, axis=0), axis=1))])
            region = _label_region(2 * np.pi * rows[:, 0].mean(), s[-1])
            s = s / max(s[-1], 1e-12)
            if rows[-1, 1] < rows[0, 1]:  # an inner wall runs downwards: keep the label upright
                s = 1.0 - s
            uu, vv = np.meshgrid(u, s)
            uv = _in_region(region, uu, vv)
        idx = np.arange(len(rows) * (n + 1)).reshape(len(rows), n + 1)
        faces = []
        for k in range(len(rows) - 1):
            a, b = idx[k, :-1], idx[k, 1:]
            c, e = idx[k + 1, :-1], idx[k + 1, 1:]
            if rows[k, 0] > 0:
                faces.append(np.stack([a, b, e], axis=1))
            if rows[k + 1, 0] > 0:
                faces.append(np.stack([a, e, c], axis=1))
        parts.append(
            _Part(ring.reshape(-1, 3), np.concatenate(faces), uv.reshape(-1, 2).astype(np.float32))
        )
        start = i
    return _closed_part(parts)


def _extrude(outline: np.ndarray, c0: float, c1: float, axis: int) -> _Part:
    """Prism of a 2D outline [P, 2] (star-shaped from vertex 0) between c0 and c1 along `axis`.

    axis 2: outline is (x, y); axis 1: outline is (x, z). The sides get the wrapped label
    (u along the perimeter, v along the axis, or up for axis 1), the end faces planar tiles.
    """
    outline = np.asarray(outline, dtype=np.float64)
    p = len(outline)

    def to_xyz(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        return np.stack([a, b, c] if axis == 2 else [a, c, b], axis=-1)

    closed = np.concatenate([outline, outline[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    region = _label_region(s[-1], abs(c1 - c0))
    s = s / s[-1]
    side_v = np.concatenate(
        [to_xyz(closed[:, 0], closed[:, 1], np.full(p + 1, c)) for c in (c0, c1)]
    )
    # v runs along the prism axis (up for axis 2; across the L or wedge for axis 1).
    uv = np.concatenate([_in_region(region, s, np.full(p + 1, v)) for v in (0.0, 1.0)])
    i = np.arange(p)
    side_f = np.concatenate(
        [np.stack([i, i + 1, i + p + 2], 1), np.stack([i, i + p + 2, i + p + 1], 1)]
    )
    parts = [_Part(side_v, side_f, uv.astype(np.float32))]
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    span = max(hi[0] - lo[0], hi[1] - lo[1])
    fan = np.stack([np.zeros(p - 2, int), np.arange(1, p - 1), np.arange(2, p)], axis=1)
    for c, region, faces in ((c0, _CAP_BOTTOM, fan[:, ::-1]), (c1, _CAP_TOP, fan)):
        verts = to_xyz(outline[:, 0], outline[:, 1], np.full(p, c))
        cap_uv = _in_region(region, (outline[:, 0] - lo[0]) / span, (outline[:, 1] - lo[1]) / span)
        parts.append(_Part(verts, faces, cap_uv.astype(np.float32)))
    return _closed_part(parts)


def _tube(path: np.ndarray, radius: float, region: tuple) -> tuple[_Part, list[np.ndarray]]:
    """A closed tube of circular section along a polyline `path` [K, 3] lying in the xz
    plane, with flat end caps. Returns the part and its cross-section rings [m, 3] each."""
    m = 12
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    binormal = np.array([0.0, 1.0, 0.0])
    normal = np.cross(binormal, tangent)
    alpha = 2 * np.pi * (np.arange(m + 1) % m) / m
    rings = (
        path[:, None]
        + radius * np.cos(alpha)[None, :, None] * normal[:, None]
        + radius * np.sin(alpha)[None, :, None] * binormal
    )  # [K, m + 1, 3]
    k = len(path)
    idx = np.arange(k * (m + 1)).reshape(k, m + 1)
    a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate(
        [np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, c], -1).reshape(-1, 3)]
    )
    t = np.linspace(0, 1, k)
    uu, vv = np.meshgrid(np.arange(m + 1) / m, t)
    parts = [_Part(rings.reshape(-1, 3), faces, _in_region(region, vv, uu).reshape(-1, 2))]
    for end, flip in ((0, True), (k - 1, False)):
        verts = np.concatenate([path[end : end + 1], rings[end, :m]])
        j = np.arange(m)
        fan = np.stack([np.zeros(m, int), 1 + j, 1 + (j + 1) % m], axis=1)
        cap_uv = _in_region(region, np.full(m + 1, t[end]), np.full(m + 1, 0.5))
        parts.append(_Part(verts, fan[:, ::-1] if flip else fan, cap_uv))
    return _closed_part(parts), [r[:m] for r in rings]


def _ring_points(profile: np.ndarray | list, n: int = 16) -> np.ndarray:
    """Points [K * n, 3] of a profile (r, z) revolved at n angles (for convex parts)."""
    profile = np.asarray(profile, dtype=np.float64)
    theta = 2 * np.pi * np.arange(n) / n
    pts = np.stack(
        [
            profile[:, :1] * np.cos(theta),
            profile[:, :1] * np.sin(theta),
            np.broadcast_to(profile[:, 1:2], (len(profile), n)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    return np.unique(np.round(pts, 9), axis=0)


def _sectors(section: np.ndarray, count: int) -> list[np.ndarray]:
    """Convex pieces of a revolved wall: the (r, z) `section` [S, 2] swept over `count` equal
    angular sectors; each piece is the section at 3 angles of its sector."""
    pieces = []
    for s in range(count):
        theta = 2 * np.pi * (s + np.array([0.0, 0.5, 1.0])) / count
        pts = np.stack(
            [
                section[:, :1] * np.cos(theta),
                section[:, :1] * np.sin(theta),
                np.broadcast_to(section[:, 1:2], (len(section), 3)),
            ],
            axis=-1,
        )
        pieces.append(pts.reshape(-1, 3))
    return pieces


def _box_points(x: tuple, y: tuple, z: tuple) -> np.ndarray:
    return np.array([[a, b, c] for a in x for b in y for c in z], dtype=np.float64)


def _label_region(width: float, height: float) -> tuple[float, float, float, float]:
    """The part of the label region that covers a surface `width` x `height` (metres) without
    stretching the image: the full label in one direction, a centred band in the other."""
    u0, v0, u1, v1 = _LABEL
    aspect = width / max(height, 1e-9)  # the label is square in pixels
    if aspect >= 1.0:
        half = 0.5 * (v1 - v0) / aspect
        vm = 0.5 * (v0 + v1)
        return (u0, vm - half, u1, vm + half)
    half = 0.5 * (u1 - u0) * aspect
    um = 0.5 * (u0 + u1)
    return (um - half, v0, um + half, v1)


def _atlas(rng: np.random.Generator) -> np.ndarray:
    """Label [S, S] above the top and bottom cap tiles [S/2, S/2]: [1.5 S, S, 3] uint8."""
    label = label_texture(rng, TEXTURE_SIZE)
    caps = [label_texture(rng, TEXTURE_SIZE // 2) for _ in range(2)]
    return np.concatenate([label, np.concatenate(caps, axis=1)], axis=0)


def _in_region(region: tuple, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0, v0, u1, v1 = region
    return np.stack([u0 + (u1 - u0) * np.asarray(u), v0 + (v1 - v0) * np.asarray(v)], axis=-1)


def _rotate(part: _Part, R: np.ndarray) -> _Part:
    return _Part(part.vertices @ R.T, part.faces, part.uv)


def _concatenate_parts(parts: Sequence[_Part]) -> _Part:
    v, f, uv = _concatenate(parts)
    return _Part(v, f, uv)


def _concatenate(parts: Sequence[_Part]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts]).astype(np.float64)
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=False)])
    uv = np.concatenate([p.uv for p in parts]).astype(np.float32)
    return vertices, faces.astype(np.int32), uv


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _closed_part(parts: Sequence[_Part]) -> _Part:
    """Join the pieces of one closed surface: faces turned outward, and each piece's u
    mirrored where needed so that its texture reads unmirrored seen from outside (a
    counter-clockwise outward triangle must stay counter-clockwise in uv)."""
    v, f, _ = _concatenate(parts)
    flip = _signed_volume(v, f) < 0
    fixed = []
    for p in parts:
        faces = p.faces[:, ::-1].copy() if flip else p.faces
        a, b, c = (p.uv[faces[:, i]].astype(np.float64) for i in range(3))
        ab, ac = b - a, c - a
        uv = p.uv
        if (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0]).sum() < 0:
            uv = p.uv.copy()
            uv[:, 0] = p.uv[:, 0].min() + p.uv[:, 0].max() - p.uv[:, 0]
        fixed.append(_Part(p.vertices, faces, uv))
    return _concatenate_parts(fixed)


def _closed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume (m^3) enclosed by a closed, outward-oriented mesh (seam duplicates are fine)."""
    return abs(_signed_volume(vertices, faces))
