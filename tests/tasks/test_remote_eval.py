"""`boxgrasp eval --estimator ws://HOST:PORT` against a real `boxgrasp serve` process: the
records equal the in-process estimator's, and a server that is down is recorded as each
estimate's failure while the run goes on."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tasks.cli import main
from tasks.evaluation.run_files import load_run

ROOT = Path(__file__).resolve().parents[2]


def _eval(out, estimators: str, *extra: str) -> list[str]:
    return ["eval", "--estimator", estimators, "--episodes", "2", "--no-grasp", "--quiet",
            "--overlays", "1", "--out", str(out), *extra]  # fmt: skip


@pytest.fixture(scope="module")
def rgbd_url():
    proc = subprocess.Popen(
        [sys.executable, "-m", "tasks.cli", "serve", "rgbd", "--port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    try:
        yield proc.stdout.readline().split(" on ", 1)[1].split()[0]
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


def test_rgbd_served_gives_the_records_of_rgbd_in_process(tmp_path, rgbd_url):
    url = rgbd_url
    args = ["--estimator-arg", f"{url}.timeout_s=60", "--workers", "2"]
    assert main(_eval(tmp_path, f"rgbd,{url}", *args)) == 0
    _, records = load_run(tmp_path)
    by = {(r["episode"], r["estimator"]): r for r in records}
    assert len(by) == 4
    for ep in range(2):
        local, remote = by[(ep, "rgbd")], by[(ep, url)]
        assert local["failure"] is None and remote["failure"] is None
        for key in ("T_cam_obj_est", "confidence", "add_m", "rot_err_deg", "adds_or_add_01d"):
            assert local[key] == remote[key], key
    assert json.loads((tmp_path / "config.json").read_text())["estimator_args"] == {
        url: {"timeout_s": 60}
    }
    assert any(p.name.endswith(".png") for p in (tmp_path / "overlays").iterdir())


def test_a_served_estimator_passes_the_check(rgbd_url, capsys):
    assert main(["check", rgbd_url, "--queries", "1"]) == 0
    out = capsys.readouterr().out
    assert "the contract holds" in out and "tracks from a previous pose" in out


def test_a_server_that_is_down_is_each_estimate_s_failure_and_the_run_goes_on(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        url = f"ws://127.0.0.1:{s.getsockname()[1]}"
    assert main(_eval(tmp_path, f"oracle,{url}")) == 0
    _, records = load_run(tmp_path)
    assert len(records) == 4
    for r in records:
        if r["estimator"] == url:
            assert r["failure"].startswith(f"RemoteEstimatorError: cannot connect to {url}")
            assert r["add_m"] is None
        else:
            assert r["failure"] is None
