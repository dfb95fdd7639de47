"""Where episodes run: in this process, on a local pool of spawned workers, or as Ray tasks.

Every backend runs the same `tasks.evaluation.worker.execute` and has the same interface:
`submit(index)` queues an episode, `next_done()` blocks until one finishes and returns
(index, outcome), `pending` counts what is queued or running, `close()` stops the workers.

The local pool is built on plain spawned processes and pipes rather than
`concurrent.futures`: a worker that dies (a segfault in a native library, the OOM killer)
breaks a `ProcessPoolExecutor` and every episode in flight with it, while here only the
episode that worker was running is lost; it is reported as an error outcome (naming the
worker's pid and exit code) and the worker is replaced. The runner retries it once, and the
pool gives a retry to another worker process than the one it failed on.
"""

from __future__ import annotations

import collections
import multiprocessing as mp
import os
from collections.abc import Callable
from multiprocessing.connection import wait

from tasks.evaluation.config import EvalConfig
from tasks.evaluation.worker import WORKER_ENV, Outcome, worker_main
from tasks.exceptions import ConfigError

__all__ = ["Backend", "SerialBackend", "PoolBackend", "RayBackend", "make_backend"]


class Backend:
    """Interface of the episode backends (see the module docstring)."""

    def submit(self, index: int) -> None:
        raise NotImplementedError

    def next_done(self) -> tuple[int, Outcome]:
        raise NotImplementedError

    @property
    def pending(self) -> int:
        raise NotImplementedError

    def close(self) -> None:
        """Stop the workers (idempotent)."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialBackend(Backend):
    """Episodes one after another in this process (rendering may use every core)."""

    def __init__(self, config: EvalConfig, on_step: Callable[[str], None] | None = None):
        self.config = config
        self.on_step = on_step
        self._queue: collections.deque[int] = collections.deque()

    def submit(self, index: int) -> None:
        self._queue.append(index)

    @property
    def pending(self) -> int:
        return len(self._queue)

    def next_done(self) -> tuple[int, Outcome]:
        from tasks.evaluation.episode import format_exception, run_episode

        index = self._queue.popleft()
        try:
            return index, ("ok", run_episode(self.config, index, on_step=self.on_step))
        except Exception as exc:  # recorded as this episode's error, the run goes on
            return index, ("error", format_exception(exc))


class _Worker:
    def __init__(self, ctx: mp.context.SpawnContext, run: Callable | None) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(
            target=worker_main, args=(child, run), daemon=True, name="boxgrasp-eval-worker"
        )
        env = {**WORKER_ENV, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)  # inherited at spawn: set before anything in it renders
        try:
            self.process.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        self.index: int | None = None

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


class PoolBackend(Backend):
    """K spawned worker processes, one episode each at a time, each with one render thread.

    run: the function a worker calls with (config, index) (default
    `tasks.evaluation.worker.execute`; a module-level function, as spawn pickles it by name).
    """

    def __init__(self, config: EvalConfig, workers: int, run: Callable | None = None):
        self.config = config
        self._run = run
        self._ctx = mp.get_context("spawn")
        self._workers = [_Worker(self._ctx, run) for _ in range(workers)]
        self._queue: collections.deque[int] = collections.deque()
        self._ran_on: dict[int, int] = {}  # episode: pid of the worker that last ran it
        self._closed = False

    def submit(self, index: int) -> None:
        self._queue.append(index)
        self._dispatch()

    @property
    def pending(self) -> int:
        return len(self._queue) + sum(w.index is not None for w in self._workers)

    def _dispatch(self) -> None:
        for w in self._workers:
            if w.index is None and self._queue:
                # a retry goes to another worker process than the one it failed on, if any
                index = next(
                    (i for i in self._queue if self._ran_on.get(i) != w.process.pid),
                    self._queue[0],
                )
                self._queue.remove(index)
                w.index = index
                self._ran_on[index] = w.process.pid
                w.conn.send((self.config, index))

    def next_done(self) -> tuple[int, Outcome]:
        busy = [w for w in self._workers if w.index is not None]
        if not busy:
            raise ConfigError("next_done called with nothing submitted")
        handles = {}
        for w in busy:
            handles[w.conn] = w
            handles[w.process.sentinel] = w
        ready = wait(list(handles))
        w = handles[ready[0]]
        index = w.index
        outcome: Outcome
        try:
            if w.conn.poll():
                got_index, outcome = w.conn.recv()
                if got_index != index:
                    raise RuntimeError(f"worker answered episode {got_index} for {index}")
            else:
                raise EOFError
            w.index = None
        except (EOFError, OSError):
            w.process.join(timeout=5)
            code = w.process.exitcode
            pid = w.process.pid
            outcome = ("error", f"WorkerCrashed: worker process {pid} died (exit code {code})")
            self._replace(w)
        self._dispatch()
        return index, outcome

    def _replace(self, dead: _Worker) -> None:
        try:
            dead.conn.close()
        except OSError:
            pass
        i = self._workers.index(dead)
        self._workers[i] = _Worker(self._ctx, self._run)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for w in self._workers:
            w.stop()


class RayBackend(Backend):
    """Episodes as Ray tasks (one CPU each) on the running Ray instance, or a local one.

    Uses `ray.init()` when Ray is not initialised, so RAY_ADDRESS points it at a cluster. Ray
    does not retry a task itself (max_retries=0): a task whose worker died is an error outcome,
    which the runner retries once as a new task, and Ray gives a new task a live worker.
    run: as PoolBackend's (default `tasks.evaluation.worker.execute`).
    """

    def __init__(self, config: EvalConfig, run: Callable | None = None):
        try:
            import ray
        except ModuleNotFoundError as exc:
            raise ConfigError(
                "--backend ray needs Ray: pip install 'boxgrasp[ray]' (or use --backend local)"
            ) from exc
        from tasks.evaluation.worker import ray_execute

        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            ray.init(log_to_driver=False)
        env = {**WORKER_ENV, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self._task = ray.remote(ray_execute).options(
            num_cpus=1, max_retries=0, runtime_env={"env_vars": env}
        )
        self.config = config
        self._run = run
        self._config_ref = ray.put(config)
        self._refs: dict = {}

    def submit(self, index: int) -> None:
        self._refs[self._task.remote(self._config_ref, index, self._run)] = index

    @property
    def pending(self) -> int:
        return len(self._refs)

    def next_done(self) -> tuple[int, Outcome]:
        ready, _ = self._ray.wait(list(self._refs), num_returns=1)
        index = self._refs.pop(ready[0])
        try:
            outcome = self._ray.get(ready[0])
        except self._ray.exceptions.RayError as exc:  # the task's worker died
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            outcome = ("error", f"{type(exc).__name__}: {first}")
        return index, outcome

    def close(self) -> None:
        for ref in list(self._refs):
            self._ray.cancel(ref, force=True)
        self._refs.clear()
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()  # only the instance this backend started


def make_backend(config: EvalConfig, on_step: Callable[[str], None] | None = None) -> Backend:
    """The backend `config` asks for: ray, a local pool (workers > 1), or this process."""
    if config.backend == "ray":
        return RayBackend(config)
    if config.workers > 1:
        return PoolBackend(config, config.workers)
    return SerialBackend(config, on_step)
