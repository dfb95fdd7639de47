"""Plug-in estimators by "pkg.module:Class" through `boxgrasp eval`: a class in a temporary
module on PYTHONPATH runs in spawned workers and Ray workers with its settings
(`--estimator-arg`), and a plug-in that cannot be used is one line and exit code 2."""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest

from tasks.cli import main
from tasks.evaluation.run_files import load_run

PLUGIN = textwrap.dedent(
    '''
    import numpy as np
    from perception.estimators import Estimator
    from perception.types import PoseEstimate

    class Centroid(Estimator):
        """The masked depth's centroid, no rotation: a user's estimator in one file."""

        def __init__(self, scale: float = 1.0):
            self.scale = float(scale)

        def estimate(self, query, record):
            if query.depth is None or query.detection.mask is None:
                return PoseEstimate.failed("Centroid needs depth and a mask")
            v, u = np.nonzero(query.detection.mask & (query.depth > 0))
            z = query.depth[v, u].astype(np.float64)
            K = query.K
            T = np.eye(4)
            T[:3, 3] = [((u - K[0, 2]) * z / K[0, 0]).mean(),
                        ((v - K[1, 2]) * z / K[1, 1]).mean(), self.scale * z.mean()]
            return PoseEstimate(T, 0.5, timings_ms={"total": 0.0})

    class NotOne:
        pass

    class Refuses(Estimator):
        def __init__(self):
            raise RuntimeError("no GPU here")

        def estimate(self, query, record):
            raise AssertionError("never built")
    '''
)


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plugins")
    (folder / "user_plugin_33.py").write_text(PLUGIN)
    sys.path.insert(0, str(folder))
    mp = pytest.MonkeyPatch()  # spawned and Ray workers import it through PYTHONPATH
    mp.setenv("PYTHONPATH", f"{folder}:{__import__('os').environ.get('PYTHONPATH', '')}")
    yield folder
    mp.undo()
    sys.path.remove(str(folder))
    sys.modules.pop("user_plugin_33", None)


def _eval(out, *extra: str) -> list[str]:
    return ["eval", "--episodes", "2", "--no-grasp", "--quiet", "--overlays", "0",
            "--out", str(out), *extra]  # fmt: skip


def _centroid_z(out) -> list[float]:
    _, records = load_run(out)
    mine = sorted(
        (r for r in records if r["estimator"] == "user_plugin_33:Centroid"),
        key=lambda r: r["episode"],
    )
    assert len(mine) == 2 and all(r["failure"] is None for r in mine), mine
    return [r["T_cam_obj_est"][2][3] for r in mine]


@pytest.fixture(scope="module")
def serial_z(plugin_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    args = ["--estimator", "user_plugin_33:Centroid", "--estimator-arg",
            "user_plugin_33:Centroid.scale=2"]  # fmt: skip
    assert main(_eval(out, *args)) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["estimator_args"] == {"user_plugin_33:Centroid": {"scale": 2}}
    return _centroid_z(out)


def test_a_plugin_s_settings_reach_its_constructor(plugin_dir, serial_z, tmp_path):
    assert main(_eval(tmp_path, "--estimator", "user_plugin_33:Centroid")) == 0
    plain = _centroid_z(tmp_path)
    assert serial_z == pytest.approx([2 * z for z in plain], rel=1e-12)


def test_a_plugin_runs_in_spawned_workers(plugin_dir, serial_z, tmp_path):
    args = ["--estimator", "user_plugin_33:Centroid", "--estimator-arg",
            "user_plugin_33:Centroid.scale=2", "--workers", "2"]  # fmt: skip
    assert main(_eval(tmp_path, *args)) == 0
    assert _centroid_z(tmp_path) == serial_z


def test_a_plugin_runs_in_ray_workers(plugin_dir, serial_z, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is optional: pip install 'boxgrasp[ray]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        args = ["--estimator", "user_plugin_33:Centroid", "--estimator-arg",
                "user_plugin_33:Centroid.scale=2", "--backend", "ray"]  # fmt: skip
        assert main(_eval(tmp_path, *args)) == 0
    finally:
        ray.shutdown()
    assert _centroid_z(tmp_path) == serial_z


@pytest.mark.parametrize(
    "name, words",
    [
        ("no_such_module_33:Thing", ["cannot import module", "no_such_module_33", "PYTHONPATH"]),
        ("user_plugin_33:Missing", ["no attribute", "Missing"]),
        ("user_plugin_33:NotOne", ["not a subclass", "perception.estimators.base.Estimator"]),
        ("user_plugin_33:Refuses", ["constructor raised RuntimeError", "no GPU here"]),
        ("nope", ["unknown estimator 'nope'", "rgbd", "pkg.module:Class", "ws://HOST:PORT"]),
    ],
)
def test_a_plugin_that_cannot_be_used_is_one_line_and_exit_2(
    plugin_dir, tmp_path, capsys, name, words
):
    assert main(_eval(tmp_path / "o", "--estimator", name)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    for w in words:
        assert w in err[0], (w, err[0])
    assert not (tmp_path / "o" / "episodes.jsonl").exists()


@pytest.mark.parametrize(
    "arg, words",
    [
        ("scale=2", ["NAME.KEY=VALUE"]),
        ("rgbd.scale=2", ["'rgbd' is none of the estimators"]),
        ("user_plugin_33:Centroid.speed=2", ["does not take", "speed", "scale"]),
    ],
)
def test_a_bad_estimator_arg_is_one_line_and_exit_2(plugin_dir, tmp_path, capsys, arg, words):
    args = ["--estimator", "user_plugin_33:Centroid", "--estimator-arg", arg]
    assert main(_eval(tmp_path / "o", *args)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for w in words:
        assert w in err[0], (w, err[0])


def test_the_example_estimator_passes_the_check_and_is_evaluated(tmp_path, capsys, monkeypatch):
    examples = str(Path(__file__).resolve().parents[2] / "examples")
    monkeypatch.syspath_prepend(examples)
    assert main(["check", "my_estimator:CentroidEstimator", "--queries", "1"]) == 0
    assert "the contract holds" in capsys.readouterr().out
    args = ["--estimator", "my_estimator:CentroidEstimator", "--episodes", "1"]
    assert main([*_eval(tmp_path), *args]) == 0
    _, records = load_run(tmp_path)
    assert len(records) == 1 and records[0]["failure"] is None


def test_check_names_a_broken_plugin_s_fault_and_exits_1(plugin_dir, capsys):
    assert main(["check", "user_plugin_33:Centroid", "--queries", "1"]) == 1
    out = capsys.readouterr().out
    assert "a tuple instead of a Query raised AttributeError" in out


def test_a_boxdreamer_checkpoint_setting_is_the_checkpoint_option(tmp_path, capsys):
    missing = tmp_path / "none.safetensors"
    args = ["--estimator", "boxdreamer", "--estimator-arg", f"boxdreamer.checkpoint={missing}"]
    assert main(_eval(tmp_path / "o", *args)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint: no file at" in err[0] and str(missing) in err[0]
