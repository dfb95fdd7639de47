"""A model compiled once per worker and object set, whose bodies settling and occluding move.

dm_control's composer and ManiSkill's reconfiguration compile a model once and re-initialise
it per episode. `ObjectPool` does that for the part of scene building that steps and segments
(`scenes.layout`, `scenes.occlusion`): the stage's physics (table, floor, robot, scene camera)
plus enough copies of every asset of a fixed object set for one scene (its objects and the
occluder search's candidates), compiled with their textures, the most lights a scene draws
and a keyframe. A layout takes copies of its assets (`ObjectPool.assign`), puts them at their
poses and resets the rest of the state; the copies it does not use are parked: out of
collision (contype and conaffinity 0), out of every render (their visual geoms in
`_HIDDEN_GROUP`), asleep and far below the floor. So a scene of real objects pays no compile
and no renderer upload for its settling and occluder search. With
`SceneConfig.shared_model` the pool is the final scene's model too (`ObjectPool.scene_model`:
the scene's lights, table tone, camera and settled keyframe written into it, its copies
named as the scene's objects) and its renderers are kept per image size
(`ObjectPool.scene_renderer`): no compile and no upload per scene at all. Without it the final
scene is compiled from its own spec (`scenes.builder`).

The pool steps with MuJoCo's sleeping islands: parked copies start every layout asleep (no
physics cost), the scene's objects fall asleep once at rest (velocities under
`opt.sleep_tolerance` for `mjMINAWAKE` steps; a contact with an awake body wakes them: an
occluder dropped among them), so settling and each occluder's settling step only what moves.
A sleeping tree has no contacts computed, so the layout checks look for interpenetration in
a second MjData with sleeping off (`contacts`).

What a layout computes depends only on the pool's model, which is a function of the object
set and the stage's physics settings (`pool_for`'s key), and on the state the layout sets,
which `mj_resetData` clears first (the sleep state included; the sleep policies are set at
every reset): the same seed gives the same scene whatever the worker
built before. The settled poses differ from those of a model holding only the scene's objects
(a larger model's solver, and objects that stop once asleep), so scenes of a pooled object set
are not those of a fresh compile.

Pools are kept per thread and process (a GL context is bound to its thread), at most
`POOLS_PER_THREAD`, least recently used dropped first (its renderers freed); object sets larger
than `MAX_POOL_BODIES` bodies are not pooled (their layouts compile as before). A scene on a
shared model is valid until the next scene is built on the same pool (one at a time per
thread, as an evaluation worker builds them).
"""

from __future__ import annotations

import atexit
import dataclasses
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from scenes.asset import COLLISION_GROUP, VISUAL_GROUP, ObjectAsset, add_object
from scenes.config import SceneConfig
from scenes.layout import object_name
from scenes.render_context import Renderer
from scenes.stage import FLOOR_Z, SCENE_CAMERA, Stage, add_lights, build_stage

__all__ = ["ObjectPool", "pool_for", "POOLS_PER_THREAD", "MAX_POOL_BODIES", "INITIAL_KEY"]

POOLS_PER_THREAD = 2
MAX_POOL_BODIES = 64
# Keyframe of a scene's settled state (the builder's name for it, in every scene model).
INITIAL_KEY = "initial"
# Scene renderers kept per pool (one per image size: the scene camera, a wrist camera, ...).
_SCENE_RENDERERS = 3
# Geom group of a parked copy's visual geoms: drawn by no renderer (MuJoCo's default option
# draws groups 0-2; `scenes.occlusion.ALONE_GROUP` is 5).
_HIDDEN_GROUP = 4
# Geom group of the decimated copies of a body's visual meshes that score occluder candidates
# (`PROXY_FACES` faces per object; drawn only alone, by `scenes.occlusion`).
_PROXY_GROUP = 4
PROXY_FACES = 1500
_MIN_PROXY_FACES = 200
_PARK_Z = FLOOR_Z - 2.0
# Occluder assets the occluder search draws per allowed occluder (`scenes.occlusion`).
POOL_PER_OCCLUDER = 3

_LOCAL = threading.local()
# Sleep policy of the copies a layout uses: at rest they sleep (MuJoCo's islands), so a
# settled object costs nothing while the rest settles or an occluder drops.
_SCENE_SLEEP = int(mujoco.mjtSleepPolicy.mjSLEEP_ALLOWED)
_PARKED_SLEEP = int(mujoco.mjtSleepPolicy.mjSLEEP_INIT)
_SLEEP = int(mujoco.mjtEnableBit.mjENBL_SLEEP)


