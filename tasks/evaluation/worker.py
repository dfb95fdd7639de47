"""What runs inside a worker process or Ray task: thread limits first, then one episode.

Kept free of heavy imports at module level: a spawned worker imports this module before it
sets `LP_NUM_THREADS=1` (Mesa's llvmpipe reads it when the first GL context is made, so each
worker then renders on one core and K workers do not oversubscribe K cores).
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from multiprocessing.connection import Connection

__all__ = ["WORKER_ENV", "Outcome", "limit_threads", "execute", "ray_execute", "worker_main"]

# Environment of every worker: one rendering thread, one BLAS/OpenMP thread, EGL by default.
WORKER_ENV = {"LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

# ("ok", EpisodeResult) or ("error", "Type: message\ntraceback")
Outcome = tuple


def limit_threads() -> None:
    """Set the worker environment and OpenCV's thread count (call before any renderer)."""
    os.environ.update(WORKER_ENV)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import cv2

    cv2.setNumThreads(1)


def execute(config, index: int) -> Outcome:
    """Run episode `index` of `config`: ("ok", EpisodeResult) or ("error", text)."""
    from tasks.evaluation.episode import format_exception, run_episode

    try:
        return ("ok", run_episode(config, index))
    except Exception as exc:  # any failure loses only this episode, which records it
        return ("error", format_exception(exc))


def ray_execute(config, index: int, run: Callable[[object, int], Outcome] | None = None) -> Outcome:
    """`run(config, index)` (default `execute`) as a Ray task runs it: thread limits first."""
    limit_threads()
    return (run or execute)(config, index)


def worker_main(conn: Connection, run: Callable[[object, int], Outcome] | None = None) -> None:
    """Loop of a local pool worker: receive (config, index), send `run(config, index)`
    (default `execute`); None stops."""
    # Ctrl-C reaches the whole process group: the parent stops the workers, so they ignore it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads()
    run = run or execute
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone
        if msg is None:
            return
        config, index = msg
        outcome = run(config, index)
        try:
            conn.send((index, outcome))
        except (BrokenPipeError, OSError):
            return
