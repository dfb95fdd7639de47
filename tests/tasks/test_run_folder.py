"""One writer per run folder: a second eval, stress, train, demo or repair on a folder in use
refuses with one line and writes nothing; a killed holder's lock is taken over; `boxgrasp
repair` makes a log written by two runs at once resumable."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tasks.cli import main
from tasks.evaluation.episode_log import read_records
from tasks.exceptions import RunFolderInUseError
from tasks.run_folder import LOCK_FILE, RunFolderLock


def _eval_args(out: Path, episodes: int) -> list[str]:
    return [
        "eval", "--estimator", "oracle,matching", "--episodes", str(episodes), "--seed", "7",
        "--clutter", "3", "--image-size", "320", "240", "--ref-size", "128", "--no-grasp",
        "--overlays", "1", "--quiet", "--out", str(out),
    ]  # fmt: skip


def _comparable(records: list[dict]) -> list[dict]:
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    return sorted(rows, key=lambda r: (r["episode"], r["target"] or "", r["estimator"]))


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished 3-episode eval folder (poses only)."""
    out = tmp_path_factory.mktemp("finished")
    assert main(_eval_args(out, 3)) == 0
    return out


def test_a_second_eval_on_a_folder_in_use_refuses_and_the_first_finishes(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "tasks.cli", *_eval_args(out, 4)]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "config.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    before = (out / "config.json").stat().st_mtime_ns
    t0 = time.monotonic()
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    refused_s = time.monotonic() - t0
    still_running = first.poll() is None
    _, first_err = first.communicate(timeout=300)
    assert still_running, "the first run ended before the second started: nothing was tested"
    assert second.returncode == 2
    err = second.stderr.strip().splitlines()
    assert len(err) == 1 and "in use by another run" in err[0] and f"pid {first.pid}" in err[0]
    assert refused_s < 10, f"refused after {refused_s:.1f} s, not at once"  # ~1.3 s at load 9
    assert first.returncode == 0, first_err
    assert (out / "config.json").stat().st_mtime_ns == before  # the second wrote nothing
    records = read_records(out / "episodes.jsonl")
    assert len(records) == len((out / "episodes.jsonl").read_text().splitlines()) == 4 * 2
    assert sorted({r["episode"] for r in records}) == [0, 1, 2, 3]
    assert not (out / LOCK_FILE).exists()  # released at the end


# a process that holds the lock of {folder} until it is killed
_HOLD = (
    "import time; from tasks.run_folder import RunFolderLock; "
    "RunFolderLock({folder!r}).acquire(); print('locked', flush=True); time.sleep(600)"
)


@pytest.mark.parametrize(
    "command",
    [
        lambda out: _eval_args(out, 1),
        lambda out: [
            "stress",
            "refs",
            "--episodes",
            "1",
            "--no-grasp",
            "--quiet",
            "--out",
            str(out),
        ],
        lambda out: ["train", "--config", "tiny", "--steps", "2", "--out", str(out)],
        lambda out: ["demo", "--no-grasp", "--out", str(out)],
        lambda out: ["repair", str(out)],
    ],
    ids=["eval", "stress", "train", "demo", "repair"],
)
def test_every_writing_command_refuses_a_folder_in_use_and_writes_nothing(
    tmp_path, capsys, command
):
    out = tmp_path / "run"
    out.mkdir()
    (out / "episodes.jsonl").write_text("")  # something for repair to look at
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD.format(folder=str(out))], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = _snapshot(out)
        t0 = time.monotonic()
        assert main(command(out)) == 2
        line = _one_error_line(capsys)
        assert "in use by another run" in line and f"pid {holder.pid}" in line
        assert time.monotonic() - t0 < 10  # at once, before any scene is built
        assert _snapshot(out) == before
    finally:
        holder.kill()
        holder.communicate()  # reaps it and closes its pipe


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLD.format(folder=str(out))], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(RunFolderInUseError, match=f"pid {holder.pid}"):
        RunFolderLock(out).acquire()
    holder.send_signal(signal.SIGKILL)
    holder.communicate()  # reaps it and closes its pipe
    assert (out / LOCK_FILE).exists()  # the file stays behind, the lock does not
    with RunFolderLock(out) as lock:
        assert lock.taken_over is not None and f"pid {holder.pid}" in lock.taken_over
    assert not (out / LOCK_FILE).exists()


def test_a_refused_command_leaves_no_folder_it_created(tmp_path, capsys):
    out = tmp_path / "new"
    assert main(["train", "--config", "tiny", "--steps", "2", "--resume", "--out", str(out)]) == 2
    assert "no checkpoint" in _one_error_line(capsys)
    assert not out.exists()


def _doubled_log(finished: Path, folder: Path) -> list[bytes]:
    """The finished run's lines as two runs at once would have written them: episodes 0 and
    1 twice (other timings), then episode 2 cut after its first line by the kill of one run,
    then episode 2 whole."""
    folder.mkdir()
    (folder / "config.json").write_bytes((finished / "config.json").read_bytes())
    lines = (finished / "episodes.jsonl").read_bytes().splitlines(keepends=True)
    by_episode: dict[int, list[bytes]] = {}
    for line in lines:
        by_episode.setdefault(json.loads(line)["episode"], []).append(line)

    def other_timings(line: bytes) -> bytes:
        row = json.loads(line)
        row["timings"] = {k: v * 1.5 for k, v in row["timings"].items()}
        return json.dumps(row, separators=(",", ":")).encode() + b"\n"

    doubled = [
        *by_episode[0],
        *(other_timings(x) for x in by_episode[0]),
        *by_episode[1],
        *(other_timings(x) for x in by_episode[1]),
        by_episode[2][0],
        *by_episode[2],
    ]
    (folder / "episodes.jsonl").write_bytes(b"".join(doubled))
    return doubled


def test_repair_keeps_one_copy_of_each_identical_episode_and_the_run_resumes(
    finished, tmp_path, capsys
):
    folder = tmp_path / "doubled"
    doubled = _doubled_log(finished, folder)
    assert main(_eval_args(folder, 3)) == 2  # as found: not resumable
    assert "appears twice" in _one_error_line(capsys)
    assert main(["repair", str(folder)]) == 0
    said = capsys.readouterr().out
    assert "dropped 2 duplicate copies of identical episodes: 0, 1" in said
    assert "dropped 1 cut episodes" in said and "kept 3 episodes" in said
    assert (folder / "episodes.jsonl.before-repair").read_bytes() == b"".join(doubled)
    original = read_records(finished / "episodes.jsonl")
    assert _comparable(read_records(folder / "episodes.jsonl")) == _comparable(original)
    assert main(_eval_args(folder, 3)) == 0  # resumes: nothing left to run
    assert "already done" in capsys.readouterr().out
    assert main(["repair", str(folder)]) == 0
    assert "nothing to repair" in capsys.readouterr().out


def test_repair_refuses_copies_that_differ_and_changes_nothing(finished, tmp_path, capsys):
    folder = tmp_path / "mixed"
    doubled = _doubled_log(finished, folder)
    row = json.loads(doubled[2])  # the second copy of episode 0's first line
    row["rot_err_deg"] = 123.0
    doubled[2] = json.dumps(row, separators=(",", ":")).encode() + b"\n"
    (folder / "episodes.jsonl").write_bytes(b"".join(doubled))
    assert main(["repair", str(folder)]) == 2
    line = _one_error_line(capsys)
    assert "episode 0" in line and "rot_err_deg" in line and "nothing was changed" in line
    assert (folder / "episodes.jsonl").read_bytes() == b"".join(doubled)
    assert not (folder / "episodes.jsonl.before-repair").exists()
