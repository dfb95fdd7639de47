import dataclasses

import numpy as np
import pytest

from geometry import project
from perception.exceptions import InvalidInputError
from perception.metrics import rotation_error_deg
from perception.references import register, render_references
from perception.registration import (
    box_from_depth,
    box_from_silhouettes,
    camera_distance,
    fps_directions,
    perturb_poses,
    reference_poses,
)
from scenes.procedural import FAMILIES, TEST_SEEDS, make_object
from sim.camera import intrinsics_from_fovy


def _min_angle_deg(dirs):
    cos = np.clip(dirs @ dirs.T, -1, 1)
    np.fill_diagonal(cos, -1)
    return np.degrees(np.arccos(cos.max()))


def test_fps_viewpoints_are_spread():
    rng = np.random.default_rng(0)
    for n in (5, 16):
        fps = _min_angle_deg(fps_directions(n, rng))
        random = []
        for _ in range(20):
            d = rng.normal(size=(n, 3))
            random.append(_min_angle_deg(d / np.linalg.norm(d, axis=1, keepdims=True)))
        # Far better than random directions, and near the best packing (5: 90, 16: 52 deg).
        assert fps > 2 * np.median(random)
        assert fps > {5: 65, 16: 38}[n]


def test_fps_viewpoints_are_deterministic_and_respect_the_hemisphere():
    a = fps_directions(12, np.random.default_rng(3), hemisphere=True)
    b = fps_directions(12, np.random.default_rng(3), hemisphere=True)
    np.testing.assert_array_equal(a, b)
    assert (a[:, 2] >= 0).all()
    with pytest.raises(InvalidInputError, match="1..64"):
        fps_directions(0, np.random.default_rng(0))


def test_reference_cameras_look_at_the_object_and_frame_it():
    K = intrinsics_from_fovy(30.0, 128, 128)
    poses = reference_poses(8, np.random.default_rng(1), radius_m=0.05, fovy_deg=30.0, fill=0.8)
    sphere = 0.05 * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.0]])
    for T in poses:
        np.testing.assert_allclose(project(K, T, np.zeros((1, 3))), [[63.5, 63.5]], atol=1e-9)
        uv = project(K, T, sphere)
        assert (uv > 0).all() and (uv < 127).all()
    assert camera_distance(0.05, 30.0, 0.8) == pytest.approx(0.05 / np.sin(np.radians(12)))


@pytest.fixture(scope="module")
def object_views():
    out = []
    for k, family in enumerate(FAMILIES):
        asset = make_object(family, TEST_SEEDS[k])
        views = render_references(asset, 16, np.random.default_rng(k), size=192)
        out.append((asset, views))
    return out


def test_depth_box_is_within_3mm_of_the_true_box(object_views):
    for asset, views in object_views:
        for n in (5, 16):
            box = box_from_depth(views[:n])  # the first n of 16 FPS views are FPS views
            err = np.abs(np.concatenate([box.min - asset.box_min, box.max - asset.box_max]))
            assert err.max() < 0.003, (asset.name, n, err)


def test_rgb_box_is_within_10_percent_of_the_true_box(object_views):
    # 10 % of the object's size (its box diagonal): along a thin axis the visual hull of 16
    # views can be 20 % of that axis too wide (a 3.6 cm slab: 7 mm).
    for asset, views in object_views:
        box = box_from_silhouettes(views)
        err = np.maximum(np.abs(box.min - asset.box_min), np.abs(box.max - asset.box_max))
        assert err.max() < 0.10 * np.linalg.norm(asset.extents), (asset.name, err)
        # The visual hull holds the object: its box is never much smaller than the truth.
        assert (box.extents > 0.97 * asset.extents).all()


def test_pose_noise_has_the_requested_size_and_degrades_the_box_gracefully(object_views):
    asset, views = object_views[0]
    poses = np.stack([v.T_cam_obj for v in views])
    noisy = perturb_poses(poses, np.random.default_rng(0), rot_deg=2.0, trans_m=0.0)
    angles = rotation_error_deg(poses[:, :3, :3], noisy[:, :3, :3])
    assert 0.5 < np.median(angles) < 4.0
    errs = []
    for rot in (0.5, 2.0):
        noisy = perturb_poses(poses, np.random.default_rng(1), rot_deg=rot, trans_m=0.002)
        box = box_from_depth(
            [dataclasses.replace(v, T_cam_obj=T) for v, T in zip(views, noisy, strict=True)]
        )
        errs.append(np.abs(np.r_[box.min - asset.box_min, box.max - asset.box_max]).max())
    assert errs[0] < errs[1] < 0.03


@pytest.mark.parametrize(
    ("n_views", "rng", "match"),
    [
        (2.5, np.random.default_rng(0), "integer in 1..64"),
        (True, np.random.default_rng(0), "integer in 1..64"),
        (3, 0, "np.random.Generator"),
        (3, np.random.RandomState(0), "np.random.Generator"),
    ],
)
def test_register_refuses_a_fractional_view_count_or_a_seed_for_an_rng(n_views, rng, match):
    with pytest.raises(InvalidInputError, match=match):
        register(make_object("box", 1_000_001), n_views, rng)


def test_box_noise_moves_the_registered_box_from_its_own_stream_and_nothing_else():
    asset = make_object(FAMILIES[0], TEST_SEEDS[0])
    exact = register(asset, 3, np.random.default_rng(5), features=())
    noisy = [
        register(
            asset, 3, np.random.default_rng(5), features=(), box_noise=0.1,
            box_rng=np.random.default_rng(9),
        )
        for _ in range(2)
    ]  # fmt: skip
    np.testing.assert_array_equal(noisy[0].box.min, noisy[1].box.min)  # seeded
    moved = np.abs(noisy[0].box.min - exact.box.min).max()
    assert 1e-4 < moved < 0.5 * exact.box.extents.max()
    # The views and their crops are the noiseless registration's: only the box moved.
    np.testing.assert_array_equal(noisy[0].crops, exact.crops)
    np.testing.assert_array_equal(noisy[0].T_cam_obj, exact.T_cam_obj)
    assert noisy[0].meta["box_noise"] == 0.1 and noisy[0].meta["box_from"] == "depth"
    with pytest.raises(InvalidInputError, match="box_rng"):
        register(asset, 3, np.random.default_rng(5), features=(), box_noise=0.1)
    with pytest.raises(InvalidInputError, match="box_noise"):
        register(
            asset, 3, np.random.default_rng(5), features=(), box_noise=float("nan"),
            box_rng=np.random.default_rng(9),
        )  # fmt: skip
