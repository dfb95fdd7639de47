"""`boxgrasp train` refuses bad arguments with one clear line and exit 2, before it renders or
trains anything, and never overwrites a run it was not told to resume."""

from __future__ import annotations

import pytest

from tasks.cli import main


def _train(out, *extra: str) -> list[str]:
    return ["train", "--config", "tiny", "--steps", "2", "--out", str(out), *extra]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_unknown_config_lists_the_valid_names(tmp_path, capsys):
    assert main(["train", "--config", "huge", "--out", str(tmp_path / "r")]) == 2
    line = _one_error_line(capsys)
    assert "huge" in line and "small" in line and "base" in line
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("flag", "value", "named"),
    [
        ("--steps", "0", "--steps"),
        ("--batch-size", "-1", "--batch-size"),
        ("--lr", "nan", "--lr"),
        ("--lr", "0", "--lr"),
        ("--nce-weight", "-1", "--nce-weight"),
        ("--nce-weight", "inf", "--nce-weight"),
        ("--spread-weight", "-0.5", "--spread-weight"),
        ("--spread-weight", "nan", "--spread-weight"),
        ("--warmup", "-5", "--warmup"),
        ("--val-every", "0", "--val-every"),
        ("--threads", "0", "--threads"),
        ("--max-minutes", "0", "--max-minutes"),
        ("--max-minutes", "nan", "--max-minutes"),
        ("--sparse-refs", "1.5", "--sparse-refs"),
        ("--sparse-refs", "nan", "--sparse-refs"),
        ("--seed", "-1", "--seed"),
        ("--train-objects", "0", "--train-objects"),
        ("--precision", "fp16", "--precision"),
    ],
)
def test_out_of_range_values_are_refused(tmp_path, capsys, flag, value, named):
    assert main([*_train(tmp_path / "r"), flag, value]) == 2
    assert named in _one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_resume_without_a_checkpoint_says_how_to_start(tmp_path, capsys):
    assert main([*_train(tmp_path / "r"), "--resume"]) == 2
    line = _one_error_line(capsys)
    assert "no checkpoint" in line and "without --resume" in line
    assert not (tmp_path / "r").exists()


def test_an_existing_run_is_not_overwritten(tmp_path, capsys):
    run = tmp_path / "r"
    run.mkdir()
    (run / "last.safetensors").write_bytes(b"weights of an earlier run")
    assert main(_train(run)) == 2
    assert "--resume" in _one_error_line(capsys)
    assert (run / "last.safetensors").read_bytes() == b"weights of an earlier run"


def test_a_missing_init_checkpoint_is_named(tmp_path, capsys):
    missing = tmp_path / "nowhere.safetensors"
    assert main([*_train(tmp_path / "r"), "--init", str(missing)]) == 2
    assert str(missing) in _one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_a_file_as_the_run_folder_is_refused(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    assert main(_train(taken)) == 2
    assert "is a file" in _one_error_line(capsys) and taken.read_text() == "keep me"
