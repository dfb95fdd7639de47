"""Mesh parts: the pieces procedural objects are built from, and their texture atlas.

A `Part` is a closed piece of a visual surface with its uv. The builders make one from a
profile or an outline (`revolve`, `extrude`, `tube`, `open_vessel`), `closed_part` joins the
pieces of one surface with faces turned outward and no mirrored texture, and `concatenate`
joins parts into one mesh. The convex pieces of a collision decomposition come from
`ring_points`, `wall_sectors` and `box_points`. Lengths in metres.

Texture atlas [1.5 S, S, 3] (`atlas`; S = `TEXTURE_SIZE`; uv in OBJ convention, v up): an
S x S label at the top, wrapped around the sides without stretching (a band of it where the
side is long and low), and two S/2 x S/2 tiles below it for the top and bottom caps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from scenes.textures import label_texture

__all__ = [
    "TEXTURE_SIZE",
    "LABEL_BAND",
    "Part",
    "revolve",
    "extrude",
    "tube",
    "open_vessel",
    "closed_part",
    "rotate",
    "concatenate",
    "closed_volume",
    "ring_points",
    "wall_sectors",
    "box_points",
    "atlas",
]

TEXTURE_SIZE = 256  # the label is TEXTURE_SIZE square; the atlas is 1.5 times as tall

_SEGMENTS = 48  # columns of a surface of revolution
_LABEL = (0.0, 1.0 / 3.0, 1.0, 1.0)  # uv region (u0, v0, u1, v1), a square of the atlas
_CAP_TOP = (0.0, 0.0, 0.5, 1.0 / 3.0)
_CAP_BOTTOM = (0.5, 0.0, 1.0, 1.0 / 3.0)
LABEL_BAND = (0.0, 0.5, 1.0, 2.0 / 3.0)  # a band of the label, for small parts (mug handle)


@dataclass(frozen=True)
class Part:
    """A closed piece of the visual surface: vertices [V, 3], faces [F, 3], uv [V, 2]."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


def open_vessel(
    r_bottom: float, r_top: float, h: float, wall: float, floor: float, sectors: int
) -> tuple[Part, tuple[np.ndarray, ...]]:
    """A straight-walled open vessel (mug body, cup) and its convex decomposition:
    `sectors` wall pieces plus the floor disk."""
    bevel = min(0.002, 0.5 * wall)  # 2 mm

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
    part = revolve(profile)
    floor_disk = ring_points(profile[[0, 1, 2]].tolist() + [(r_at(floor), floor), (0.0, floor)])
    section = np.array(
        [(r_at(floor), floor), (r_top, h), (r_top - wall, h), (r_at(floor) - wall, floor)]
    )
    return part, (floor_disk, *wall_sectors(section, sectors))


def revolve(profile: np.ndarray) -> Part:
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
            Part(ring.reshape(-1, 3), np.concatenate(faces), uv.reshape(-1, 2).astype(np.float32))
        )
        start = i
    return closed_part(parts)


def extrude(outline: np.ndarray, c0: float, c1: float, axis: int) -> Part:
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
    parts = [Part(side_v, side_f, uv.astype(np.float32))]
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    span = max(hi[0] - lo[0], hi[1] - lo[1])
    fan = np.stack([np.zeros(p - 2, int), np.arange(1, p - 1), np.arange(2, p)], axis=1)
    for c, region, faces in ((c0, _CAP_BOTTOM, fan[:, ::-1]), (c1, _CAP_TOP, fan)):
        verts = to_xyz(outline[:, 0], outline[:, 1], np.full(p, c))
        cap_uv = _in_region(region, (outline[:, 0] - lo[0]) / span, (outline[:, 1] - lo[1]) / span)
        parts.append(Part(verts, faces, cap_uv.astype(np.float32)))
    return closed_part(parts)


def tube(path: np.ndarray, radius: float, region: tuple) -> tuple[Part, list[np.ndarray]]:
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
    parts = [Part(rings.reshape(-1, 3), faces, _in_region(region, vv, uu).reshape(-1, 2))]
    for end, flip in ((0, True), (k - 1, False)):
        verts = np.concatenate([path[end : end + 1], rings[end, :m]])
        j = np.arange(m)
        fan = np.stack([np.zeros(m, int), 1 + j, 1 + (j + 1) % m], axis=1)
        cap_uv = _in_region(region, np.full(m + 1, t[end]), np.full(m + 1, 0.5))
        parts.append(Part(verts, fan[:, ::-1] if flip else fan, cap_uv))
    return closed_part(parts), [r[:m] for r in rings]


def ring_points(profile: np.ndarray | list, n: int = 16) -> np.ndarray:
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


def wall_sectors(section: np.ndarray, count: int) -> list[np.ndarray]:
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


def box_points(x: tuple, y: tuple, z: tuple) -> np.ndarray:
    """The 8 corners [8, 3] of the box spanning the (min, max) pairs x, y, z."""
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


def atlas(rng: np.random.Generator) -> np.ndarray:
    """Label [S, S] above the top and bottom cap tiles [S/2, S/2]: [1.5 S, S, 3] uint8."""
    label = label_texture(rng, TEXTURE_SIZE)
    caps = [label_texture(rng, TEXTURE_SIZE // 2) for _ in range(2)]
    return np.concatenate([label, np.concatenate(caps, axis=1)], axis=0)


def _in_region(region: tuple, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    u0, v0, u1, v1 = region
    return np.stack([u0 + (u1 - u0) * np.asarray(u), v0 + (v1 - v0) * np.asarray(v)], axis=-1)


def rotate(part: Part, R: np.ndarray) -> Part:
    """part with its vertices turned by the rotation matrix R [3, 3]."""
    return Part(part.vertices @ R.T, part.faces, part.uv)


def _concatenate_parts(parts: Sequence[Part]) -> Part:
    v, f, uv = concatenate(parts)
    return Part(v, f, uv)


def concatenate(parts: Sequence[Part]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One mesh of the parts: vertices [V, 3] float64, faces [F, 3] int32, uv [V, 2] float32."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts]).astype(np.float64)
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=False)])
    uv = np.concatenate([p.uv for p in parts]).astype(np.float32)
    return vertices, faces.astype(np.int32), uv


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def closed_part(parts: Sequence[Part]) -> Part:
    """Join the pieces of one closed surface: faces turned outward, and each piece's u
    mirrored where needed so that its texture reads unmirrored seen from outside (a
    counter-clockwise outward triangle must stay counter-clockwise in uv)."""
    v, f, _ = concatenate(parts)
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
        fixed.append(Part(p.vertices, faces, uv))
    return _concatenate_parts(fixed)


def closed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume (m^3) enclosed by a closed, outward-oriented mesh (seam duplicates are fine)."""
    return abs(_signed_volume(vertices, faces))
