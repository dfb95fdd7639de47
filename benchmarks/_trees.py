"""Benchmarks that run other source trees side by side: each tree's child process.

A child runs this benchmark's own file with `--child ...`, the tree first on PYTHONPATH, no
bytecode written into the other checkout, and an eval worker's thread limits
(`tasks.evaluation.worker.WORKER_ENV`, OpenBLAS's own variable too): with more threads
OpenBLAS spins a thread per core beside every small matrix product and a process's CPU time
is several times its single thread's. The child prints its result as the last line of its
output, one JSON object.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from tasks.evaluation.worker import WORKER_ENV

__all__ = ["tree_env", "child_result", "run_child"]


def tree_env(tree: str) -> dict[str, str]:
    """The environment of a child process running source tree `tree`."""
    env = dict(os.environ, PYTHONPATH=str(Path(tree).resolve()), **WORKER_ENV)
    env.update(OPENBLAS_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    return env


def child_result(label: str, returncode: int, stdout: str, stderr: str) -> dict:
    """The JSON object a finished child printed last; SystemExit naming `label` (its tree,
    or what ran on it) with its stderr's tail where it failed."""
    if returncode != 0:
        raise SystemExit(f"{label} failed:\n{stderr[-3000:]}")
    return json.loads(stdout.strip().splitlines()[-1])


def run_child(tree: str, command: list[str], label: str | None = None) -> dict:
    """Run `command` (this benchmark's `--child` call) on source tree `tree` to its end."""
    out = subprocess.run(command, env=tree_env(tree), capture_output=True, text=True, check=False)
    return child_result(label or tree, out.returncode, out.stdout, out.stderr)
