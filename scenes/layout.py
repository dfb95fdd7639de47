"""Object layout: rest poses, footprints, drop poses, and settling them into a checked layout.

Objects are dropped from a small height with a random yaw (upright, or lying on a face where
that is stable and graspable), on footprints sampled without overlap in the workspace and
clear of the robot (`sample_placement`). A `Layout` is a stage plus objects, compiled, with
its MjData; `settled_layout` samples, drops and settles layouts until one ends with nothing
interpenetrating, off the table or still moving. `scenes.occlusion` works on a `Layout` too.
"""

from __future__ import annotations

import functools
import math
import re
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from geometry import matrix_from_quat
from scenes.asset import VISUAL_GROUP, ObjectAsset, add_object
from scenes.config import WORKSPACE, SceneConfig
from scenes.exceptions import PlacementError
from scenes.panda import set_panda_state
from scenes.stage import FLOOR_Z, Stage

__all__ = [
    "Placement",
    "Layout",
    "settled_layout",
    "sample_layout",
    "sample_placement",
    "object_name",
    "grasp_width",
    "polygons_overlap",
    "settle",
    "GRASP_WIDTH_MAX",
]

_ROBOT_KEEPOUT = 0.2  # radius around the Panda's base that no object may cover (metres)
_FOOTPRINT_GAP = 0.004  # clearance between footprints when sampled (metres)
# Widest horizontal extent the Panda's 8 cm gripper closes across with room to spare (metres).
GRASP_WIDTH_MAX = 0.07


@dataclass(frozen=True, eq=False)
class Placement:
    """One object's drop pose: body position [3] and quaternion [4] (w, x, y, z), world frame.

    hull: its footprint, a convex polygon [M, 2] (world xy, counter-clockwise).
    """

    name: str
    asset: ObjectAsset
    pos: np.ndarray
    quat: np.ndarray
    hull: np.ndarray

    @functools.cached_property
    def circle(self) -> tuple[np.ndarray, float]:
        """A circle (centre [2], radius) around the footprint: a cheap first overlap test."""
        return _circle(self.hull)

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """Unit normals [M, 2] of the footprint's edges (`edge_normals`)."""
        return edge_normals(self.hull)


def sample_layout(
    assets: Sequence[ObjectAsset], config: SceneConfig, rng: np.random.Generator
) -> list[Placement] | None:
    """Non-overlapping drop poses for `assets`, or None when they do not fit."""
    placed: list[Placement] = []
    for i, asset in enumerate(assets):
        p = sample_placement(
            asset, object_name(i, asset), placed, config, rng, region=WORKSPACE, tries=200
        )
        if p is None:
            return None
        placed.append(p)
    return placed


def object_name(index: int, asset: ObjectAsset) -> str:
    """Body name of the scene's object number `index`: `obj{index}_{asset name}`."""
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "-", asset.name).strip("-") or "object"
    return f"obj{index}_{slug}"


