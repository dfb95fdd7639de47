"""An eval killed at random moments and resumed each time ends as a run never killed.

The harness starts `boxgrasp eval` (2 workers) in its own process group and, at random
moments drawn over what is left of the run, SIGKILLs the whole group or sends it SIGINT (as
Ctrl-C does), then starts the same command again. The last moments fall where only the
summary and the report are left to write. At the end the records equal an uninterrupted run's
key for key (timings aside), and the summary and report are those of the records.

BOXGRASP_KILLS sets the number of kills (default 4; issue 22 asks for 20:
`BOXGRASP_KILLS=20 python -m pytest -q tests/tasks/test_kill_resume.py`), BOXGRASP_KILL_SEED
the seed of the moments (0).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _proc import group_members  # benchmarks/_proc.py (tests/conftest.py puts it on the path)

from tasks.evaluation.episode_log import EPISODES_FILE, read_records
from tasks.evaluation.report import load, report_markdown
from tasks.evaluation.run_files import load_run
from tasks.evaluation.summary import summarize

KILLS = int(os.environ.get("BOXGRASP_KILLS", "4"))
SEED = int(os.environ.get("BOXGRASP_KILL_SEED", "0"))
N_EPISODES = max(5, KILLS // 2 + 2)  # room for kills among the episodes, then the outputs


def _command(out: Path) -> list[str]:
    return [
        sys.executable, "-m", "tasks.cli", "eval", "--estimator", "oracle,matching",
        "--episodes", str(N_EPISODES), "--seed", "11", "--clutter", "3", "--image-size", "320",
        "240", "--ref-size", "128", "--no-grasp", "--overlays", "1", "--workers", "2",
        "--quiet", "--out", str(out),
    ]  # fmt: skip


def _comparable(records: list[dict]) -> list[dict]:
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    return sorted(rows, key=lambda r: (r["episode"], r["target"] or "", r["estimator"]))


def _run(out: Path) -> float:
    """Run the command to its end; its wall time in seconds."""
    t0 = time.monotonic()
    done = subprocess.run(_command(out), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return time.monotonic() - t0


def _done_episodes(out: Path) -> int:
    return len({r["episode"] for r in read_records(out / EPISODES_FILE)})


def _stage(out: Path, since: float) -> str:
    """How far a run started at `since` (time.time()) had got with its outputs when killed."""
    if _done_episodes(out) < N_EPISODES:
        return "episodes"

    def written(name: str) -> bool:
        return (out / name).exists() and (out / name).stat().st_mtime >= since

    if not written("summary.json"):
        return "before the summary"
    return "report written" if written("report.md") else "summary written, report not"


def _wait_for(proc: subprocess.Popen, condition, timeout: float = 120) -> None:
    """Poll `condition()` until it holds or `proc` ends."""
    deadline = time.monotonic() + timeout
    while proc.poll() is None and not condition() and time.monotonic() < deadline:
        time.sleep(0.02)


def test_an_eval_killed_at_random_moments_ends_as_a_run_never_killed(tmp_path):
    reference = tmp_path / "reference"
    t_full = _run(reference)
    # the outputs' share: from the last record to the report
    t_write = (reference / "report.md").stat().st_mtime - (
        reference / EPISODES_FILE
    ).stat().st_mtime
    t_write = max(t_write, 0.3)
    t_tail = _run(reference)  # a resume with nothing left: start-up, summary and report
    t_episode = max(t_full - t_tail, 0.0) / N_EPISODES
    out = tmp_path / "killed"
    rng = np.random.default_rng(SEED)
    landed = []  # (signal, where aimed, episodes left before, after)
    for k in range(KILLS):
        left = N_EPISODES - _done_episodes(out)
        sig = signal.SIGKILL if k % 2 == 0 else signal.SIGINT
        # while episodes are left, anywhere or just after a record (the last one's is followed
        # by the summary and report); then in the start-up or the outputs of a run with none
        aims = ("anywhere", "after a record") if left > 0 else ("anywhere", "outputs")
        aim = aims[(k // 2) % 2]
        started = time.time()
        proc = subprocess.Popen(
            _command(out),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group, as a shell job
        )
        if aim == "anywhere":  # in the start-up or the next two episodes
            moment = rng.uniform(0.1, t_tail + min(left, 2) * t_episode)
        elif aim == "after a record":
            _wait_for(proc, lambda n=left: N_EPISODES - _done_episodes(out) < n)
            moment = rng.uniform(0.0, 0.5 * t_episode)  # in the next episode or its record
        else:  # while the summary and report are written
            moment = rng.uniform(max(t_tail - 2 * t_write, 0.1), t_tail)
        try:  # communicate, not wait: it reads the pipe and closes it however the run ends
            _, err = proc.communicate(timeout=moment)
            assert proc.returncode == 0, err  # it ended before the moment
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, sig)
            proc.communicate(timeout=120)
            landed.append(
                (sig.name, aim, left, N_EPISODES - _done_episodes(out), _stage(out, started))
            )
        deadline = time.monotonic() + 60
        while group_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not group_members(proc.pid), f"{sig.name} left processes of the run behind"
    _run(out)
    print(f"{len(landed)} of {KILLS} kills landed (signal, aimed at, episodes left before")
    print("and after, what the outputs were at the kill):")
    print("\n".join(map(str, landed)))
    assert len(landed) >= KILLS // 2, f"only {len(landed)} of {KILLS} kills landed: {landed}"

    config, records = load_run(out)
    _, expected = load_run(reference)
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == len(records) == len(expected)  # none lost, none twice, no cut line
    assert _comparable(records) == _comparable(expected)
    summary = json.loads((out / "summary.json").read_text())
    recomputed = summarize(records, config.to_dict(), config.estimators)
    assert summary == json.loads(json.dumps(recomputed))  # the summary of these records
    assert (out / "report.md").read_text() == report_markdown(load(out), out)
