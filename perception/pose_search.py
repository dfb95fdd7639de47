"""The batched pieces of a pose-hypothesis search against an RGB-D observation.

Poses travel as (A [H, 3, 3], b [H, 3]): T_obj_cam of H hypotheses at once (x_obj = A x_cam +
b), and point sets as planes [3, H, M] (x, y, z arrays), so that the small products run as
wide array operations. The object model is read through a `ModelIndex`, the observation
through a `perception.observation.Observation`: damped point-to-plane Gauss-Newton steps
(`gauss_newton_step`), the free-space test (`free_space_share`, `free_space_pairs`), and the
sets of poses the search builds (`distinct_poses`, `half_turns`, `turned_poses`,
`turn_between`). `perception.estimators.rgbd_search` composes these into its stages.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geometry import rodrigues, rotation_angle_deg
from perception.object_model import ObjectModel
from perception.observation import Observation, subsample
from perception.record import ObjectRecord

__all__ = [
    "ModelIndex",
    "ObservationRows",
    "stack_observations",
    "subsample",
    "apply_poses",
    "nearest_points",
    "gauss_newton_step",
    "facing",
    "project_samples",
    "free_space_violations",
    "free_space_pairs",
    "apply_planes",
    "free_space_share",
    "below_support",
    "distinct_poses",
    "half_turns",
    "turned_poses",
    "turn_between",
    "from_T_cam_obj",
    "to_T_cam_obj",
]


@dataclass
class ModelIndex:
    """A record's object model indexed for the search: its points and normals (float64, and
    as contiguous planes [3, N]), their KD-tree, the indices of the evenly spread sample the
    free-space test projects, and the centroid of the surface facing each grid viewpoint
    [V, 3] (`perception.estimators.rgbd_search.model_index` builds it once per record)."""

    record: ObjectRecord
    model: ObjectModel
    tree: cKDTree
    points: np.ndarray
    normals: np.ndarray
    sample: np.ndarray
    facing_centroids: np.ndarray
    points_planes: np.ndarray  # [3, N]: points.T, contiguous
    normals_planes: np.ndarray
    spins: bool | None = None  # the record's shape has an axis (`rgbd_search.spins`), once known
    # The sample's points and normals [S, 3] and points as planes [3, S], read once.
    sample_points: np.ndarray = field(init=False, repr=False)
    sample_normals: np.ndarray = field(init=False, repr=False)
    sample_planes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.sample_points = self.points[self.sample]
        self.sample_normals = self.normals[self.sample]
        self.sample_planes = self.points_planes[:, self.sample]


@dataclass(frozen=True)
class ObservationRows:
    """Several observations of one frame (one K) as each hypothesis row's own: their windows
    (depth, mask, allowed pixels) flattened into one store, and per row [H, 1] the start of
    its observation's window there, its shape (h, w), its offset (u0, v0), its support plane
    (`plane` [4, H, 1], zeros and has_plane False where it has none) and depth noise. The
    free-space functions below read it as they read one `Observation` (`stack_observations`
    builds it; a batched search of several pieces runs all its hypotheses at once)."""

    K: np.ndarray
    window: np.ndarray  # [N] float32: the windows' min-filtered depth, one after another
    mask_window: np.ndarray  # [N] bool
    allowed_uv: np.ndarray  # [2, N]
    base: np.ndarray  # [H, 1] intp
    h: np.ndarray  # [H, 1] intp
    w: np.ndarray  # [H, 1] intp
    u0: np.ndarray  # [H, 1] intp
    v0: np.ndarray  # [H, 1] intp
    plane: np.ndarray | None  # [4, H, 1]; None where no observation has one
    has_plane: np.ndarray  # [H, 1] bool
    noise_m: np.ndarray  # [H, 1]


def stack_observations(observations: list[Observation], rows: np.ndarray) -> ObservationRows:
    """The observations (of one frame: one K) as the rows' own, row h reading
    observations[rows[h]] (`ObservationRows`)."""
    K = observations[0].K
    if any(not np.array_equal(o.K, K) for o in observations):
        raise ValueError("stack_observations needs the observations of one frame (one K)")
    sizes = np.array([o.window.size for o in observations], dtype=np.intp)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.intp)
    col = rows[:, None]
    shapes = np.array([o.window.shape for o in observations], dtype=np.intp)
    has = np.array([o.plane is not None for o in observations])
    plane = None
    if has.any():
        planes = np.stack([np.zeros(4) if o.plane is None else o.plane for o in observations])
        plane = planes[rows].T[:, :, None]
    return ObservationRows(
        K, np.concatenate([o.window.ravel() for o in observations]),
        np.concatenate([o.mask_window.ravel() for o in observations]),
        np.concatenate([o.allowed_uv.reshape(2, -1) for o in observations], axis=1),
        starts[col], shapes[rows, 0][:, None], shapes[rows, 1][:, None],
        np.array([o.u0 for o in observations], dtype=np.intp)[col],
        np.array([o.v0 for o in observations], dtype=np.intp)[col],
        plane, has[col], np.array([o.noise_m for o in observations])[col],
    )  # fmt: skip


def _window(obs: Observation | ObservationRows) -> tuple:
    """(depth [N], mask [N], allowed [2, N], h, w, start) of the observation's window, flat:
    ints for one `Observation`, [H, 1] per row for `ObservationRows`."""
    if isinstance(obs, ObservationRows):
        return obs.window, obs.mask_window, obs.allowed_uv, obs.h, obs.w, obs.base
    h, w = obs.window.shape
    return obs.window.ravel(), obs.mask_window.ravel(), obs.allowed_uv.reshape(2, -1), h, w, 0


def _flat(v: np.ndarray, u: np.ndarray, w: int | np.ndarray, start: int | np.ndarray) -> np.ndarray:
    """Flat index of window pixels (u, v) [H, S]: into one window (start 0), or into each
    row's window of an `ObservationRows` (w, start [H, 1])."""
    flat = v * w + u
    if isinstance(start, np.ndarray):
        flat += start
    return flat