def sample_placement(
    asset: ObjectAsset,
    name: str,
    placed: Sequence[Placement],
    config: SceneConfig,
    rng: np.random.Generator,
    region: tuple[tuple[float, float], tuple[float, float]] = WORKSPACE,
    tries: int = 200,
    centre: Callable[[np.random.Generator], np.ndarray] | None = None,
    upright: bool = False,
) -> Placement | None:
    """A drop pose for `asset` whose footprint overlaps none of `placed`, or None.

    Orientation: a random yaw, tipped onto a stable side with probability `config.lying_prob`
    (never when `upright`). Only rest poses the gripper can grasp are drawn (`grasp_width` under
    GRASP_WIDTH_MAX); an object that is graspable only lying always lies (unless `upright`), one
    graspable in no pose stands upright. The centre is drawn uniformly in `region` (x range,
    y range) unless `centre(rng)` gives it; the footprint must lie on the table, clear of the robot.
    """
    poses = _rest_poses(asset)
    lying = [q for q in poses[1:] if q.graspable]
    always_lying = not poses[0].graspable and bool(lying)
    circles = [q.circle for q in placed]
    centres = np.array([c for c, _ in circles]).reshape(-1, 2)
    radii = np.array([r for _, r in circles])
    for _ in range(tries):
        yaw = rng.uniform(-math.pi, math.pi)
        tip = poses[0]
        if not upright and lying and (always_lying or rng.random() < config.lying_prob):
            tip = lying[int(rng.integers(len(lying)))]
        c, s = math.cos(yaw), math.sin(yaw)
        xy = (
            centre(rng)
            if centre is not None
            else np.array([rng.uniform(*region[0]), rng.uniform(*region[1])])
        )
        hull = tip.hull @ np.array([[c, s], [-s, c]]) + xy
        if not _on_table(hull, config.table_size):
            continue
        # The nearest vertex's distance, as np.linalg.norm computes it (sqrt is monotonic).
        if config.with_robot and math.sqrt((hull * hull).sum(axis=1).min()) < _ROBOT_KEEPOUT:
            continue
        centre_xy, radius = _circle(hull)
        d = centres - centre_xy
        near = np.flatnonzero(np.sqrt((d * d).sum(axis=1)) < radius + radii + _FOOTPRINT_GAP)
        if len(near):
            normals = edge_normals(hull)
            if any(
                _overlap(hull, normals, placed[k].hull, placed[k].normals, _FOOTPRINT_GAP)
                for k in near
            ):
                continue
        quat = np.empty(4)
        mujoco.mju_mulQuat(
            quat, np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), tip.quat
        )
        pos = np.array([*xy, config.drop_height - tip.z_min])
        return Placement(name=name, asset=asset, pos=pos, quat=quat, hull=hull)
    return None


@dataclass(frozen=True, eq=False)
class _RestPose:
    """An orientation an object can rest in (before yaw): quat [4], footprint hull [M, 2]
    about the body origin, the height of its lowest point below the origin, and whether the
    gripper can grasp it there (`grasp_width` <= GRASP_WIDTH_MAX)."""

    quat: np.ndarray
    hull: np.ndarray
    z_min: float
    graspable: bool


_REST_POSES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _rest_poses(asset: ObjectAsset) -> list[_RestPose]:
    """Upright first, then the 90-degree tips onto a side that are stable (cached per asset)."""
    if asset not in _REST_POSES:
        points = np.concatenate([asset.model_points, *map(np.asarray, asset.collision)])
        s = math.sqrt(0.5)
        tips = [(1.0, 0, 0, 0), (s, s, 0, 0), (s, -s, 0, 0), (s, 0, s, 0), (s, 0, -s, 0)]
        poses = []
        for i, q in enumerate(tips):
            quat = np.array(q, dtype=np.float64)
            rotated = points @ matrix_from_quat(quat).T
            if i == 0 or _is_stable(rotated):
                hull = _hull2d(rotated[:, :2])
                graspable = grasp_width(hull) <= GRASP_WIDTH_MAX
                poses.append(_RestPose(quat, hull, float(rotated[:, 2].min()), graspable))
        _REST_POSES[asset] = poses
    return _REST_POSES[asset]


def grasp_width(xy: np.ndarray) -> float:
    """Narrowest horizontal extent (metres) of a resting object with points (or footprint) xy
    [N, 2], world frame: the least width of their convex hull over all directions.

    This is what a parallel gripper must close across. From above the fingers close along a
    horizontal direction of the gripper's choosing (its yaw), so the narrowest one counts; from
    the side they close across a horizontal direction too (the same widths), or across the
    height, which would need a finger under the object, through the table. So the height alone
    never makes an object graspable, and a low object qualifies exactly when it is narrow.
    """
    xy = np.asarray(xy, dtype=np.float64)
    try:
        ring = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):  # collinear or too few points: a segment
        d = xy - xy.mean(axis=0)
        return float(0.0 if len(xy) < 2 else np.ptp(d @ np.linalg.svd(d)[2][-1]))
    edges = np.roll(ring, -1, axis=0) - ring
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    proj = ring @ normals.T  # [M points, M directions]
    return float(np.min(proj.max(axis=0) - proj.min(axis=0)))  # rotating calipers