@dataclass(eq=False)
class _Copy:
    body: int
    qposadr: int
    dofadr: int
    visual: np.ndarray  # visual geom ids
    collision: np.ndarray  # collision geom ids
    proxy: np.ndarray  # decimated visual geom ids (never drawn but alone)


class ObjectPool:
    """A compiled stage plus `copies` copies of each asset of `assets`, with one MjData.

    A layout built on it is valid until the next `reset` (one scene is built at a time per
    thread). Internal to `scenes`.
    """

    def __init__(self, assets: Sequence[ObjectAsset], copies: int, config: SceneConfig):
        self.assets = tuple(assets)
        # A canonical stage with the most lights a scene draws: lights, the table's tone and
        # the camera's jitter (drawn from the scene's rng) matter to neither physics nor
        # segmentation, and a shared scene writes its own into the model (`scene_model`).
        most = config.lights.count[1]
        lights = dataclasses.replace(config.lights, count=(most, most))
        stage = build_stage(dataclasses.replace(config, lights=lights), np.random.default_rng(0))
        spec = stage.spec.copy()
        proxies = [_add_proxy_meshes(spec, asset, f"proxy{i}") for i, asset in enumerate(assets)]
        names = []
        for _ in range(copies):
            for i, asset in enumerate(self.assets):
                # Named as a scene's object (`object_name`): a shared scene's objects are
                # these bodies. Compiled at its parking slot: mj_resetData puts it there,
                # asleep (below).
                name = object_name(len(names), asset)
                body = add_object(spec, asset, name, pos=_park_pos(len(names)))
                for j, mesh in enumerate(proxies[i]):
                    body.add_geom(
                        name=f"{name}/proxy{j}", type=mujoco.mjtGeom.mjGEOM_MESH,
                        meshname=mesh, contype=0, conaffinity=0, group=_PROXY_GROUP,
                        density=0.0,
                    )  # fmt: skip
                names.append((i, name))
        spec.add_key(name=INITIAL_KEY)
        self.model = model = spec.compile()
        # Segmentation draws without multisampling (see scenes.occlusion._Probe); the scene
        # renderers draw with the compiled count.
        self._offsamples = int(model.vis.quality.offsamples)
        model.vis.quality.offsamples = 0
        # Sleeping trees (MuJoCo's islands): a copy a layout does not use starts asleep at
        # every reset (policy INIT) and costs the physics nothing; MuJoCo wakes it when a
        # layout moves it. The scene's objects fall asleep once at rest (a contact with an
        # awake tree wakes them); the stage's trees (the robot) never sleep.
        model.opt.enableflags |= _SLEEP
        model.tree_sleep_policy[:] = int(mujoco.mjtSleepPolicy.mjSLEEP_NEVER)
        self.data = mujoco.MjData(model)
        self._check = mujoco.MjData(model)  # for `contacts`
        self.copies: dict[ObjectAsset, list[_Copy]] = {a: [] for a in self.assets}
        for i, name in names:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            jnt = model.body_jntadr[b]
            mine = model.geom_bodyid == b
            self.copies[self.assets[i]].append(
                _Copy(
                    b,
                    int(model.jnt_qposadr[jnt]),
                    int(model.jnt_dofadr[jnt]),
                    np.flatnonzero(mine & (model.geom_group == VISUAL_GROUP)),
                    np.flatnonzero(mine & (model.geom_group == COLLISION_GROUP)),
                    np.flatnonzero(mine & (model.geom_group == _PROXY_GROUP)),
                )
            )
        self._all = self.copies_all = [c for cs in self.copies.values() for c in cs]
        self._copy_trees = np.array([model.body_treeid[c.body] for c in self._all])
        self._contype = model.geom_contype.copy()
        self._conaffinity = model.geom_conaffinity.copy()
        self._group = model.geom_group.copy()
        self._camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, SCENE_CAMERA)
        self._lights = [
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_LIGHT, f"light{i}") for i in range(most)
        ]
        self._table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "table")
        self._key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, INITIAL_KEY)
        self._renderer: Renderer | None = None
        self._renderer_size: tuple[int, int] | None = None
        self._scene_renderers: OrderedDict[tuple[int, int], Renderer] = OrderedDict()

    def reset(self, stage: Stage, awake: Sequence[_Copy] = ()) -> None:
        """Clear the state (mj_resetData: every copy at its parking slot, at rest, asleep
        but the scene's copies `awake`, which sleep only once at rest) and put the scene
        camera where `stage` has it."""
        policy = self.model.tree_sleep_policy
        policy[self._copy_trees] = _PARKED_SLEEP
        for c in awake:
            policy[self.model.body_treeid[c.body]] = _SCENE_SLEEP
        mujoco.mj_resetData(self.model, self.data)
        self.reset_camera(stage)

    def reset_camera(self, stage: Stage) -> None:
        """Put the scene camera where `stage` has it."""
        quat = np.array(stage.camera_quat, dtype=np.float64)
        mujoco.mju_normalize4(quat)
        self.model.cam_pos[self._camera] = stage.eye
        self.model.cam_quat[self._camera] = quat
        self.model.cam_fovy[self._camera] = float(stage.config.camera.fovy_deg)

    def contacts(self, data: mujoco.MjData) -> mujoco.MjData:
        """An MjData at `data`'s positions with every contact found as if no tree slept
        (MuJoCo computes no contact of a sleeping tree); valid until the next call."""
        m, d = self.model, self._check
        d.qpos[:] = data.qpos
        flags = m.opt.enableflags
        m.opt.enableflags = flags & ~_SLEEP
        try:
            mujoco.mj_fwdPosition(m, d)
        finally:
            m.opt.enableflags = flags
        return d

    def join_scene(self, c: _Copy) -> None:
        """Copy `c` joins the scene: it sleeps only once at rest, as the scene's objects."""
        self.model.tree_sleep_policy[self.model.body_treeid[c.body]] = _SCENE_SLEEP

    def assign(self, assets: Sequence[ObjectAsset]) -> list[_Copy]:
        """A distinct copy for each of `assets`, in order (the first free copy of each)."""
        used: dict[ObjectAsset, int] = {}
        out = []
        for a in assets:
            k = used.get(a, 0)
            out.append(self.copies[a][k])
            used[a] = k + 1
        return out

    def activate(self, active: Sequence[_Copy]) -> None:
        """Make `active` copies collide and be drawn as compiled; every other copy neither."""
        m = self.model
        m.geom_contype[:] = self._contype
        m.geom_conaffinity[:] = self._conaffinity
        m.geom_group[:] = self._group
        ids = {id(c) for c in active}
        off = [c for c in self._all if id(c) not in ids]
        if off:
            coll = np.concatenate([c.collision for c in off])
            m.geom_contype[coll] = 0
            m.geom_conaffinity[coll] = 0
            m.geom_group[np.concatenate([c.visual for c in off])] = _HIDDEN_GROUP

    def renderer(self, width: int, height: int) -> Renderer:
        """The pool's segmentation renderer at width x height (made once, kept)."""
        if self._renderer is None or self._renderer_size != (width, height):
            self.close()
            self._renderer = Renderer(self.model, height=height, width=width)
            self._renderer_size = (width, height)
        return self._renderer

    def scene_model(self, stage: Stage, qpos: np.ndarray, ctrl: np.ndarray) -> mujoco.MjModel:
        """The pool's model as the final scene of `stage`: its lights (the rest switched
        off), table colour and camera, and the keyframe `INITIAL_KEY` at `qpos` [nq] (the
        layout's settled state, parked copies in their slots) with `ctrl` [nu], at rest.

        The scene's copies must be the active ones (`activate`) with their sleep policies
        set (`reset`, `join_scene`), as the layout the scene comes from leaves them; every
        field a scene sets is set here, so nothing of an earlier scene remains."""
        m = self.model
        if len(stage.lights) > len(self._lights):
            n = len(stage.lights)
            raise ValueError(f"{n} lights, the pool has room for {len(self._lights)}")
        # The compiler's own arrays for these lights and the camera (its normalisation of a
        # direction or a quaternion differs from numpy's in the last bits): a spec of them
        # alone compiles in ~0.7 ms.
        spec = mujoco.MjSpec()
        add_lights(spec, stage.lights, stage.config.shadows)
        spec.worldbody.add_camera(
            name=stage.camera, pos=stage.eye.tolist(), quat=stage.camera_quat.tolist(),
            fovy=stage.config.camera.fovy_deg,
        )  # fmt: skip
        own = spec.compile()
        m.light_active[self._lights] = 0
        ids = self._lights[: own.nlight]
        for field in ("pos", "dir", "diffuse", "specular", "castshadow", "active"):
            getattr(m, f"light_{field}")[ids] = getattr(own, f"light_{field}")
        m.mat_rgba[self._table] = stage.table_rgba
        for field in ("pos", "quat", "fovy"):
            getattr(m, f"cam_{field}")[self._camera] = getattr(own, f"cam_{field}")[0]
        k = self._key
        m.key_qpos[k] = qpos
        m.key_qvel[k] = 0.0
        m.key_act[k] = 0.0
        m.key_time[k] = 0.0
        m.key_ctrl[k] = ctrl
        return m

    def scene_renderer(self, width: int, height: int) -> Renderer:
        """A renderer of the pool's model as a scene (multisampled as compiled) at
        width x height, made once per size and kept (`_SCENE_RENDERERS` sizes, least recently
        used freed first); its scene flags back at their defaults. Owned by the pool."""
        key = (width, height)
        r = self._scene_renderers.get(key)
        if r is None:
            m = self.model
            m.vis.quality.offsamples = self._offsamples
            try:
                r = Renderer(m, height=height, width=width)
            finally:
                m.vis.quality.offsamples = 0
            self._flags = r.scene.flags.copy()
            self._scene_renderers[key] = r
            while len(self._scene_renderers) > _SCENE_RENDERERS:
                self._scene_renderers.popitem(last=False)[1].close()
        self._scene_renderers.move_to_end(key)
        np.copyto(r.scene.flags, self._flags)
        r.disable_depth_rendering()
        r.disable_segmentation_rendering()
        return r

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        while self._scene_renderers:
            self._scene_renderers.popitem()[1].close()