def _clamp(x: np.ndarray, hi: int | np.ndarray) -> np.ndarray:
    """x clipped to [0, hi], as `np.clip` (two ufuncs: without its Python wrapper, which
    costs more than the clip on these arrays)."""
    return np.minimum(np.maximum(x, 0), hi)


def apply_poses(A: np.ndarray, b: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Object-frame points [3, H, M] (x, y, z planes) of camera points q [M, 3] (or each
    pose its own, q [H, M, 3]) under each (A, b). Planes of [H, M], not [H, M, 3]: the small
    products then run as wide array operations instead of einsum's 3-vectors (about 5x
    faster here)."""
    if q.ndim == 3:
        q = q.transpose(2, 0, 1)[:, :, None, :]  # [3, H, 1, M]: each pose's own points
        return (
            A[:, :, 0, None] * q[0] + A[:, :, 1, None] * q[1] + A[:, :, 2, None] * q[2]
            + b[:, :, None]
        ).transpose(1, 0, 2)  # fmt: skip
    return (
        A[:, :, 0, None] * q[:, 0] + A[:, :, 1, None] * q[:, 1] + A[:, :, 2, None] * q[:, 2]
        + b[:, :, None]
    ).transpose(1, 0, 2)  # fmt: skip


def nearest_points(
    x: np.ndarray, index: ModelIndex, grid: bool, bound: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(index [H, M], nearest model point planes [3, H, M], distance [H, M]) of each point of
    x [3, H, M]: from the model's grid, or exact from its KD-tree, which stops looking beyond
    `bound` (such points get distance inf, and some model point as their index)."""
    if grid:
        idx = index.model.nearest_index_planes(x)
    else:
        flat = np.stack([x[0].ravel(), x[1].ravel(), x[2].ravel()], 1)
        dist, idx = index.tree.query(flat, k=1, distance_upper_bound=bound)
        far = ~np.isfinite(dist)
        idx[far] = 0
        p = index.points_planes[:, idx].reshape(x.shape)
        dist = dist.reshape(x.shape[1:])
        return idx.reshape(x.shape[1:]), p, dist
    idx, p, _, dist = _nearest_on_grid(x, index)
    return idx, p, dist


