import numpy as np

from perception.record import ObjectRecord
from tasks.cli import main


def test_register_command_writes_a_record_and_prints_the_time(tmp_path, capsys):
    code = main(
        ["register", "--object", "procedural:box:1000001", "--views", "3", "--out", str(tmp_path)]
    )
    out = capsys.readouterr().out
    assert code == 0 and "time:" in out and " s " in out
    record = ObjectRecord.load(tmp_path / "box_1000001.npz")
    assert record.n_views == 3 and {"matching", "rgbd"} <= set(record.features)
    assert np.isfinite(record.box.extents).all()


def test_register_command_turns_bad_input_into_exit_2(tmp_path, capsys):
    cases = [
        (["--object", "procedural:box", "--views", "3"], "procedural:FAMILY:SEED"),
        (["--object", "procedural:teapot:1", "--views", "3"], "teapot"),
        (["--object", "procedural:box:1", "--views", "0"], "1..64"),
        (["--object", str(tmp_path / "nothing.obj"), "--views", "3"], "nothing.obj"),
        (["--object", "procedural:box:1", "--seed", "-1"], "--seed"),
        (["--object", "procedural:box:1", "--pose-noise", "nan", "0"], "pose noise"),
        (["--object", "procedural:box:1", "--pose-noise", "-5", "0"], "pose noise"),
    ]
    for args, message in cases:
        code = main(["register", *args, "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert code == 2 and message in err and "Traceback" not in err


def test_register_command_refuses_a_file_as_its_output_folder(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    code = main(["register", "--object", "procedural:box:1", "--views", "1", "--out", str(taken)])
    err = capsys.readouterr().err
    assert code == 2 and "is a file" in err and taken.read_text() == "keep me"
