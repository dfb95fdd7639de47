"""`boxgrasp render`: the files and gt.json it writes, same bytes per seed, and bad input."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest
import trimesh

from geometry import project
from tasks.cli import main

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--width", "160", "--height", "120"]
FILES = {"rgb.png", "depth.npy", "segmentation.png", "scene.xml", "gt.json", "assets"}


def _hashes(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "seed7"
    assert main(["render", "--seed", "7", "--objects", "3", *SMALL, "--out", str(out)]) == 0
    return out


def test_render_writes_images_scene_and_ground_truth(rendered):
    assert {p.name for p in rendered.iterdir()} == FILES
    gt = json.loads((rendered / "gt.json").read_text())
    assert set(gt) == {"width", "height", "K", "T_world_cam", "target", "objects"}
    assert gt["target"] in {obj["name"] for obj in gt["objects"]}
    assert (gt["width"], gt["height"]) == (160, 120)
    rgb = cv2.imread(str(rendered / "rgb.png"), cv2.IMREAD_UNCHANGED)
    depth = np.load(rendered / "depth.npy")
    seg = cv2.imread(str(rendered / "segmentation.png"), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8
    assert depth.shape == (120, 160) and depth.dtype == np.float32
    assert seg.shape == (120, 160) and seg.dtype == np.uint16
    assert len(gt["objects"]) == 3
    K = np.array(gt["K"])
    keys = {
        "name",
        "segmentation_id",
        "T_cam_obj",
        "box3d_min",
        "box3d_max",
        "visible_fraction",
        "symmetric",
    }
    for obj in gt["objects"]:
        assert set(obj) == keys
        mask = seg == obj["segmentation_id"]
        assert 0.0 <= obj["visible_fraction"] <= 1.0
        if obj["visible_fraction"] > 0.0 and mask.sum() > 10:
            lo, hi = np.array(obj["box3d_min"]), np.array(obj["box3d_max"])
            corners = (
                np.array(np.meshgrid(*zip(lo, hi, strict=True), indexing="ij")).reshape(3, -1).T
            )
            uv = project(K, np.array(obj["T_cam_obj"]), corners)
            v, u = np.nonzero(mask)
            assert u.min() >= uv[:, 0].min() - 1 and u.max() <= uv[:, 0].max() + 1
            assert v.min() >= uv[:, 1].min() - 1 and v.max() <= uv[:, 1].max() + 1
            assert np.all(depth[mask] > 0.1)
    model = mujoco.MjModel.from_xml_path(str(rendered / "scene.xml"))
    assert {model.body(o["name"]).id > 0 for o in gt["objects"]} == {True}


def test_same_seed_same_bytes_in_process_and_in_another_process(rendered, tmp_path):
    again = tmp_path / "again"
    assert main(["render", "--seed", "7", "--objects", "3", *SMALL, "--out", str(again)]) == 0
    assert _hashes(again) == _hashes(rendered)
    child = tmp_path / "child"
    cmd = [sys.executable, "-m", "tasks.cli", "render", "--seed", "7", "--objects", "3", *SMALL]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    run = subprocess.run(
        [*cmd, "--out", str(child)], cwd=ROOT, env=env, capture_output=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert _hashes(child) == _hashes(rendered)


def test_render_reaches_the_requested_visible_fraction(tmp_path, capsys):
    out = tmp_path / "occluded"
    args = ["render", "--seed", "2", "--objects", "3", "--visible", "0.2", "0.5", "--no-robot"]
    assert main([*args, *SMALL, "--out", str(out)]) == 0
    target = capsys.readouterr().out.split("(target ")[1].split(",")[0]
    gt = json.loads((out / "gt.json").read_text())
    fractions = {o["name"]: o["visible_fraction"] for o in gt["objects"]}
    assert 0.2 <= fractions[target] <= 0.5
    assert len(fractions) > 3  # occluders are objects of the scene too


def test_render_refuses_a_non_empty_output_folder(rendered, capsys):
    before = _hashes(rendered)
    assert main(["render", "--seed", "1", "--out", str(rendered)]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert _hashes(rendered) == before


def _bad_inputs(tmp: Path) -> dict[str, list[str]]:
    corrupt = tmp / "corrupt.stl"
    corrupt.write_bytes(b"solid nothing\nthis is not a mesh\n" + bytes(range(256)))
    empty = tmp / "empty"
    empty.mkdir()
    huge = tmp / "huge.stl"
    trimesh.creation.box((0.9, 0.7, 0.3)).export(huge)
    return {
        "missing mesh file": ["--objects-from", str(tmp / "nope.obj")],
        "corrupt mesh file": ["--objects-from", str(corrupt)],
        "empty folder": ["--objects-from", str(empty)],
        "mesh too large for the table": ["--objects-from", str(huge)],
        "negative object count": ["--objects", "-2"],
        "negative seed": ["--seed", "-1"],
        "unknown preset": ["--preset", "crowded"],
        "bad visible range": ["--visible", "0.8", "0.2"],
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing mesh file",
        "corrupt mesh file",
        "empty folder",
        "mesh too large for the table",
        "negative object count",
        "negative seed",
        "unknown preset",
        "bad visible range",
    ],
)
def test_bad_input_is_one_stderr_line_exit_2_and_no_output(case, tmp_path, capsys):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    args = _bad_inputs(inputs)[case]
    runs = tmp_path / "runs"
    runs.mkdir()
    out = runs / "out"
    assert main(["render", *args, *SMALL, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("boxgrasp"), err
    assert "Traceback" not in err
    assert _leftovers(runs) == []  # no output folder, no temporary folder


def test_bad_input_from_the_shell_gets_one_line_and_exit_2(tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    run = subprocess.run(
        [sys.executable, "-m", "tasks.cli", "render", "--preset", "crowded", "--out", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "valid: clutter, heavy_occlusion, single" in run.stderr
    assert not out.exists()
