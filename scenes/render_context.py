"""Offscreen renderers on a GL context kept for the thread, and views sharing one upload.

Creating a `mujoco.Renderer` makes a new GL context (about 0.05-0.2 s with EGL on a CPU
rasteriser) and uploads the model's meshes and textures into a new `MjrContext` (0.3-1 s for
a scene of scanned objects). `Renderer` keeps one GL context per thread, per process, and
size (`_CONTEXTS_PER_THREAD` at most), so only the upload is paid per model; `Renderer.view`
renders the same model at another size from the same upload (what a separate renderer of
that size draws: MuJoCo always draws into the model's offscreen buffer with a viewport of the
requested size). The images are those of a plain `mujoco.Renderer`, byte for byte.
`Renderer.render_geom_ids` decodes segmentation in one look-up and, given a pixel box, draws
only that box (the frustum cut to it), at a fraction of a whole image's cost.

A GL context must not cross a fork: create renderers in the process that uses them (the
evaluation's pools and the data workers use the spawn start method); a forked child gets a
new context because the cache is keyed by the process id.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict

import mujoco
import numpy as np

__all__ = ["Renderer"]

_CONTEXTS_PER_THREAD = 4
_LOCAL = threading.local()
# Room in the abstract scene beyond the model's own geoms, for what MuJoCo adds (tendons,
# decorations a caller turns on). mujoco.Renderer's default of 10000 geoms cost 57-95 ms to
# allocate (MjvScene) per renderer here against 4 ms for 1000, for the same images.
_EXTRA_GEOMS = 1000
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)


def _gl_context(width: int, height: int):
    """The calling thread's kept GL context for (width, height), made on first use."""
    from mujoco import gl_context

    if gl_context.GLContext is None:  # a backend without contexts (e.g. Filament)
        return None
    key = (os.getpid(), width, height)
    contexts = getattr(_LOCAL, "contexts", None)
    if contexts is None or getattr(_LOCAL, "pid", None) != os.getpid():
        contexts = _LOCAL.contexts = OrderedDict()
        _LOCAL.pid = os.getpid()
    if key in contexts:
        contexts.move_to_end(key)
        return contexts[key]
    gl = gl_context.GLContext(width, height)
    contexts[key] = gl
    while len(contexts) > _CONTEXTS_PER_THREAD:
        contexts.popitem(last=False)  # freed when the last renderer on it is gone
    return gl


def _cut_frustum(
    scene: mujoco.MjvScene, width: int, height: int, box: tuple[int, int, int, int]
) -> list[tuple[float, float, float, float]]:
    """Cut the scene's cameras' frusta (as `mjr_render` reads them for a width x height
    viewport) to the pixel box (u0, v0, u1, v1), top row 0, for a viewport of the box's
    size; returns each camera's (center, width, bottom, top) before, to restore."""
    u0, v0, u1, v1 = box
    saved = []
    for cam in scene.camera:
        bottom, top = float(cam.frustum_bottom), float(cam.frustum_top)
        half = float(cam.frustum_width) or 0.5 * width / height * (top - bottom)
        left = float(cam.frustum_center) - half
        saved.append((cam.frustum_center, cam.frustum_width, bottom, top))
        du, dv = 2.0 * half / width, (top - bottom) / height
        cam.frustum_center = left + 0.5 * (u0 + u1) * du
        cam.frustum_width = 0.5 * (u1 - u0) * du
        cam.frustum_bottom, cam.frustum_top = top - v1 * dv, top - v0 * dv
    return saved


