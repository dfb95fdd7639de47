"""Renderers on a kept GL context draw what a plain mujoco.Renderer draws, byte for byte,
whatever else was rendered on that context before; a view at another size too."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from scenes.builder import CameraConfig, SceneConfig, build_scene
from scenes.render_context import Renderer

CAMERA = CameraConfig(width=96, height=72)


@pytest.fixture(scope="module")
def scenes():
    config = SceneConfig(n_objects=3, camera=CAMERA)
    return [build_scene(config, np.random.default_rng(s)) for s in (1, 2)]


def _images(renderer, model) -> list[np.ndarray]:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    out = []
    for mode in ("rgb", "depth", "seg"):
        renderer.disable_depth_rendering()
        renderer.disable_segmentation_rendering()
        if mode == "depth":
            renderer.enable_depth_rendering()
        elif mode == "seg":
            renderer.enable_segmentation_rendering()
        renderer.update_scene(data, "scene")
        out.append(renderer.render().copy())
    return out


def _plain(model, height, width) -> list[np.ndarray]:
    with mujoco.Renderer(model, height=height, width=width) as r:
        return _images(r, model)


def test_kept_context_renders_as_a_plain_renderer_whatever_came_before(scenes):
    a, b = (s.model for s in scenes)
    expected_a, expected_b = _plain(a, 72, 96), _plain(b, 72, 96)
    first = Renderer(a, 72, 96)
    got_a = _images(first, a)
    second = Renderer(b, 72, 96)  # same thread and size: the same GL context
    assert second._gl_context is first._gl_context
    got_b = _images(second, b)
    again_a = _images(first, a)  # first again, after second bound its own buffer
    second.close()
    first.close()
    pairs = [(expected_a, got_a), (expected_b, got_b), (expected_a, again_a)]
    for wants, gots in pairs:
        for want, got in zip(wants, gots, strict=True):
            np.testing.assert_array_equal(got, want)


def test_a_view_renders_as_a_plain_renderer_of_its_size(scenes):
    model = scenes[0].model
    with Renderer(model, 72, 96) as full:
        small = full.view(36, 48)
        got_small, got_full = _images(small, model), _images(full, model)
        small.close()  # frees nothing: full still renders
        got_full_again = _images(full, model)
    for want, got in zip(_plain(model, 36, 48), got_small, strict=True):
        np.testing.assert_array_equal(got, want)
    for want, got, again in zip(_plain(model, 72, 96), got_full, got_full_again, strict=True):
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(again, want)


def test_a_size_over_the_offscreen_buffer_is_a_value_error(scenes):
    model = scenes[0].model
    with pytest.raises(ValueError, match="offscreen buffer"):
        Renderer(model, 72, model.vis.global_.offwidth + 1)


def test_a_boxed_render_draws_the_ids_of_that_crop_of_the_whole_image(scenes):
    model = scenes[0].model
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    with Renderer(model, 72, 96) as full:
        for r in (full, full.view(36, 48)):
            r.update_scene(data, "scene")
            whole = r.render_geom_ids()
            assert len(np.unique(whole)) > 3  # table, floor, objects: something to compare
            frustum = [(c.frustum_center, c.frustum_width) for c in r.scene.camera]
            differ = total = 0
            for _ in range(30):
                u0, u1 = sorted(int(x) for x in rng.choice(r.width + 1, 2, replace=False))
                v0, v1 = sorted(int(x) for x in rng.choice(r.height + 1, 2, replace=False))
                got = r.render_geom_ids((u0, v0, u1, v1))
                want = whole[v0:v1, u0:u1]
                assert got.shape == want.shape
                differ, total = differ + int((got != want).sum()), total + want.size
            # A pixel centre within the rasteriser's sub-pixel precision of an edge may fall
            # on the other side: a few pixels in ten thousands at most.
            assert differ <= max(2, total // 5000)
            assert [(c.frustum_center, c.frustum_width) for c in r.scene.camera] == frustum
            np.testing.assert_array_equal(r.render_geom_ids(), whole)  # the camera restored