_HULL_POINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _hull_points(asset: ObjectAsset) -> np.ndarray:
    """The vertices of the convex hull of the asset's visual vertices [K, 3] (object frame;
    cached per asset): a rotated footprint or lowest point needs only these, and a scanned
    mesh has tens of thousands of vertices."""
    if asset not in _HULL_POINTS:
        points = asset.model_points
        try:
            points = points[ConvexHull(points).vertices]
        except (QhullError, ValueError):  # flat: keep every vertex
            pass
        _HULL_POINTS[asset] = points
    return _HULL_POINTS[asset]


_POSED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_POSED_PER_ASSET = 32


def _posed_hull(asset: ObjectAsset, pos: np.ndarray, rot: np.ndarray) -> tuple[float, np.ndarray]:
    """(lowest z, footprint [M, 2]) of `asset` at world position `pos` [3] and rotation `rot`:
    a quaternion [4] (w, x, y, z) or a flattened matrix [9] (as MuJoCo's xquat and xmat).
    Kept per asset under the pose's bits (an object at rest is asked again and again, and
    the same bits give the same hull)."""
    kept = _POSED.setdefault(asset, {})
    key = (pos.tobytes(), rot.tobytes())
    hit = kept.get(key)
    if hit is None:
        R = matrix_from_quat(rot) if rot.size == 4 else rot.reshape(3, 3)
        xyz = _hull_points(asset) @ R.T + pos
        if len(kept) >= _POSED_PER_ASSET:
            kept.clear()
        hull = _hull2d(xyz[:, :2])
        hull.flags.writeable = False  # shared by every placement at this pose
        hit = kept[key] = (float(xyz[:, 2].min()), hull)
    return hit


def _circle(hull: np.ndarray) -> tuple[np.ndarray, float]:
    """A circle (centre [2], radius) around a polygon [M, 2]: a cheap first overlap test."""
    centre = hull.sum(axis=0) / len(hull)  # np.mean's arithmetic
    d = hull - centre
    return centre, math.sqrt((d * d).sum(axis=1).max())  # np.linalg.norm's arithmetic


def _is_stable(points: np.ndarray, band: float = 0.002) -> bool:
    """Whether the object resting on its lowest points has a broad support under its centre.

    A face resting flat qualifies; a cylinder on its side (a line of support) does not. The
    centre of the box stands in for the centre of mass.
    """
    low = points[points[:, 2] < points[:, 2].min() + band][:, :2]
    try:
        support = ConvexHull(low)
        footprint = ConvexHull(points[:, :2])
    except (QhullError, ValueError):
        return False
    if support.volume < 0.3 * footprint.volume:  # 2D hull "volume" is its area
        return False
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))[:2]
    eqs = support.equations
    return bool(np.all(eqs[:, :2] @ centre + eqs[:, 2] <= -0.002))


def _hull2d(xy: np.ndarray) -> np.ndarray:
    hull = ConvexHull(xy)
    return xy[hull.vertices]  # counter-clockwise for 2D input


