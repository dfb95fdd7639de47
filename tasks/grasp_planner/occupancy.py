"""Obstacles as the cameras saw them: an occupancy of the workspace built from depth images,
and the clearance test of the Panda's collision geometry against it.

`build_occupancy` turns one or more `DepthView`s (a depth image in metres, its intrinsics K,
the camera's pose T_world_cam, the target's *estimated* pose and box in that frame, and the
arm's measured joint angles then) into an `Occupancy`: a boolean voxel grid (`voxel_m`, 4 mm
by default) plus the support plane. Nothing here reads a simulation's state;
the arm's geometry (`ArmShape`) is the robot's own model (its collision geoms and kinematics).

The rule, per view (`OccupancyConfig` holds every number):

1. Every `pixel_stride`-th valid pixel (depth > 0, finite, under `max_range_m`) is
   back-projected into the world; only those within `workspace_m` (horizontal distance) of
   the target's estimated centre are kept.
2. The support plane (a table known to be horizontal, the robot standing on it) is the mode
   of the kept points' heights (`table_bin_m` bins, refined by the median within
   `table_tol_m` of it). Points within `table_tol_m` above it are the table: dropped from the
   cloud, and everything below the plane is occupied (a half-space, tested analytically).
3. Points inside the target's estimated box grown by `target_margin_m` are the target's own
   (explained by its pose): dropped. Points inside the arm's collision geoms at the view's
   joint angles, grown by `arm_margin_m`, are the arm's own: dropped.
4. The rest are obstacle surfaces, voxelised at `voxel_m`. Unseen space (the shadow behind
   a surface) is occupied for `shadow_m` behind each observed surface point along its camera
   ray (sampled every 3/4 voxel), and free beyond (a neighbour deeper than that along the
   ray is only partly known; docs/experiments/obstacles.md measures the length). The target's own
   shadow is not extended (its volume is the target's). Shadow voxels that fall inside the
   grown target box, the arm's grown geometry or below the table are dropped.
5. Views are united (each with its own target estimate and arm angles): a closed-loop
   re-plan adds the frame it re-estimated from to the first view. Free space seen by one view
   does not clear what another saw occupied.

The clearance test (`ArmShape.first_hit`) puts the arm at a configuration by forward
kinematics of the robot's model, and reports the first collision geom that holds an
occupied voxel centre (each geom a convex polytope: a box's six planes, a mesh's convex hull,
as MuJoCo collides meshes) or reaches below the support plane. Only the occupied voxels in
each geom's world bounding box are tested, those inside its 26-DOP first.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from perception.box import Box3D
from tasks.exceptions import ConfigError, PlanningError

__all__ = [
    "ArmShape",
    "DepthView",
    "Occupancy",
    "OccupancyConfig",
    "build_occupancy",
]


@dataclass(frozen=True)
class OccupancyConfig:
    """How a depth view becomes an occupancy (metres).

    Attributes:
        voxel_m: voxel edge of the occupancy grid.
        shadow_m: unseen space behind each observed surface point counted as occupied, along
            its camera ray.
        target_margin_m: the target's estimated box is grown by this before its points are
            removed (pose error, the box's own slack).
        arm_margin_m: the arm's collision geoms are grown by this before its points are
            removed.
        workspace_m: points farther than this from the target's estimated centre, in the
            table plane, are ignored.
        max_range_m: depth readings beyond this are ignored.
        pixel_stride: every n-th pixel in each image direction is used.
        table_bin_m: bin width of the height histogram that finds the support plane.
        table_tol_m: points this close above the support plane are the table.
    """

    voxel_m: float = 0.004
    shadow_m: float = 0.05
    target_margin_m: float = 0.01
    arm_margin_m: float = 0.02
    workspace_m: float = 0.4
    max_range_m: float = 3.0
    pixel_stride: int = 2
    table_bin_m: float = 0.002
    table_tol_m: float = 0.005

    def __post_init__(self) -> None:
        for key in ("voxel_m", "workspace_m", "max_range_m", "table_bin_m"):
            v = getattr(self, key)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ConfigError(f"OccupancyConfig.{key} must be a finite number > 0, got {v!r}")
        for key in ("shadow_m", "target_margin_m", "arm_margin_m", "table_tol_m"):
            v = getattr(self, key)
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"OccupancyConfig.{key} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.pixel_stride, int) and self.pixel_stride >= 1):
            raise ConfigError(
                f"OccupancyConfig.pixel_stride must be an int >= 1, got {self.pixel_stride!r}"
            )


@dataclass(frozen=True, eq=False)
class DepthView:
    """One depth image and what the robot knew when it was taken.

    depth [H, W] metres along the optical axis (0 or NaN: no reading); K [3, 3] intrinsics;
    T_world_cam [4, 4] (OpenCV camera frame); T_world_obj [4, 4]: the target's pose as
    estimated from this view; q_arm [7]: the arm's measured joint angles (rad) then;
    opening_m: the gripper's measured opening (metres) then.
    """

    depth: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    T_world_obj: np.ndarray
    q_arm: np.ndarray
    opening_m: float


class ArmShape:
    """The Panda's collision geometry and kinematics, from the robot's model.

    model: a compiled model holding the Panda (prefix `panda/`); only its arm joints, bodies
    and collision geoms are used, on a scratch `MjData` of its own (object states in it stay
    at the model's defaults and are never read). The base link (fixed on the table) is left
    out of the test.
    """

    def __init__(self, model: mujoco.MjModel, prefix: str = "panda/") -> None:
        from scenes.panda import panda_geom_ids

        self.model = model
        self._data = mujoco.MjData(model)
        ids = panda_geom_ids(model, prefix)
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}link0")
        collide = (model.geom_contype[ids] != 0) | (model.geom_conaffinity[ids] != 0)
        self.all_geoms = ids[collide]
        self.geoms = self.all_geoms[model.geom_bodyid[self.all_geoms] != base]
        self._arm_qadr = np.array(
            [
                model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]
                for name in (f"{prefix}joint{i}" for i in range(1, 8))
            ]
        )
        self._finger_qadr = np.array(
            [
                model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]
                for name in (f"{prefix}finger_left", f"{prefix}finger_right")
            ]
        )
        # Each geom a convex polytope in its own frame: vertices V and planes A x + b <= 0,
        # tested in chunks behind the 26-DOP around it (`_plane_chunks`).
        self._chunks: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._verts: dict[int, np.ndarray] = {}
        for g in self.all_geoms:
            self._verts[int(g)], self._chunks[int(g)] = _shape(model, int(g))
        self._names = {int(g): model.geom(int(g)).name or f"geom {int(g)}" for g in ids}
        # The tested geoms' vertices stacked [V, 3], each row's geom index, each geom's first.
        sizes = [len(self._verts[int(g)]) for g in self.geoms]
        self._stack = np.concatenate([self._verts[int(g)] for g in self.geoms])
        self._owner = np.repeat(np.arange(len(self.geoms)), sizes)
        self._starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])

    def geom_poses(
        self, q_arm: np.ndarray, opening_m: float, geoms: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """World positions [G, 3] and rotations [G, 3, 3] of `geoms` (default: the tested
        ones) with the arm at q_arm [7] (rad) and the gripper open by opening_m (metres)."""
        d = self._data
        d.qpos[self._arm_qadr] = q_arm
        d.qpos[self._finger_qadr] = opening_m / 2
        mujoco.mj_kinematics(self.model, d)
        g = self.geoms if geoms is None else geoms
        return d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(-1, 3, 3).copy()

    def inside(
        self, points: np.ndarray, q_arm: np.ndarray, opening_m: float, margin_m: float = 0.0
    ) -> np.ndarray:
        """Mask [N]: points [N, 3] (world) inside any arm collision geom (base included)
        grown by margin_m, the arm at q_arm [7] with opening_m."""
        out = np.zeros(len(points), dtype=bool)
        if len(points) == 0:
            return out
        pos, rot = self.geom_poses(q_arm, opening_m, self.all_geoms)
        boxes = []
        for g, p, R in zip(self.all_geoms, pos, rot, strict=True):
            world = self._verts[int(g)] @ R.T + p
            boxes.append((world.min(axis=0) - margin_m, world.max(axis=0) + margin_m))
        # Only points in the box around every geom's box can be in one (most of a depth
        # image's points are far from the arm): each geom tests those.
        lo_all = np.min([lo for lo, _ in boxes], axis=0)
        hi_all = np.max([hi for _, hi in boxes], axis=0)
        some = np.flatnonzero(np.all((points >= lo_all) & (points <= hi_all), axis=1))
        candidates = points[some]
        for g, p, R, (lo, hi) in zip(self.all_geoms, pos, rot, boxes, strict=True):
            near = some[np.all((candidates >= lo) & (candidates <= hi), axis=1)]
            if len(near):
                local = (points[near] - p) @ R
                out[near[_inside(local, self._chunks[int(g)], margin_m)]] = True
        return out

    def first_hit(self, occupancy: Occupancy, q_arm: np.ndarray, opening_m: float) -> str | None:
        """Name of the first tested collision geom, with the arm at q_arm [7] (or at each of
        several configurations [C, 7]) and the gripper open by opening_m, that holds an
        occupied voxel centre ("seen obstacle (by ...)") or reaches below the support plane
        ("table (by ...)"), or None."""
        qs = np.atleast_2d(np.asarray(q_arm, dtype=np.float64))
        n_geoms = len(self.geoms)
        poses = [self.geom_poses(q, opening_m) for q in qs]
        pos = np.concatenate([p for p, _ in poses])  # [C * G, 3]
        rot = np.concatenate([R for _, R in poses])
        own = (self._owner[None, :] + n_geoms * np.arange(len(qs))[:, None]).ravel()
        world = np.einsum("vij,vj->vi", rot[own], np.tile(self._stack, (len(qs), 1))) + pos[own]
        starts = (self._starts[None, :] + len(self._stack) * np.arange(len(qs))[:, None]).ravel()
        lo = np.minimum.reduceat(world, starts, axis=0)
        hi = np.maximum.reduceat(world, starts, axis=0)
        below = np.flatnonzero(lo[:, 2] < occupancy.table_z)
        if len(below):
            return f"table (by {self._names[int(self.geoms[below[0] % n_geoms])]})"
        # Only geoms whose bounding box holds an occupied voxel are tested voxel by voxel.
        for i in np.flatnonzero(occupancy.count_in(lo, hi)):
            gi = int(self.geoms[i % n_geoms])
            local = (occupancy.cells_in(lo[i], hi[i]) - pos[i]) @ rot[i]
            if _inside(local, self._chunks[gi], 0.0).any():
                return f"seen obstacle (by {self._names[gi]})"
        return None


@dataclass(frozen=True, eq=False)
class Occupancy:
    """Occupied space as seen, a voxel grid: `grid` [X, Y, Z] bool, voxel (i, j, k) spanning
    `origin` + (i, j, k) * voxel_m to one voxel_m more (world, metres); `points` [N, 3] the
    centres of its occupied voxels; the support plane's height `table_z` (below it is
    occupied); how many voxels came from surfaces (`n_surface`) and from the shadow rule
    (`n_shadow`); `counts` [X+1, Y+1, Z+1] int32 the grid's summed-volume table (occupied
    voxels below each index on all three axes), for `count_in`."""

    grid: np.ndarray
    origin: np.ndarray
    voxel_m: float
    table_z: float
    points: np.ndarray
    n_surface: int
    n_shadow: int
    counts: np.ndarray

    def count_in(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Occupied voxels [B] that meet each world box lo[b]..hi[b] ([B, 3] each)."""
        shape = np.array(self.grid.shape)
        a = np.clip(np.floor((lo - self.origin) / self.voxel_m).astype(np.int64), 0, shape)
        b = np.clip(np.floor((hi - self.origin) / self.voxel_m).astype(np.int64) + 1, 0, shape)
        b = np.maximum(a, b)
        S = self.counts
        return (
            S[b[:, 0], b[:, 1], b[:, 2]]
            - S[a[:, 0], b[:, 1], b[:, 2]]
            - S[b[:, 0], a[:, 1], b[:, 2]]
            - S[b[:, 0], b[:, 1], a[:, 2]]
            + S[a[:, 0], a[:, 1], b[:, 2]]
            + S[a[:, 0], b[:, 1], a[:, 2]]
            + S[b[:, 0], a[:, 1], a[:, 2]]
            - S[a[:, 0], a[:, 1], a[:, 2]]
        )

    def occupied(self, xyz: np.ndarray) -> np.ndarray:
        """Mask [N]: world points xyz [N, 3] in an occupied voxel, or below the plane."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=np.float64))
        ijk = np.floor((xyz - self.origin) / self.voxel_m).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < self.grid.shape), axis=1)
        out = np.zeros(len(xyz), dtype=bool)
        out[ok] = self.grid[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]]
        return out | (xyz[:, 2] < self.table_z)

    def cells_in(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Centres [M, 3] of the occupied voxels that meet the world box lo..hi [3]."""
        a = np.maximum(np.floor((lo - self.origin) / self.voxel_m).astype(np.int64), 0)
        b = np.minimum(
            np.floor((hi - self.origin) / self.voxel_m).astype(np.int64) + 1, self.grid.shape
        )
        if np.any(b <= a):
            return np.empty((0, 3))
        ijk = np.argwhere(self.grid[a[0] : b[0], a[1] : b[1], a[2] : b[2]]) + a
        return self.origin + (ijk + 0.5) * self.voxel_m


