"""`boxgrasp eval --rerun FILE.rrd` writes a Rerun recording that reads back with the camera,
the true and estimated boxes and, with grasping, the hand's motion over simulated time."""

from __future__ import annotations

import json
import sys
from datetime import timedelta

import numpy as np
import pytest

from tasks.cli import main

rerun_chunk = pytest.importorskip(
    "rerun.chunk", reason="rerun-sdk is optional: pip install 'boxgrasp[rerun]'"
)


def _eval(out, rrd, *extra: str) -> list[str]:
    return ["eval", "--estimator", "oracle", "--episodes", "1", "--seed", "7", "--clutter", "3",
            "--image-size", "160", "120", "--ref-size", "96", "--overlays", "0", "--quiet",
            "--out", str(out), "--rerun", str(rrd), *extra]  # fmt: skip


def _chunks(rrd) -> dict[str, list]:
    """Entity path -> its chunks' record batches, read back with rerun's own reader."""
    store = rerun_chunk.RrdReader(str(rrd)).stream().collect()
    found: dict[str, list] = {}
    for chunk in store.stream().to_chunks():
        found.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return found


def _column(batches: list, name: str) -> list:
    return [v for rb in batches if name in rb.schema.names for v in rb.column(name).to_pylist()]


def _records(out) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def no_grasp(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rerun_no_grasp")
    rrd = tmp / "run.rrd"
    assert main(_eval(tmp / "out", rrd, "--no-grasp")) == 0
    return rrd, _records(tmp / "out")


def test_no_grasp_recording_holds_camera_image_and_true_and_estimated_boxes(no_grasp):
    rrd, records = no_grasp
    assert rrd.stat().st_size > 1000
    found = _chunks(rrd)
    target = records[0]["target"]
    for path in (
        "/world/camera",
        "/world/camera/image",
        f"/world/targets/{target}/true",
        f"/world/targets/{target}/oracle",
        f"/world/camera/image/boxes/{target}/true",
        f"/world/camera/image/boxes/{target}/oracle",
        "/metrics/oracle/rot_err_deg",
    ):
        assert path in found, sorted(found)
    assert not any(p.startswith("/world/grasps") for p in found)
    strips = _column(found[f"/world/camera/image/boxes/{target}/true"], "LineStrips2D:strips")
    assert len(strips[0]) == 12  # the box's 12 edges
    assert _column(found["/world/camera/image"], "episode") == [0]


def test_logged_true_box_sits_where_the_ground_truth_pose_puts_the_object(no_grasp):
    rrd, records = no_grasp
    found = _chunks(rrd)
    t = np.array(_column(found["/world/camera"], "Transform3D:translation")[0][0])
    # rerun stores 3x3 matrices column-major.
    R = np.array(_column(found["/world/camera"], "Transform3D:mat3x3")[0][0]).reshape(3, 3).T
    T_cam_obj = np.array(records[0]["T_cam_obj_gt"])
    boxes = found[f"/world/targets/{records[0]['target']}/true"]
    centre = np.array(_column(boxes, "Boxes3D:centers")[0][0])
    # Procedural objects are centred on their box: the box centre is the object's origin.
    assert np.abs(centre - (R @ T_cam_obj[:3, 3] + t)).max() < 1e-4


def test_grasp_recording_samples_the_hand_at_about_20_hz_of_sim_time(tmp_path):
    rrd = tmp_path / "grasp.rrd"
    assert main(_eval(tmp_path / "out", rrd)) == 0
    records = _records(tmp_path / "out")
    found = _chunks(rrd)
    base = f"/world/grasps/{records[0]['target']}/oracle"
    assert f"{base}/hand_path" in found and f"{base}/object" in found
    times = _column(found[f"{base}/hand"], "sim_time")
    seconds = np.array([t.total_seconds() if isinstance(t, timedelta) else t * 1e-9 for t in times])
    assert len(seconds) > 10
    steps = np.diff(np.sort(seconds))
    assert 0.045 < np.median(steps) < 0.07
    hand = np.array([p[0] for p in _column(found[f"{base}/hand"], "Points3D:positions")])
    assert np.isfinite(hand).all() and np.ptp(hand, axis=0).max() > 0.05  # the arm moved


def test_missing_rerun_gives_one_line_naming_the_extra_and_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    assert main(_eval(tmp_path / "out", tmp_path / "x.rrd", "--no-grasp")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'boxgrasp[rerun]'" in err[0], err
    assert not (tmp_path / "x.rrd").exists()


def test_parallel_workers_log_every_episode_from_the_parent(tmp_path):
    rrd = tmp_path / "w2.rrd"
    args = _eval(tmp_path / "out", rrd, "--no-grasp", "--workers", "2")
    args[args.index("--episodes") + 1] = "2"
    assert main(args) == 0
    episodes = _column(_chunks(rrd)["/world/camera/image"], "episode")
    assert sorted(episodes) == [0, 1]
