"""Test-wide settings: headless EGL rendering unless the caller chose a backend, and
`benchmarks/` on the path for the helpers tests share with the benchmarks
(`benchmarks/_proc.py`: a process's children and process group, from /proc)."""

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
