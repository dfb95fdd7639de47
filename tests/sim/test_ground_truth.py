"""Ground truth agrees with the rendered images: boxes, depth, determinism, visible fraction."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from geometry import invert, project
from scenes.builder import CameraConfig, SceneConfig, build_scene
from sim.object_view import ObjectViewRenderer
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import pixel_counts, visible_fraction, visible_fractions

ROOT = Path(__file__).resolve().parents[2]
CAMERA = CameraConfig(width=320, height=240)
CLUTTER = SceneConfig(n_objects=6, camera=CAMERA)
MIN_PIXELS = 30


@pytest.fixture(scope="module")
def rendered():
    """A cluttered scene with the arm, rendered at 320x240 from the scene camera."""
    sim = Simulation(build_scene(CLUTTER, np.random.default_rng(21)))
    with SceneRenderer(sim) as r:
        yield sim, r, r.depth("scene"), r.segmentation("scene")


def _box_corners(asset) -> np.ndarray:
    lo, hi = asset.box_min, asset.box_max
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


def test_projected_box_corners_enclose_each_segmentation_mask(rendered):
    sim, renderer, _, seg = rendered
    K = renderer.K("scene")
    checked = 0
    for name in sim.objects:
        mask = seg == sim.object_id(name)
        if mask.sum() < MIN_PIXELS:
            continue
        uv = project(K, sim.T_cam_obj("scene", name), _box_corners(sim.asset(name)))
        hull = cv2.convexHull(uv.astype(np.float32))
        v, u = np.nonzero(mask)
        inside = [
            cv2.pointPolygonTest(hull, (float(a), float(b)), True)
            for a, b in zip(u, v, strict=True)
        ]
        assert min(inside) > -1.0, f"{name}: mask pixel {-min(inside):.1f} px outside its box"
        checked += 1
    assert checked >= 3


def test_depth_at_mask_pixels_lies_on_the_posed_object(rendered):
    sim, renderer, depth, seg = rendered
    K = renderer.K("scene")
    for name in sim.objects:
        mask = seg == sim.object_id(name)
        if mask.sum() < MIN_PIXELS:
            continue
        v, u = np.nonzero(mask)
        z = depth[v, u].astype(np.float64)
        p_cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
        T_obj_cam = invert(sim.T_cam_obj("scene", name))
        p_obj = p_cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
        asset = sim.asset(name)
        assert np.all(p_obj >= asset.box_min - 3e-3), name
        assert np.all(p_obj <= asset.box_max + 3e-3), name


def test_scene_depth_and_masks_match_the_object_rendered_alone(rendered):
    sim, renderer, depth, seg = rendered
    counts = pixel_counts(sim, renderer, "scene")
    checked = 0
    for name in sim.objects:
        mask = seg == sim.object_id(name)
        if mask.sum() < MIN_PIXELS:
            continue
        with ObjectViewRenderer(sim.asset(name), CAMERA.width, CAMERA.height, 42.0) as alone:
            view = alone.render(sim.T_cam_obj("scene", name))
        np.testing.assert_allclose(view.K, renderer.K("scene"))
        # Two different models (scene, object alone) rasterise the object the same way.
        assert (mask & ~view.mask).sum() <= 0.005 * mask.sum(), name
        err = np.abs(depth[mask & view.mask] - view.depth[mask & view.mask])
        assert np.median(err) < 1e-4 and err.max() < 1e-3, name
        visible, alone_px = counts[name]
        assert visible == mask.sum()
        assert abs(alone_px - view.mask.sum()) <= 0.005 * alone_px + 1, name
        checked += 1
    assert checked >= 3


def _image_hashes(config: SceneConfig, seed: int) -> dict[str, str]:
    sim = Simulation(build_scene(config, np.random.default_rng(seed)))
    with SceneRenderer(sim) as r:
        images = {"rgb": r.rgb("scene"), "depth": r.depth("scene"), "seg": r.segmentation("scene")}
    return {k: hashlib.sha256(v.tobytes()).hexdigest() for k, v in images.items()}


DETERMINISM = dataclasses.replace(CLUTTER, n_objects=4, camera=CameraConfig(width=160, height=120))
_CHILD = """
import json, numpy as np, sys
sys.path.insert(0, {tests!r})
from test_ground_truth import DETERMINISM, _image_hashes
print(json.dumps(_image_hashes(DETERMINISM, 8)))
"""


def test_same_seed_same_images_across_builds_and_processes():
    first = _image_hashes(DETERMINISM, 8)
    assert _image_hashes(DETERMINISM, 8) == first
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    child = subprocess.run(
        [sys.executable, "-c", _CHILD.format(tests=str(Path(__file__).parent))],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
        check=True,
    )
    assert json.loads(child.stdout.strip().splitlines()[-1]) == first
    assert _image_hashes(DETERMINISM, 9) != first


def test_visible_fraction_falls_as_occluders_are_added_and_meets_the_range():
    lo, hi = 0.25, 0.55
    config = SceneConfig(n_objects=3, camera=CAMERA, target_visible=(lo, hi))
    scene = build_scene(config, np.random.default_rng(4))
    sim = Simulation(scene)
    assert scene.occluders, "this seed needs at least one occluder"
    with SceneRenderer(sim) as r:
        v = visible_fraction(sim, r, "scene", scene.target)
        assert lo <= v <= hi
        assert v == pytest.approx(scene.meta["target_visible_fraction"], abs=1e-9)
        # Take the occluders away one at a time, last first: the target only gains pixels.
        fractions = [v]
        for i, name in enumerate(reversed(scene.occluders)):
            adr = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.body_id(name)]]
            sim.data.qpos[adr : adr + 3] = (3.0 + i, 3.0, -0.7)
            sim.forward()
            fractions.append(visible_fraction(sim, r, "scene", scene.target))
        all_fractions = visible_fractions(sim, r, "scene")
    assert all(b >= a for a, b in zip(fractions[:-1], fractions[1:], strict=True)), fractions
    assert fractions[-1] > hi
    assert all_fractions[scene.target] == fractions[-1]
    assert all(0.0 <= f <= 1.0 for f in all_fractions.values())
