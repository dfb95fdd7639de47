"""A compiled scene at run time: stepping, settling, resets, name-checked ids, ground truth.

`Simulation(scene)` owns one `MjData` over `scene.model`. Object i of `scene.objects` has
segmentation id i + 1 (0 is background, table and robot); geoms map to objects by the body
they belong to, which `scenes.asset.add_object` names `{name}/visual{i}`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from geometry import T_world_cam_from_mujoco, check_int, check_number, invert, is_int
from scenes.asset import VISUAL_GROUP, ObjectAsset
from scenes.builder import Scene
from scenes.layout import settle
from sim.camera import intrinsics_from_fovy
from sim.exceptions import InvalidName, InvalidValueError

__all__ = ["Simulation"]


class Simulation:
    """Physics and ground truth of a built `Scene`.

    Attributes: scene, model (`mujoco.MjModel`), data (`mujoco.MjData`), rng (reseeded by
    `reset`). The state starts at the scene's settled keyframe.
    """

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.model: mujoco.MjModel = scene.model
        self.data = mujoco.MjData(self.model)
        self._key = scene.initial_key
        self._object_ids = {name: i + 1 for i, name in enumerate(scene.objects)}
        self._geom_object = np.zeros(self.model.ngeom, dtype=np.uint16)
        self._object_geoms: dict[str, np.ndarray] = {}
        for name, oid in self._object_ids.items():
            b = self.body_id(name)
            geoms = np.flatnonzero(
                (self.model.geom_bodyid == b) & (self.model.geom_group == VISUAL_GROUP)
            )
            self._geom_object[geoms] = oid
            self._object_geoms[name] = geoms
        self.rng = np.random.default_rng()
        self.reset()

    # -- state -----------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> None:
        """Back to the settled initial state (objects at rest, arm at home); reseeds `rng`.

        seed: an integer >= 0, or None for fresh entropy; InvalidValueError otherwise.
        """
        if seed is not None:
            check_int(seed, "seed", 0, hint="or None for fresh entropy", error=InvalidValueError)
        if self._key >= 0:
            mujoco.mj_resetDataKeyframe(self.model, self.data, self._key)
        else:
            mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.rng = np.random.default_rng(seed)

    def step(self, n: int = 1) -> None:
        """Advance physics by `n` timesteps (`model.opt.timestep` seconds each).

        n: an integer >= 0; InvalidValueError otherwise (a duration in seconds is
        `round(seconds / sim.timestep)` steps).
        """
        check_int(n, "step count", 0, error=InvalidValueError)
        if n:
            mujoco.mj_step(self.model, self.data, nstep=int(n))

    def settle(self, max_time: float = 3.0, tol: float = 0.005) -> float:
        """Step until every object moves slower than `tol` (m/s, surface speed) for 0.1 s.

        Returns the simulated seconds spent (at most about `max_time`). InvalidValueError unless
        max_time is finite and >= 0 and tol finite and > 0.
        """
        check_number(max_time, "max_time", 0.0, what="a time (s)", error=InvalidValueError)
        check_number(tol, "tol", 0.0, low_open=True, what="a speed (m/s)", error=InvalidValueError)
        return settle(self.model, self.data, self.object_speeds, max_time, tol)

    def forward(self) -> None:
        """Recompute positions after editing `data.qpos` (mj_forward)."""
        mujoco.mj_forward(self.model, self.data)

    @property
    def time(self) -> float:
        """Simulated time since the last reset, seconds."""
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        """Physics timestep, seconds."""
        return float(self.model.opt.timestep)

    # -- objects ---------------------------------------------------------------------------

    @property
    def objects(self) -> tuple[str, ...]:
        """Object names in segmentation order (id i + 1 for objects[i])."""
        return self.scene.objects

    @property
    def target(self) -> str | None:
        """The scene's target object (None when the scene has no objects)."""
        return self.scene.target

    def asset(self, name: str) -> ObjectAsset:
        """The ObjectAsset of object `name`."""
        self._check_object(name)
        return self.scene.assets[name]

    def object_id(self, name: str) -> int:
        """Segmentation id (1..N) of object `name`."""
        self._check_object(name)
        return self._object_ids[name]

    def object_geoms(self, name: str) -> np.ndarray:
        """Geom ids [k] of the visual geoms of object `name`."""
        self._check_object(name)
        return self._object_geoms[name]

    @property
    def geom_object_ids(self) -> np.ndarray:
        """Segmentation id of every geom [ngeom] uint16 (0 for table, robot, floor)."""
        return self._geom_object

    def object_speeds(self) -> np.ndarray:
        """Surface speed bound |v| + |w| * half-diagonal of each object [N], m/s."""
        out = np.empty(len(self.objects))
        for i, name in enumerate(self.objects):
            b = self.scene.body_ids[name]
            vel = np.empty(6)
            mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, b, vel, 0)
            radius = 0.5 * float(np.linalg.norm(self.scene.assets[name].extents))
            out[i] = np.linalg.norm(vel[3:]) + np.linalg.norm(vel[:3]) * radius
        return out

    def _check_object(self, name: str) -> None:
        if name not in self._object_ids:
            raise InvalidName("object", name, list(self._object_ids))

    # -- name-checked ids ------------------------------------------------------------------

    def body_id(self, name: str) -> int:
        """Id of body `name`; InvalidName lists the valid names."""
        return self._id(mujoco.mjtObj.mjOBJ_BODY, "body", name, self.model.nbody)

    def camera_id(self, name: str | int) -> int:
        """Id of camera `name` (a valid id passes through); InvalidName lists the valid names."""
        if is_int(name):
            if 0 <= name < self.model.ncam:
                return int(name)
            raise InvalidName(
                "camera", str(name), self._names(mujoco.mjtObj.mjOBJ_CAMERA, self.model.ncam)
            )
        return self._id(mujoco.mjtObj.mjOBJ_CAMERA, "camera", name, self.model.ncam)

    def geom_id(self, name: str) -> int:
        """Id of geom `name`; InvalidName lists the valid names."""
        return self._id(mujoco.mjtObj.mjOBJ_GEOM, "geom", name, self.model.ngeom)

    def site_id(self, name: str) -> int:
        """Id of site `name`; InvalidName lists the valid names."""
        return self._id(mujoco.mjtObj.mjOBJ_SITE, "site", name, self.model.nsite)

    def joint_id(self, name: str) -> int:
        """Id of joint `name`; InvalidName lists the valid names."""
        return self._id(mujoco.mjtObj.mjOBJ_JOINT, "joint", name, self.model.njnt)

    def actuator_id(self, name: str) -> int:
        """Id of actuator `name`; InvalidName lists the valid names."""
        return self._id(mujoco.mjtObj.mjOBJ_ACTUATOR, "actuator", name, self.model.nu)

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the model's cameras (the scene camera first)."""
        return tuple(self._names(mujoco.mjtObj.mjOBJ_CAMERA, self.model.ncam))

    def _id(self, obj: mujoco.mjtObj, kind: str, name: str, count: int) -> int:
        i = mujoco.mj_name2id(self.model, obj, name) if isinstance(name, str) else -1
        if i < 0:
            raise InvalidName(kind, str(name), self._names(obj, count))
        return i

    def _names(self, obj: mujoco.mjtObj, count: int) -> list[str]:
        names = (mujoco.mj_id2name(self.model, obj, i) for i in range(count))
        return [n for n in names if n]

    # -- ground truth ----------------------------------------------------------------------

    def T_world_obj(self, name: str) -> np.ndarray:
        """Pose [4, 4] of object (or body) `name` in the world frame, metres."""
        b = self.scene.body_ids[name] if name in self._object_ids else self.body_id(name)
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def T_world_cam(self, camera: str | int) -> np.ndarray:
        """Pose [4, 4] of `camera` in the world frame, OpenCV axes (x right, y down, z ahead)."""
        c = self.camera_id(camera)
        return T_world_cam_from_mujoco(self.data.cam_xpos[c], self.data.cam_xmat[c])

    def T_cam_obj(self, camera: str | int, name: str) -> np.ndarray:
        """Ground-truth pose [4, 4] of object `name` in `camera`'s OpenCV frame."""
        return invert(self.T_world_cam(camera)) @ self.T_world_obj(name)

    def K(
        self, camera: str | int, width: int | None = None, height: int | None = None
    ) -> np.ndarray:
        """Intrinsics [3, 3] of `camera` for an image width x height (default: scene camera's)."""
        c = self.camera_id(camera)
        w = self.scene.config.camera.width if width is None else width
        h = self.scene.config.camera.height if height is None else height
        return intrinsics_from_fovy(float(self.model.cam_fovy[c]), w, h)