def build_occupancy(
    views: list[DepthView] | tuple[DepthView, ...],
    box: Box3D,
    arm: ArmShape,
    config: OccupancyConfig | None = None,
) -> Occupancy:
    """The occupancy (module docstring's rule) of `views` united; box: the target's box in
    its object frame (each view removes it at its own T_world_obj). Raises PlanningError when
    no view holds a valid depth reading."""
    cfg = OccupancyConfig() if config is None else config
    vox = cfg.voxel_m
    surface_keys, shadow_keys, tables = [], [], []
    kept: list[tuple[DepthView, np.ndarray, np.ndarray]] = []
    for view in views:
        xyz, origin = _back_project(view, cfg)
        if len(xyz) == 0:
            continue
        kept.append((view, xyz, origin))
        tables.append(_support_height(xyz[:, 2], cfg))
    if not kept:
        raise PlanningError("no depth view with a valid reading to build the obstacles from")
    table_z = float(np.median(tables))
    for view, xyz, origin in kept:
        obstacle = xyz[:, 2] >= table_z + cfg.table_tol_m
        xyz = xyz[obstacle]
        xyz = xyz[~_in_box(xyz, view.T_world_obj, box, cfg.target_margin_m)]
        xyz = xyz[~arm.inside(xyz, view.q_arm, view.opening_m, cfg.arm_margin_m)]
        keys = _pack(xyz, vox)
        surface_keys.append(keys)
        if cfg.shadow_m > 0 and len(keys):
            ray = xyz - origin
            ray /= np.linalg.norm(ray, axis=1, keepdims=True)
            n_steps = int(np.ceil(cfg.shadow_m / (0.75 * vox)))
            steps = np.linspace(cfg.shadow_m / n_steps, cfg.shadow_m, n_steps)
            behind = (xyz[:, None, :] + steps[None, :, None] * ray[:, None, :]).reshape(-1, 3)
            behind = _unpack(_pack(behind, vox), vox)  # voxel centres, once each
            behind = behind[behind[:, 2] >= table_z]
            behind = behind[~_in_box(behind, view.T_world_obj, box, cfg.target_margin_m)]
            behind = behind[~arm.inside(behind, view.q_arm, view.opening_m, cfg.arm_margin_m)]
            shadow_keys.append(_pack(behind, vox))
    surface = np.unique(np.concatenate(surface_keys))
    every = np.unique(np.concatenate([surface, *shadow_keys]))
    points = _unpack(every, vox)
    if len(points) == 0:
        grid, lo = np.zeros((1, 1, 1), dtype=bool), np.zeros(3, dtype=np.int64)
    else:
        ijk = np.floor(points / vox).astype(np.int64)
        lo = ijk.min(axis=0)
        grid = np.zeros(ijk.max(axis=0) - lo + 1, dtype=bool)
        grid[tuple((ijk - lo).T)] = True
    counts = np.zeros(np.array(grid.shape) + 1, dtype=np.int32)
    counts[1:, 1:, 1:] = grid.cumsum(0, dtype=np.int32).cumsum(1).cumsum(2)
    return Occupancy(
        counts=counts,
        grid=grid,
        origin=lo * vox,
        voxel_m=vox,
        table_z=table_z,
        points=points,
        n_surface=len(surface),
        n_shadow=len(every) - len(surface),
    )