def _nearest_on_grid(
    x: np.ndarray, index: ModelIndex
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`nearest_points` from the grid, with the offsets d = x - p [3, H, M] beside them (a
    Gauss-Newton step reads them again)."""
    idx = index.model.nearest_index_planes(x)
    p = index.points_planes[:, idx]
    d = x - p
    return idx, p, d, np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def gauss_newton_step(
    A: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    index: ModelIndex,
    thr: float,
    *,
    grid: bool,
    obs: Observation | None = None,
    free_space_tol: tuple[float, float] = (0.0, 0.0),
    facing_cos: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One damped point-to-plane Gauss-Newton step of every pose (A, b) [H]: pairs of each
    observed point q [M, 3] with its nearest model point closer than thr. With `obs`, model
    samples in free space are paired too, each with where it may stand (`free_space_pairs`).
    With `facing_cos`, a pair whose model normal turns away from the camera (cosine to the
    direction back to the camera under facing_cos) is dropped: an observed point lies on a
    surface that faces the camera, so its partner cannot be the far side of a thin wall.
    A hypothesis with fewer than 6 pairs, or a singular system, is given no step."""
    x = apply_poses(A, b, q)
    if grid:
        idx, p, d, dist = _nearest_on_grid(x, index)
    else:
        idx, p, dist = nearest_points(x, index, grid, bound=thr)
        d = x - p
    n = index.normals_planes[:, idx]  # [3, H, M]
    r = d[0] * n[0] + d[1] * n[1] + d[2] * n[2]
    paired = dist < thr
    if facing_cos is not None:
        paired &= facing(n, p, b) >= facing_cos
    w = paired.astype(np.float64)
    if obs is not None:
        xf, pf, wf = free_space_pairs(obs, index, A, b, *free_space_tol)
        df = xf - pf
        rf = np.sqrt(df[0] * df[0] + df[1] * df[1] + df[2] * df[2])
        nf = df / np.maximum(rf, 1e-12)
        x, n = np.concatenate([x, xf], axis=2), np.concatenate([n, nf], axis=2)
        r, w = np.concatenate([r, rf], axis=1), np.concatenate([w, wf], axis=1)
    # d r / d (omega, tau) with x' = x + omega x x + tau: rows (x x n, n), [H, 6, M].
    J = np.stack(
        [x[1] * n[2] - x[2] * n[1], x[2] * n[0] - x[0] * n[2], x[0] * n[1] - x[1] * n[0],
         n[0], n[1], n[2]],
        axis=1,
    )  # fmt: skip
    Jw = J * w[:, None, :]
    H = Jw @ J.transpose(0, 2, 1)
    g = (Jw @ r[:, :, None])[..., 0]
    # Levenberg damping, per block (rotation and translation have different units): a
    # direction the points leave free (a wedge's faces do not fix its slide along its edge)
    # takes a small step instead of one driven by noise over a vanishing curvature.
    diag = np.einsum("hii->hi", H)
    lam = DAMPING * diag.reshape(-1, 2, 3).mean(axis=2).repeat(3, axis=1)
    H[:, _SIX, _SIX] += lam + 1e-12
    ok = w.sum(axis=1) >= 6
    step = np.zeros((len(A), 6))
    try:
        if ok.all():
            step = -np.linalg.solve(H, g[..., None])[..., 0]
        else:
            step[ok] = -np.linalg.solve(H[ok], g[ok][..., None])[..., 0]
    except np.linalg.LinAlgError:
        for i in np.flatnonzero(ok):
            try:
                step[i] = -np.linalg.solve(H[i], g[i])
            except np.linalg.LinAlgError:
                pass
    dR = rodrigues(step[:, :3])
    return dR @ A, (dR @ b[:, :, None])[..., 0] + step[:, 3:]


DAMPING = 1e-3
_SIX = np.arange(6)


def facing(n: np.ndarray, p: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cosine [H, M] between model normals n [3, H, M] at points p [3, H, M] and the
    direction from them to the camera, which stands at b [H, 3] in the object frame."""
    t = b.T[:, :, None] - p
    norm = np.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
    return (n[0] * t[0] + n[1] * t[1] + n[2] * t[2]) / np.maximum(norm, 1e-12)


def project_samples(
    obs: Observation, index: ModelIndex, A: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The model samples under each pose: camera points p [3, H, S], facing [H, S], window
    pixel (u, v) [H, S], inside-window [H, S], and the observed depth there [H, S] (inf: none
    or off the window)."""
    R = A.transpose(0, 2, 1)
    t = -(R @ b[:, :, None])[..., 0]
    p = apply_poses(R, t, index.sample_points)  # camera frame [3, H, S]
    # The normals turned (no translation); only the sign of p . n is read.
    m = index.sample_normals
    n = (
        R[:, :, 0, None] * m[:, 0] + R[:, :, 1, None] * m[:, 1] + R[:, :, 2, None] * m[:, 2]
    ).transpose(1, 0, 2)  # fmt: skip
    facing = p[0] * n[0] + p[1] * n[1] + p[2] * n[2] < 0.0
    z = np.maximum(p[2], 1e-6)
    K = obs.K
    u = np.rint(K[0, 0] * p[0] / z + K[0, 2]).astype(np.intp) - obs.u0
    v = np.rint(K[1, 1] * p[1] / z + K[1, 2]).astype(np.intp) - obs.v0
    depth, _, _, h, w, start = _window(obs)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (p[2] > 0)
    read = depth[np.where(inside, _flat(v, u, w, start), 0)]
    seen = np.where(inside, read, np.float64(np.inf))  # float64, as the window's depth is read
    return p, facing, u, v, inside, seen


def free_space_violations(
    obs: Observation,
    p: np.ndarray,
    facing: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    seen: np.ndarray,
    tol: float,
    tol_out: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(in free space [H, S], on the mask [H, S]) of projected model samples: facing the
    camera and more than tol (on the detection mask: the target's own surface, whose depth the
    pose may not match exactly yet) or tol_out (off it: the model sticks out of the silhouette
    in front of what lies behind) in front of the observed depth."""
    _, mask, _, h, w, start = _window(obs)
    in_mask = mask[_flat(_clamp(v, h - 1), _clamp(u, w - 1), w, start)]
    bad = facing & np.isfinite(seen) & (p[2] < seen - np.where(in_mask, tol, tol_out))
    return bad, in_mask


def free_space_pairs(
    obs: Observation, index: ModelIndex, A: np.ndarray, b: np.ndarray, tol: float, tol_out: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each camera-facing model sample in free space: where it may stand, as object-frame
    planes (targets [3, H, S], model points [3, H, S], weight [H, S] 1 for a violation). Inside
    the mask that is back along its ray, at the observed depth; outside, the nearest pixel
    where the target may be seen or hidden (`Observation.allowed_uv`), at the same depth;
    behind the support plane by more than tol_out (`below_support`), onto the plane."""
    p, facing, u, v, inside, seen = project_samples(obs, index, A, b)
    bad, in_mask = free_space_violations(obs, p, facing, u, v, seen, tol, tol_out)
    _, _, allowed, h, w, start = _window(obs)
    flat = _flat(_clamp(v, h - 1), _clamp(u, w - 1), w, start)
    target = p.copy()
    back = bad & in_mask
    scale = np.where(back, seen / np.maximum(p[2], 1e-6), 1.0)
    target *= scale[None]
    side = bad & ~in_mask
    tu = allowed[0][flat] + obs.u0
    tv = allowed[1][flat] + obs.v0
    K = obs.K
    z = p[2]
    target[0] = np.where(side, (tu - K[0, 2]) * z / K[0, 0], target[0])
    target[1] = np.where(side, (tv - K[1, 2]) * z / K[1, 1], target[1])
    # Inside the table: up onto the support plane.
    below, signed = below_support(obs, p, facing, tol_out)
    below &= ~bad
    if below.any():
        normal = obs.plane[:3] if obs.plane.ndim == 3 else obs.plane[:3, None, None]
        target = np.where(below[None], p - signed[None] * normal, target)
    target_obj = apply_planes(A, b, target)
    model = np.broadcast_to(index.sample_planes[:, None, :], (3, len(A), len(index.sample)))
    return target_obj, model, (bad | below).astype(np.float64)


def apply_planes(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Planes x [3, H, S] mapped by each (A, b) [H] (row h by pose h)."""
    return np.stack(
        [A[:, i, 0, None] * x[0] + A[:, i, 1, None] * x[1] + A[:, i, 2, None] * x[2]
         + b[:, i, None] for i in range(3)]
    )  # fmt: skip


def free_space_share(
    obs: Observation, index: ModelIndex, A: np.ndarray, b: np.ndarray, tol: float, tol_out: float
) -> np.ndarray:
    """Share [H] of the camera-facing model samples that each pose puts more than tol in
    front of the observed (min-filtered) depth, or more than tol_out (or 3 x the depth's
    noise) behind the support plane, inside the table; samples off the window give no
    evidence of the first."""
    p, facing, u, v, _, seen = project_samples(obs, index, A, b)
    bad, _ = free_space_violations(obs, p, facing, u, v, seen, tol, tol_out)
    bad |= below_support(obs, p, facing, tol_out)[0]
    return bad.sum(axis=1) / np.maximum(facing.sum(axis=1), 1)


def below_support(
    obs: Observation, p: np.ndarray, facing: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """(below [H, S], signed distance [H, S]) of camera-facing model samples p [3, H, S]
    more than tol (or 3 x the depth's noise) behind the support plane (`support_plane`:
    inside the table); none where the observation has no plane."""
    if obs.plane is None:
        return np.zeros(facing.shape, bool), np.zeros(facing.shape)
    n, d = obs.plane[:3], obs.plane[3]
    signed = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] + d
    if isinstance(obs, ObservationRows):  # each row its own plane [H, 1] and noise
        return facing & obs.has_plane & (signed < -np.maximum(tol, 3.0 * obs.noise_m)), signed
    return facing & (signed < -max(tol, 3.0 * obs.noise_m)), signed


def distinct_poses(
    A: np.ndarray, b: np.ndarray, order: np.ndarray, keep: int, min_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """The first `keep` poses of `order` (indices, repeats allowed) each at least min_deg in
    rotation from those taken before it."""
    R = A.transpose(0, 2, 1)
    chosen: list[int] = []
    for i in order:
        if i not in chosen and all(rotation_angle_deg(R[i], R[j]) >= min_deg for j in chosen):
            chosen.append(int(i))
            if len(chosen) == keep:
                break
    return A[chosen], b[chosen]


def half_turns(A: np.ndarray, b: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The poses (A, b) [P] turned by half a turn about each box axis through the box centre
    [3] (object frame): [3 P] poses, the geometric twins 8 corners or a symmetric-looking
    depth cannot tell apart. With S the half turn, T_obj_cam' = S T_obj_cam."""
    out_A, out_b = [], []
    for axis in range(3):
        S = -np.eye(3)
        S[axis, axis] = 1.0
        out_A.append(S @ A)
        out_b.append((b - centre) @ S.T + centre)
    return np.concatenate(out_A), np.concatenate(out_b)


def turned_poses(
    A: np.ndarray,
    b: np.ndarray,
    centre: np.ndarray,
    angles_deg: np.ndarray,
    axes: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The poses (A, b) [P] turned by each of `angles_deg` [N] about each of `axes` [X, 3]
    (unit vectors, object frame; None: the box axes) through `centre` [3]: [X N P] poses,
    axis-major. With S the turn, T_obj_cam' = S T_obj_cam (`half_turns` is 180 degrees about
    the box axes)."""
    axes = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    w = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    S = rodrigues((axes[:, None, :] * w[None, :, None]).reshape(-1, 3))  # [X N, 3, 3]
    out_A = np.einsum("sij,pjk->spik", S, A).reshape(-1, 3, 3)
    out_b = (np.einsum("sij,pj->spi", S, b - centre) + centre).reshape(-1, 3)
    return out_A, out_b


def turn_between(
    A: np.ndarray, b: np.ndarray, A_to: np.ndarray, b_to: np.ndarray, near: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The axis [3] (unit, object frame) and the point on it nearest `near` [3] of the turn
    that carries pose (A, b) to (A_to, b_to): with M = A_to A^T, x_to = M (x - p) + p moves
    the object as the two poses differ (up to a slide along the axis). The search's free
    turns (`rgbd_search.try_free_turns`) read a turn the depth leaves free off this."""
    M = A_to @ A.T
    t = b_to - M @ b
    w = Rotation.from_matrix(M).as_rotvec()
    axis = w / max(float(np.linalg.norm(w)), 1e-12)
    offset = np.linalg.lstsq(np.eye(3) - M, t - (np.eye(3) - M) @ near, rcond=None)[0]
    return axis, near + offset - axis * float(axis @ offset)


def from_T_cam_obj(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (A [3, 3], b [3]) of a pose T_cam_obj [4, 4], i.e. T_obj_cam: `to_T_cam_obj`'s
    inverse."""
    R = T[:3, :3]
    return R.T, -R.T @ T[:3, 3]


def to_T_cam_obj(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The pose T_cam_obj [4, 4] of one (A [3, 3], b [3]), i.e. of T_obj_cam."""
    T = np.eye(4)
    T[:3, :3] = A.T
    T[:3, 3] = -A.T @ b
    return T
