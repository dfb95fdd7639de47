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