_KEY_BITS = 20  # voxel indices in [-2^19, 2^19): +-2 km at 4 mm


# A dense grid over the voxels' bounds finds `_pack`'s unique keys when it has at most this
# many cells (else a sort does).
_DENSE_MAX_CELLS = 1 << 24


def _pack(xyz: np.ndarray, vox: float) -> np.ndarray:
    """Sorted unique int64 keys [M] of the voxels holding points xyz [N, 3]."""
    ijk = np.floor(xyz / vox).astype(np.int64) + (1 << (_KEY_BITS - 1))
    if len(ijk):
        lo = ijk.min(axis=0)
        dims = ijk.max(axis=0) - lo + 1
        if int(np.prod(dims)) <= _DENSE_MAX_CELLS:
            # The keys order voxels as (i, j, k) lexicographically: a C-order grid's cells,
            # so the grid's marked cells in order are np.unique's keys, without the sort.
            grid = np.zeros(tuple(dims), dtype=bool)
            grid[tuple((ijk - lo).T)] = True
            ijk = np.argwhere(grid) + lo
            return (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]
    return np.unique((ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2])


def _unpack(keys: np.ndarray, vox: float) -> np.ndarray:
    """Voxel centres [M, 3] (metres) of int64 keys [M] (`_pack`)."""
    mask = (1 << _KEY_BITS) - 1
    ijk = np.stack([keys >> (2 * _KEY_BITS), (keys >> _KEY_BITS) & mask, keys & mask], axis=1)
    return (ijk - (1 << (_KEY_BITS - 1)) + 0.5) * vox