class Renderer(mujoco.Renderer):
    """A `mujoco.Renderer` on the thread's kept GL context; `close()` frees its upload only.

    Same arguments and images as `mujoco.Renderer(model, height, width)`. Raises ValueError
    for a size over the model's offscreen buffer, as mujoco.Renderer does.
    """

    def __init__(
        self, model: mujoco.MjModel, height: int = 240, width: int = 320, *, _parent=None
    ) -> None:
        self._gl_context = None
        self._mjr_context = None
        self._parent = _parent
        glob = model.vis.global_
        if not (0 < width <= glob.offwidth and 0 < height <= glob.offheight):
            raise ValueError(
                f"image {width}x{height} is not within the model's offscreen buffer "
                f"{glob.offwidth}x{glob.offheight}; raise <visual><global offwidth/offheight>"
            )
        self._width, self._height, self._model = width, height, model
        self._scene_option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._depth_rendering = False
        self._segmentation_rendering = False
        if _parent is not None:
            # update_scene fills the scene before every render: the view may share it.
            self._scene = _parent._scene
            self._gl_context, self._mjr_context = _parent._gl_context, _parent._mjr_context
            return
        self._scene = mujoco.MjvScene(model=model, maxgeom=model.ngeom + _EXTRA_GEOMS)
        self._gl_context = _gl_context(width, height)
        if self._gl_context is not None:
            self._gl_context.make_current()
        self._mjr_context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr_context)
        self._mjr_context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR

    def view(self, height: int, width: int) -> Renderer:
        """A renderer of the same model at height x width sharing this one's upload and scene;
        valid while this one is open, closing it frees nothing."""
        return Renderer(self._model, height, width, _parent=self)

    def render(self, *, out=None):
        """As `mujoco.Renderer.render`, after binding this renderer's offscreen buffer (other
        renderers on the same GL context bind theirs)."""
        if self._mjr_context is not None:
            if self._gl_context is not None:
                self._gl_context.make_current()
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr_context)
        return super().render(out=out)

    def render_geom_ids(
        self, box: tuple[int, int, int, int] | None = None, *, _depth_out: np.ndarray | None = None
    ) -> np.ndarray:
        """Geom id [H, W] int32 seen at each pixel (-1: nothing, or something not a geom) of
        the scene last updated: what segmentation rendering gives in its first channel where
        the second is mjOBJ_GEOM, decoded with one table look-up instead of mujoco.Renderer's
        general (id, type) decoding.

        box: (u0, v0, u1, v1), pixel columns u0 <= u < u1 and rows v0 <= v < v1 (top row 0),
        within the image: only those pixels are drawn, read back and decoded
        ([v1 - v0, u1 - u0]): a viewport of the box's size with the camera's frustum cut to
        it, so that each pixel samples the ray it samples in the whole image (the same ids
        but where a triangle's edge passes within the rasteriser's sub-pixel precision of a
        pixel centre, ~1/256 px: `tests/scenes/test_render_context.py`)."""
        if self._mjr_context is None:
            raise RuntimeError("render cannot be called after close.")
        u0, v0, u1, v1 = (0, 0, self._width, self._height) if box is None else box
        if not (0 <= u0 < u1 <= self._width and 0 <= v0 < v1 <= self._height):
            raise ValueError(f"box {box} is not within the {self._width}x{self._height} image")
        crop = self._gl_context is None and box is not None  # rows top down: crop after
        scene = self._scene
        viewport, frustum = self._rect, None
        if not crop and (u1 - u0, v1 - v0) != (self._width, self._height):
            viewport = mujoco.MjrRect(0, 0, u1 - u0, v1 - v0)
            frustum = _cut_frustum(scene, self._width, self._height, (u0, v0, u1, v1))
        flags = scene.flags.copy()
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            if self._gl_context is not None:
                self._gl_context.make_current()
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr_context)
            mujoco.mjr_render(viewport, scene, self._mjr_context)
            rgb = np.empty((viewport.height, viewport.width, 3), dtype=np.uint8)
            mujoco.mjr_readPixels(rgb, _depth_out, viewport, self._mjr_context)
        finally:
            np.copyto(scene.flags, flags)
            if frustum is not None:
                for cam, saved in zip(scene.camera, frustum, strict=True):
                    cam.frustum_center, cam.frustum_width = saved[0], saved[1]
                    cam.frustum_bottom, cam.frustum_top = saved[2], saved[3]
        ngeom = scene.ngeom
        table = np.full(ngeom + 1, -1, dtype=np.int32)  # segment id + 1 -> geom id
        for g in scene.geoms[:ngeom]:
            if g.segid != -1 and g.objtype == _GEOM:
                table[g.segid + 1] = g.objid
        rgb = rgb.astype(np.int32)
        seg = rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16)
        if crop:
            return table[seg[v0:v1, u0:u1]]
        return table[seg[::-1] if self._gl_context is not None else seg]

    def render_geom_ids_and_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """`render_geom_ids()` of the whole image and the depth [H, W] float32 (metres along
        the optical axis, as `mujoco.Renderer`'s depth mode gives, far plane where nothing is
        hit) from the same draw: depth mode draws with the segmentation flags too, so one
        `mjr_render` gives both, read back together (one render instead of two, the same
        images: `tests/sim/test_scene_render.py`)."""
        if self._mjr_context is None:
            raise RuntimeError("render cannot be called after close.")
        z = np.empty((self._height, self._width), dtype=np.float32)
        ids = self.render_geom_ids(None, _depth_out=z)
        depth = _metric_depth(z, self._model, bool(self._scene.camera[0].orthographic))
        return ids, depth[::-1] if self._gl_context is not None else depth

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # at interpreter exit the GL library may be torn down already
            pass

    def close(self) -> None:
        """Free the model's upload (a view frees nothing); the GL context is kept."""
        if self._parent is None and self._mjr_context is not None:
            if self._gl_context is not None:
                self._gl_context.make_current()
            self._mjr_context.free()
        self._mjr_context = None
        self._gl_context = None
        self._parent = None


def _metric_depth(z: np.ndarray, model: mujoco.MjModel, orthographic: bool) -> np.ndarray:
    """Metres [H, W] float32 from the depth buffer z [H, W] (MuJoCo's reversed-Z window
    depth, rows as read back): `mujoco.Renderer.render`'s depth-mode conversion, the same
    arithmetic step by step (float32 planes, float64 division), so the same values."""
    extent = model.stat.extent
    zfar = np.float32(model.vis.map.zfar * extent)
    znear = np.float32(model.vis.map.znear * extent)
    out_64 = z.astype(np.float64)
    if orthographic:
        out_64 = zfar - out_64 * (zfar - znear)
    else:
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        out_64 = d_coef / (out_64 + c_coef)
    return out_64.astype(np.float32)
