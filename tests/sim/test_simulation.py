"""Simulation: stepping, reset, name checks, frames; SceneRenderer outputs and options;
bad arguments of the simulation, the camera model and ObjectViewRenderer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from geometry import invert
from scenes.builder import CameraConfig, SceneConfig, build_scene
from scenes.procedural import make_object
from sim.camera import fovy_from_intrinsics, intrinsics_from_fovy
from sim.exceptions import InvalidName, InvalidValueError, SimError
from sim.object_view import ObjectViewRenderer
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation

CONFIG = SceneConfig(n_objects=4, camera=CameraConfig(width=160, height=120))


@pytest.fixture(scope="module")
def sim():
    return Simulation(build_scene(CONFIG, np.random.default_rng(3)))


@pytest.fixture(scope="module")
def renderer(sim):
    with SceneRenderer(sim) as r:
        yield r


def test_reset_returns_to_the_settled_state(sim):
    sim.reset()
    qpos0 = sim.data.qpos.copy()
    sim.data.qpos[:3] += 0.01  # disturb whatever comes first
    sim.step(50)
    assert sim.time == pytest.approx(50 * sim.timestep)
    sim.reset(seed=4)
    np.testing.assert_array_equal(sim.data.qpos, qpos0)
    assert sim.time == 0.0
    assert sim.rng.integers(1 << 30) == np.random.default_rng(4).integers(1 << 30)


def test_settle_from_rest_ends_at_once_and_objects_stay_put(sim):
    sim.reset()
    start = {n: sim.T_world_obj(n)[:3, 3] for n in sim.objects}
    spent = sim.settle(max_time=2.0)
    assert spent < 0.5
    for n in sim.objects:
        assert np.linalg.norm(sim.T_world_obj(n)[:3, 3] - start[n]) < 1e-3
    assert sim.object_speeds().max() < 0.005


@pytest.mark.parametrize(
    "lookup, kind",
    [
        (lambda s: s.body_id("nope"), "body"),
        (lambda s: s.camera_id("nope"), "camera"),
        (lambda s: s.camera_id(99), "camera"),
        (lambda s: s.object_id("nope"), "object"),
        (lambda s: s.site_id("nope"), "site"),
        (lambda s: s.joint_id("nope"), "joint"),
        (lambda s: s.actuator_id("nope"), "actuator"),
        (lambda s: s.T_cam_obj("nope", s.objects[0]), "camera"),
        (lambda s: s.T_world_obj("nope"), "body"),
    ],
)
def test_unknown_names_raise_invalid_name_listing_valid_ones(sim, lookup, kind):
    with pytest.raises(InvalidName) as info:
        lookup(sim)
    assert info.value.kind == kind and info.value.valid
    assert "valid:" in str(info.value)


def test_valid_names_resolve(sim):
    assert sim.camera_id("scene") == 0 and sim.camera_id(0) == 0
    assert sim.cameras[0] == "scene" and "panda/wrist" in sim.cameras
    assert sim.site_id("panda/grasp") >= 0 and sim.actuator_id("panda/gripper") >= 0
    assert [sim.object_id(n) for n in sim.objects] == list(range(1, len(sim.objects) + 1))


def test_frames_compose_and_the_camera_is_upright(sim):
    sim.reset()
    for name in sim.objects:
        T = sim.T_world_cam("scene") @ sim.T_cam_obj("scene", name)
        np.testing.assert_allclose(T, sim.T_world_obj(name), atol=1e-12)
    T_world_cam = sim.T_world_cam("scene")
    # Image down (OpenCV +y) points down in the world; the optical axis looks down at the table.
    assert T_world_cam[2, 1] < -0.5 and T_world_cam[2, 2] < -0.5
    np.testing.assert_allclose(T_world_cam[:3, 3], sim.scene.meta["camera_eye"], atol=1e-9)
    target = np.asarray(sim.scene.meta["camera_target"])
    p_cam = invert(T_world_cam) @ np.append(target, 1.0)
    np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-9)  # the target is on the optical axis


def test_K_follows_fovy_and_image_size(sim, renderer):
    np.testing.assert_allclose(sim.K("scene"), intrinsics_from_fovy(42.0, 160, 120))
    np.testing.assert_allclose(sim.K("scene", 640, 480), intrinsics_from_fovy(42.0, 640, 480))
    np.testing.assert_allclose(renderer.K("scene"), sim.K("scene"))


def test_renderer_gives_rgb_depth_and_object_ids(sim, renderer):
    sim.reset()
    rgb, depth, seg = renderer.rgb("scene"), renderer.depth("scene"), renderer.segmentation("scene")
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8 and rgb.std() > 5
    assert depth.shape == (120, 160) and depth.dtype == np.float32
    assert seg.shape == (120, 160) and seg.dtype == np.uint16
    assert set(np.unique(seg)) <= set(range(len(sim.objects) + 1))
    assert 0 in seg and len(np.unique(seg)) > 2
    on_table = seg == 0
    assert 0.3 < np.median(depth[on_table]) < 2.0  # the table, tens of centimetres away
    wrist = renderer.rgb("panda/wrist")
    assert wrist.shape == rgb.shape and not np.array_equal(wrist, rgb)


def test_segmentation_and_depth_from_one_draw_equal_the_two_renders(sim, renderer):
    # From the scene camera and from the wrist camera (another view, near and far).
    for camera in (sim.scene.camera, "panda/wrist"):
        seg, depth = renderer.segmentation_and_depth(camera)
        np.testing.assert_array_equal(seg, renderer.segmentation(camera))
        np.testing.assert_array_equal(depth, renderer.depth(camera))
        assert depth.dtype == np.float32 and (depth > 0).any()
    # The arm moved: both follow the new state, still equal.
    sim.data.qpos[:7] += 0.3
    sim.forward()
    try:
        seg, depth = renderer.segmentation_and_depth(sim.scene.camera)
        np.testing.assert_array_equal(depth, renderer.depth(sim.scene.camera))
        np.testing.assert_array_equal(seg, renderer.segmentation(sim.scene.camera))
    finally:
        sim.reset()


def test_renderer_refuses_images_larger_than_the_offscreen_buffer(sim):
    with pytest.raises(SimError, match="offscreen buffer"):
        SceneRenderer(sim, width=5000, height=100)


def test_closed_renderer_raises(sim):
    r = SceneRenderer(sim, 32, 24)
    r.close()
    r.close()
    with pytest.raises(SimError, match="closed"):
        r.rgb("scene")


def test_shadows_option_changes_the_image_and_is_off_by_default():
    base = SceneConfig(n_objects=3, with_robot=False, camera=CameraConfig(width=160, height=120))
    images = []
    for shadows in (False, True):
        config = dataclasses.replace(base, shadows=shadows)
        sim = Simulation(build_scene(config, np.random.default_rng(1)))
        with SceneRenderer(sim) as r:
            images.append(r.rgb("scene").astype(int))
    assert np.abs(images[0] - images[1]).max() > 20  # shadows darken some table pixels


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda sim: sim.step(1.5), "step count must be an integer >= 0"),
        (lambda sim: sim.step(-1), "step count"),
        (lambda sim: sim.settle(float("nan")), r"max_time must be a time \(s\), a finite"),
        (lambda sim: sim.settle(-1.0), "max_time"),
        (lambda sim: sim.settle(1.0, tol=0.0), r"tol must be a speed .*> 0"),
        (lambda sim: sim.reset(-1), r"seed must be an integer >= 0, got -1 \(or None"),
        (lambda sim: sim.reset(1.5), "seed"),
    ],
)
def test_bad_step_settle_and_reset_arguments_raise_before_anything_moves(sim, call, message):
    sim.reset()
    sim.step(3)
    time0, qpos = sim.time, sim.data.qpos.copy()
    with pytest.raises(InvalidValueError, match=message) as err:
        call(sim)
    assert isinstance(err.value, (SimError, ValueError))
    assert sim.time == time0
    np.testing.assert_array_equal(sim.data.qpos, qpos)


def test_numpy_integer_step_counts_and_seeds_are_accepted(sim):
    sim.reset(np.int64(4))
    sim.step(np.int32(2))
    assert sim.time == pytest.approx(2 * sim.timestep)


@pytest.mark.parametrize(
    "args, message",
    [
        ((0.0, 64, 48), "fovy_deg must be a vertical field of view .* in \\(0, 180\\)"),
        ((180.0, 64, 48), "fovy_deg"),
        ((float("nan"), 64, 48), "fovy_deg"),
        ((45.0, 0, 0), "image width must be an integer >= 1"),
        ((45.0, 64, 47.5), "image height"),
    ],
)
def test_intrinsics_from_fovy_refuses_bad_fovy_and_sizes(args, message):
    with pytest.raises(InvalidValueError, match=message):
        intrinsics_from_fovy(*args)


@pytest.mark.parametrize(
    "K, height, message",
    [
        (np.zeros((3, 3)), 48, "focal length fy"),
        (np.full((3, 3), np.nan), 48, "finite 3x3"),
        (np.eye(2), 48, "3x3"),
        (np.eye(3), 0, "image height"),
    ],
)
def test_fovy_from_intrinsics_refuses_bad_K_and_height(K, height, message):
    with pytest.raises(InvalidValueError, match=message):
        fovy_from_intrinsics(K, height)


def test_fovy_and_intrinsics_round_trip():
    assert fovy_from_intrinsics(intrinsics_from_fovy(37.5, 64, 48), 48) == pytest.approx(37.5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"fovy_deg": float("nan")}, "fovy_deg"),
        ({"width": 0}, "image width"),
        ({"light_dir": (np.nan, 0.0, -1.0)}, "light_dir must be 3 finite"),
        ({"multisamples": -1}, "multisamples"),
    ],
)
def test_object_view_renderer_refuses_bad_arguments(kwargs, message):
    with pytest.raises(InvalidValueError, match=message):
        ObjectViewRenderer(make_object("box", 0), **{"width": 64, "height": 48, **kwargs})


def test_object_view_render_requires_a_rigid_transform():
    T = np.eye(4)
    T[2, 3] = 0.5
    with ObjectViewRenderer(make_object("box", 0), 16, 16, multisamples=0) as renderer:
        assert renderer.render(T).mask.any()
        scaled = T.copy()
        scaled[:3, :3] *= 2.0
        with pytest.raises(InvalidValueError, match="T_cam_obj must be rigid"):
            renderer.render(scaled)
        with pytest.raises(InvalidValueError, match="T_cam_obj contains NaN"):
            renderer.render(np.full((4, 4), np.nan))
