"""Worker deaths: a pool worker killed from outside mid-episode costs one retry on another
worker and the episode is recorded once; on Ray, a task whose worker dies is retried once and
one that dies again becomes an episode error record, and the run goes on."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _proc import children  # benchmarks/_proc.py (tests/conftest.py puts it on the path)

from tasks.cli import main
from tasks.evaluation.config import EvalConfig
from tasks.evaluation.episode_log import read_records
from tasks.evaluation.runner import run_eval


def _eval_args(out: Path, workers: int) -> list[str]:
    return [
        "eval", "--estimator", "oracle,matching", "--episodes", "4", "--seed", "3",
        "--clutter", "3", "--image-size", "320", "240", "--ref-size", "128", "--no-grasp",
        "--overlays", "0", "--workers", str(workers), "--quiet", "--out", str(out),
    ]  # fmt: skip


def _comparable(records: list[dict]) -> list[dict]:
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    return sorted(rows, key=lambda r: (r["episode"], r["target"] or "", r["estimator"]))


def _pool_workers(pid: int) -> list[int]:
    """Pids of the spawned pool workers of process `pid`."""
    workers = []
    for child in children(pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline:
            workers.append(child)
    return workers


def test_a_pool_worker_killed_mid_episode_costs_one_retry_and_one_record(tmp_path):
    reference = tmp_path / "serial"
    assert main(_eval_args(reference, 1)) == 0
    out = tmp_path / "pool"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", *_eval_args(out, 2)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    victim = None
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        # after the first record both workers are busy: episodes 1 to 3 are left for them
        if (out / "episodes.jsonl").exists() and read_records(out / "episodes.jsonl"):
            victim = _pool_workers(proc.pid)[0]
            os.kill(victim, signal.SIGKILL)
        time.sleep(0.05)
    stdout, stderr = proc.communicate(timeout=300)
    assert victim is not None, "the run ended before a worker could be killed"
    assert proc.returncode == 0, stderr
    errors = [json.loads(x) for x in (out / "errors.jsonl").read_text().splitlines()]
    assert len(errors) == 1 and errors[0]["attempt"] == 1
    assert f"worker process {victim} died (exit code -9)" in errors[0]["error"]
    records = read_records(out / "episodes.jsonl")
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(records) == 4 * 2
    assert all(r["error"] is None for r in records)  # the retry succeeded
    assert _comparable(records) == _comparable(read_records(reference / "episodes.jsonl"))


def crash_on_ray(config: EvalConfig, index: int):
    """A Ray task body whose process dies on every attempt at episode 0 and on the first
    attempt at episode 1."""
    from tasks.evaluation.worker import execute

    marker = Path(config.out) / f".crashed-{index}"
    if index == 0 or (index == 1 and not marker.exists()):
        marker.write_text("")
        os.kill(os.getpid(), signal.SIGKILL)
    return execute(config, index)


def test_ray_workers_that_die_are_retried_once_then_recorded_as_errors(tmp_path):
    ray = pytest.importorskip("ray", reason="ray is optional: pip install 'boxgrasp[ray]'")
    from tasks.evaluation.backends import RayBackend

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # tests are no package
    config = EvalConfig(
        estimators=("oracle", "matching"), episodes=3, seed=3, clutter=3, grasp=False,
        image_size=(320, 240), ref_size=128, overlays=0, backend="ray", out=str(tmp_path),
    )  # fmt: skip
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = run_eval(
            config, progress=False, report=False, backend=RayBackend(config, crash_on_ray)
        )
    finally:
        ray.shutdown()
    assert result.errors == 1
    errors = [json.loads(x) for x in (tmp_path / "errors.jsonl").read_text().splitlines()]
    assert sorted((e["episode"], e["attempt"]) for e in errors) == [(0, 1), (0, 2), (1, 1)]
    records = read_records(tmp_path / "episodes.jsonl")
    assert len(records) == 3 * 2  # each episode once
    crashed = [r for r in records if r["episode"] == 0]
    assert len(crashed) == 2
    assert all(r["error"] and r["failure"].startswith("episode error") for r in crashed)
    assert all(r["error"] is None for r in records if r["episode"] > 0)
    assert all("WorkerCrashedError" in r["failure"] for r in crashed)  # the reason is kept
