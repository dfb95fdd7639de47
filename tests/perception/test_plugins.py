"""Estimators by name beyond the built-ins: "pkg.module:Class", `register_estimator`, the
entry-point group `boxgrasp.estimators` of installed packages."""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from perception.estimators.base import (
    _REGISTRY,
    ENTRY_POINT_GROUP,
    REGISTRY_ENV,
    Estimator,
    estimator_names,
    make_estimator,
    register_estimator,
)
from perception.exceptions import InvalidInputError, PluginError, UnknownEstimatorError
from perception.plugins import _entry_points
from tasks.commands.eval import add_arguments as add_eval_arguments

MODULE = textwrap.dedent(
    """
    from perception.estimators import Estimator
    from perception.types import PoseEstimate

    class Fixed(Estimator):
        def __init__(self, z: float = 1.0):
            self.z = z

        def estimate(self, query, record):
            return PoseEstimate.failed(f"fixed at {self.z}")

    class Named(Fixed):
        name = "named"

    class Half(Estimator):
        pass
    """
)


@pytest.fixture()
def plugin(tmp_path, monkeypatch):
    """A module `plug_33` on sys.path, and an installed distribution (a .dist-info folder on
    sys.path, as pip leaves one) declaring `fixed33` in the entry-point group."""
    (tmp_path / "plug_33.py").write_text(MODULE)
    dist = tmp_path / "plug33-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: plug33\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nfixed33 = plug_33:Fixed\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv(REGISTRY_ENV, raising=False)
    _entry_points.cache_clear()
    saved = dict(_REGISTRY)
    yield tmp_path
    _REGISTRY.clear()
    _REGISTRY.update(saved)
    _entry_points.cache_clear()
    sys.modules.pop("plug_33", None)
    importlib.invalidate_caches()


def test_a_module_class_name_builds_the_class_with_its_settings(plugin):
    est = make_estimator("plug_33:Fixed", z=3.0)
    assert isinstance(est, Estimator) and est.z == 3.0
    assert est.name == "plug_33:Fixed"  # a plug-in that names itself not gets its name
    assert make_estimator("plug_33:Named").name == "named"


def test_an_installed_package_s_entry_point_is_a_name(plugin):
    assert "fixed33" in estimator_names()
    assert make_estimator("fixed33", z=2.0).z == 2.0
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    assert "installed: fixed33" in " ".join(parser.format_help().split())
    with pytest.raises(UnknownEstimatorError, match="fixed33"):
        make_estimator("fixed34")


def test_register_estimator_names_a_class_here_and_in_processes_started_later(plugin):
    register_estimator("mine33", "plug_33:Fixed")
    assert make_estimator("mine33+rgbd").inner.z == 1.0
    code = "from perception.estimators import make_estimator; print(make_estimator('mine33').z)"
    path = f"{plugin}:{Path(__file__).resolve().parents[2]}"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True,
        env={**os.environ, "PYTHONPATH": path},
    )  # fmt: skip
    assert out.stdout.strip() == "1.0"


@pytest.mark.parametrize(
    "name, entry",
    [("rgbd", "plug_33:Fixed"), ("x+sift", "plug_33:Fixed"), ("ws://a", "plug_33:Fixed"),
     ("ok", "plug_33.Fixed"), ("", "plug_33:Fixed")],
)  # fmt: skip
def test_register_estimator_refuses_bad_names_and_entries(plugin, name, entry):
    with pytest.raises(InvalidInputError):
        register_estimator(name, entry)


@pytest.mark.parametrize(
    "name, words",
    [
        ("plug_33:Half", "abstract: implement estimate"),
        ("plug_33:Nope", "no attribute"),
        ("plug_none_33:Fixed", "cannot import module"),
    ],
)
def test_a_plugin_that_is_no_estimator_is_a_plugin_error(plugin, name, words):
    with pytest.raises(PluginError, match=words):
        make_estimator(name)


def test_settings_a_plugin_does_not_take_are_named(plugin):
    with pytest.raises(InvalidInputError, match=r"does not take.*'w'.*it takes: z"):
        make_estimator("plug_33:Fixed", w=1)
