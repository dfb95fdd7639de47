"""The rigid symmetries of a registered object, found from its reference surface points.

`object_symmetries(points_obj, box)` returns the transforms S = T_obj_obj' [S, 4, 4] under
which the object maps onto itself, identity first: a pose T_world_obj and every
T_world_obj @ S put the object's surface in the same place, so a pose estimate that is right
only up to S (ADD-S-correct, as for a can turned about its axis) is as good as the true one
for grasping (`tasks.grasp_planner` plans over all of them).

Which transforms are tried: those that matter to a parallel-jaw grasp laid out on the box,
all about axes of the box (object frame) through the box centre:
- a half turn about each box axis;
- where the two other extents are nearly equal (within `equal_extents_rel` of the larger),
  quarter turns about that axis, and turns in steps of `spin_step_deg` (a shape of
  revolution: a can, a capsule, a bowl);
- then products of those accepted (a capsule's end-over-end flip after a spin), until no new
  one appears or `max_symmetries` are found (a sphere's group is not finite).
An axis of symmetry that is not a box axis is not found.

How each is tested: the reference points are partial (a few views, concavities half seen),
so a transformed point that lands where no point was seen is no evidence either way. A
sample of the points is mapped by S (and by S^-1: both directions); each mapped point is
*matched* when a reference point lies within `tol_m` of it (KD-tree), and *contradicted*
when the reference views saw empty space there: it projects outside every object pixel of a
view's mask within `edge_px`, or in front of the observed depth by more than 2 `tol_m` there
(the views carve free space, as a visual hull does). S is accepted when matched / (matched +
contradicted) >= `min_agreement` both ways, and enough of the points are decided. Without
views only the match counts (the share of mapped points matched must reach `min_agreement`
of them): right for complete surfaces (a fused model), weaker for a few partial views.

On 80 procedural test objects (8 of each family) registered from 5 views, every true
candidate agreed at 1.00 and every false one at most 0.93 (a mug turned end over end, a
stadium bar a quarter turn), which the 0.96 default separates; a scanned can that is not
quite round (YCB's tomato soup) agrees at 0.963 for its 60-degree spins, which 0.97 missed
(benchmarks/bench_symmetry.py: 118 of 118 objects then agree with the asset's flag, 117 at
0.97; docs/experiments/symmetry.md). The views must agree with each
other: registered with pose noise (0.5 degrees, 0.5 mm) most symmetries are no longer found
(the identity alone is the safe answer), and its box is off by millimetres anyway.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from geometry import check_int, check_number
from perception.box import Box3D
from perception.exceptions import InvalidInputError

__all__ = [
    "DepthView",
    "Symmetry",
    "colour_agreement",
    "in_free_space",
    "infer_symmetry",
    "object_symmetries",
    "rotation_about",
    "symmetry_axis",
]


class DepthView(Protocol):
    """What the test reads of a reference view (`perception.registration.ReferenceView` and
    `sim.object_view.ObjectView` have it): depth [H, W] metres (0 = none), mask [H, W] bool,
    K [3, 3], T_cam_obj [4, 4] (object frame to camera, OpenCV axes)."""

    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray


def rotation_about(axis: np.ndarray, angle_rad: float, centre: np.ndarray) -> np.ndarray:
    """The rigid transform [4, 4] turning by angle_rad about the line through centre [3]
    along axis [3] (any length > 0), right-handed."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    R = np.eye(3) + s * K + (1.0 - c) * (K @ K)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre, dtype=np.float64) - R @ centre
    return T


