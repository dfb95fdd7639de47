"""`boxgrasp eval` and `boxgrasp stress` refuse bad arguments with one clear line and exit 2,
before any episode runs."""

from __future__ import annotations

import pytest

from tasks.cli import main


def _eval(out, *extra: str) -> list[str]:
    return ["eval", "--estimator", "oracle", "--episodes", "1", "--no-grasp", "--quiet",
            "--out", str(out), *extra]  # fmt: skip


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_unknown_estimator_lists_the_valid_names(tmp_path, capsys):
    assert main([*_eval(tmp_path / "o"), "--estimator", "oracle,nope"]) == 2
    line = _one_error_line(capsys)
    assert "nope" in line and "matching" in line and "oracle" in line
    assert not (tmp_path / "o").exists()


def test_missing_object_folder_is_named(tmp_path, capsys):
    missing = tmp_path / "no_such_objects"
    assert main([*_eval(tmp_path / "o"), "--objects", str(missing)]) == 2
    line = _one_error_line(capsys)
    assert str(missing) in line and "procedural" in line


def test_zero_episodes_is_refused(tmp_path, capsys):
    assert main([*_eval(tmp_path / "o"), "--episodes", "0"]) == 2
    assert "episodes" in _one_error_line(capsys)


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--refs", "0"),
        ("--visible", "0.8 0.2"),
        ("--detection-noise", "-1"),
        ("--depth-noise", "-1"),
        ("--depth-noise", "nan"),
        ("--mask-noise", "-1"),
        ("--mask-noise", "inf"),
    ],
)
def test_out_of_range_values_are_refused(tmp_path, capsys, flag, value):
    assert main([*_eval(tmp_path / "o"), flag, *value.split()]) == 2
    assert flag.lstrip("-").split("-")[0] in _one_error_line(capsys)


def test_a_missing_or_damaged_checkpoint_is_named_before_any_episode(tmp_path, capsys):
    missing = tmp_path / "none.safetensors"
    assert main([*_eval(tmp_path / "o"), "--checkpoint", str(missing)]) == 2
    line = _one_error_line(capsys)
    assert "checkpoint" in line and str(missing) in line
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(b"not weights")
    assert main([*_eval(tmp_path / "p"), "--checkpoint", str(damaged)]) == 2
    assert str(damaged) in _one_error_line(capsys)
    assert not (tmp_path / "p" / "episodes.jsonl").exists()
    stress = ["stress", "refs", "--estimator", "boxdreamer", "--episodes", "1", "--no-grasp"]
    assert (
        main([*stress, "--quiet", "--out", str(tmp_path / "s"), "--checkpoint", str(damaged)]) == 2
    )
    assert str(damaged) in _one_error_line(capsys)


def test_an_output_path_that_is_a_file_is_refused(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert main(_eval(blocker)) == 2
    assert "choose another --out" in _one_error_line(capsys)
    assert blocker.read_text() == "not a folder"


def test_an_unreadable_episode_log_is_refused(tmp_path, capsys):
    out = tmp_path / "o"
    (out / "episodes.jsonl").mkdir(parents=True)  # a folder where the log should be
    assert main(_eval(out)) == 2
    assert "choose another --out" in _one_error_line(capsys)


@pytest.mark.parametrize("text", ["[1, 2]", "7", "{not json"])
def test_an_output_folder_with_a_foreign_config_is_refused(tmp_path, capsys, text):
    out = tmp_path / "o"
    out.mkdir()
    (out / "config.json").write_text(text)
    assert main(_eval(out)) == 2
    assert "config.json" in _one_error_line(capsys)
    assert (out / "config.json").read_text() == text and not (out / "episodes.jsonl").exists()


def test_an_output_folder_that_cannot_be_made_is_refused(tmp_path, capsys):
    """mkdir fails for any user, root included, under a regular file: one line, exit 2, and
    nothing written anywhere."""
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = blocker / "a" / "b"
    assert main(_eval(out)) == 2
    line = _one_error_line(capsys)
    assert str(out) in line and "choose another --out" in line
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == "not a folder"


def test_unknown_stress_sweep_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["stress", "weather", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "weather" in _one_error_line(capsys)


def test_the_stress_command_offers_every_sweep():
    from tasks.commands.stress import _SWEEPS
    from tasks.evaluation.stress import SWEEPS

    assert _SWEEPS == tuple(SWEEPS)
    assert {"depth-noise", "mask-noise"} <= set(_SWEEPS)


def test_an_unknown_detector_is_refused_with_the_valid_names(tmp_path, capsys):
    for command in (_eval(tmp_path / "o"), ["demo", "--out", str(tmp_path / "d")]):
        assert main([*command, "--detector", "nope"]) == 2
        line = _one_error_line(capsys)
        assert "unknown detector 'nope'" in line and "truth" in line and "rgbd" in line
    assert main([*_eval(tmp_path / "o"), "--detector", "no.such.module:Det"]) == 2
    assert "cannot import module" in _one_error_line(capsys)
    assert main([*_eval(tmp_path / "o"), "--detector", "perception.types:Query"]) == 2
    assert "not a subclass of perception.detectors.base.Detector" in _one_error_line(capsys)
    assert not (tmp_path / "o").exists() and not (tmp_path / "d").exists()


@pytest.mark.parametrize("flag", ["--detection-noise", "--mask-noise"])
def test_truth_noise_with_another_detector_is_refused(tmp_path, capsys, flag):
    other = "perception.sim_query:TruthDetector"  # any detector but the one named "truth"
    assert main([*_eval(tmp_path / "o"), "--detector", other, flag, "0.1"]) == 2
    assert "truth detector alone" in _one_error_line(capsys)
    sweep = flag.lstrip("-")
    stress = ["stress", sweep, "--quiet", "--out", str(tmp_path / "s"), "--detector", other]
    assert main(stress) == 2
    assert "--detector truth" in _one_error_line(capsys)


def test_eval_records_its_detector_in_the_config_and_prints_its_recall(tmp_path, capsys):
    import json

    out = tmp_path / "o"
    small = ["--image-size", "160", "120", "--ref-size", "64", "--overlays", "0"]
    assert main([*_eval(out), *small, "--detector", "truth", "--mask-noise", "1"]) == 0
    printed = capsys.readouterr().out
    assert "detector truth: recall 100.0% (IoU >= 0.5, 1 frames)" in printed
    config = json.loads((out / "config.json").read_text())
    assert config["detector"] == "truth" and config["mask_noise"] == 1.0
    (record,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert record["detection"]["detector"] == "truth" and record["detection"]["iou"] > 0.5
