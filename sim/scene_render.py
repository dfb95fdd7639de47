"""Offscreen RGB, depth (metres) and instance segmentation of a `Simulation` from any camera.

One GL context per `SceneRenderer`; create it in the process that uses it (forking after a
renderer exists hangs EGL and OSMesa) and `close()` it, or use it as a context manager.
Shadows follow the scene (`SceneConfig.shadows`, off by default: about 7x cheaper); the skybox
can be left out (`skybox=False`) where the background does not matter.
"""

from __future__ import annotations

import mujoco
import numpy as np

from scenes.occlusion import segment_geoms
from scenes.render_context import Renderer
from sim.exceptions import SimError
from sim.render import make_renderer
from sim.simulation import Simulation

__all__ = ["SceneRenderer"]


class SceneRenderer:
    """Renders `sim`'s current state; width x height default to the scene camera's size.

    rgb: [H, W, 3] uint8; depth: [H, W] float32 metres along the optical axis (0 where no
    surface is hit); segmentation: [H, W] uint16 object ids (0: background, table, robot).
    """

    def __init__(
        self,
        sim: Simulation,
        width: int | None = None,
        height: int | None = None,
        *,
        skybox: bool = True,
    ):
        cam = sim.scene.config.camera
        self.width = cam.width if width is None else int(width)
        self.height = cam.height if height is None else int(height)
        gl = sim.model.vis.global_
        if not (0 < self.width <= gl.offwidth and 0 < self.height <= gl.offheight):
            raise SimError(
                f"image size must be positive and at most the model's offscreen buffer "
                f"{gl.offwidth}x{gl.offheight}, got {self.width}x{self.height}; raise "
                "CameraConfig width/height when building the scene"
            )
        self.sim = sim
        # A scene on a worker's shared model (`scenes.pool`) renders with the pool's kept
        # renderer (its meshes and textures uploaded once per worker); others get their own.
        shared = sim.scene.renderer(self.width, self.height)
        self._owner = shared is None
        if shared is None:
            shared = make_renderer(sim.model, self.height, self.width)
        self._renderer = shared
        # The sky is a textured sphere drawn behind everything: ~15 % of a software-GL frame.
        # Without it the background is black; tabletop views from above rarely see the sky.
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = bool(skybox)
        self._lut = np.concatenate([[0], sim.geom_object_ids]).astype(np.uint16)
        self._far = 0.99 * sim.model.vis.map.zfar * sim.model.stat.extent

    @property
    def mj_renderer(self):
        """The underlying `mujoco.Renderer` (its mode changes with every call)."""
        if self._renderer is None:
            raise SimError("the renderer is closed")
        return self._renderer

    def K(self, camera: str | int) -> np.ndarray:
        """Intrinsics [3, 3] of `camera` at this renderer's image size."""
        return self.sim.K(camera, self.width, self.height)

    def rgb(self, camera: str | int) -> np.ndarray:
        """Colour image [H, W, 3] uint8 from `camera` (name or id)."""
        r = self.mj_renderer
        r.disable_depth_rendering()
        r.disable_segmentation_rendering()
        r.update_scene(self.sim.data, self.sim.camera_id(camera))
        return r.render()

    def depth(self, camera: str | int) -> np.ndarray:
        """Depth [H, W] float32, metres along the camera's z axis; 0 where nothing is hit."""
        r = self.mj_renderer
        r.enable_depth_rendering()
        r.update_scene(self.sim.data, self.sim.camera_id(camera))
        depth = r.render()
        depth[depth >= self._far] = 0.0
        return depth

    def segmentation_and_depth(self, camera: str | int) -> tuple[np.ndarray, np.ndarray]:
        """(`segmentation(camera)`, `depth(camera)`) from one draw where the renderer can read
        both back together (`scenes.render_context.Renderer.render_geom_ids_and_depth`: depth
        mode draws with the segmentation flags), else from two; the same arrays either way."""
        r = self.mj_renderer
        if not isinstance(r, Renderer):
            return self.segmentation(camera), self.depth(camera)
        r.enable_segmentation_rendering()
        r.update_scene(self.sim.data, self.sim.camera_id(camera))
        ids, depth = r.render_geom_ids_and_depth()
        depth[depth >= self._far] = 0.0
        return self._lut[ids + 1], depth

    def geom_ids(self, camera: str | int, only: np.ndarray | None = None) -> np.ndarray:
        """Geom id seen at each pixel [H, W] int32 (-1: nothing); `only`: render those alone."""
        return segment_geoms(self.mj_renderer, self.sim.data, self.sim.camera_id(camera), only)

    def segmentation(self, camera: str | int) -> np.ndarray:
        """Object ids [H, W] uint16: objects[i] is i + 1; 0 for background, table and robot."""
        return self._lut[self.geom_ids(camera) + 1]

    def close(self) -> None:
        """Free the model's upload (idempotent; a shared scene's renderer stays its pool's)."""
        if self._renderer is not None and self._owner:
            self._renderer.close()
        self._renderer = None

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