def object_symmetries(
    points_obj: np.ndarray,
    box: Box3D,
    *,
    views: Sequence[DepthView] | None = None,
    tol_m: float | None = None,
    spin_step_deg: float = 30.0,
    equal_extents_rel: float = 0.05,
    min_agreement: float = 0.96,
    min_decided: float = 0.5,
    edge_px: int = 2,
    max_test_points: int = 2000,
    max_symmetries: int = 48,
) -> np.ndarray:
    """The symmetries T_obj_obj' [S, 4, 4] of the object, identity first (module docstring).

    points_obj [N, 3]: its surface points, object frame, metres (`record_points` of a
    registration, or a fused model). box: its box, object frame; the candidates turn about its
    axes through its centre. views: the reference views the points came from (poses in the
    object frame); with them, points mapped into unseen space do not count against a
    candidate. tol_m: match distance (default 1.5 % of the box diagonal, at least 0.1 mm).
    spin_step_deg: step of the turns tried about an axis of revolution (a divisor of 360).
    equal_extents_rel: two extents are "nearly equal" within this share of the larger.
    min_agreement: matched share of the decided points (both directions) to accept.
    min_decided: with views, the share of mapped points that must be matched or contradicted
    (else undecided: rejected). edge_px: silhouette margin of the free-space test (pixels).
    max_test_points: mapped points per test (an even thinning of the points).
    max_symmetries: at most this many are returned.

    Deterministic: the same inputs give the same transforms in the same order. Raises
    InvalidInputError for points that are not finite [N>=1, 3] or settings out of range.
    """
    pts = np.asarray(points_obj, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
        raise InvalidInputError(f"points_obj must be finite [N>=1, 3] points, got {pts.shape}")
    if not isinstance(box, Box3D):
        raise InvalidInputError(f"box must be a Box3D, got {type(box).__name__}")
    n_steps = 360.0 / spin_step_deg if spin_step_deg > 0 else math.nan
    if not (math.isfinite(n_steps) and abs(n_steps - round(n_steps)) < 1e-9 and n_steps >= 2):
        raise InvalidInputError(f"spin_step_deg must divide 360 (<= 180), got {spin_step_deg}")
    for name, share in (("min_agreement", min_agreement), ("min_decided", min_decided)):
        check_number(share, name, 0, 1, low_open=True, what="a share", error=InvalidInputError)
    check_int(max_test_points, "max_test_points", 1, error=InvalidInputError)
    check_int(max_symmetries, "max_symmetries", 1, error=InvalidInputError)
    check_int(edge_px, "edge_px", 0, hint="pixels", error=InvalidInputError)
    if tol_m is None:
        tol = max(0.015 * box.diagonal, 1e-4)
    else:
        tol = check_number(
            tol_m, "tol_m", 0, low_open=True, what="a distance (m)", error=InvalidInputError
        )
    test = _Test(pts, views, tol, edge_px, max_test_points, min_agreement, min_decided)

    accepted = [np.eye(4)]
    tried = _Tried()
    generators = []
    for S in _candidates(box, round(n_steps), equal_extents_rel):
        if tried.holds(S):
            continue
        tried.add(S)
        if test(S):
            accepted.append(S)
            generators.append(S)
            if len(accepted) >= max_symmetries:
                return np.stack(accepted)
    # Close under products: each new one is tested as well (tolerances add up).
    i = 1
    while i < len(accepted):
        for G in generators:
            S = accepted[i] @ G
            if tried.holds(S):
                continue
            tried.add(S)
            if test(S):
                accepted.append(S)
                if len(accepted) >= max_symmetries:
                    return np.stack(accepted)
        i += 1
    return np.stack(accepted)


def _candidates(box: Box3D, n_steps: int, equal_rel: float) -> list[np.ndarray]:
    """Half turns about x, y, z; then, per axis whose cross-section is square (nearly),
    quarter turns and the turns in steps of 360 / n_steps degrees, ascending."""
    c, e = box.center, box.extents
    out = [rotation_about(np.eye(3)[a], math.pi, c) for a in range(3)]
    for a in range(3):
        u, v = (e[b] for b in range(3) if b != a)
        if abs(u - v) > equal_rel * max(u, v, 1e-12):
            continue
        angles = {0.5 * math.pi, 1.5 * math.pi}
        angles |= {2.0 * math.pi * k / n_steps for k in range(1, n_steps)}
        out += [rotation_about(np.eye(3)[a], t, c) for t in sorted(angles)]
    return out


class _Tried:
    """The transforms tried so far (identity first), their rotations kept stacked [T, 3, 3]
    as they come (stacking them anew for every look-up cost more than the look-ups)."""

    def __init__(self) -> None:
        self._R = np.empty((16, 3, 3))
        self._R[0] = np.eye(3)
        self._n = 1

    def add(self, S: np.ndarray) -> None:
        if self._n == len(self._R):
            self._R = np.concatenate([self._R, np.empty_like(self._R)])
        self._R[self._n] = S[:3, :3]
        self._n += 1

    def holds(self, S: np.ndarray) -> bool:
        """Whether S equals one tried (all turn about the same centre: rotations decide)."""
        R = self._R[: self._n]
        return bool((np.abs(R - S[:3, :3]).max(axis=(1, 2)) < 1e-6).any())


# The match search's distance bound over the match distance (a bound just past it: only
# whether a point lies within the match distance is read).
_BOUND_SLACK = 1.001


class _Test:
    """Whether a candidate maps the points onto themselves (module docstring)."""

    def __init__(
        self,
        pts: np.ndarray,
        views: Sequence[DepthView] | None,
        tol: float,
        edge_px: int,
        max_points: int,
        min_agreement: float,
        min_decided: float,
    ) -> None:
        # Only distances are read (the same from any tree): the cheaper, unbalanced build.
        self.tree = cKDTree(pts, balanced_tree=False, compact_nodes=False)
        self.sample = pts[:: max(1, math.ceil(len(pts) / max_points))]
        self.tol, self.min_agreement, self.min_decided = tol, min_agreement, min_decided
        self.views = [] if views is None else [_free_space(v, edge_px) for v in views]
        self.stacked = _stack_views(self.views)

    def __call__(self, S: np.ndarray) -> bool:
        return all(self._agrees(T) for T in (S, np.linalg.inv(S)))

    def _agrees(self, T: np.ndarray) -> bool:
        q = self.sample @ T[:3, :3].T + T[:3, 3]
        # Only "within tol" is read: a bound just past it prunes the search (the nearest
        # distance is the same wherever it is below the bound).
        d, _ = self.tree.query(q, distance_upper_bound=_BOUND_SLACK * self.tol)
        matched = d <= self.tol
        if not self.views:
            return float(matched.mean()) >= self.min_agreement
        rest = q[~matched]
        if self.stacked is not None:
            contradicted = _in_free_space_any(rest, *self.stacked, 2.0 * self.tol)
        else:
            contradicted = np.zeros(len(rest), dtype=bool)
            for K, T_cam_obj, free_to in self.views:
                contradicted |= in_free_space(rest, K, T_cam_obj, free_to, 2.0 * self.tol)
        n_matched, n_contradicted = int(matched.sum()), int(contradicted.sum())
        decided = n_matched + n_contradicted
        if decided == 0 or decided < self.min_decided * len(q):
            return False
        return n_matched / decided >= self.min_agreement


def _free_space(view: DepthView, edge_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, T_cam_obj, free_to [H, W]): along each pixel's ray the view saw empty space up to
    free_to metres (inf off the object, the depth on it, 0 where its depth is missing),
    the least over the pixel's (2 edge_px + 1) square so that silhouette edges are spared."""
    depth = np.asarray(view.depth, dtype=np.float64)
    mask = np.asarray(view.mask, dtype=bool)
    K, T = np.asarray(view.K, dtype=np.float64), np.asarray(view.T_cam_obj, dtype=np.float64)
    if depth.ndim != 2 or mask.shape != depth.shape or K.shape != (3, 3) or T.shape != (4, 4):
        raise InvalidInputError(
            f"a view needs depth and mask [H, W], K [3, 3] and T_cam_obj [4, 4], got "
            f"{depth.shape}, {mask.shape}, {K.shape}, {T.shape}"
        )
    free_to = np.where(mask, np.where(np.isfinite(depth) & (depth > 0), depth, 0.0), np.inf)
    if edge_px > 0:
        free_to = minimum_filter(free_to, size=2 * edge_px + 1, mode="nearest")
    return K, T, free_to


def in_free_space(
    xyz: np.ndarray, K: np.ndarray, T_cam_obj: np.ndarray, free_to: np.ndarray, margin: float
) -> np.ndarray:
    """[N] bool: points xyz [N, 3] (object frame) that a view (K, T_cam_obj) saw as empty by
    `margin` m: nearer its camera than free_to [H, W] (metres of empty space along each
    pixel's ray, inf where it saw past everything) less the margin. Points off its image or
    behind its camera are not seen."""
    cam = xyz @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    z = cam[:, 2]
    out = np.zeros(len(xyz), dtype=bool)
    front = z > 1e-6
    if front.all():  # as a rule: no copies of the points in front
        x, y, zf, idx = cam[:, 0], cam[:, 1], z, np.arange(len(z))
    else:
        idx = np.flatnonzero(front)
        x, y, zf = cam[idx, 0], cam[idx, 1], z[idx]
    u = np.round(K[0, 0] * x / zf + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * y / zf + K[1, 2]).astype(np.int64)
    h, w = free_to.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    idx = idx[inside]
    out[idx] = z[idx] < free_to.ravel()[v[inside] * w + u[inside]] - margin
    return out


def _stack_views(
    views: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """`_in_free_space_any`'s form of `_free_space` views (K, T_cam_obj, free_to [H, W]):
    rotations side by side [3, 3 V], translations [3 V], intrinsics (fx, cx, fy, cy) [4, V]
    and free_to stacked [V, H, W]; None without views or when their images differ in size."""
    if not views or len({v[2].shape for v in views}) != 1:
        return None
    R_all = np.concatenate([T[:3, :3].T for _, T, _ in views], axis=1)
    t_all = np.concatenate([T[:3, 3] for _, T, _ in views])
    K = np.array([[k[a, b] for k, _, _ in views] for a, b in ((0, 0), (0, 2), (1, 1), (1, 2))])
    return R_all, t_all, K, np.stack([f for _, _, f in views])


def _in_free_space_any(
    xyz: np.ndarray,
    R_all: np.ndarray,
    t_all: np.ndarray,
    K: np.ndarray,
    free_to: np.ndarray,
    margin: float,
) -> np.ndarray:
    """[N] bool: the points xyz [N, 3] (object frame) that any of V views saw as empty by
    `margin` m (`in_free_space` of each, or-ed; the views as `_stack_views` gives them; the
    same arithmetic per point and view)."""
    n_views, h, w = free_to.shape
    cam = (xyz @ R_all + t_all).reshape(len(xyz), n_views, 3)
    z = cam[..., 2]
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    u = np.round(K[0] * cam[..., 0] / zs + K[1]).astype(np.int64)
    v = np.round(K[2] * cam[..., 1] / zs + K[3]).astype(np.int64)
    ok = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    n, j = np.nonzero(ok)
    out = np.zeros(len(xyz), dtype=bool)
    out[n[z[n, j] < free_to[j, v[n, j], u[n, j]] - margin]] = True
    return out


# --- what a registration infers: the shape's symmetries, and which of them the colour keeps ---


class RecordViews(Protocol):
    """What `infer_symmetry` reads of a registration (`perception.record.ObjectRecord` has
    it): box, crops [N, S, S, 3] uint8, masks [N, S, S] bool, depths [N, S, S] metres (0 =
    none), K_crops [N, 3, 3], T_cam_obj [N, 4, 4]."""

    box: Box3D
    crops: np.ndarray
    masks: np.ndarray
    depths: np.ndarray
    K_crops: np.ndarray
    T_cam_obj: np.ndarray


# All the points of 5 to 10 views of 128 x 128 crops.
SHAPE_POINTS = 100_000
# A surface point whose colour is compared: chromaticity within this (L1 of r, g, b shares)...
CHROMA_TOL = 0.06
# ... plus this over the darker one's r + g + b (0-765).
CHROMA_DARK = 6.0
# A turn keeps the look where its pairs agree nearly as often as the same point's two views do.
LOOK_SLACK = 0.15


@dataclass(frozen=True, eq=False)
class Symmetry:
    """The symmetries a registration inferred for an object (`infer_symmetry`), object frame.

    turns [S, 4, 4]: the rigid transforms T_obj_obj' that map the object's *shape* onto
    itself (`object_symmetries` of the reference depth), identity first; looks_same [S] bool:
    which of them also keep its look (the reference colour finds itself again: a plain box's
    half turn, not a printed one's), True for the identity. source: how they were found
    ("references": from the reference depth and colour; "no depth": a registration without
    depth, the identity; "inferred on load (...)": one of those, for a record file written
    before records held them; "not inferred": the default of a record built by hand).
    A pose right up to a shape turn is as good for a grasp (`tasks.grasp_planner` plans over
    `turns`); one right up to a look-same turn cannot be told from the truth by any camera.
    """

    turns: np.ndarray
    looks_same: np.ndarray
    source: str = "references"

    def __post_init__(self) -> None:
        T = np.asarray(self.turns, dtype=np.float64)
        look = np.asarray(self.looks_same, dtype=bool)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0 or not np.isfinite(T).all():
            raise InvalidInputError(f"Symmetry.turns must be finite [S>=1, 4, 4], got {T.shape}")
        if np.abs(T[0] - np.eye(4)).max() > 1e-9:
            raise InvalidInputError("Symmetry.turns must start with the identity")
        if look.shape != (len(T),) or not look[0]:
            raise InvalidInputError(
                f"Symmetry.looks_same must be [{len(T)}] bool, True for the identity, got "
                f"{look.shape}"
            )
        T.setflags(write=False)
        look.setflags(write=False)
        object.__setattr__(self, "turns", T)
        object.__setattr__(self, "looks_same", look)

    @classmethod
    def identity(cls, source: str = "no depth") -> Symmetry:
        """No symmetry but the identity (an object whose shape nothing maps onto itself, or a
        registration without depth to tell)."""
        return cls(np.eye(4)[None], np.ones(1, dtype=bool), source)

    def axis(self, box: Box3D, *, looks: bool = False) -> np.ndarray | None:
        """The box axis [3] (object frame, unit) of a continuous symmetry (`symmetry_axis`) of
        the shape, or with looks=True of the look as well; None if there is none."""
        return symmetry_axis(self.turns[self.looks_same] if looks else self.turns, box)

    def discrete(self, *, looks: bool = False) -> np.ndarray:
        """The turns [S', 4, 4], identity first, of the shape (looks=True: that keep the
        look too)."""
        return self.turns[self.looks_same] if looks else self.turns


def infer_symmetry(record: RecordViews, *, max_pairs: int = 1500, **kwargs) -> Symmetry:
    """The symmetries of a registered object: those of the shape the reference depth shows
    (`object_symmetries` on all the back-projected reference depth, tested against the views'
    free space; identity first), and which of them the reference colour keeps
    (`colour_agreement`: a printed box's half turn maps its shape onto itself but its label
    elsewhere; a turn keeps the look where its share is within `LOOK_SLACK` of the identity's
    across views). The identity alone for a registration without depth. kwargs go to
    `object_symmetries`. Deterministic: the same record gives the same Symmetry."""
    points = _record_points(record, SHAPE_POINTS)
    if len(points) == 0:
        return Symmetry.identity("no depth")
    views = [
        _View(depth, mask, K, T)
        for depth, mask, K, T in zip(
            record.depths, record.masks, record.K_crops, record.T_cam_obj, strict=True
        )
    ]
    shape = object_symmetries(points, record.box, views=views, **kwargs)
    if len(shape) == 1:
        return Symmetry(shape, np.ones(1, dtype=bool))
    same, base = colour_agreement(record, shape, max_pairs=max_pairs)
    looks = same >= base - LOOK_SLACK
    looks[0] = True
    return Symmetry(shape, looks)


def colour_agreement(
    record: RecordViews, transforms: np.ndarray, *, max_pairs: int = 1500
) -> tuple[np.ndarray, float]:
    """(share [S], base): for each transform S [S, 4, 4], the share of reference surface
    pixels whose colour the turn finds again: a masked pixel of view i with depth, at object
    point X, is compared with the pixel of each view j that sees S X on its surface (its depth
    within 1.5 % of the box diagonal of S X's, off the silhouette edge), agreeing when their
    chromaticities lie within `CHROMA_TOL` (+ `CHROMA_DARK` over the darker's r + g + b:
    brightness is not compared, since shading differs between views).
    base: the same share for the identity across two different views (the same point seen
    twice: what rendering, shading and resampling leave of agreement). At most max_pairs
    pixels per view, evenly thinned."""
    n = len(record.crops)
    if n == 0:
        return np.zeros(len(transforms)), 0.0
    tol = max(0.015 * record.box.diagonal, 1e-4)
    samples, targets = [], []
    for i in range(n):
        depth = np.asarray(record.depths[i], dtype=np.float64)
        mask = np.asarray(record.masks[i], dtype=bool)
        inner = _eroded(mask) & (depth > 0)
        v, u = np.nonzero(inner)
        step = max(1, math.ceil(len(v) / max_pairs))
        v, u = v[::step], u[::step]
        K, T = np.asarray(record.K_crops[i]), np.asarray(record.T_cam_obj[i])
        z = depth[v, u]
        cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
        T_obj_cam = np.linalg.inv(T)
        X = cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
        samples.append((X, record.crops[i][v, u].astype(np.float64)))
        targets.append((K, T, depth, inner, record.crops[i].astype(np.float64)))

    # Every target view at once (the same arithmetic per point and view as one at a time):
    # the rotations side by side [3, 3 n], translations [3 n], images stacked [n, S, S].
    R_all = np.concatenate([T[:3, :3].T for _, T, *_ in targets], axis=1)
    t_all = np.concatenate([T[:3, 3] for _, T, *_ in targets])
    fx, cx, fy, cy = (np.array([t[0][a, b] for t in targets]) for a, b in _K_ENTRIES)
    depths = np.stack([t[2] for t in targets])
    inners = np.stack([t[3] for t in targets])
    rgbs = np.stack([t[4] for t in targets])
    h, w = depths.shape[1:]
    views = np.arange(n)
    inners_flat, depths_flat = inners.ravel(), depths.ravel()
    chroma_flat, bright_flat = _chroma(rgbs.reshape(-1, 3))
    sample_chroma = [_chroma(colour) for _, colour in samples]

    def share(S: np.ndarray, same_view: bool) -> float:
        agree = total = 0
        for i, (X, _) in enumerate(samples):
            Y = X @ S[:3, :3].T + S[:3, 3]
            cam = (Y @ R_all + t_all).reshape(len(Y), n, 3)
            z = cam[..., 2]
            ok = z > 1e-6
            zs = np.where(ok, z, 1)
            u = np.round(fx * cam[..., 0] / zs + cx).astype(np.int64)
            v = np.round(fy * cam[..., 1] / zs + cy).astype(np.int64)
            ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
            if not same_view:
                ok[:, i] = False
            flat = np.where(ok, (views * h + v) * w + u, 0)  # pixel of the stacked images
            ok &= inners_flat[flat] & (np.abs(depths_flat[flat] - z) < tol)
            if not ok.any():
                continue
            pix = np.nonzero(ok)
            (ca, sa), at = sample_chroma[i], flat[pix]
            chroma = np.abs(ca[pix[0]] - chroma_flat[at]).sum(axis=1)
            # Alike: chromaticity within CHROMA_TOL, 8-bit steps weighing more in the darker.
            limit = CHROMA_TOL + CHROMA_DARK / np.minimum(sa[pix[0]], bright_flat[at])
            agree += int((chroma <= limit).sum())
            total += len(pix[0])
        return agree / total if total else 0.0

    base = share(np.eye(4), same_view=False)
    return np.array([share(S, same_view=True) for S in transforms]), base


# (row, column) of fx, cx, fy, cy in an intrinsics matrix K.
_K_ENTRIES = ((0, 0), (0, 2), (1, 1), (1, 2))


def _chroma(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(shares [M, 3], r + g + b + 3 [M]) of colours c [M, 3] (0-255): each colour's
    chromaticity ((r + 1) / (r + g + b + 3), ...) and brightness, as `colour_agreement`
    compares them."""
    total = c.sum(axis=1) + 3.0
    return (c + 1.0) / total[:, None], total


def _eroded(mask: np.ndarray) -> np.ndarray:
    """The mask less its one-pixel rim (where the colour blends with the background)."""
    from scipy.ndimage import binary_erosion

    return binary_erosion(mask, iterations=1)


class _View:
    """A reference view as `object_symmetries` reads it (`DepthView`)."""

    def __init__(self, depth: np.ndarray, mask: np.ndarray, K: np.ndarray, T: np.ndarray):
        self.depth, self.mask, self.K, self.T_cam_obj = depth, mask, K, T


def _record_points(record: RecordViews, max_points: int) -> np.ndarray:
    """Object-frame points [M, 3] of the masked reference depth, evenly thinned."""
    clouds = []
    for depth, mask, K, T in zip(
        record.depths, record.masks, record.K_crops, record.T_cam_obj, strict=True
    ):
        valid = (np.asarray(depth) > 0) & np.asarray(mask, dtype=bool)
        v, u = np.nonzero(valid)
        if not len(v):
            continue
        z = np.asarray(depth)[v, u].astype(np.float64)
        cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
        T_obj_cam = np.linalg.inv(T)
        clouds.append(cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3])
    if not clouds:
        return np.zeros((0, 3))
    pts = np.concatenate(clouds)
    return pts[:: max(1, math.ceil(len(pts) / max_points))]


def symmetry_axis(
    symmetries: np.ndarray, box: Box3D, spin_step_deg: float = 30.0
) -> np.ndarray | None:
    """The box axis [3] (object frame, unit) about which every turn in steps of spin_step_deg
    is among `symmetries` (a continuous symmetry, as `object_symmetries` samples one), or
    None."""
    S = np.asarray(symmetries, dtype=np.float64)
    R = S[:, :3, :3]  # all turn about the same centre: rotations decide (`_Tried.holds`)
    n = round(360.0 / spin_step_deg)
    for a in range(3):
        axis = np.eye(3)[a]
        turns = (rotation_about(axis, 2.0 * math.pi * k / n, box.center) for k in range(1, n))
        if all((np.abs(R - T[:3, :3]).max(axis=(1, 2)) < 1e-6).any() for T in turns):
            return axis
    return None