def pool_for(config: SceneConfig) -> ObjectPool | None:
    """The calling thread's pool for `config`'s object set, made on first use; None when the
    source is not a fixed sequence of assets (procedural objects: new ones every scene) or is
    too large to pool."""
    source = config.objects
    if source is None or callable(source):
        return None
    assets = tuple(dict.fromkeys(source))  # the set, in the source's order
    if not assets or len(assets) > MAX_POOL_BODIES:
        return None
    if not all(isinstance(a, ObjectAsset) for a in assets):
        return None
    draws = config.n_objects
    if config.target_visible is not None:
        draws += POOL_PER_OCCLUDER * config.max_occluders
    # Sequence draws go without replacement while the sequence lasts (`asset_drawer`).
    copies = max(1, math.ceil(draws / len(source)) * max(source.count(a) for a in assets))
    if copies * len(assets) > MAX_POOL_BODIES:
        return None
    key = (
        assets,
        copies,
        config.table_size,
        config.with_robot,
        config.wrist_camera,
        config.camera,
        config.lights.count[1],
        config.lights.ambient,
        config.shadows,
    )
    pools = getattr(_LOCAL, "pools", None)
    if pools is None or getattr(_LOCAL, "pid", None) != os.getpid():
        pools = _LOCAL.pools = OrderedDict()
        _LOCAL.pid = os.getpid()
    if key in pools:
        pools.move_to_end(key)
        return pools[key]
    if not pools:
        atexit.register(_close_all, pools)
    pools[key] = pool = ObjectPool(assets, copies, config)
    while len(pools) > POOLS_PER_THREAD:
        pools.popitem(last=False)[1].close()
    return pool


