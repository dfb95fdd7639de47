"""Render one object alone (no table, no arm) from any camera pose: reference views,
training crops, and the denominator of the visible fraction.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from geometry import check_int, check_transform, opencv_to_mujoco, quat_from_matrix
from scenes.asset import ObjectAsset, add_object
from sim.camera import intrinsics_from_fovy
from sim.exceptions import InvalidValueError, SimError
from sim.render import make_renderer

__all__ = ["ObjectView", "ObjectViewRenderer"]


@dataclass(frozen=True)
class ObjectView:
    """One rendered view of an object alone.

    rgb [H, W, 3] uint8 (background composited), depth [H, W] float32 metres (0 where empty),
    mask [H, W] bool, K [3, 3], T_cam_obj [4, 4].
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    T_cam_obj: np.ndarray


class ObjectViewRenderer:
    """Renders `asset` alone at the world origin from arbitrary `T_cam_obj` poses.

    Create it in the process that uses it (never fork after) and `close()` it, or use it as a
    context manager. `light_dir` is the world direction of a directional light (None: the
    headlight only). `multisamples` is the anti-aliasing sample count (0 turns it off: about
    twice as fast in software GL, with jagged silhouettes). K [3, 3]: render with these
    pinhole intrinsics instead of fovy_deg's (any fx, fy and principal point: MuJoCo's
    intrinsic camera, `focal_pixel` / `principal_pixel`). InvalidValueError for a size that
    is not an integer >= 1, a fovy_deg outside (0, 180), a non-finite or zero light_dir, a
    negative multisamples or a K that is not a pinhole camera matrix.
    """

    def __init__(
        self,
        asset: ObjectAsset,
        width: int = 128,
        height: int = 128,
        fovy_deg: float = 30.0,
        light_dir: tuple[float, float, float] | None = (0.3, 0.2, -1.0),
        multisamples: int = 4,
        K: np.ndarray | None = None,
    ) -> None:
        K_fovy = intrinsics_from_fovy(fovy_deg, width, height)  # checks the size and fovy
        if K is not None:
            K = np.asarray(K, dtype=np.float64)
            if (
                K.shape != (3, 3) or not np.isfinite(K).all() or not (K[0, 0] > 0 and K[1, 1] > 0)
                or abs(K[0, 1]) > 1e-12 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0
            ):  # fmt: skip
                raise InvalidValueError(f"K must be a pinhole camera matrix [3, 3], got {K}")
        key_dir = None if light_dir is None else _light_direction(light_dir)
        check_int(multisamples, "multisamples", 0, error=InvalidValueError)
        spec = mujoco.MjSpec()
        spec.stat.extent = 1.0
        spec.visual.map.znear = 0.005
        spec.visual.map.zfar = 20.0
        spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
        spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
        spec.visual.global_.offwidth = max(width, 64)
        spec.visual.global_.offheight = max(height, 64)
        spec.visual.quality.offsamples = multisamples
        # No light here casts a shadow, so no shadow map: MuJoCo's default 4096 x 4096 one
        # cost about 100 ms of every renderer's creation in software GL, for the same images.
        spec.visual.quality.shadowsize = 0
        add_object(spec, asset, "object", free=False)
        if key_dir is not None:
            spec.worldbody.add_light(
                name="key",
                type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                dir=key_dir.tolist(),
                diffuse=[0.6, 0.6, 0.6],
                castshadow=False,
            )
        cam = spec.worldbody.add_camera(name="view", fovy=fovy_deg)
        if K is not None:
            # MuJoCo's intrinsic camera: focal lengths and the principal point's offset from the
            # image centre ((W-1)/2, (H-1)/2), which MuJoCo counts the other way on both axes
            # (checked against the projection with K in tests/sim/test_object_view.py).
            cam.resolution = [width, height]
            cam.sensor_size = [width * 1e-3, height * 1e-3]  # 1 mm pixels: only ratios count
            cam.focal_pixel = [K[0, 0], K[1, 1]]
            cam.principal_pixel = [(width - 1) / 2 - K[0, 2], (height - 1) / 2 - K[1, 2]]
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.width, self.height = width, height
        self.K = K_fovy if K is None else K
        # One GL context serves both passes: creating a context costs more than a render.
        self._renderer = make_renderer(self.model, height, width)

    def render(self, T_cam_obj: np.ndarray, background: np.ndarray | None = None) -> ObjectView:
        """Render the object seen from a camera at `T_cam_obj` [4, 4] (OpenCV axes).

        background: [H, W, 3] uint8 composited behind the object (None: black).
        InvalidValueError when T_cam_obj is not a finite rigid transform.
        """
        T_cam_obj = check_transform(T_cam_obj, "T_cam_obj", error=InvalidValueError)
        R_obj_cam = T_cam_obj[:3, :3].T
        t_obj_cam = -R_obj_cam @ T_cam_obj[:3, 3]
        self.model.cam_pos[0] = t_obj_cam
        self.model.cam_quat[0] = quat_from_matrix(opencv_to_mujoco(R_obj_cam))
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera=0)
        rgb = self._renderer.render().copy()
        self._renderer.enable_depth_rendering()
        try:
            depth = self._renderer.render().astype(np.float32)
        finally:
            self._renderer.disable_depth_rendering()
        mask = depth < 0.99 * self.model.vis.map.zfar * self.model.stat.extent
        depth[~mask] = 0.0
        if background is None:
            rgb[~mask] = 0
        else:
            background = np.asarray(background)
            if background.shape != rgb.shape or background.dtype != np.uint8:
                raise SimError(
                    f"background must be {rgb.shape} uint8, got {background.shape} "
                    f"{background.dtype}"
                )
            rgb = np.where(mask[..., None], rgb, background)
        return ObjectView(rgb=rgb, depth=depth, mask=mask, K=self.K.copy(), T_cam_obj=T_cam_obj)

    def close(self) -> None:
        """Free the GL context."""
        self._renderer.close()

    def __enter__(self) -> ObjectViewRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _light_direction(light_dir: tuple[float, float, float]) -> np.ndarray:
    """light_dir as a float [3]; InvalidValueError when it is not a finite non-zero vector."""
    try:
        d = np.asarray(light_dir, dtype=np.float64)
    except (TypeError, ValueError):
        d = np.full(0, np.nan)
    if d.shape != (3,) or not np.isfinite(d).all() or not np.any(d):
        raise InvalidValueError(
            f"light_dir must be 3 finite numbers, not all zero (or None), got {light_dir!r}"
        )
    return d
