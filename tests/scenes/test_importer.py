"""Object import: the development objects, MuJoCo models written here, bare mesh files."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh
from PIL import Image

from geometry import opencv_to_mujoco, quat_from_matrix
from scenes.asset import add_object
from scenes.exceptions import AssetError
from scenes.importer import DEFAULT_DENSITY, load_object, load_objects
from sim.object_view import ObjectViewRenderer
from sim.render import make_renderer

DEV = Path(__file__).resolve().parents[2] / ".." / "shared" / "assets" / "objects_dev"
DEV_OBJECTS = (
    sorted(p.name for p in DEV.iterdir() if (p / "model.xml").is_file()) if DEV.is_dir() else []
)
needs_dev = pytest.mark.skipif(not DEV_OBJECTS, reason=f"development objects absent: {DEV}")
dev_params = DEV_OBJECTS or [pytest.param("none", marks=needs_dev)]


def settle_on_plane(asset, seconds: float = 1.5):
    """Drop `asset` 1 cm onto a plane in its model orientation; return (model, data) after."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1])
    add_object(spec, asset, "obj", pos=(0.0, 0.0, 0.01 - asset.box_min[2]))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=int(round(seconds / model.opt.timestep)))
    return model, data


def camera_looking_at_box(asset, direction=(0.6, 0.5, 0.55)) -> np.ndarray:
    """T_obj_cam [4, 4] (OpenCV axes) of an upright camera that frames the object's box."""
    centre = 0.5 * (asset.box_min + asset.box_max)
    d = np.asarray(direction) / np.linalg.norm(direction)
    eye = centre + 2.2 * np.linalg.norm(asset.extents) * d
    z = (centre - eye) / np.linalg.norm(centre - eye)
    x = np.cross(z, [0.0, 0.0, -1.0])  # image down is world down
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def render_model_xml(xml: Path, T_obj_cam: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's own render (rgb, mask) of a model.xml, camera given in the object body frame,
    lit like ObjectViewRenderer with light_dir=None (headlight only)."""
    spec = mujoco.MjSpec.from_file(str(xml))
    spec.visual.headlight.ambient = [0.35] * 3
    spec.visual.headlight.diffuse = [0.45] * 3
    spec.stat.extent = 1.0
    spec.visual.map.znear, spec.visual.map.zfar = 0.005, 20.0
    probe = spec.compile()
    data = mujoco.MjData(probe)
    mujoco.mj_kinematics(probe, data)
    body = next(int(probe.jnt_bodyid[j]) for j in range(probe.njnt) if probe.jnt_type[j] == 0)
    T_world_body = np.eye(4)
    T_world_body[:3, :3] = data.xmat[body].reshape(3, 3)
    T_world_body[:3, 3] = data.xpos[body]
    T_world_cam = T_world_body @ T_obj_cam
    quat = quat_from_matrix(opencv_to_mujoco(T_world_cam[:3, :3]))
    spec.worldbody.add_camera(
        name="probe", pos=T_world_cam[:3, 3].tolist(), quat=quat.tolist(), fovy=30.0
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    renderer = make_renderer(model, size, size)
    try:
        renderer.update_scene(data, camera="probe")
        rgb = renderer.render().copy()
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera="probe")
        mask = renderer.render() < 0.99 * model.vis.map.zfar
    finally:
        renderer.close()
    rgb[~mask] = 0
    return rgb, mask


# --- the development objects -----------------------------------------------------------------


@pytest.mark.parametrize("name", dev_params)
def test_dev_object_imports_settles_and_renders(name):
    folder = DEV / name
    source = json.loads((folder / "SOURCE.json").read_text())
    asset = load_object(folder)
    assert asset.textured == source["textured"]
    assert asset.textured == any(m.texture is not None for m in asset.visual)
    if "mass_kg" in source:
        assert asset.mass == pytest.approx(source["mass_kg"], rel=1e-3)
    if "extents_mesh" in source:
        np.testing.assert_allclose(asset.extents, source["extents_mesh"], atol=1e-3)
    model, data = settle_on_plane(asset)
    assert np.linalg.norm(data.qvel[:3]) < 0.01, "still moving"
    assert np.linalg.norm(data.qvel[3:6]) < 0.2, "still rotating"
    R = data.xmat[1].reshape(3, 3)
    lowest = (asset.model_points @ R.T + data.xpos[1])[:, 2].min()
    assert -0.004 < lowest < 0.01, "sank through or floats above the plane"
    with ObjectViewRenderer(asset, 64, 64) as renderer:
        view = renderer.render(np.linalg.inv(camera_looking_at_box(asset)))
    assert view.mask.sum() > 100
    assert view.rgb[view.mask].mean() > 20, "object renders black"


@pytest.mark.parametrize(
    "name",
    [
        n
        for n in (
            "robosuite_can",  # one geom both visual and collision, nested body, texuniform
            "ycb_003_cracker_box",  # .msh visual mesh re-centred by geom pos
            "gso_Diamond_Visions_Scissors_Red",  # geom classes, meshdir/texturedir, OBJ uv
            "gso_android_toy",  # flat material colour
        )
        if n in DEV_OBJECTS
    ]
    or [pytest.param("none", marks=needs_dev)],
)
def test_dev_object_renders_like_mujoco_renders_its_model_xml(name):
    """Frame, uv orientation, texture repeat and colour all survive the import."""
    asset = load_object(DEV / name)
    T_obj_cam = camera_looking_at_box(asset)
    ref_rgb, ref_mask = render_model_xml(DEV / name / "model.xml", T_obj_cam, 96)
    with ObjectViewRenderer(asset, 96, 96, fovy_deg=30.0, light_dir=None) as renderer:
        view = renderer.render(np.linalg.inv(T_obj_cam))
    iou = (ref_mask & view.mask).sum() / (ref_mask | view.mask).sum()
    assert iou > 0.98
    both = ref_mask & view.mask
    assert np.abs(ref_rgb[both].astype(int) - view.rgb[both].astype(int)).mean() < 3.0


@needs_dev
def test_load_objects_reads_every_dev_object_in_name_order():
    assets = load_objects(DEV)
    assert len(assets) == len(DEV_OBJECTS)
    assert [Path(a.source).name for a in assets] == DEV_OBJECTS


@needs_dev
def test_cans_are_symmetric_and_boxes_are_not():
    assert load_object(DEV / "ycb_005_tomato_soup_can").symmetric
    assert not load_object(DEV / "ycb_003_cracker_box").symmetric


@needs_dev
def test_a_texuniform_pattern_or_a_flat_colour_is_a_uniform_look_and_a_label_is_not():
    assert load_object(DEV / "robosuite_lemon").uniform_look  # texuniform="true"
    assert load_object(DEV / "robosuite_can").uniform_look
    assert load_object(DEV / "gso_honey_dipper").uniform_look  # no texture: flat colour
    assert not load_object(DEV / "robosuite_cereal").uniform_look  # texuniform="false"
    assert not load_object(DEV / "ycb_005_tomato_soup_can").uniform_look  # a label


# --- MuJoCo models written here ---------------------------------------------------------------

PRIMITIVES_XML = """
<mujoco>
  <default>
    <default class="vis"><geom group="2" contype="0" conaffinity="0" density="0"/></default>
    <default class="col"><geom group="3" density="400"/></default>
  </default>
  <worldbody>
    <body name="thing" pos="0.3 0.2 0.5" euler="0 0 30">
      <freejoint/>
      <geom class="vis" type="box" size="0.03 0.02 0.04" rgba="0.8 0.1 0.1 1"/>
      <body name="inner" pos="0 0 0.05">
        <geom class="vis" type="sphere" size="0.015" rgba="0.1 0.8 0.1 1"/>
        <geom class="col" type="sphere" size="0.015"/>
        <site name="top" pos="0 0 0.02"/>
      </body>
      <geom class="col" type="box" size="0.03 0.02 0.04"/>
      <geom class="col" type="cylinder" size="0.01 0.01" pos="0 0 -0.05"/>
      <geom class="col" type="capsule" size="0.005 0.01" pos="0.035 0 0" euler="90 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_primitive_geoms_and_nested_bodies_import_in_the_body_frame(tmp_path):
    (tmp_path / "model.xml").write_text(PRIMITIVES_XML)
    asset = load_object(tmp_path, name="thing")
    assert asset.name == "thing" and not asset.textured and not asset.symmetric
    assert len(asset.visual) == 2 and len(asset.collision) == 4
    # The box is centred on the body frame, the sphere 5 cm above it; world pose ignored.
    np.testing.assert_allclose(asset.visual[0].vertices.min(0), [-0.03, -0.02, -0.04], atol=1e-9)
    np.testing.assert_allclose(asset.visual[1].vertices.mean(0), [0.0, 0.0, 0.05], atol=1e-3)
    model = mujoco.MjModel.from_xml_string(PRIMITIVES_XML)
    assert asset.mass == pytest.approx(model.body_subtreemass[1])
    _, data = settle_on_plane(asset)
    assert np.linalg.norm(data.qvel) < 0.05


def test_two_free_bodies_are_refused(tmp_path):
    body = '<body><freejoint/><geom type="box" size=".02 .02 .02"/></body>'
    (tmp_path / "model.xml").write_text(f"<mujoco><worldbody>{body}{body}</worldbody></mujoco>")
    with pytest.raises(AssetError, match="2 bodies have a free joint"):
        load_object(tmp_path)


# --- bare mesh files ---------------------------------------------------------------------------


def textured_box(extents=(0.06, 0.04, 0.1)) -> trimesh.Trimesh:
    """A box with its own vertices per face and a planar uv, textured with a colour ramp."""
    box = trimesh.creation.box(extents=extents)
    box = trimesh.Trimesh(box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(-1, 3))
    lo, hi = box.vertices.min(0), box.vertices.max(0)
    uv = (box.vertices[:, [0, 2]] - lo[[0, 2]]) / (hi - lo)[[0, 2]]
    ramp = np.zeros((32, 48, 3), np.uint8)
    ramp[..., 0] = np.linspace(0, 255, 48).astype(np.uint8)
    ramp[..., 1] = np.linspace(255, 0, 32).astype(np.uint8)[:, None]
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(ramp))
    return box


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_textured_mesh_file_round_trips(tmp_path, suffix):
    box = textured_box()
    path = tmp_path / f"box{suffix}"
    box.export(path)
    asset = load_object(path)
    assert asset.textured and asset.name == "box" and len(asset.collision) == 1
    np.testing.assert_allclose(asset.extents, [0.06, 0.04, 0.1], atol=1e-6)
    np.testing.assert_array_equal(asset.visual[0].texture, np.asarray(box.visual.material.image))
    # Every (position, uv) pair of the file comes back (order and duplicates aside).
    want = {
        tuple(np.round(np.r_[p, t], 5)) for p, t in zip(box.vertices, box.visual.uv, strict=True)
    }
    got = {
        tuple(np.round(np.r_[p, t], 5))
        for p, t in zip(asset.visual[0].vertices, asset.visual[0].uv, strict=True)
    }
    assert got == want
    assert asset.mass == pytest.approx(DEFAULT_DENSITY * 0.06 * 0.04 * 0.1, rel=1e-6)


