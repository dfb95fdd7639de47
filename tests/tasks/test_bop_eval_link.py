"""`boxgrasp eval --bop-results` and `--estimator bop:FILE`: an eval's first estimates written
as a BOP results file and replayed into the eval on the same episodes give the same poses and
grasp outcomes; a missing row is a failed estimate with its reason; a file for other scenes
or a malformed one is refused before any episode, in one line with exit code 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perception.bop.formats import parse_result_name, read_results
from tasks.bop.ids import dataset_name
from tasks.cli import main
from tasks.evaluation.config import EvalConfig

SCENE = ["--episodes", "3", "--clutter", "3", "--image-size", "320", "240", "--refs", "3",
         "--ref-size", "128", "--seed", "5", "--quiet"]  # fmt: skip
CONFIG = EvalConfig(episodes=3, clutter=3, image_size=(320, 240), n_refs=3, ref_size=128, seed=5)


def _records(run) -> list[dict]:  # noqa: ANN001
    return [json.loads(x) for x in (run / "episodes.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The oracle's eval with grasping, its estimates written in BOP's format (a folder)."""
    root = tmp_path_factory.mktemp("link")
    run, res = root / "live", root / "res"
    argv = ["eval", *SCENE, "--estimator", "oracle", "--out", str(run), "--bop-results", str(res)]
    assert main(argv) == 0
    (csv,) = res.glob("*.csv")
    return run, csv


def test_results_written_are_named_for_the_scenes_and_hold_every_first_estimate(live):
    run, csv = live
    method, dataset, split = parse_result_name(csv)
    assert (method, dataset, split) == ("oracle", dataset_name(CONFIG), "test")
    rows = read_results(csv)
    recs = _records(run)
    assert [(r.scene_id, r.obj_id) for r in rows] == [(x["episode"], x["obj_id"]) for x in recs]
    for r, x in zip(rows, recs, strict=True):
        assert np.abs(r.T_cam_obj - np.asarray(x["T_cam_obj_est"])).max() < 1e-12


def test_replayed_into_the_eval_the_poses_and_grasps_are_the_live_ones(live, tmp_path):
    run, csv = live
    out = tmp_path / "replay"
    assert main(["eval", *SCENE, "--estimator", f"bop:{csv}", "--out", str(out)]) == 0
    a, b = _records(run), _records(out)
    assert len(a) == len(b) == 3
    for x, y in zip(a, b, strict=True):
        assert (x["episode"], x["target"], x["obj_id"]) == (y["episode"], y["target"], y["obj_id"])
        assert np.abs(np.subtract(x["T_cam_obj_est"], y["T_cam_obj_est"])).max() < 1e-9
        assert x["adds_or_add_01d"] == y["adds_or_add_01d"]
        assert (x["grasp_success"], x["grasp_failure"]) == (y["grasp_success"], y["grasp_failure"])


def test_a_missing_row_is_a_failed_estimate_with_its_reason(live, tmp_path):
    _, csv = live
    lines = csv.read_text().splitlines()
    short = tmp_path / csv.name
    short.write_text("\n".join([lines[0], *lines[2:]]) + "\n")  # scene 0's row gone
    out = tmp_path / "short"
    argv = ["eval", *SCENE, "--no-grasp", "--estimator", f"bop:{short}", "--out", str(out)]
    assert main(argv) == 0
    recs = _records(out)
    assert recs[0]["T_cam_obj_est"] is None and "no row" in recs[0]["failure"]
    assert "scene 0" in recs[0]["failure"] and recs[0]["adds_or_add_01d"] is False
    assert all(r["T_cam_obj_est"] is not None for r in recs[1:])


def _refused(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


def test_files_for_other_scenes_and_malformed_files_are_refused(live, tmp_path, capsys):
    _, csv = live
    text = csv.read_text()
    lines = text.splitlines()
    head, row = lines[0], lines[1].split(",")

    def replay(name: str, body: str, *extra: str) -> str:
        p = tmp_path / name
        p.write_text(body)
        out = tmp_path / f"o_{name}"
        err = _refused(capsys, ["eval", *SCENE, *extra, "--estimator", f"bop:{p}", "--out",
                                str(out)])  # fmt: skip
        assert not (out / "episodes.jsonl").exists()  # refused before any episode
        return err

    assert "dataset 'bg00000000'" in replay("oracle_bg00000000-test.csv", text)
    other_seed = replay(csv.name, text, "--seed", "6")  # the same file, other scenes
    assert "results for dataset" in other_seed
    far = ",".join(["7", *row[1:]])
    assert "scene 7" in replay("far.csv", f"{head}\n{far}\n")
    stranger = ",".join([row[0], row[1], "999", *row[3:]])
    assert "obj_id 999" in replay("stranger.csv", f"{head}\n{stranger}\n")
    assert "header" in replay("header.csv", text.replace("score", "conf"))
    nan = ",".join([*row[:3], "nan", *row[4:]])
    assert "score" in replay("nan.csv", f"{head}\n{nan}\n")
    R = row[4].split()
    R[0] = str(2 * float(R[0]))
    not_rot = ",".join([*row[:4], " ".join(R), *row[5:]])
    assert "rotation" in replay("notrot.csv", f"{head}\n{not_rot}\n")
    gone = tmp_path / "gone.csv"
    assert "no such" in _refused(capsys, ["eval", *SCENE, "--estimator", f"bop:{gone}", "--out",
                                          str(tmp_path / "gone")])  # fmt: skip
    assert "closed" in _refused(capsys, ["eval", *SCENE, "--closed-loop", "--estimator",
                                         f"bop:{csv}", "--out", str(tmp_path / "cl")])  # fmt: skip
    assert "one method" in _refused(capsys, ["eval", *SCENE, "--estimator", "oracle,rgbd",
                                             "--bop-results", str(tmp_path / "two.csv"),
                                             "--out", str(tmp_path / "two")])  # fmt: skip
