"""Procedural objects: determinism, geometry, physics on a plane, texture orientation."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import trimesh

from scenes.asset import ObjectAsset, VisualMesh, add_object
from scenes.exceptions import InvalidValueError, UnknownNameError
from scenes.procedural import (
    DENSITY_RANGE,
    FAMILIES,
    SYMMETRIC,
    TEST_SEEDS,
    TRAIN_SEEDS,
    make_object,
    sample_object,
)
from scenes.textures import label_texture
from sim.object_view import ObjectViewRenderer

CONCAVE = ("mug", "bowl", "cup", "lblock")


def settle_on_plane(
    asset: ObjectAsset,
    seconds: float = 1.0,
    drop: float = 0.02,
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
):
    """Drop `asset` (its box bottom `drop` metres up) onto a plane; return (model, data)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1])
    lift = drop + 0.5 * np.linalg.norm(asset.extents) if quat[0] != 1.0 else drop - asset.box_min[2]
    add_object(spec, asset, "obj", pos=(0.0, 0.0, lift), quat=quat)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=int(round(seconds / model.opt.timestep)))
    return model, data


def lowest_point_z(asset: ObjectAsset, data: mujoco.MjData) -> float:
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, data.qpos[3:7])
    return float((asset.model_points @ R.reshape(3, 3).T + data.qpos[:3])[:, 2].min())


def welded(mesh: VisualMesh) -> trimesh.Trimesh:
    """The geometry of a visual mesh with its uv-seam duplicate vertices merged."""
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    m.merge_vertices()
    return m


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_settles_on_a_plane(family):
    asset = make_object(family, 11)
    model, data = settle_on_plane(asset)
    assert np.linalg.norm(data.qvel[:3]) < 0.01, "still moving after 1 s"
    assert np.linalg.norm(data.qvel[3:6]) < 0.1, "still rotating after 1 s"
    assert lowest_point_z(asset, data) > -0.004, "sank through the plane"
    assert np.linalg.norm(data.qpos[:2]) < 0.05, "slid or jumped away"
    assert data.qpos[2] < 0.25, "exploded upwards"


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_comes_to_rest_from_a_tilted_drop(family):
    asset = make_object(family, 21)
    q = np.random.default_rng(FAMILIES.index(family)).normal(size=4)
    model, data = settle_on_plane(asset, seconds=3.0, quat=tuple(q / np.linalg.norm(q)))
    assert np.linalg.norm(data.qvel[:3]) < 0.01 and np.linalg.norm(data.qvel[3:6]) < 0.1
    assert lowest_point_z(asset, data) > -0.004
    assert np.linalg.norm(data.qpos[:2]) < 0.15


@pytest.mark.parametrize("family", FAMILIES)
def test_make_object_is_deterministic_and_seeds_differ(family):
    a, b, c = make_object(family, 3), make_object(family, 3), make_object(family, 4)
    assert a.name == f"{family}_3" and a.source == f"procedural:{family}:3"
    assert np.array_equal(a.visual[0].vertices, b.visual[0].vertices)
    assert np.array_equal(a.visual[0].texture, b.visual[0].texture)
    assert a.mass == b.mass
    assert not np.allclose(a.extents, c.extents)
    assert not np.array_equal(a.visual[0].texture, c.visual[0].texture)


@pytest.mark.parametrize("family", FAMILIES)
def test_geometry_is_watertight_centred_graspable_and_sized(family):
    for seed in range(6):
        asset = make_object(family, seed)
        mesh = welded(asset.visual[0])
        assert mesh.is_watertight and mesh.is_winding_consistent, (family, seed)
        assert mesh.volume > 0, "faces must point outwards"
        np.testing.assert_allclose(asset.box_min, -asset.box_max, atol=1e-12)
        assert min(asset.extents[:2]) < 0.075, "no width fits the 8 cm gripper"
        assert 0.03 <= asset.extents[2] <= 0.20, asset.extents
        density = asset.mass / mesh.volume
        assert DENSITY_RANGE[0] <= density <= DENSITY_RANGE[1]


@pytest.mark.parametrize("family", FAMILIES)
def test_collision_parts_are_few_and_inside_the_visual_box(family):
    asset = make_object(family, 5)
    assert 1 <= len(asset.collision) <= 16
    if family in CONCAVE:
        assert len(asset.collision) > 1, "a concave object needs a decomposition"
    for part in asset.collision:
        assert (part >= asset.box_min - 1e-3).all() and (part <= asset.box_max + 1e-3).all()


def test_concave_decomposition_leaves_the_cavity_open():
    """A point in the middle of a mug or bowl cavity lies in no collision part's hull."""
    from scipy.spatial import ConvexHull

    for family in ("mug", "bowl", "cup"):
        asset = make_object(family, 2)
        centre = np.array([0.0, 0.0, 0.5 * asset.box_max[2]])
        if family == "mug":  # the cup's axis, not the box centre (the handle shifts it)
            centre[0] = asset.collision[0][:, 0].mean()
        for part in asset.collision:
            planes = ConvexHull(part).equations  # outward normals n, offsets b: n.x + b <= 0
            assert (planes[:, :3] @ centre + planes[:, 3] > 0).any(), family