@pytest.mark.parametrize("suffix", [".stl", ".ply"])
def test_untextured_mesh_file_round_trips(tmp_path, suffix):
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.08, sections=24)
    mesh.visual.vertex_colors = [200, 40, 40, 255]
    mesh.export(tmp_path / f"can{suffix}")
    asset = load_object(tmp_path / f"can{suffix}")
    assert not asset.textured and asset.visual[0].texture is None
    np.testing.assert_allclose(asset.extents, [0.06, 0.06, 0.08], atol=1e-6)
    assert asset.mass == pytest.approx(DEFAULT_DENSITY * mesh.volume, rel=1e-6)
    if suffix == ".ply":
        np.testing.assert_allclose(asset.visual[0].rgba, (200 / 255, 40 / 255, 40 / 255, 1.0))
    _, data = settle_on_plane(asset)
    assert np.linalg.norm(data.qvel) < 0.05


def test_ten_metre_object_is_reported_and_scale_fixes_it(tmp_path):
    trimesh.creation.box(extents=(10.0, 4.0, 6.0)).export(tmp_path / "huge.stl")
    with pytest.raises(AssetError, match=r"10 m across.*scale=0\.001.*scale=0\.01"):
        load_object(tmp_path / "huge.stl")
    asset = load_object(tmp_path / "huge.stl", scale=0.01)
    np.testing.assert_allclose(asset.extents, [0.1, 0.04, 0.06], atol=1e-9)
    assert asset.mass == pytest.approx(DEFAULT_DENSITY * 0.1 * 0.04 * 0.06, rel=1e-6)


