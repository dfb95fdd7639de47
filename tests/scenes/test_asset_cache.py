"""Asset caches: meshes and textures through MuJoCo's cache compile to the same model as
inline arrays; loaded objects are kept per process and a changed file is loaded anew."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import trimesh

from scenes.asset import add_object, mesh_cache_dir
from scenes.builder import CameraConfig, SceneConfig, build_scene
from scenes.importer import CACHE_SIZE, load_object
from scenes.mjcf_io import save_scene
from scenes.procedural import make_object
from scenes.stage import build_stage


@pytest.fixture
def cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path / "cache"


# Where a mesh or texture file's path is recorded: the only fields a file may change; and a
# PNG texture's colour space, which compiles from the file to LINEAR where an in-memory
# texture keeps AUTO (both drawn as linear: the images are compared instead).
_PATH_FIELDS = {
    "paths", "npaths", "mesh_pathadr", "tex_pathadr", "tex_contenttypeadr", "narena", "nbuffer",
    "tex_colorspace",
}  # fmt: skip


def _model_bytes(model: mujoco.MjModel) -> bytes:
    """Every field of the model but the file paths, as bytes."""
    out = []
    for name in sorted(dir(model)):
        if name.startswith("_") or name in _PATH_FIELDS:
            continue
        value = getattr(model, name)
        if isinstance(value, np.ndarray):
            out.append(name.encode() + value.tobytes())
        elif isinstance(value, int | float):
            out.append(f"{name}={value!r}".encode())
    return b"|".join(out)


def _compiled(assets) -> mujoco.MjModel:
    config = SceneConfig(n_objects=1, with_robot=False, camera=CameraConfig(width=64, height=48))
    spec = build_stage(config, np.random.default_rng(0)).spec.copy()
    for i, asset in enumerate(assets):
        add_object(spec, asset, f"obj{i}", pos=(0.4 + 0.1 * i, 0.0, 0.1))
    return spec.compile()


def test_file_collision_meshes_compile_to_the_model_inline_vertices_give(cache_home):
    procedural = [make_object(f, 3) for f in ("mug", "bottle", "lblock")]
    procedural.append(make_object("box", 3, textured=False))
    imported = [dataclasses.replace(a, source=f"/objects/{a.name}") for a in procedural]
    inline = _compiled(procedural)
    from_files = _compiled(imported)
    again = _compiled(imported)  # served from MuJoCo's mesh cache this time
    n_meshes = sum(len(a.visual) + len(a.collision) for a in imported)
    assert len(list(mesh_cache_dir().glob("*.msh"))) == n_meshes
    assert not any(mesh_cache_dir().glob("*.tmp"))
    assert _model_bytes(from_files) == _model_bytes(inline)
    assert _model_bytes(again) == _model_bytes(inline)
    n_textures = sum(vm.texture is not None for a in imported for vm in a.visual)
    assert n_textures and len(list(mesh_cache_dir().glob("*.png"))) == n_textures
    np.testing.assert_array_equal(from_files.tex_data, inline.tex_data)
    np.testing.assert_array_equal(_image(from_files), _image(inline))


def _image(model: mujoco.MjModel) -> np.ndarray:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 48, 64) as renderer:
        renderer.update_scene(data, 0)
        return renderer.render().copy()


def test_a_removed_cache_file_is_written_again(cache_home):
    asset = dataclasses.replace(make_object("box", 5), source="/objects/box")
    first = _model_bytes(_compiled([asset]))
    for f in mesh_cache_dir().glob("*.msh"):
        f.unlink()
    assert _model_bytes(_compiled([asset])) == first
    assert any(mesh_cache_dir().glob("*.msh"))


def test_saved_scene_holds_cached_meshes_inline_and_textures_beside_it(cache_home, tmp_path):
    assets = tuple(
        dataclasses.replace(make_object(f, 2), source=f"/objects/{f}") for f in ("box", "cylinder")
    )
    config = SceneConfig(
        n_objects=2, objects=assets, with_robot=False, camera=CameraConfig(width=64, height=48)
    )
    scene = build_scene(config, np.random.default_rng(4))
    assert any(m.file for m in scene.spec.meshes)  # built from the cache files
    path = save_scene(scene, tmp_path / "out" / "scene.xml")
    assert ".msh" not in path.read_text()
    assert any(t.file for t in scene.spec.textures)  # textures from the cache's PNG files
    assert str(mesh_cache_dir()) not in path.read_text()  # the saved scene needs no cache
    reloaded = mujoco.MjModel.from_xml_path(str(path))
    np.testing.assert_array_equal(reloaded.tex_data, scene.model.tex_data)
    # XML holds floats to about 7 digits, inline vertices as before.
    np.testing.assert_allclose(reloaded.mesh_vert, scene.model.mesh_vert, atol=1e-6)
    np.testing.assert_allclose(reloaded.body_mass, scene.model.body_mass, rtol=1e-5)


def _write_box(path, size) -> None:
    trimesh.creation.box(size).export(path)


def test_a_loaded_object_is_kept_and_a_changed_file_loaded_anew(tmp_path):
    path = tmp_path / "box.obj"
    _write_box(path, (0.05, 0.04, 0.03))
    first = load_object(path)
    assert load_object(path) is first  # kept: the same asset, its per-asset caches hot
    assert load_object(path, name="other") is not first  # another input, another entry
    _write_box(path, (0.08, 0.04, 0.03))  # another size on disk: a new mtime and size
    changed = load_object(path)
    assert changed is not first
    np.testing.assert_allclose(changed.extents, [0.08, 0.04, 0.03], atol=1e-9)
    np.testing.assert_allclose(first.extents, [0.05, 0.04, 0.03], atol=1e-9)


def test_the_object_cache_is_bounded(tmp_path):
    paths = []
    for i in range(CACHE_SIZE + 2):  # one folder each: a file beside it is part of its key
        (tmp_path / f"o{i}").mkdir()
        paths.append(tmp_path / f"o{i}" / "box.obj")
        _write_box(paths[-1], (0.03 + 0.001 * i, 0.04, 0.03))
    first = load_object(paths[0])
    assert load_object(paths[0]) is first
    for p in paths[1:]:
        load_object(p)
    assert load_object(paths[0]) is not first  # evicted, least recently used first


def test_cached_asset_arrays_are_read_only():
    asset = make_object("mug", 1)
    assert asset.model_points is asset.model_points
    with pytest.raises(ValueError):
        asset.model_points[0, 0] = 1.0
    with pytest.raises(ValueError):
        asset.extents[0] = 1.0


def test_a_model_without_textures_steps_as_the_textured_one():
    asset = make_object("box", 8)  # textured
    assert any(vm.texture is not None for vm in asset.visual)
    config = SceneConfig(n_objects=1, with_robot=False, camera=CameraConfig(width=64, height=48))
    stage = build_stage(config, np.random.default_rng(0))
    models = []
    for textures in (True, False):
        spec = stage.spec.copy()
        add_object(spec, asset, "obj0", pos=(0.5, 0.0, 0.05), textures=textures)
        models.append(spec.compile())
    textured, plain = models
    assert plain.ntex < textured.ntex
    for name in ("body_mass", "body_inertia", "geom_size", "geom_group", "mesh_vert"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(textured, name))
    datas = [mujoco.MjData(m) for m in models]
    for m, d in zip(models, datas, strict=True):
        mujoco.mj_step(m, d, nstep=200)
    np.testing.assert_array_equal(datas[0].qpos, datas[1].qpos)