def test_symmetry_flags_follow_geometry():
    assert set(SYMMETRIC) == set(FAMILIES)
    for family in ("cylinder", "bowl", "capsule"):
        assert make_object(family, 0).symmetric
    for family in ("box", "mug", "lblock"):
        assert not make_object(family, 0).symmetric


def test_textureless_variant_has_no_texture_and_same_geometry():
    for family in FAMILIES:
        plain, textured = make_object(family, 9, textured=False), make_object(family, 9)
        assert not plain.textured and plain.visual[0].texture is None and plain.visual[0].uv is None
        assert textured.textured and textured.visual[0].texture.dtype == np.uint8
        assert np.array_equal(plain.visual[0].vertices, textured.visual[0].vertices)
        assert plain.mass == textured.mass


def test_train_and_test_seeds_never_overlap_and_sampling_respects_the_split():
    assert TRAIN_SEEDS.stop <= TEST_SEEDS.start
    rng = np.random.default_rng(0)
    for split, seeds in (("train", TRAIN_SEEDS), ("test", TEST_SEEDS)):
        for _ in range(10):
            asset = sample_object(rng, split)
            assert int(asset.source.rsplit(":", 1)[1]) in seeds
    a = sample_object(np.random.default_rng(1), "test", families=("mug",))
    b = sample_object(np.random.default_rng(1), "test", families=("mug",))
    assert a.name == b.name and a.name.startswith("mug_") and a.textured == b.textured
    flags = [sample_object(rng, "train", families=("box",)).textured for _ in range(40)]
    assert 20 <= sum(flags) < 40, "about 80% textured by default"


def test_unknown_names_raise_with_the_valid_ones():
    with pytest.raises(UnknownNameError, match="family 'teapot'.*bottle"):
        make_object("teapot", 0)
    with pytest.raises(UnknownNameError, match="split 'val'"):
        sample_object(np.random.default_rng(0), "val")
    with pytest.raises(UnknownNameError):
        sample_object(np.random.default_rng(0), families=("box", "teapot"))


@pytest.mark.parametrize("seed", [-1, float("nan"), 1.7, 2.0, True, "3", None])
def test_seed_that_is_not_an_integer_at_least_zero_is_refused(seed):
    with pytest.raises(InvalidValueError, match="seed must be an integer >= 0") as err:
        make_object("box", seed)
    assert isinstance(err.value, ValueError)


def test_numpy_integer_seed_gives_the_same_object_as_the_int():
    a, b = make_object("box", np.int64(3)), make_object("box", 3)
    assert a.name == b.name == "box_3" and type(a.meta["seed"]) is int
    np.testing.assert_array_equal(a.visual[0].vertices, b.visual[0].vertices)


def test_label_textures_are_rgb_uint8_and_differ_by_rng():
    a = label_texture(np.random.default_rng(0), 128)
    b = label_texture(np.random.default_rng(1), 128)
    assert a.shape == (128, 128, 3) and a.dtype == np.uint8
    assert not np.array_equal(a, b)
    assert a.std() > 10, "a label needs visible structure"


@pytest.mark.parametrize("family", ["box", "cylinder"])
def test_label_reads_upright_and_unmirrored_from_outside(family):
    """Texture red grows to the image's right, green towards its top; seen from the side with
    an upright camera, red must grow to the right and green upwards in the render too."""
    asset = make_object(family, 1)
    h, w = asset.visual[0].texture.shape[:2]
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    tex = np.zeros((h, w, 3), np.uint8)
    tex[..., 0] = (255 * cols / (w - 1)).astype(np.uint8)
    tex[..., 1] = (255 * (1 - rows / (h - 1))).astype(np.uint8)
    tex[..., 2] = 128
    vm = asset.visual[0]
    probe = ObjectAsset(
        name="probe",
        visual=(VisualMesh(vm.vertices, vm.faces, uv=vm.uv, texture=tex),),
        collision=asset.collision,
        mass=asset.mass,
    )
    # An upright camera on the horizontal direction d, away from the cylinder's uv seam at +x.
    # OpenCV axes: image right = z x d, image down = -z, forward = -d.
    d = np.array([1.0, 0.0, 0.0] if family == "box" else [0.0, 1.0, 0.0])
    T_obj_cam = np.eye(4)
    T_obj_cam[:3, :3] = np.stack([np.cross([0.0, 0.0, 1.0], d), [0.0, 0.0, -1.0], -d], axis=1)
    T_obj_cam[:3, 3] = 0.6 * d
    with ObjectViewRenderer(probe, 96, 96, fovy_deg=30, light_dir=None) as renderer:
        view = renderer.render(np.linalg.inv(T_obj_cam))
    # The central part of the facing side (away from silhouette edges and the caps).
    v, u = np.nonzero(view.mask)
    keep = (np.abs(u - u.mean()) < 0.3 * np.ptp(u)) & (np.abs(v - v.mean()) < 0.3 * np.ptp(v))
    rgb = view.rgb[v[keep], u[keep]].astype(float)
    assert np.corrcoef(u[keep], rgb[:, 0])[0, 1] > 0.5, "label is mirrored"
    assert np.corrcoef(v[keep], rgb[:, 1])[0, 1] < -0.5, "label is upside down"