def test_tiny_object_and_bad_scale_are_refused(tmp_path):
    trimesh.creation.box(extents=(0.004, 0.004, 0.004)).export(tmp_path / "crumb.stl")
    with pytest.raises(AssetError, match="smaller than"):
        load_object(tmp_path / "crumb.stl")
    with pytest.raises(AssetError, match="scale must be a length factor, a finite number > 0"):
        load_object(tmp_path / "crumb.stl", scale=-1.0)


@needs_dev
def test_scale_applies_to_mujoco_objects():
    plain = load_object(DEV / "robosuite_can")
    double = load_object(DEV / "robosuite_can", scale=2.0)
    np.testing.assert_allclose(double.extents, 2 * plain.extents)
    assert double.mass == pytest.approx(8 * plain.mass)


@pytest.mark.parametrize("name", ["junk.obj", "junk.glb", "junk.stl", "junk.ply", "model.xml"])
def test_corrupt_files_raise_asset_error(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(AssetError) as err:
        load_object(tmp_path if name == "model.xml" else path)
    assert "\n" not in str(err.value)


def test_missing_empty_and_faceless_inputs_raise_asset_error(tmp_path):
    with pytest.raises(AssetError, match="no such file"):
        load_object(tmp_path / "absent.obj")
    with pytest.raises(AssetError, match="holds no objects"):
        load_objects(tmp_path)
    with pytest.raises(AssetError, match="no model.xml"):
        load_object(tmp_path)
    trimesh.PointCloud(np.random.default_rng(0).random((50, 3)) * 0.1).export(tmp_path / "pts.ply")
    with pytest.raises(AssetError, match="no triangles"):
        load_object(tmp_path / "pts.ply")
    (tmp_path / "notes.txt").write_text("not a mesh")
    with pytest.raises(AssetError, match="unsupported file type"):
        load_object(tmp_path / "notes.txt")


@pytest.mark.parametrize("line", ["v nan nan nan", "v nan 0 0.05", "v 0.03 inf 0.05"])
def test_obj_with_a_non_finite_vertex_names_it(tmp_path, line):
    path = tmp_path / "box.obj"
    trimesh.creation.box(extents=(0.06, 0.04, 0.1)).export(path)
    lines = path.read_text().splitlines()
    third = [i for i, text in enumerate(lines) if text.startswith("v ")][2]
    lines[third] = line
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(AssetError, match="vertex 2 of mesh .* is NaN/inf"):
        load_object(path)


@pytest.mark.parametrize("suffix", [".glb", ".ply", ".stl"])
def test_binary_mesh_with_a_nan_vertex_is_refused(tmp_path, suffix):
    box = trimesh.creation.box(extents=(0.06, 0.04, 0.1))
    vertices = box.vertices.copy()
    vertices[3] = np.nan
    trimesh.Trimesh(vertices, box.faces, process=False).export(tmp_path / f"box{suffix}")
    with pytest.raises(AssetError, match="is NaN/inf"):
        load_object(tmp_path / f"box{suffix}")


def test_load_objects_takes_mesh_files_and_one_mesh_subfolders(tmp_path):
    trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(tmp_path / "cube.stl")
    (tmp_path / "boxy").mkdir()
    textured_box().export(tmp_path / "boxy" / "mesh.obj")
    (tmp_path / "empty").mkdir()
    assets = load_objects(tmp_path)
    assert [a.name for a in assets] == ["boxy", "cube"]
    assert assets[0].textured and not assets[1].textured
