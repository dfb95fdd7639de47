import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception.box import Box3D
from perception.exceptions import InvalidInputError, RecordError
from perception.object_model import ObjectModel, fuse_object_model, model_voxel_m
from perception.references import render_references
from scenes.procedural import TEST_SEEDS, make_object


@pytest.fixture(scope="module")
def box_views():
    asset = make_object("box", TEST_SEEDS[0])
    views = render_references(asset, 5, np.random.default_rng(0))
    return asset, views


def test_fused_points_lie_on_the_mesh_surface_with_outward_normals(box_views):
    asset, views = box_views
    box = Box3D(asset.box_min, asset.box_max)
    model = fuse_object_model(views, box)
    # On the surface: a box's points are as far from the surface as from its nearest face.
    p = model.points.astype(np.float64)
    outside = np.maximum(np.maximum(box.min - p, p - box.max), 0.0)
    inside = np.minimum(p - box.min, box.max - p).min(axis=1)
    d = np.where(outside.max(axis=1) > 0, np.linalg.norm(outside, axis=1), inside)
    assert np.median(d) < 0.5 * model.voxel_m and np.percentile(d, 95) < 1.5 * model.voxel_m
    # Outward: a box's normals point away from its centre, along one of its axes.
    out = np.einsum("ij,ij->i", model.normals, model.points - box.center)
    assert (out > 0).mean() > 0.97
    np.testing.assert_allclose(np.linalg.norm(model.normals, axis=1), 1.0, atol=1e-5)
    assert model.voxel_m == pytest.approx(model_voxel_m(box))


def test_the_grid_finds_the_nearest_point_up_to_its_cell(box_views):
    asset, views = box_views
    model = fuse_object_model(views, Box3D(asset.box_min, asset.box_max))
    rng = np.random.default_rng(1)
    probes = model.points[rng.integers(len(model), size=500)] + rng.normal(0, 0.004, (500, 3))
    exact, _ = cKDTree(model.points).query(probes)
    by_grid = np.linalg.norm(probes - model.points[model.nearest_index(probes)], axis=1)
    assert (by_grid >= exact - 1e-7).all()
    assert (by_grid - exact).max() < model.grid_cell_m  # at worst the cell's half-diagonal
    planes = model.nearest_index_planes(probes.T.reshape(3, 5, 100))
    np.testing.assert_array_equal(planes.ravel(), model.nearest_index(probes))


def test_model_round_trips_through_arrays_and_refuses_damage(box_views):
    asset, views = box_views
    model = fuse_object_model(views, Box3D(asset.box_min, asset.box_max))
    again = ObjectModel.from_arrays(model.to_arrays())
    np.testing.assert_array_equal(again.points, model.points)
    np.testing.assert_array_equal(again.grid_nearest, model.grid_nearest)
    np.testing.assert_array_equal(again.grid_free, model.grid_free)
    arrays = model.to_arrays()
    with pytest.raises(RecordError, match="grid_free"):
        ObjectModel.from_arrays({**arrays, "grid_free": arrays["grid_free"][:-1]})
    # A model saved before the views' free space was kept: every cell counts as seen empty.
    old = ObjectModel.from_arrays({k: v for k, v in arrays.items() if k != "grid_free"})
    assert old.free_planes(model.points.T).all()
    with pytest.raises(RecordError, match="missing"):
        ObjectModel.from_arrays({k: v for k, v in arrays.items() if k != "normals"})
    with pytest.raises(RecordError, match="normals"):
        ObjectModel.from_arrays({**arrays, "normals": arrays["normals"][:-1]})
    bad_grid = arrays["grid_nearest"].copy()
    bad_grid.flat[0] = len(model) + 5
    with pytest.raises(RecordError, match="grid_nearest"):
        ObjectModel.from_arrays({**arrays, "grid_nearest": bad_grid})


def test_the_model_knows_what_space_its_references_saw_empty_and_what_they_never_saw():
    # References from above only: the bottom face is never seen, so the model has no points
    # there, and its space is not seen empty either (every view sees the top in front of it);
    # beside the box every view looks past, and inside it none does.
    asset = make_object("box", TEST_SEEDS[0])
    views = render_references(asset, 5, np.random.default_rng(0), hemisphere=True)
    box = Box3D(asset.box_min, asset.box_max)
    model = fuse_object_model(views, box)
    lo, hi, c = box.min, box.max, box.center
    e = box.extents
    middle = [np.linspace(lo[i] + e[i] / 4, hi[i] - e[i] / 4, 5) for i in range(2)]
    bottom = np.stack(np.meshgrid(*middle), -1).reshape(-1, 2)
    bottom = np.column_stack([bottom, np.full(len(bottom), lo[2])])
    gap, _ = cKDTree(model.points).query(bottom)
    assert gap.min() > 2 * model.voxel_m  # the unseen face: far from the model
    assert not model.free_planes(bottom.T).any()
    assert not model.free_planes(c[:, None]).any()
    beside = c + np.array([[e[0], 0, 0], [-e[0], 0, 0], [0, e[1], 0], [0, 0, e[2]]])
    assert model.free_planes(beside.T).all()


def test_a_hole_in_a_reference_s_depth_on_its_mask_carves_nothing():
    # A sensor's depth misses pixels on the object; the mask still says the object is there,
    # so the ray behind such a hole is not empty space.
    import dataclasses

    asset = make_object("box", TEST_SEEDS[0])
    views = render_references(asset, 5, np.random.default_rng(0), hemisphere=True)
    centre = Box3D(asset.box_min, asset.box_max).center
    holed = []
    for v in views:
        p = v.T_cam_obj[:3, :3] @ centre + v.T_cam_obj[:3, 3]
        u, w = (v.K @ (p / p[2]))[:2].round().astype(int)
        depth = v.depth.copy()
        depth[w - 10 : w + 11, u - 10 : u + 11] = 0.0  # wider than the 2 px edge ring
        holed.append(dataclasses.replace(v, depth=depth))
    model = fuse_object_model(holed, Box3D(asset.box_min, asset.box_max))
    assert not model.free_planes(centre[:, None]).any()


def test_fusion_without_depth_says_how_to_register(box_views):
    asset, views = box_views
    import dataclasses

    empty = [dataclasses.replace(v, depth=np.zeros_like(v.depth)) for v in views]
    with pytest.raises(InvalidInputError, match="register with depth"):
        fuse_object_model(empty, Box3D(asset.box_min, asset.box_max))
