"""`EvalConfig`'s sensor-noise options: checked, serialised, and old run folders still resume."""

from __future__ import annotations

import json

import pytest

from tasks.cli import main
from tasks.evaluation.config import EvalConfig
from tasks.evaluation.stress import SWEEPS
from tasks.exceptions import ConfigError


@pytest.mark.parametrize("field", ["depth_noise", "mask_noise"])
@pytest.mark.parametrize("value", [-0.5, float("nan"), float("inf"), 1e6, "1"])
def test_noise_options_are_checked(field, value):
    with pytest.raises(ConfigError, match=field):
        EvalConfig(**{field: value})


def test_noise_options_default_off_and_round_trip():
    assert EvalConfig().depth_noise == 0.0 and EvalConfig().mask_noise == 0.0
    config = EvalConfig(depth_noise=1.5, mask_noise=3.0)
    again = EvalConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config
    assert {"depth_noise", "mask_noise"} <= set(config.result_fields())


def test_a_config_written_before_the_noise_options_loads_at_their_defaults():
    old = EvalConfig(seed=3).to_dict()
    del old["depth_noise"], old["mask_noise"]
    assert EvalConfig.from_dict(old) == EvalConfig(seed=3)
    filled = EvalConfig.with_defaults(old)
    assert filled["depth_noise"] == 0.0 and filled["mask_noise"] == 0.0
    assert EvalConfig.with_defaults({"seed": 9, "future": 1})["future"] == 1


def test_the_noise_sweeps_vary_their_options_from_off():
    for name, field in (("depth-noise", "depth_noise"), ("mask-noise", "mask_noise")):
        sweep = SWEEPS[name]
        assert sweep.field == field and sweep.values[0] == 0.0
        assert list(sweep.values) == sorted(sweep.values) and len(sweep.values) >= 4
        for value in sweep.values:
            EvalConfig(**{field: value})  # every point is a valid run


def _tiny(out, *extra: str) -> list[str]:
    return ["eval", "--estimator", "oracle", "--episodes", "1", "--no-grasp", "--quiet",
            "--clutter", "2", "--image-size", "160", "120", "--ref-size", "64",
            "--overlays", "0", "--out", str(out), *extra]  # fmt: skip


def test_a_run_folder_from_before_the_noise_options_resumes(tmp_path, capsys):
    out = tmp_path / "old"
    assert main(_tiny(out)) == 0
    stored = json.loads((out / "config.json").read_text())
    del stored["depth_noise"], stored["mask_noise"]  # as an older version wrote it
    (out / "config.json").write_text(json.dumps(stored))
    capsys.readouterr()
    assert main(_tiny(out)) == 0
    assert "resumed: 1 episodes were already done, ran 0" in capsys.readouterr().out
    assert main(_tiny(out, "--depth-noise", "1")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "depth_noise" in err[0] and "another configuration" in err[0]


def test_the_noise_sweeps_run_and_reach_the_episode(tmp_path, capsys):
    from tasks.evaluation.episode import run_episode
    from tasks.evaluation.episode_log import read_records

    out = tmp_path / "depth"
    stress = ["stress", "depth-noise", "--estimator", "oracle+rgbd", *_tiny(out)[3:]]
    assert main(stress) == 0
    report = (out / "report.md").read_text()
    for value in SWEEPS["depth-noise"].values:
        assert f"| {value} |" in report
    rows = {v: read_records(out / str(v) / "episodes.jsonl")[0] for v in (0.0, 1.0)}
    # The same scene and seed: only the depth the seeded search reads differs.
    assert rows[0.0]["T_cam_obj_gt"] == rows[1.0]["T_cam_obj_gt"]
    assert rows[0.0]["T_cam_obj_est"] != rows[1.0]["T_cam_obj_est"]
    exact = EvalConfig.from_dict(json.loads((out / "0.0" / "config.json").read_text()))
    masked = run_episode(exact.with_(mask_noise=4.0), 0).records[0]
    assert masked["T_cam_obj_gt"] == rows[0.0]["T_cam_obj_gt"]
    assert masked["T_cam_obj_est"] != rows[0.0]["T_cam_obj_est"]


def test_a_config_written_before_the_detector_option_ran_the_truth_detector():
    """Folders from before `detector` ran the segmentation: they load as "truth" whatever
    DEFAULT_DETECTOR says now; a bad name or noise for another detector is refused."""
    old = EvalConfig(seed=3).to_dict()
    del old["detector"]
    assert EvalConfig.from_dict(old).detector == "truth"
    assert EvalConfig.with_defaults(old)["detector"] == "truth"
    other = "perception.sim_query:TruthDetector"
    assert EvalConfig.from_dict({**old, "detector": other}).detector == other
    with pytest.raises(ConfigError, match="unknown detector 'nope'; valid: rgbd, truth"):
        EvalConfig(detector="nope")
    for noise in ({"detection_noise": 0.1}, {"mask_noise": 1.0}):
        with pytest.raises(ConfigError, match="truth detector alone"):
            EvalConfig(detector=other, **noise)
        assert EvalConfig(**noise).detector == "truth"


def test_a_run_folder_from_before_the_detector_option_resumes(tmp_path, capsys):
    out = tmp_path / "old"
    assert main(_tiny(out)) == 0
    stored = json.loads((out / "config.json").read_text())
    del stored["detector"]  # as an older version wrote it
    (out / "config.json").write_text(json.dumps(stored))
    capsys.readouterr()
    assert main(_tiny(out, "--detector", "truth")) == 0
    assert "resumed: 1 episodes were already done, ran 0" in capsys.readouterr().out
    assert main(_tiny(out, "--detector", "perception.sim_query:TruthDetector")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "detector" in err[0] and "another configuration" in err[0]
