"""Offscreen renderers: backend selection with a clear error, and renderer creation."""

from __future__ import annotations

import os

import mujoco

from scenes.render_context import Renderer
from sim.exceptions import RenderBackendError

__all__ = ["make_renderer"]


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A `mujoco.Renderer` for `model`; EGL unless MUJOCO_GL says otherwise. Its GL context
    is the thread's kept one (`scenes.render_context`): only the model's upload is new.

    Raises RenderBackendError with the fix when no OpenGL backend works. Create renderers in
    the process that uses them: forking after one exists hangs EGL and OSMesa.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        return Renderer(model, height=height, width=width)
    except Exception as exc:
        backend = os.environ.get("MUJOCO_GL")
        raise RenderBackendError(
            f"no usable OpenGL backend for offscreen rendering (MUJOCO_GL={backend}): {exc}; "
            "install EGL (apt install libegl1 libgl1) or OSMesa (apt install libosmesa6) "
            "and set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
        ) from exc