def _back_project(view: DepthView, cfg: OccupancyConfig) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] of the view's valid pixels within the workspace, and the camera
    centre [3]."""
    T = np.asarray(view.T_world_cam, dtype=np.float64)
    xyz = _valid_points(view, cfg)
    centre = np.asarray(view.T_world_obj, dtype=np.float64)[:2, 3]
    near = np.sum((xyz[:, :2] - centre) ** 2, axis=1) <= cfg.workspace_m**2
    return xyz[near], T[:3, 3].copy()


def _valid_points(view: DepthView, cfg: OccupancyConfig) -> np.ndarray:
    """World points [N, 3] (read-only) of the view's valid pixels (every `pixel_stride`-th,
    depth > 0, finite, under `max_range_m`). The last view's are kept, under a copy of its
    depth, K, T_world_cam and the settings: an episode plans a grasp for each estimator from
    the same depth image, and only the workspace around each estimate differs."""
    key = (cfg.pixel_stride, cfg.max_range_m)
    last = _LAST_POINTS.get("view")
    if last is not None:
        depth, K, T, last_key, xyz = last
        if (
            last_key == key and np.array_equal(K, view.K)
            and np.array_equal(T, view.T_world_cam) and np.array_equal(depth, view.depth)
        ):  # fmt: skip
            return xyz
    depth = np.asarray(view.depth, dtype=np.float64)
    K = np.asarray(view.K, dtype=np.float64)
    T = np.asarray(view.T_world_cam, dtype=np.float64)
    s = cfg.pixel_stride
    v, u = np.mgrid[0 : depth.shape[0] : s, 0 : depth.shape[1] : s]
    z = depth[::s, ::s]
    ok = np.isfinite(z) & (z > 0) & (z < cfg.max_range_m)
    z, u, v = z[ok], u[ok], v[ok]
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    xyz = cam @ np.ascontiguousarray(T[:3, :3].T) + T[:3, 3]
    xyz.flags.writeable = False
    _LAST_POINTS["view"] = (np.array(view.depth), K.copy(), T.copy(), key, xyz)
    return xyz


# The last view's valid points (`_valid_points`): copies of its depth, K and T_world_cam,
# the settings, the points.
_LAST_POINTS: dict[str, tuple] = {}


def _support_height(z: np.ndarray, cfg: OccupancyConfig) -> float:
    """Height of the dominant horizontal surface: the mode of the heights, refined."""
    lo = float(z.min())
    bins = np.floor((z - lo) / cfg.table_bin_m).astype(np.int64)
    mode = lo + (np.bincount(bins).argmax() + 0.5) * cfg.table_bin_m
    near = z[np.abs(z - mode) <= max(cfg.table_tol_m, cfg.table_bin_m)]
    return float(np.median(near))


def _in_box(xyz: np.ndarray, T_world_obj: np.ndarray, box: Box3D, margin_m: float) -> np.ndarray:
    """Mask [N]: world points inside the object's box at T_world_obj grown by margin_m."""
    T = np.asarray(T_world_obj, dtype=np.float64)
    local = (xyz - T[:3, 3]) @ T[:3, :3]
    lo = np.asarray(box.min, dtype=np.float64) - margin_m
    hi = np.asarray(box.max, dtype=np.float64) + margin_m
    return np.all((local >= lo) & (local <= hi), axis=1)


