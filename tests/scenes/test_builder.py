"""Scene builder: settled, non-overlapping layouts; config errors; presets; MJCF round trip."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import trimesh

from scenes.asset import ObjectAsset, VisualMesh
from scenes.builder import (
    GRASP_WIDTH_MAX,
    INITIAL_KEY,
    WORKSPACE,
    CameraConfig,
    LightConfig,
    SceneConfig,
    build_scene,
    grasp_width,
)
from scenes.exceptions import AssetError, SceneError, UnknownNameError
from scenes.layout import polygons_overlap
from scenes.mjcf_io import save_scene
from scenes.presets import CLUTTER, HEAVY_OCCLUSION, PRESETS, SINGLE, get_preset
from scenes.procedural import make_object

SMALL_CAMERA = CameraConfig(width=160, height=120)


def _box_asset(name: str, size: tuple[float, float, float]) -> ObjectAsset:
    mesh = trimesh.creation.box(size)
    v = np.asarray(mesh.vertices)
    return ObjectAsset(name, (VisualMesh(v, np.asarray(mesh.faces, np.int32)),), (v,), 0.2)


@pytest.fixture(scope="module")
def clutter():
    """A cluttered scene with the Panda: eight procedural objects, settled."""
    config = dataclasses.replace(CLUTTER, camera=SMALL_CAMERA)
    return build_scene(config, np.random.default_rng(11))


def _settled_data(scene) -> mujoco.MjData:
    data = mujoco.MjData(scene.model)
    mujoco.mj_resetDataKeyframe(scene.model, data, scene.initial_key)
    mujoco.mj_forward(scene.model, data)
    return data


def _world_points(scene, data, name) -> np.ndarray:
    b = scene.body_ids[name]
    R = data.xmat[b].reshape(3, 3)
    return scene.assets[name].model_points @ R.T + data.xpos[b]


def test_scene_settles_objects_at_rest_on_the_table(clutter):
    data = _settled_data(clutter)
    start = data.xpos.copy()
    mujoco.mj_step(clutter.model, data, nstep=250)  # 0.5 s more
    for name in clutter.objects:
        b = clutter.body_ids[name]
        assert np.linalg.norm(data.xpos[b] - start[b]) < 2e-3, name
        z = _world_points(clutter, data, name)[:, 2]
        assert z.min() > -3e-3, f"{name} sinks {z.min() * 1000:.1f} mm below the table top"
        x, y = data.xpos[b, :2]
        assert WORKSPACE[0][0] - 0.1 < x < WORKSPACE[0][1] + 0.1 and abs(y) < 0.35, name


def test_settled_objects_do_not_interpenetrate(clutter):
    data = _settled_data(clutter)
    bodies = set(clutter.body_ids.values())
    for c in data.contact[: data.ncon]:
        pair = {clutter.model.geom_bodyid[c.geom[0]], clutter.model.geom_bodyid[c.geom[1]]}
        if pair & bodies:
            assert c.dist > -3e-3, f"penetration {c.dist * 1000:.1f} mm"


def test_scene_holds_names_assets_body_ids_and_a_target(clutter):
    assert len(clutter.objects) == 8 == len(set(clutter.objects))
    assert clutter.target in clutter.objects
    for name in clutter.objects:
        assert clutter.model.body(clutter.body_ids[name]).name == name
        assert clutter.assets[name].name in name
    assert clutter.model.camera("scene").id == 0
    assert clutter.model.camera("panda/wrist").id > 0
    assert mujoco.mj_name2id(clutter.model, mujoco.mjtObj.mjOBJ_KEY, INITIAL_KEY) >= 0


def test_same_seed_same_scene_other_seed_other_scene():
    config = SceneConfig(n_objects=4, with_robot=False, camera=SMALL_CAMERA)
    a = build_scene(config, np.random.default_rng(5))
    b = build_scene(config, np.random.default_rng(5))
    c = build_scene(config, np.random.default_rng(6))
    assert a.objects == b.objects
    np.testing.assert_array_equal(a.model.key_qpos, b.model.key_qpos)
    assert a.model.key_qpos.shape != c.model.key_qpos.shape or not np.array_equal(
        a.model.key_qpos, c.model.key_qpos
    )


def test_lying_objects_rest_on_a_face():
    config = SceneConfig(
        n_objects=4,
        objects=[make_object("box", 3), make_object("lblock", 4)],
        with_robot=False,
        lying_prob=1.0,
        camera=SMALL_CAMERA,
    )
    scene = build_scene(config, np.random.default_rng(2))
    data = _settled_data(scene)
    for name in scene.objects:
        R = data.xmat[scene.body_ids[name]].reshape(3, 3)
        # The object's z axis lies flat (tipped over) and one of its axes points straight up.
        assert abs(R[2, 2]) < 0.1, name
        assert np.max(np.abs(R[2])) > 0.99, name


def test_every_settled_object_is_narrow_enough_for_the_gripper():
    # Lying wherever allowed, the case that used to lay wide boxes flat.
    config = SceneConfig(n_objects=6, with_robot=False, lying_prob=1.0, camera=SMALL_CAMERA)
    widths = []
    for seed in range(6):
        scene = build_scene(config, np.random.default_rng(100 + seed))
        data = _settled_data(scene)
        for name in scene.objects:
            width = grasp_width(_world_points(scene, data, name)[:, :2])
            widths.append(width)
            # Settling may tilt an object a little; 5 mm of slack stays inside the 8 cm opening.
            assert width < GRASP_WIDTH_MAX + 0.005, (seed, name, width)
    assert len(widths) == 36


def test_object_graspable_only_lying_is_laid_on_its_side():
    # 9 x 9 cm upright (too wide to grasp); on a side its footprint is 9 x 4 cm.
    config = SceneConfig(
        n_objects=1,
        objects=[_box_asset("slab", (0.09, 0.09, 0.04))],
        with_robot=False,
        lying_prob=0.0,
        camera=SMALL_CAMERA,
    )
    scene = build_scene(config, np.random.default_rng(0))
    data = _settled_data(scene)
    (name,) = scene.objects
    assert abs(data.xmat[scene.body_ids[name]].reshape(3, 3)[2, 2]) < 0.1  # z axis lies flat
    assert grasp_width(_world_points(scene, data, name)[:, :2]) == pytest.approx(0.04, abs=0.003)


def test_grasp_width_is_the_narrowest_extent_over_all_directions():
    square = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.05], [0.0, 0.05]])
    c, s = np.cos(0.7), np.sin(0.7)
    assert grasp_width(square @ np.array([[c, s], [-s, c]])) == pytest.approx(0.05)
    assert grasp_width(np.array([[0.0, 0.0], [0.1, 0.1], [0.2, 0.2]])) == pytest.approx(0.0)


def test_lights_and_camera_are_randomised_within_their_config():
    lights = LightConfig(count=(2, 3), intensity=(0.5, 0.6))
    camera = dataclasses.replace(SMALL_CAMERA, eye_jitter=0.05, target_jitter=0.02)
    config = SceneConfig(n_objects=1, with_robot=False, lights=lights, camera=camera)
    eyes = []
    for seed in range(3):
        scene = build_scene(config, np.random.default_rng(seed))
        assert 2 <= scene.model.nlight <= 3
        assert 0.5 <= scene.model.light_diffuse[:, 0].sum() <= 0.6
        assert not scene.model.light_castshadow.any()  # shadows are off by default
        eye = np.asarray(scene.meta["camera_eye"])
        assert np.all(np.abs(eye - np.asarray(camera.eye)) <= 0.05 + 1e-9)
        eyes.append(eye)
    assert np.ptp(np.array(eyes), axis=0).max() > 1e-3
    shadowed = build_scene(dataclasses.replace(config, shadows=True), np.random.default_rng(0))
    assert shadowed.model.light_castshadow.all()


def test_footprint_overlap_test_separates_and_detects():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert polygons_overlap(square, square + 0.5)
    assert not polygons_overlap(square, square + [1.1, 0.0])
    assert polygons_overlap(square, square + [1.05, 0.0], gap=0.1)


def test_mesh_too_large_for_the_table_is_a_clear_asset_error():
    config = SceneConfig(n_objects=1, objects=[_box_asset("slab", (0.8, 0.6, 0.05))])
    with pytest.raises(AssetError, match="too large for the table"):
        build_scene(config, np.random.default_rng(0))


@pytest.mark.parametrize(
    "config, message",
    [
        (SceneConfig(n_objects=-1), "n_objects must be an integer >= 0, got -1"),
        (SceneConfig(n_objects=0, target_visible=(0.2, 0.5)), "needs a target"),
        (SceneConfig(target_visible=(0.6, 0.2)), "target_visible"),
        (SceneConfig(camera=CameraConfig(width=0)), "camera"),
        (SceneConfig(camera=CameraConfig(width=100_000)), r"camera.width .* in 16..4096"),
        (SceneConfig(camera=CameraConfig(height=64.5)), "camera.height must be an integer"),
        (SceneConfig(camera=CameraConfig(fovy_deg=float("nan"))), "camera.fovy_deg"),
        (SceneConfig(lights=LightConfig(count=(3, 1))), "lights.count max"),
        (SceneConfig(camera=CameraConfig(eye=(float("nan"), 0.0, 0.5))), "camera.eye must be 3"),
        (SceneConfig(camera=CameraConfig(eye=(0.53, 0.0, 0.0))), "too close to its target"),
        (SceneConfig(camera=CameraConfig(eye_jitter=-0.1)), "eye_jitter"),
        (SceneConfig(lights=LightConfig(intensity=(np.nan, np.nan))), "lights.intensity"),
        (SceneConfig(lights=LightConfig(intensity=(0.8, 0.2))), "min <= max"),
        (SceneConfig(lights=LightConfig(elevation_deg=(40.0, 120.0))), "elevation_deg"),
        (SceneConfig(lights=LightConfig(ambient=np.inf)), "lights.ambient"),
        (SceneConfig(lying_prob=5), r"lying_prob must be a probability.*\[0.0, 1.0\]"),
        (SceneConfig(settle_time=-1), "settle_time must be a time"),
        (SceneConfig(settle_time=float("nan")), "settle_time"),
        (SceneConfig(settle_tol=0.0), "settle_tol"),
        (SceneConfig(drop_height=-1), "drop_height must be a height"),
        (SceneConfig(table_size=(float("nan"), 1.2)), "table_size must be 2 finite"),
        (SceneConfig(max_attempts=0), "max_attempts"),
        (SceneConfig(objects=[]), "empty"),
    ],
)
def test_bad_config_raises_scene_error_saying_what_is_wrong(config, message):
    with pytest.raises(SceneError, match=message):
        build_scene(config, np.random.default_rng(0))


def test_too_many_objects_raise_placement_error():
    config = SceneConfig(
        n_objects=40,
        objects=[_box_asset("crate", (0.15, 0.15, 0.1))],
        with_robot=False,
        max_attempts=1,
    )
    with pytest.raises(SceneError, match="could not place 40 objects"):
        build_scene(config, np.random.default_rng(0))


def test_presets_are_configs_and_unknown_names_list_the_valid_ones():
    assert PRESETS["single"] is SINGLE and SINGLE.n_objects == 1
    assert HEAVY_OCCLUSION.target_visible is not None
    assert get_preset("Heavy-Occlusion") is HEAVY_OCCLUSION
    with pytest.raises(UnknownNameError, match="clutter, heavy_occlusion, single"):
        get_preset("crowded")


def test_saved_mjcf_reloads_in_plain_mujoco_with_the_same_poses(clutter, tmp_path):
    path = save_scene(clutter, tmp_path / "scene.xml")
    assert (tmp_path / "assets").is_dir() and any((tmp_path / "assets").glob("*.png"))
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    reference = _settled_data(clutter)
    no_key = mujoco.MjData(model)
    mujoco.mj_forward(model, no_key)  # the bodies' own pos/quat are the settled poses too
    for name in clutter.objects:
        b, b0 = model.body(name).id, clutter.body_ids[name]
        np.testing.assert_allclose(data.xpos[b], reference.xpos[b0], atol=1e-5)
        np.testing.assert_allclose(data.xquat[b], reference.xquat[b0], atol=1e-5)
        np.testing.assert_allclose(no_key.xpos[b], reference.xpos[b0], atol=1e-5)
    np.testing.assert_array_equal(model.tex_data, clutter.model.tex_data)
    again = save_scene(clutter, tmp_path / "again" / "scene.xml")
    assert again.read_bytes() == path.read_bytes()
