"""Test-wide settings: headless EGL rendering unless the caller chose a backend."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