def polygons_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Whether convex polygons a [N, 2] and b [M, 2] come closer than `gap` (separating axes).

    Conservative near corners (the gap is measured along edge normals only).
    """
    return _overlap(a, edge_normals(a), b, edge_normals(b), gap)


def edge_normals(poly: np.ndarray) -> np.ndarray:
    """Unit normals [N, 2] of the edges of polygon `poly` [N, 2] (edge i from vertex i)."""
    edges = np.concatenate([poly[1:], poly[:1]]) - poly
    normals = np.empty_like(edges)
    normals[:, 0], normals[:, 1] = edges[:, 1], -edges[:, 0]
    normals /= np.sqrt((normals * normals).sum(axis=1, keepdims=True)) + 1e-12
    return normals


def _overlap(a: np.ndarray, na: np.ndarray, b: np.ndarray, nb: np.ndarray, gap: float) -> bool:
    """`polygons_overlap` of a and b with their edge normals na, nb given."""
    normals = np.concatenate([na, nb]).T  # both polygons' edge normals in one projection
    pa, pb = a @ normals, b @ normals
    return not (
        (pa.min(axis=0) > pb.max(axis=0) + gap) | (pb.min(axis=0) > pa.max(axis=0) + gap)
    ).any()


def _on_table(hull: np.ndarray, table_size: tuple[float, float], margin: float = 0.02) -> bool:
    sx, sy = table_size
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    half = sy / 2 - margin
    return bool(
        lo[0] > -0.3 + margin and hi[0] < -0.3 + sx - margin and -lo[1] < half and hi[1] < half
    )


@dataclass(eq=False)
class Layout:
    """A stage plus objects, compiled, with its MjData: what settling and occluding work on.

    placements: the scene's objects, in order. parked: bodies compiled into the model but not
    (yet) part of the scene, out of every camera's view (occluder candidates). On a stage with
    a pool (`scenes.pool`) the model and data are the pool's, `bodies` maps each name to its
    copy, and parked copies collide with nothing and are drawn by no renderer; such a layout
    is valid until the next one is made on the pool. Internal to `scenes` (the builder and
    `scenes.occlusion`).
    """

    stage: Stage
    placements: list[Placement]
    model: mujoco.MjModel
    data: mujoco.MjData
    config: SceneConfig
    parked: list[Placement] = field(default_factory=list)
    bodies: dict | None = None
    _speed_key: tuple = field(default=(), repr=False)
    _speed_dofs: np.ndarray | None = field(default=None, repr=False)
    _speed_radii: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def create(
        cls,
        stage: Stage,
        placements: Sequence[Placement],
        config: SceneConfig,
        parked: Sequence[ObjectAsset] = (),
        parked_names: Sequence[str] = (),
    ) -> Layout:
        """Compile `placements` at their poses (and `parked` assets off stage), arm at home;
        on a stage with a pool, move the pool's copies there instead of compiling.

        Without the objects' texture images: a layout is stepped and segmented, never shown
        (physics and segmentation do not see textures; the scene's final model has them)."""
        parked_p = [
            _parking(asset, name, k)
            for k, (asset, name) in enumerate(zip(parked, parked_names, strict=True))
        ]
        if stage.pool is not None:
            return cls._on_pool(stage, list(placements), config, parked_p)
        spec = stage.spec.copy()
        for p in placements:
            add_object(spec, p.asset, p.name, pos=p.pos, quat=p.quat, textures=False)
        for p in parked_p:
            add_object(spec, p.asset, p.name, pos=p.pos, quat=p.quat, textures=False)
        model = spec.compile()
        data = mujoco.MjData(model)
        world = cls(stage, list(placements), model, data, config, parked_p)
        if stage.robot:
            set_panda_state(model, data)
        mujoco.mj_forward(model, data)
        return world

    @classmethod
    def _on_pool(
        cls, stage: Stage, placements: list[Placement], config: SceneConfig, parked: list
    ) -> Layout:
        pool = stage.pool
        everything = [*placements, *parked]
        copies = pool.assign([p.asset for p in everything])
        pool.reset(stage, awake=copies[: len(placements)])
        qpos = pool.data.qpos
        for p, c in zip(placements, copies, strict=False):
            quat = np.array(p.quat, dtype=np.float64)
            mujoco.mju_normalize4(quat)
            qpos[c.qposadr : c.qposadr + 3] = p.pos
            qpos[c.qposadr + 3 : c.qposadr + 7] = quat
        bodies = {p.name: c for p, c in zip(everything, copies, strict=True)}
        world = cls(stage, placements, pool.model, pool.data, config, parked, bodies)
        world.sync()
        if stage.robot:
            set_panda_state(pool.model, pool.data)
        mujoco.mj_forward(pool.model, pool.data)
        return world

    def sync(self) -> None:
        """On a pool: make the scene's objects collide and be drawn, the parked copies not."""
        if self.bodies is not None:
            self.stage.pool.activate([self.bodies[p.name] for p in self.placements])

    def place(self, p: Placement, on_table: bool = False) -> None:
        """Bring parked body `p.name` into the scene at p's pose (lowered by the drop height
        when on_table: standing on the table rather than dropped), with a full mj_forward."""
        self.placements.append(p)
        if self.bodies is not None:
            self.stage.pool.join_scene(self.bodies[p.name])
        self.sync()
        self.pose_body(p, on_table=on_table, forward=True)

    def initial_qpos(self) -> np.ndarray:
        """qpos of the scene's model (the stage's joints, then each object's free joint in
        placement order) at this layout's state."""
        if self.bodies is None:
            return self.data.qpos.copy()
        n_stage = min(c.qposadr for c in self.stage.pool.copies_all)
        parts = [self.data.qpos[:n_stage]]
        for p in self.placements:
            adr = self.bodies[p.name].qposadr
            parts.append(self.data.qpos[adr : adr + 7])
        return np.concatenate(parts)

    def without_parked(self) -> Layout:
        """A fresh layout of the scene's objects at their resting poses, nothing parked."""
        return Layout.create(self.stage, self.resting_placements(), self.config)

    def body_id(self, name: str) -> int:
        if self.bodies is not None:
            return self.bodies[name].body
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)

    @property
    def eye(self) -> np.ndarray:
        """World position [3] of the scene camera."""
        return self.stage.eye

    @property
    def camera(self) -> str:
        """Name of the scene camera."""
        return self.stage.camera

    def draw_placement(
        self,
        asset: ObjectAsset,
        name: str,
        rng: np.random.Generator,
        centre: Callable[[np.random.Generator], np.ndarray],
        tries: int = 20,
        placed: Sequence[Placement] | None = None,
    ) -> Placement | None:
        """An upright pose for `asset` centred by `centre(rng)`, clear of `placed` (default:
        the scene's objects where they are now)."""
        return sample_placement(
            asset,
            name,
            self.resting_placements() if placed is None else placed,
            self.config,
            rng,
            tries=tries,
            centre=centre,
            upright=True,
        )

    def pose_body(self, p: Placement, on_table: bool, forward: bool | None = None) -> None:
        """Put body `p.name` at rest at p's pose (lowered by the drop height when on_table);
        a full mj_forward when `forward` (default: when not on_table), kinematics only
        otherwise (for a quick look)."""
        b = self.body_id(p.name)
        jnt = self.model.body_jntadr[b]
        adr, dof = self.model.jnt_qposadr[jnt], self.model.jnt_dofadr[jnt]
        pos = np.array(p.pos, dtype=np.float64)
        if on_table:
            pos[2] -= self.config.drop_height
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = p.quat
        self.data.qvel[dof : dof + 6] = 0.0
        if forward is None:
            forward = not on_table
        if forward:
            mujoco.mj_forward(self.model, self.data)
        else:
            mujoco.mj_kinematics(self.model, self.data)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, list[Placement]]:
        """State to come back to with `restore`: (qpos, qvel, placements)."""
        return self.data.qpos.copy(), self.data.qvel.copy(), list(self.placements)

    def restore(self, snap: tuple[np.ndarray, np.ndarray, list[Placement]]) -> None:
        """Return to a `snapshot` (positions, velocities and the scene's object list)."""
        self.data.qpos[:], self.data.qvel[:] = snap[0], snap[1]
        self.placements = list(snap[2])
        self.sync()
        mujoco.mj_forward(self.model, self.data)

    def object_speeds(self) -> np.ndarray:
        """Surface speed bound (m/s) of each object: |v| + |w| * radius."""
        if not self.placements:
            return np.zeros(0)
        key = tuple(p.name for p in self.placements)
        if self._speed_key != key:  # dof addresses [N, 6] and radii [N] of the objects
            dofs = [self.model.jnt_dofadr[self.model.body_jntadr[self.body_id(n)]] for n in key]
            self._speed_dofs = np.asarray(dofs)[:, None] + np.arange(6)
            self._speed_radii = np.array(
                [float(np.linalg.norm(p.asset.extents)) / 2 for p in self.placements]
            )
            self._speed_key = key
        qvel = self.data.qvel[self._speed_dofs]
        v = np.sqrt((qvel[:, :3] ** 2).sum(axis=1))
        w = np.sqrt((qvel[:, 3:] ** 2).sum(axis=1))
        return v + w * self._speed_radii

    def settle(self, max_time: float, tol: float) -> float:
        """Step until every object moves slower than `tol` (m/s) for 0.1 s; returns the time."""
        return settle(self.model, self.data, self.object_speeds, max_time, tol)

    def problem(self, tol: float) -> str | None:
        """What is wrong with the settled layout (None: nothing)."""
        if len(self.placements) and self.object_speeds().max() > tol:
            return "objects still moving when settling ran out of time"
        for p in self.placements:
            b = self.body_id(p.name)
            z_min, hull = _posed_hull(p.asset, self.data.xpos[b], self.data.xmat[b])
            if z_min < -0.005:
                return f"{p.name} fell below the table top"
            if not _on_table(hull, self.config.table_size, margin=0.0):
                return f"{p.name} left the table"
        obj_bodies = {self.body_id(p.name) for p in self.placements}
        # A pool's sleeping objects have no contacts computed: look for them as if awake.
        data = self.data if self.bodies is None else self.stage.pool.contacts(self.data)
        for c in data.contact[: data.ncon]:
            bodies = {self.model.geom_bodyid[c.geom[0]], self.model.geom_bodyid[c.geom[1]]}
            if bodies & obj_bodies and c.dist < -0.003:
                return f"interpenetration of {c.dist * 1000:.1f} mm"
        return None

    def resting_placements(self) -> list[Placement]:
        """The scene's objects at their current poses (hulls updated)."""
        out = []
        for p in self.placements:
            b = self.body_id(p.name)
            pos, quat = self.data.xpos[b].copy(), self.data.xquat[b].copy()
            out.append(Placement(p.name, p.asset, pos, quat, _posed_hull(p.asset, pos, quat)[1]))
        return out

    def proxy_geoms(self, name: str) -> np.ndarray:
        """Ids of the geoms that stand in for body `name`'s visual geoms when occluder
        candidates are scored: decimated copies on a pool, the visual geoms otherwise."""
        if self.bodies is not None:
            return self.bodies[name].proxy
        return self.object_geoms(name)

    def object_geoms(self, name: str) -> np.ndarray:
        """Ids of the visual geoms of body `name`."""
        if self.bodies is not None:
            return self.bodies[name].visual
        b = self.body_id(name)
        return np.flatnonzero(
            (self.model.geom_bodyid == b) & (self.model.geom_group == VISUAL_GROUP)
        )


