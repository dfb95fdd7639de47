"""Object symmetries from registered reference views: spins of shapes of revolution, half
turns of boxes, the identity alone for asymmetric shapes; each found one maps the true mesh
onto itself."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from perception.box import Box3D
from perception.exceptions import InvalidInputError
from perception.references import register
from perception.registration import backproject
from perception.symmetry import Symmetry, infer_symmetry, object_symmetries, rotation_about
from perception.types import ReferenceView
from scenes.procedural import make_object

# (family, test-split seed): extents in the comments (cm).
OBJECTS = {
    "capsule": ("capsule", 1000002),  # 7.9 x 4.8 x 4.8, axis x
    "cylinder": ("cylinder", 1000001),  # 6.2 x 6.2 x 12.2, axis z
    "box": ("box", 1000002),  # 4.9 x 12.0 x 7.5: three different extents
    "lblock": ("lblock", 1000002),
    "mug": ("mug", 1000002),
}


def _views(record) -> list[ReferenceView]:
    return [
        ReferenceView(c, d, m, K, T)
        for c, d, m, K, T in zip(
            record.crops, record.depths, record.masks, record.K_crops, record.T_cam_obj, strict=True
        )
    ]


def _points(record) -> np.ndarray:
    """The reference depth back-projected into the object frame (as record_points does)."""
    clouds = []
    for depth, mask, K, T in zip(
        record.depths, record.masks, record.K_crops, record.T_cam_obj, strict=True
    ):
        T_obj_cam = np.linalg.inv(T)
        clouds.append(backproject(depth, K, mask) @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3])
    return np.concatenate(clouds)


@pytest.fixture(scope="module")
def found():
    """name -> (asset, record, symmetries found from 5 reference views)."""
    out = {}
    for name, (family, seed) in OBJECTS.items():
        asset = make_object(family, seed)
        record = register(asset, 5, np.random.default_rng(0), features=())
        S = object_symmetries(_points(record), record.box, views=_views(record))
        out[name] = (asset, record, S)
    return out


def _rotvecs(S: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(S[:, :3, :3]).as_rotvec()


def test_every_found_symmetry_is_rigid_turns_about_the_box_centre_and_identity_comes_first(
    found,
):
    for _, record, S in found.values():
        assert S.ndim == 3 and S.shape[1:] == (4, 4)
        np.testing.assert_array_equal(S[0], np.eye(4))
        R = S[:, :3, :3]
        np.testing.assert_allclose(
            np.einsum("sji,sjk->sik", R, R), np.tile(np.eye(3), (len(S), 1, 1)), atol=1e-9
        )
        c = record.box.center
        np.testing.assert_allclose(
            S[:, :3, :3] @ c + S[:, :3, 3], np.tile(c, (len(S), 1)), atol=1e-9
        )


def test_every_found_symmetry_maps_the_true_mesh_onto_itself(found):
    for asset, _, S in found.values():
        vertices = asset.model_points
        tree = cKDTree(vertices)
        for T in S:
            d, _ = tree.query(vertices @ T[:3, :3].T + T[:3, 3])
            assert d.max() < 1e-3, (asset.name, np.degrees(np.linalg.norm(_rotvecs(T[None])[0])))


@pytest.mark.parametrize(("name", "axis"), [("capsule", 0), ("cylinder", 2)])
def test_a_shape_of_revolution_gets_its_spins_in_30_degree_steps_and_its_flips(found, name, axis):
    _, _, S = found[name]
    rv = _rotvecs(S)
    angle = np.degrees(np.linalg.norm(rv, axis=1))
    about_axis = np.abs(rv[:, axis]) >= np.linalg.norm(rv, axis=1) - 1e-9
    # Signed spins about the axis: all twelve 30-degree steps.
    spins = np.round(np.degrees(rv[about_axis, axis])) % 360
    assert set(spins.astype(int)) == set(range(0, 360, 30))
    # And end over end: the dihedral group of the 12 spins, 24 in all.
    assert len(S) == 24
    np.testing.assert_allclose(angle[~about_axis], 180.0, atol=1e-6)
    assert (~about_axis).sum() == 12


def test_a_box_with_three_different_extents_gets_its_three_half_turns(found):
    _, record, S = found["box"]
    assert len(np.unique(np.round(record.box.extents, 3))) == 3
    assert len(S) == 4
    rv = _rotvecs(S[1:])
    np.testing.assert_allclose(np.linalg.norm(rv, axis=1), math.pi, atol=1e-9)
    assert sorted(int(np.argmax(np.abs(v))) for v in rv) == [0, 1, 2]


@pytest.mark.parametrize("name", ["lblock", "mug"])
def test_an_asymmetric_object_gets_only_the_identity(found, name):
    _, _, S = found[name]
    np.testing.assert_array_equal(S, np.eye(4)[None])


def test_the_same_inputs_give_the_same_symmetries(found):
    _, record, S = found["capsule"]
    again = object_symmetries(_points(record), record.box, views=_views(record))
    np.testing.assert_array_equal(again, S)


def test_without_views_a_complete_surface_is_enough():
    """The mesh vertices cover the whole surface: no views are needed to tell."""
    cylinder = make_object("cylinder", 1000001)
    box = Box3D(cylinder.box_min, cylinder.box_max)
    assert len(object_symmetries(cylinder.model_points, box)) == 24
    lblock = make_object("lblock", 1000002)
    box = Box3D(lblock.box_min, lblock.box_max)
    assert len(object_symmetries(lblock.model_points, box)) == 1


def test_rotation_about_fixes_its_axis_and_inverts_with_the_opposite_angle():
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis, centre, angle = rng.normal(size=3), rng.normal(size=3), rng.uniform(-4, 4)
        T = rotation_about(axis, angle, centre)
        on_axis = centre + rng.normal() * axis
        np.testing.assert_allclose(T[:3, :3] @ on_axis + T[:3, 3], on_axis, atol=1e-12)
        np.testing.assert_allclose(T @ rotation_about(axis, -angle, centre), np.eye(4), atol=1e-12)
        assert np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())) == (
            pytest.approx(np.degrees(abs((angle + math.pi) % (2 * math.pi) - math.pi)))
        )


@pytest.mark.parametrize(
    ("points", "kwargs", "match"),
    [
        (np.full((5, 3), np.nan), {}, "finite"),
        (np.zeros((5, 2)), {}, "finite"),
        (np.zeros((5, 3)), {"spin_step_deg": 7.0}, "divide 360"),
        (np.zeros((5, 3)), {"tol_m": -1.0}, "tol_m"),
        (np.zeros((5, 3)), {"min_agreement": 1.5}, "min_agreement"),
    ],
)
def test_bad_input_is_refused(points, kwargs, match):
    box = Box3D([-0.01] * 3, [0.01] * 3)
    with pytest.raises(InvalidInputError, match=match):
        object_symmetries(points, box, **kwargs)


# --- what registration infers: the shape's turns, and which of them keep the look ---

INFERRED = {
    "plain box": ("box", 1000002, False),
    "printed box": ("box", 1000002, True),
    "plain can": ("cylinder", 1000001, False),
    "printed can": ("cylinder", 1000001, True),
    "mug": ("mug", 1000002, False),
}


@pytest.fixture(scope="module")
def inferred():
    """name -> (record, Symmetry inferred from 5 reference views)."""
    out = {}
    for name, (family, seed, textured) in INFERRED.items():
        asset = make_object(family, seed, textured=textured)
        record = register(asset, 5, np.random.default_rng(0), features=())
        out[name] = (record, infer_symmetry(record))
    return out


def test_a_plain_box_registers_with_its_three_half_turns_and_no_axis(inferred):
    record, sym = inferred["plain box"]
    assert len(sym.turns) == 4 and sym.looks_same.all()
    assert sym.axis(record.box) is None
    angles = np.degrees(np.linalg.norm(_rotvecs(sym.turns[1:]), axis=1))
    np.testing.assert_allclose(angles, 180.0, atol=1e-6)


def test_a_printed_box_s_half_turns_are_its_shape_s_but_not_its_look_s(inferred):
    record, sym = inferred["printed box"]
    assert len(sym.turns) == 4
    np.testing.assert_array_equal(sym.looks_same, [True, False, False, False])
    assert len(sym.discrete(looks=True)) == 1


def test_a_can_registers_with_an_axis_and_a_printed_one_s_look_has_none(inferred):
    record, sym = inferred["plain can"]
    np.testing.assert_allclose(sym.axis(record.box), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(sym.axis(record.box, looks=True), [0.0, 0.0, 1.0])
    record, sym = inferred["printed can"]
    np.testing.assert_allclose(sym.axis(record.box), [0.0, 0.0, 1.0])
    assert sym.axis(record.box, looks=True) is None


def test_a_mug_with_its_handle_registers_with_neither_turns_nor_an_axis(inferred):
    record, sym = inferred["mug"]
    np.testing.assert_array_equal(sym.turns, np.eye(4)[None])
    assert sym.axis(record.box) is None


def test_inferring_twice_gives_the_same_symmetry(inferred):
    for record, sym in inferred.values():
        again = infer_symmetry(record)
        np.testing.assert_array_equal(again.turns, sym.turns)
        np.testing.assert_array_equal(again.looks_same, sym.looks_same)


def test_a_registration_without_depth_infers_the_identity(inferred):
    record, _ = inferred["plain can"]
    flat = dataclasses.replace(record, depths=np.zeros_like(record.depths))
    sym = infer_symmetry(flat)
    assert sym.source == "no depth"
    np.testing.assert_array_equal(sym.turns, np.eye(4)[None])


@pytest.mark.parametrize(
    ("turns", "looks", "match"),
    [
        (np.zeros((1, 4, 4)), [True], "identity"),
        (np.eye(4)[None], [False], "looks_same"),
        (np.eye(4)[None], [True, True], "looks_same"),
        (np.eye(3)[None], [True], r"\[S>=1, 4, 4\]"),
    ],
)
def test_a_malformed_symmetry_is_refused(turns, looks, match):
    with pytest.raises(InvalidInputError, match=match):
        Symmetry(turns, np.array(looks))


def test_in_free_space_any_equals_each_view_or_ed():
    """The stacked free-space test gives exactly the or of `in_free_space` per view, with
    points behind a camera, off its image, in front of and behind its depth."""
    from perception.symmetry import _in_free_space_any, _stack_views, in_free_space

    rng = np.random.default_rng(3)
    K = np.array([[120.0, 0.0, 64.0], [0.0, 118.0, 63.5], [0.0, 0.0, 1.0]])
    views = []
    for a in range(4):
        T = rotation_about(rng.normal(size=3), 0.8 * a, np.zeros(3))
        T[:3, 3] += [0.01 * a, -0.02, 0.4]
        free_to = rng.uniform(0.3, 0.5, size=(128, 128))
        free_to[rng.random((128, 128)) < 0.3] = np.inf
        views.append((K, T, free_to))
    xyz = rng.normal(scale=0.25, size=(5000, 3))
    xyz[:50] -= [0.0, 0.0, 2.0]  # behind some cameras
    expected = np.zeros(len(xyz), dtype=bool)
    for v in views:
        expected |= in_free_space(xyz, *v, 0.004)
    got = _in_free_space_any(xyz, *_stack_views(views), 0.004)
    assert 0.05 < expected.mean() < 0.95
    np.testing.assert_array_equal(got, expected)
    assert _stack_views([]) is None
    assert _stack_views([views[0], (K, views[1][1], np.zeros((64, 64)))]) is None


def test_in_free_space_matches_a_point_by_point_projection():
    """`in_free_space` against the projection written out for each point, with points
    behind the camera and off its image."""
    from perception.symmetry import in_free_space

    rng = np.random.default_rng(4)
    K = np.array([[120.0, 0.0, 64.0], [0.0, 118.0, 63.5], [0.0, 0.0, 1.0]])
    T = rotation_about(np.array([0.3, 1.0, 0.2]), 0.7, np.zeros(3))
    T[:3, 3] += [0.02, -0.01, 0.4]
    free_to = rng.uniform(0.3, 0.5, size=(128, 128))
    free_to[rng.random((128, 128)) < 0.3] = np.inf
    xyz = rng.normal(scale=0.3, size=(600, 3))
    xyz[:40] -= T[:3, :3].T @ [0.0, 0.0, 1.5]  # behind the camera
    expected = np.zeros(len(xyz), dtype=bool)
    for n, p in enumerate(xyz):
        x, y, z = T[:3, :3] @ p + T[:3, 3]
        if z <= 1e-6:
            continue
        u, v = round(K[0, 0] * x / z + K[0, 2]), round(K[1, 1] * y / z + K[1, 2])
        if 0 <= u < 128 and 0 <= v < 128:
            expected[n] = z < free_to[v, u] - 0.004
    got = in_free_space(xyz, K, T, free_to, 0.004)
    assert 0.05 < expected.mean() < 0.95 and (xyz @ T[:3, 2] + T[2, 3] <= 0).sum() >= 40
    np.testing.assert_array_equal(got, expected)
    assert not in_free_space(xyz[:40], K, T, free_to, 0.004).any()


def test_colour_agreement_without_views_agrees_nowhere():
    """A record with no reference views: every share 0 (nothing to compare), no error."""
    from types import SimpleNamespace

    from perception.symmetry import colour_agreement

    empty = SimpleNamespace(
        box=Box3D(np.full(3, -0.02), np.full(3, 0.02)),
        crops=np.zeros((0, 8, 8, 3), np.uint8),
        masks=np.zeros((0, 8, 8), bool),
        depths=np.zeros((0, 8, 8), np.float32),
        K_crops=np.zeros((0, 3, 3)),
        T_cam_obj=np.zeros((0, 4, 4)),
    )
    share, base = colour_agreement(empty, np.stack([np.eye(4), np.eye(4)]))
    np.testing.assert_array_equal(share, [0.0, 0.0])
    assert base == 0.0
