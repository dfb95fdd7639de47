"""A full disk and a read-only output folder: one clear line, exit 2, the last complete state
readable (records written before stay valid, no half checkpoint taken for a whole one), and
the same command resumes once there is room.

On a small tmpfs mounted for the test (needs root where `mount` is allowed; skipped with the
reason elsewhere), filled with a file until a few 4 KiB pages are left.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from perception.corner_net import load_weights
from tasks.evaluation.episode_log import read_records

PAGE = 4096


@contextlib.contextmanager
def _tmpfs(path: Path, size: str):
    path.mkdir()
    try:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
            capture_output=True,
            text=True,
        )
    except FileNotFoundError:
        pytest.skip("no mount command: cannot make a small filesystem for the test")
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip()}): needs root and mount")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _fill(fs: Path, leave_pages: int) -> Path:
    """Fill filesystem `fs` with one file until `leave_pages` pages are free; the file."""
    filler = fs / "filler"
    st = os.statvfs(fs)
    with open(filler, "wb") as f:
        f.write(b"\0" * (st.f_bavail * st.f_frsize - leave_pages * PAGE))
    st = os.statvfs(fs)
    assert st.f_bavail * st.f_frsize == leave_pages * PAGE
    return filler


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "tasks.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _eval_args(out: Path) -> list[str]:
    return [
        "eval", "--estimator", "oracle,matching", "--episodes", "6", "--seed", "5",
        "--clutter", "3", "--image-size", "320", "240", "--ref-size", "128", "--no-grasp",
        "--overlays", "0", "--quiet", "--out", str(out),
    ]  # fmt: skip


def _comparable(records: list[dict]) -> list[dict]:
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    return sorted(rows, key=lambda r: (r["episode"], r["target"] or "", r["estimator"]))


def _one_line(stderr: str) -> str:
    """The one error line of stderr (training's progress bar is there too)."""
    assert "Traceback" not in stderr, stderr
    lines = [x for x in stderr.splitlines() if x.startswith("boxgrasp ")]
    assert len(lines) == 1 and "error:" in lines[0], stderr
    return lines[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("reference")
    done = _cli(*_eval_args(out))
    assert done.returncode == 0, done.stderr
    return read_records(out / "episodes.jsonl")


def test_eval_on_a_full_disk_stops_with_one_line_and_resumes_once_there_is_room(
    tmp_path, reference
):
    with _tmpfs(tmp_path / "fs", "1m") as fs:
        out = fs / "run"
        filler = _fill(fs, leave_pages=4)  # the lock, config.json, two pages of records
        done = _cli(*_eval_args(out))
        assert done.returncode == 2
        line = _one_line(done.stderr)
        assert "No space left on device" in line and "intact" in line and "resume" in line
        kept = read_records(out / "episodes.jsonl")  # what was written before stays valid
        episodes = {r["episode"] for r in kept}
        assert 1 <= len(episodes) < 6 and len(kept) == 2 * len(episodes)
        assert _comparable(kept) == _comparable([r for r in reference if r["episode"] in episodes])
        assert not (out / "summary.json").exists()
        filler.unlink()
        done = _cli(*_eval_args(out))
        assert done.returncode == 0, done.stderr
        assert _comparable(read_records(out / "episodes.jsonl")) == _comparable(reference)


def test_eval_on_a_read_only_filesystem_refuses_with_one_line_and_resumes_later(
    tmp_path, reference
):
    with _tmpfs(tmp_path / "fs", "8m") as fs:
        out = fs / "run"
        log = out / "episodes.jsonl"
        proc = subprocess.Popen(
            [sys.executable, "-m", "tasks.cli", *_eval_args(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            if log.exists() and read_records(log):
                break
            time.sleep(0.05)
        proc.kill()  # a run cut short; its folder then becomes read-only (no file is open
        proc.wait()  # for writing: a tmpfs with one cannot be remounted read-only)
        before = log.read_bytes()
        subprocess.run(["mount", "-o", "remount,ro", str(fs)], check=True)
        try:
            done = _cli(*_eval_args(out))
        finally:
            subprocess.run(["mount", "-o", "remount,rw", str(fs)], check=True)
        assert done.returncode == 2
        assert "Read-only file system" in _one_line(done.stderr)
        assert log.read_bytes() == before and 1 <= len({r["episode"] for r in read_records(log)})
        done = _cli(*_eval_args(out))
        assert done.returncode == 0, done.stderr
        assert _comparable(read_records(log)) == _comparable(reference)


def _train_args(out: Path, steps: int, *extra: str) -> list[str]:
    return [
        "train", "--config", "tiny", "--steps", str(steps), "--train-objects", "2",
        "--val-objects", "1", "--val-every", "1000", "--batch-size", "2", "--threads", "1",
        "--precision", "fp32", "--checkpoint-every", "3", "--out", str(out), *extra,
    ]  # fmt: skip


def test_a_checkpoint_that_does_not_fit_leaves_the_last_whole_one(tmp_path):
    with _tmpfs(tmp_path / "fs", "64m") as fs:
        out = fs / "run"
        done = _cli(*_train_args(out, 6), timeout=600)
        assert done.returncode == 0, done.stderr
        weights = (out / "last.safetensors").read_bytes()
        _fill(fs, leave_pages=8)  # room for the lock, config.json and log rows, not weights
        done = _cli(*_train_args(out, 12, "--resume"), timeout=600)
        assert done.returncode == 2
        line = _one_line(done.stderr)
        assert "No space left on device" in line and "intact" in line and "--resume" in line
        assert (out / "last.safetensors").read_bytes() == weights  # the step-6 checkpoint
        assert load_weights(out / "last.safetensors") is not None
        assert json.loads((out / "progress.json").read_text())["step"] == 6
        assert not list(out.glob("*.tmp")) and not (out / "checkpoint.commit").exists()