def _park_pos(k: int) -> tuple[float, float, float]:
    """Parking slot k: far below the floor, behind the robot (a parked copy collides with
    nothing and is drawn by no renderer)."""
    return (-1.5 - 0.5 * (k % 8), -1.5 - 0.5 * (k // 8), _PARK_Z)


def _close_all(pools: OrderedDict) -> None:
    """Free the pools' renderers before the GL library is torn down at exit."""
    while pools:
        try:
            pools.popitem()[1].close()
        except Exception:  # another thread's context, or EGL already gone: nothing to free
            pass


def _add_proxy_meshes(spec: mujoco.MjSpec, asset: ObjectAsset, prefix: str) -> list[str]:
    """Add the asset's visual meshes decimated to about PROXY_FACES faces in all (quadric
    error, `fast-simplification`; deterministic) to `spec`; returns their mesh names."""
    import fast_simplification

    total = sum(len(vm.faces) for vm in asset.visual)
    names = []
    for j, vm in enumerate(asset.visual):
        v = np.asarray(vm.vertices, dtype=np.float32)
        f = np.asarray(vm.faces, dtype=np.int32)
        target = max(_MIN_PROXY_FACES, round(PROXY_FACES * len(f) / total))
        if target < len(f):
            v, f = fast_simplification.simplify(v, f, target_reduction=1.0 - target / len(f))
        mesh = spec.add_mesh(name=f"{prefix}/visual{j}")
        mesh.uservert = np.asarray(v, dtype=np.float64).ravel().tolist()
        mesh.userface = np.asarray(f, dtype=np.int32).ravel().tolist()
        names.append(mesh.name)
    return names
