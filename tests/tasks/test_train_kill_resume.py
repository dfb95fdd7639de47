"""`boxgrasp train` killed at random moments and resumed gives the weights of a run never
killed: the same bits (tolerance 0), on one machine with the same thread count, fp32.

The harness runs the command in its own process group and, at random moments over what is left
of the run, SIGKILLs the group or sends it SIGINT, then runs it again with --resume (once a
checkpoint exists), until it ends. The first kill lands while the objects are generated, soon
after the first is in the cache (the worker processes die with the group; the resumed run makes
the same objects, see `perception.training.data.generate_objects`), most others just after a
random checkpoint still ahead, the rest during the start-up. BOXGRASP_KILLS sets the number
of kills (default 4), BOXGRASP_KILL_SEED the seed of the moments (0).
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from perception.corner_net import load_weights

KILLS = int(os.environ.get("BOXGRASP_KILLS", "4"))
SEED = int(os.environ.get("BOXGRASP_KILL_SEED", "0"))
STEPS = 30
OBJECTS = 3  # --train-objects 2 --val-objects 1


def _command(out: Path, resume: bool) -> list[str]:
    return [
        sys.executable, "-m", "tasks.cli", "train", "--config", "tiny", "--steps", str(STEPS),
        "--train-objects", "2", "--val-objects", "1", "--val-every", "12", "--batch-size", "2",
        "--warmup", "4", "--threads", "1", "--precision", "fp32", "--checkpoint-every", "3",
        "--out", str(out), *(["--resume"] if resume else []),
    ]  # fmt: skip


def _objects(out: Path) -> int:
    return len(list((out / "cache").glob("t*_*[0-9].npz")))  # train_ and test_, not .tmp.npz


def _run_watching_objects(out: Path) -> tuple[float, float, float]:
    """Run from nothing: (seconds in all, when the first object was in the cache, when the
    last was)."""
    t0 = time.monotonic()
    first = last = None
    log = out.parent / f"{out.name}.stderr"  # a file, not a pipe: nobody reads it while polling
    with (
        open(log, "w") as err,
        subprocess.Popen(_command(out, False), stdout=subprocess.DEVNULL, stderr=err) as proc,
    ):
        while proc.poll() is None:
            n, now = _objects(out), time.monotonic() - t0
            first = now if first is None and n >= 1 else first
            last = now if last is None and n >= OBJECTS else last
            time.sleep(0.05)
    assert proc.returncode == 0, log.read_text()
    assert first is not None and last is not None, "the run made no objects"
    return time.monotonic() - t0, first, last


def _has_checkpoint(out: Path) -> bool:
    return (out / "last.safetensors").exists() or (out / "checkpoint.commit").exists()


def _run(out: Path) -> float:
    t0 = time.monotonic()
    done = subprocess.run(
        _command(out, _has_checkpoint(out)), capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return time.monotonic() - t0


def _step(out: Path) -> int:
    import json

    try:
        return json.loads((out / "progress.json").read_text())["step"]
    except (OSError, ValueError):
        return 0


def _rows(path: Path, drop: tuple[str, ...]) -> list[dict]:
    with open(path) as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def test_training_killed_at_random_moments_gives_the_weights_of_a_run_never_killed(tmp_path):
    reference = tmp_path / "reference"
    t_first, first_object, all_objects = _run_watching_objects(reference)
    t_start = _run(reference)  # a resume with nothing left: start-up alone
    log = _rows(reference / "log.csv", ())
    t_step = float(log[-1]["wall_s"]) / STEPS
    out = tmp_path / "killed"
    rng = np.random.default_rng(SEED)
    landed, while_generating = [], 0
    for k in range(KILLS):
        # Where each kill lands, chosen by what the run has done rather than by the clock (a
        # run goes faster or slower than the reference as the machine's load changes): the
        # first soon after the first object is in the cache, while the others are made; then
        # most of them a moment after the run has checkpointed a random step still ahead of
        # it (within the next checkpoint or while it writes), the rest during the start-up
        # (imports, the cache, the checkpoint read back).
        done, until_objects, until_step = _step(out), 0, 0
        if k == 0:
            until_objects = 1
            delay = rng.uniform(0.0, 0.5 * (all_objects - first_object))
        elif done + 6 <= STEPS and rng.random() < 0.8:
            until_step = int(rng.integers(done + 1, STEPS - 2))
            delay = rng.uniform(0.0, 3 * t_step)
        else:
            delay = rng.uniform(0.3, 0.9) * t_start
        sig = signal.SIGKILL if k % 2 == 0 else signal.SIGINT
        log = tmp_path / f"run_{k}.stderr"  # a file, not a pipe: nobody reads it while waiting
        with (
            open(log, "w") as err,
            subprocess.Popen(
                _command(out, _has_checkpoint(out)),
                stdout=subprocess.DEVNULL,
                stderr=err,
                start_new_session=True,
            ) as proc,
        ):
            while proc.poll() is None and (
                _objects(out) < until_objects or _step(out) < until_step
            ):
                time.sleep(0.02)
            try:
                proc.wait(timeout=delay)
                assert proc.returncode == 0, log.read_text()
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, sig)
                proc.wait(timeout=120)
                landed.append((sig.name, _objects(out), _step(out)))
                while_generating += 0 < _objects(out) < OBJECTS
    _run(out)
    print(f"run {t_first:.1f} s, objects made {first_object:.1f}-{all_objects:.1f} s")
    print(f"resumed start-up {t_start:.1f} s, {t_step:.2f} s a step")
    print(f"{len(landed)} of {KILLS} kills landed (signal, objects, checkpointed step): {landed}")
    assert len(landed) >= KILLS // 2, f"only {len(landed)} of {KILLS} kills landed"
    assert while_generating >= 1, f"no kill landed while the objects were made: {landed}"

    ref = load_weights(reference / "last.safetensors").state_dict()
    got = load_weights(out / "last.safetensors").state_dict()
    assert ref.keys() == got.keys()
    for name in ref:
        assert torch.equal(ref[name], got[name]), name  # tolerance 0: the same bits
    timings = ("wall_s", "samples_per_s")
    assert [int(r["step"]) for r in _rows(out / "log.csv", ())] == list(range(1, STEPS + 1))
    assert _rows(out / "log.csv", timings) == _rows(reference / "log.csv", timings)
    assert _rows(out / "val.csv", timings) == _rows(reference / "val.csv", timings)
    assert not list(out.glob("*.tmp")) and not (out / "checkpoint.commit").exists()