# The 26 directions of a k-DOP: the cube's faces, edges and corners, unit length.
_DOP = np.array(
    sorted(
        (np.array(d, dtype=np.float64) - 1.0 for d in np.ndindex(3, 3, 3) if d != (1, 1, 1)),
        key=lambda v: int(np.count_nonzero(v)),
    )
)
_DOP /= np.linalg.norm(_DOP, axis=1, keepdims=True)


def _inside(
    local: np.ndarray, chunks: list[tuple[np.ndarray, np.ndarray]], margin_m: float
) -> np.ndarray:
    """Mask [N]: geom-frame points [N, 3] inside the polytope whose planes (A x + b <= 0) come
    in `chunks`, grown by margin_m; each chunk tests only the points the earlier ones kept."""
    keep = np.arange(len(local))
    for A, b in chunks:
        keep = keep[np.all(local[keep] @ A.T + b <= margin_m, axis=1)]
        if len(keep) == 0:
            break
    out = np.zeros(len(local), dtype=bool)
    out[keep] = True
    return out


def _plane_chunks(
    V: np.ndarray, A: np.ndarray, b: np.ndarray, size: int = 32
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The planes a point test goes through, cheapest rejections first: the 26-DOP around
    vertices V [K, 3] (its 6 faces, then the other 20), then the polytope's own planes A, b in
    chunks of `size`."""
    d = -np.max(V @ _DOP.T, axis=0)
    out = [(_DOP[:6], d[:6]), (_DOP[6:], d[6:])]
    return out + [(A[i : i + size], b[i : i + size]) for i in range(0, len(A), size)]


def _shape(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Geom g's polytope vertices [V, 3] and its test chunks (`_polytope`, `_plane_chunks`),
    kept per process under the geom's type, size and mesh vertices (read-only arrays): each
    grasp plans on a new scene with the same arm, and its meshes' hulls cost most of an
    `ArmShape`."""
    kind = int(model.geom_type[g])
    mesh = b""
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        adr, n = model.mesh_vertadr[m], model.mesh_vertnum[m]
        mesh = model.mesh_vert[adr : adr + n].tobytes()
    key = (kind, model.geom_size[g].tobytes(), mesh)
    shape = _SHAPES.get(key)
    if shape is None:
        A, b, V = _polytope(model, g)
        chunks = _plane_chunks(V, A, b)
        for a in (V, *(x for chunk in chunks for x in chunk)):
            a.flags.writeable = False
        shape = _SHAPES[key] = (V, chunks)
        while len(_SHAPES) > _SHAPE_CACHE_SIZE:
            _SHAPES.pop(next(iter(_SHAPES)))
    return shape


# Arm geom shapes kept per process (`_shape`): the Panda has about 20 collision geoms.
_SHAPE_CACHE_SIZE = 128
_SHAPES: dict[tuple, tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]] = {}


def _polytope(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planes (A [F, 3] unit normals, b [F]; inside: A x + b <= 0) and vertices [V, 3] of
    geom g's convex shape in its own frame (a box, or a mesh's convex hull)."""
    kind = model.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        h = model.geom_size[g].astype(np.float64)
        A = np.vstack([np.eye(3), -np.eye(3)])
        b = -np.concatenate([h, h])
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        return A, b, signs * h
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        adr, n = model.mesh_vertadr[m], model.mesh_vertnum[m]
        V = model.mesh_vert[adr : adr + n].astype(np.float64)
        hull = ConvexHull(V)
        eq = np.unique(np.round(hull.equations, 6), axis=0)
        return eq[:, :3], eq[:, 3], V[hull.vertices]
    raise PlanningError(
        f"arm geom {model.geom(g).name!r} has type {int(kind)}; the occupancy test knows "
        "boxes and meshes"
    )