def _parking(asset: ObjectAsset, name: str, k: int) -> Placement:
    """A resting pose on the floor behind the robot, out of the cameras' view, slot k."""
    rest = _rest_poses(asset)[0]
    xy = np.array([-1.2 - 0.3 * (k % 5), -1.2 - 0.3 * (k // 5)])
    pos = np.array([*xy, FLOOR_Z - rest.z_min])
    return Placement(name, asset, pos, rest.quat.copy(), rest.hull + xy)


def settle(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    speeds: Callable[[], np.ndarray],
    max_time: float,
    tol: float,
    hold_time: float = 0.1,
) -> float:
    """Step physics until max(speeds()) < tol (m/s) for `hold_time` s, or `max_time` s passed.

    Returns the simulated time spent (seconds).
    """
    dt = model.opt.timestep
    chunk = max(1, int(round(0.02 / dt)))
    t, calm = 0.0, 0.0
    while t < max_time:
        mujoco.mj_step(model, data, nstep=chunk)
        t += chunk * dt
        s = speeds()
        calm = calm + chunk * dt if (len(s) == 0 or s.max() < tol) else 0.0
        if calm >= hold_time:
            break
    return t


def settled_layout(
    stage: Stage, assets: Sequence[ObjectAsset], config: SceneConfig, rng: np.random.Generator
) -> tuple[Layout, int, float]:
    """Sample, drop and settle layouts until one passes the checks: (layout, attempts, time)."""
    problem = "no layout without overlap"
    for attempt in range(1, config.max_attempts + 1):
        placements = sample_layout(assets, config, rng)
        if placements is None:
            problem = "no layout without overlap"
            continue
        world = Layout.create(stage, placements, config)
        settle_s = world.settle(config.settle_time, config.settle_tol)
        problem = world.problem(config.settle_tol)
        if problem is None:
            return world, attempt, settle_s
    raise PlacementError(
        f"could not place {len(assets)} objects in the workspace x {WORKSPACE[0]} "
        f"y {WORKSPACE[1]} in {config.max_attempts} attempts (last: {problem}); use fewer or "
        "smaller objects"
    )
