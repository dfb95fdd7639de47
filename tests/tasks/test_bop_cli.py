"""`boxgrasp export-bop` and `boxgrasp eval-bop` end to end, and their bad input: one line on
stderr and exit code 2."""

from __future__ import annotations

import json
import shutil

import pytest

from tasks.cli import main

SCENE = ["--episodes", "2", "--clutter", "3", "--image-size", "320", "240", "--refs", "3",
         "--ref-size", "128", "--seed", "3", "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "set"
    assert main(["export-bop", *SCENE, "--out", str(out)]) == 0
    return out


def test_export_then_eval_bop_then_replay(dataset, tmp_path, capsys):
    capsys.readouterr()
    res = tmp_path / "res"
    rc = main(["eval-bop", str(dataset), "--estimator", "oracle", "--refs", "3", "--ref-size",
               "128", "--bop-results", str(res), "--out", str(tmp_path / "o"),
               "--quiet"])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "AR_MSSD" in out and "oracle" in out
    (csv,) = res.glob("oracle_*-test.csv")
    assert (tmp_path / "o" / "summary.json").is_file()
    rc = main(["eval-bop", str(dataset), "--estimator", f"bop:{csv}", "--quiet"])
    assert rc == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("bop:"))
    assert line.split()[2] == "1.000"  # ADD(S)-0.1d of the replayed oracle


def _one_line_exit_2(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    return err


def test_bad_input_is_one_line_and_exit_2(dataset, tmp_path, capsys):
    err = _one_line_exit_2(capsys, ["eval-bop", str(tmp_path / "none"), "--estimator", "oracle"])
    assert "no such dataset folder" in err
    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    (bad / "test/000000/scene_gt.json").write_text("{")
    err = _one_line_exit_2(capsys, ["eval-bop", str(bad), "--estimator", "oracle", "--quiet"])
    assert "scene_gt.json: not valid JSON" in err
    csv = tmp_path / "x.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t\n")
    err = _one_line_exit_2(capsys, ["eval-bop", str(dataset), "--estimator", f"bop:{csv}"])
    assert "header" in err
    err = _one_line_exit_2(capsys, ["eval-bop", str(dataset), "--estimator", "nosuch"])
    assert "unknown estimator" in err
    err = _one_line_exit_2(capsys, ["export-bop", *SCENE, "--out", str(dataset)])
    assert "exists" in err
    err = _one_line_exit_2(capsys, ["eval-bop", str(dataset), "--estimator", "oracle",
                                    "--detector", "nosuch", "--quiet"])  # fmt: skip
    assert "unknown detector" in err
    err = _one_line_exit_2(capsys, ["eval-bop", str(dataset), "--estimator", "oracle", "--grasp"])
    assert "grades results files" in err


def test_an_eval_run_s_estimates_become_bop_results_and_are_graded(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["eval", *SCENE, "--estimator", "oracle", "--no-grasp", "--overlays", "0",
                 "--out", str(run)]) == 0  # fmt: skip
    res = tmp_path / "res"
    capsys.readouterr()
    rc = main(["eval-bop", str(dataset), "--from-run", str(run), "--bop-results", str(res),
               "--quiet"])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    (csv,) = res.glob("oracle_bg*-test.csv")
    line = next(x for x in out.splitlines() if x.startswith("bop:"))
    assert line.split()[1:4] == ["2", "1.000", "1.000"]  # n, ADD(S)-0.1d, AR_MSSD
    other = tmp_path / "other"  # the same run, claimed for other scenes (another seed)
    shutil.copytree(run, other)
    cfg = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**cfg, "seed": 4}))
    err = _one_line_exit_2(capsys, ["eval-bop", str(dataset), "--from-run", str(other),
                                    "--bop-results", str(res)])  # fmt: skip
    assert "export the run's scene options" in err
