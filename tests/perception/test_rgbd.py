import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geometry import make_T
from perception.detection import detection_from_mask
from perception.estimators.appearance import colour_agreement, visible_texture
from perception.estimators.oracle import OracleEstimator
from perception.estimators.rgbd import (
    RGBDEstimator,
    SearchConfig,
    Seeded,
    icosphere,
    rotation_grid,
)
from perception.estimators.rgbd_search import Appearance, choose_winner, fine_stage
from perception.exceptions import InvalidInputError, RecordError
from perception.metrics import add, adds, diameter, rotation_error_deg
from perception.object_model import model_voxel_m
from perception.observation import depth_noise_m, observe, support_plane
from perception.pose_search import (
    ModelIndex,
    free_space_share,
    gauss_newton_step,
    half_turns,
    to_T_cam_obj,
    turn_between,
    turned_poses,
)
from perception.record import ObjectRecord
from perception.references import random_background, render_query, render_references
from perception.registration import build_record
from perception.sim_query import query_from_camera
from perception.types import Detection, Query
from scenes.procedural import TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer


def _registered(asset, seed=0):
    rng = np.random.default_rng(seed)
    views = render_references(asset, 5, rng)
    record = build_record(views, rng, name=asset.name)
    return record.with_features("rgbd", RGBDEstimator().prepare(views, record))


def _queries(asset, n, seed=1):
    with ObjectViewRenderer(asset, 320, 240) as r:
        return [render_query(r, asset, np.random.default_rng([seed, i])) for i in range(n)]


def _query(view, *, depth="view"):
    d = view.depth if isinstance(depth, str) else depth
    return Query(view.rgb, view.K, detection_from_mask(view.mask), d)


@pytest.fixture(scope="module")
def estimator():
    return RGBDEstimator()


@pytest.fixture(scope="module")
def lblock():
    asset = make_object("lblock", TEST_SEEDS[2])
    return asset, _registered(asset), _queries(asset, 3)


def test_rotation_grid_is_rotations_that_cover_the_sphere_of_rotations():
    R, viewpoint = rotation_grid(1, 12)
    assert R.shape == (504, 3, 3) and viewpoint.shape == (504,)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), eye, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    # Each rotation sees the object from its viewpoint: row 3 of R_cam_obj is -viewpoint.
    np.testing.assert_allclose(R[:, 2], -icosphere(1)[viewpoint], atol=1e-9)
    # Every rotation lies within the coarse stage's basin (~25 deg) of a grid rotation.
    probe = Rotation.random(300, random_state=0).as_matrix()
    cos = (np.einsum("pij,gij->pg", probe, R) - 1.0) / 2.0
    nearest = np.degrees(np.arccos(np.clip(cos.max(axis=1), -1, 1)))
    assert nearest.max() < 25.0


def test_recovers_an_asymmetric_object_within_3_mm_and_3_degrees(estimator, lblock):
    asset, record, views = lblock
    for view in views:
        est = estimator.estimate(_query(view), record)
        assert est.ok, est.failure
        assert add(asset.model_points, view.T_cam_obj, est.T_cam_obj) < 0.003
        assert rotation_error_deg(view.T_cam_obj, est.T_cam_obj) < 3.0
        assert 0.0 < est.confidence <= 1.0
        assert {"hypotheses", "coarse", "fine", "scoring", "total"} <= set(est.timings_ms)


def test_recovers_a_symmetric_object_within_adds_a_tenth_of_its_diameter(estimator):
    asset = make_object("cylinder", TEST_SEEDS[1])
    record = _registered(asset)
    d = diameter(asset.model_points)
    for view in _queries(asset, 2):
        est = estimator.estimate(_query(view), record)
        assert est.ok and adds(asset.model_points, view.T_cam_obj, est.T_cam_obj) < 0.1 * d


def test_same_inputs_give_the_same_estimate(lblock):
    asset, record, views = lblock
    a = RGBDEstimator().estimate(_query(views[0]), record)
    b = RGBDEstimator().estimate(_query(views[0]), record)
    np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)
    assert a.confidence == b.confidence


def test_a_search_given_its_observation_is_the_search_that_makes_it(lblock):
    asset, record, views = lblock
    est = RGBDEstimator()
    query = _query(views[0])
    cfg = est.config
    obs = observe(query, record, cfg.mask_erosion_px, cfg.smooth_above_m)
    a = est.search(query, record)
    b = est.search(query, record, observation=obs)
    np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)
    assert a.confidence == b.confidence


def test_observe_reads_the_mask_s_depth_as_over_the_whole_frame(lblock):
    _, record, _ = lblock
    h, w = 120, 160
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w]
    depth = (0.5 + 0.001 * u + 0.0005 * v).astype(np.float32)  # a tilted plane, no noise
    depth[50:53, 70:90] = 0.0  # a strip without readings
    masks = []
    for rows, cols in ((slice(30, 80), slice(40, 100)), (slice(0, 25), slice(0, 30)),
                       (slice(100, h), slice(130, w)), (slice(0, h), slice(0, w))):  # fmt: skip
        m = np.zeros((h, w), bool)
        m[rows, cols] = True
        masks.append(m)
    for mask in masks:
        query = Query(np.zeros((h, w, 3), np.uint8), K, detection_from_mask(mask), depth)
        obs = observe(query, record, 1)
        # The reference: the erosion and the readings over the whole frame.
        valid = mask & (depth > 0)
        eroded = cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        rv, ru = np.nonzero(eroded if eroded.sum() >= 10 else valid)
        z = depth[rv, ru].astype(np.float64)
        near = np.abs(z - np.median(z)) <= record.box.diagonal
        ru, rv, z = ru[near], rv[near], z[near]
        ref = np.stack([(ru - K[0, 2]) * z / K[0, 0], (rv - K[1, 2]) * z / K[1, 1], z], axis=1)
        np.testing.assert_array_equal(obs.points, ref)


def test_a_saved_and_loaded_record_gives_the_same_estimate(estimator, lblock, tmp_path):
    asset, record, views = lblock
    loaded = ObjectRecord.load(record.save(tmp_path / "lblock"))
    a = estimator.estimate(_query(views[1]), record)
    b = RGBDEstimator().estimate(_query(views[1]), loaded)
    np.testing.assert_allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-9)


def test_seeded_search_converges_from_a_pose_90_degrees_off(lblock):
    asset, record, views = lblock
    view = views[2]
    off = make_T(Rotation.from_rotvec([0.0, np.pi / 2, 0.0]).as_matrix(), [0.0, 0.0, 0.0])
    T_seed = view.T_cam_obj @ off
    T_seed[:3, 3] += [0.02, -0.01, 0.03]
    est = Seeded(OracleEstimator(T_seed)).estimate(_query(view), record)
    assert est.ok and rotation_error_deg(view.T_cam_obj, est.T_cam_obj) < 3.0
    assert "oracle/total" not in est.timings_ms and est.timings_ms["total"] > 0
    # The seeds alone (no grid) converge from near the truth, and give the seed's half turn
    # a chance: from 20 degrees off a half turn away, the twin is found.
    near = view.T_cam_obj @ make_T(Rotation.from_rotvec([0.2, 0.2, 0.1]).as_matrix(), [0, 0, 0])
    twin = near @ make_T(np.diag([-1.0, -1.0, 1.0]), 2 * np.diag([1, 1, 0]) @ record.box.center)
    for seed in (near, twin):
        est = Seeded(OracleEstimator(seed), grid=False).estimate(_query(view), record)
        assert est.ok and rotation_error_deg(view.T_cam_obj, est.T_cam_obj) < 3.0


def test_without_usable_depth_the_estimate_fails_with_a_reason(estimator, lblock):
    asset, record, views = lblock
    view = views[0]
    est = estimator.estimate(_query(view, depth=None), record)
    assert not est.ok and "needs depth" in est.failure
    est = estimator.estimate(_query(view, depth=np.zeros_like(view.depth)), record)
    assert not est.ok and "no depth inside the detection mask" in est.failure
    no_mask = Detection(detection_from_mask(view.mask).box_xyxy)
    est = estimator.estimate(Query(view.rgb, view.K, no_mask, view.depth), record)
    assert not est.ok and "mask" in est.failure
    with pytest.raises(InvalidInputError, match="NaN everywhere"):
        _query(view, depth=np.full_like(view.depth, np.nan))
    with pytest.raises(InvalidInputError, match="matching the image"):
        _query(view, depth=view.depth[:-1])
    with pytest.raises(InvalidInputError, match="negative"):
        _query(view, depth=-view.depth)


def test_a_record_without_the_model_says_how_to_register(estimator, lblock):
    asset, record, views = lblock
    bare = ObjectRecord(**{**record.__dict__, "features": {}})
    with pytest.raises(RecordError, match="rgbd"):
        estimator.estimate(_query(views[0]), bare)


def test_tracking_follows_a_target_moved_between_frames(estimator, lblock):
    asset, record, views = lblock
    view = views[0]
    # The previous frame's pose: 4 degrees and 6 mm from where the target is now.
    move = make_T(Rotation.from_rotvec([0.0, 0.0, np.radians(4.0)]).as_matrix(), [0.006, 0, 0])
    T_prev = view.T_cam_obj @ move
    est = estimator.track(_query(view), record, T_prev)
    assert est.ok and est.confidence > 0.5 and "coarse" not in est.timings_ms  # no search
    assert add(asset.model_points, view.T_cam_obj, est.T_cam_obj) < 0.003
    with pytest.raises(InvalidInputError, match="T_prev"):
        estimator.track(_query(view), record, np.full((4, 4), np.nan))


def test_a_lost_track_drops_its_confidence_and_falls_back_to_the_search(estimator, lblock):
    asset, record, views = lblock
    view = views[1]
    # The previous pose is a half turn and 4 cm away: the fine stage cannot recover it. A
    # wall 20 cm behind the object, as a table scene always has something behind its
    # objects: with nothing behind, no reading refutes a wrong pose whose visible side fits.
    depth = view.depth.copy()
    depth[depth == 0] = depth.max() + 0.2
    query = _query(view, depth=depth)
    T_prev = view.T_cam_obj @ make_T(np.diag([-1.0, 1.0, -1.0]), [0.04, 0.0, 0.0])
    fine_only = estimator.track(query, record, T_prev, min_confidence=0.0)
    assert fine_only.confidence < 0.5
    est = estimator.track(query, record, T_prev)
    assert est.ok and {"track", "coarse", "fine"} <= set(est.timings_ms)
    assert add(asset.model_points, view.T_cam_obj, est.T_cam_obj) < 0.003
    assert est.timings_ms["total"] >= est.timings_ms["track"] + est.timings_ms["coarse"]


def test_search_config_refuses_nonsense():
    with pytest.raises(InvalidInputError, match="inplane"):
        SearchConfig(inplane=0)
    with pytest.raises(InvalidInputError, match="free_space_tol_m"):
        SearchConfig(free_space_tol_m=float("nan"))
    with pytest.raises(InvalidInputError, match="rounds"):
        SearchConfig(rounds=())
    with pytest.raises(InvalidInputError, match="free_turn_deg"):
        SearchConfig(free_turn_deg=(10.0, float("inf")))
    with pytest.raises(InvalidInputError, match="free_turn_deg"):
        SearchConfig(free_turn_deg=10.0)


def test_confidence_separates_a_pose_without_rivals_from_an_even_tie(estimator):
    # A textured box's half turns fit its depth as well as its pose does, but its label tells
    # them apart: a confident answer. A plain box's half turns fit depth and colour alike, so
    # whichever wins, the estimate says it is a coin flip. A cylinder's spins are one pose up
    # to its symmetry: no rival at all.
    confidence = {}
    for family, textured in (("box", True), ("box", False), ("cylinder", True)):
        asset = make_object(family, TEST_SEEDS[3], textured=textured)
        record = _registered(asset)
        confidence[family, textured] = [
            estimator.estimate(_query(view), record).confidence for view in _queries(asset, 2)
        ]
    assert min(confidence["box", True]) > 0.7
    assert max(confidence["box", False]) < 0.5
    assert min(confidence["cylinder", True]) > 0.7


def test_visible_texture_tells_a_printed_label_from_a_plain_surface():
    for textured, lo, hi in ((True, 0.9, 1.0), (False, 0.0, 0.1)):
        asset = make_object("lblock", TEST_SEEDS[2], textured=textured)
        for view in _queries(asset, 2):
            assert lo <= visible_texture(_query(view)) <= hi


def test_colour_agreement_reads_the_print_and_not_the_shading():
    # A box seen as rendered, and again darkened by a ramp across the image (light falling
    # off, as shading does). Textured, the true pose agrees with the references better than
    # each of its half turns; plain, no pose agrees much, for the colour of a plain face is
    # its shading, and shading depends on how each face meets the light, in the references
    # and in the query alike (brightness correlated 0.96 with a plain box's half turn); on the
    # textured box the ramp changes no pose's agreement.
    for textured in (True, False):
        asset = make_object("box", TEST_SEEDS[3], textured=textured)
        record = _registered(asset)
        view = _queries(asset, 1)[0]
        T = view.T_cam_obj
        A, b = T[:3, :3].T[None], (-T[:3, :3].T @ T[:3, 3])[None]
        At, bt = half_turns(A, b, record.box.center)
        A, b = np.concatenate([A, At]), np.concatenate([b, bt])
        tol = 2.0 * model_voxel_m(record.box)
        ramp = np.linspace(0.35, 1.0, view.rgb.shape[1])[None, :, None]
        scores = []
        for rgb in (view.rgb, np.rint(view.rgb * ramp).astype(np.uint8)):
            query = Query(rgb, view.K, detection_from_mask(view.mask), view.depth)
            scores.append(colour_agreement(observe(query, record, 1), record, A, b, tol))
        if textured:
            assert np.abs(scores[0] - scores[1]).max() < 0.02
            assert scores[0][0] > scores[0][1:].max() + 0.2
        else:
            assert np.abs(np.concatenate(scores)).max() < 0.35


def test_appearance_overrules_the_depth_only_as_far_as_the_target_shows_texture(lblock):
    # Three fine poses, the first the best fit by a hair, the third the best look: the look
    # wins where the target is textured, and the depth where it is plain.
    asset, record, views = lblock
    est = RGBDEstimator()
    index = est.model_index(record)
    T = views[0].T_cam_obj
    A0, b0 = T[:3, :3].T[None], (-T[:3, :3].T @ T[:3, 3])[None]
    A, b = half_turns(A0, b0, record.box.center)
    cost = np.array([1.00, 1.01, 1.02]) * 1e-3
    look = np.array([0.1, 0.2, 0.9])
    for evidence, winner in ((1.0, 2), (0.5, 2), (0.0, 0)):
        appearance = Appearance(lambda A_, b_: look[: len(A_)], 0.05, evidence)
        assert choose_winner(index, A, b, cost, appearance, est.config)[0] == winner


def test_a_mug_turned_to_hide_its_handle_is_no_tie_with_the_true_pose():
    # Seen from above, its handle in view. Turned about its axis, the body fits the depth
    # as well and the handle's points (about 2 % of the observed ones here) fall in the
    # share the trimmed fit leaves out: without the share of observed points a pose leaves
    # unexplained, every turn cost within 4-9 % of the true pose, a tie for appearance to
    # break. With it, the depth alone tells them apart.
    asset = make_object("mug", 1219265)
    R = Rotation.from_matrix(
        [[0.0159, -0.9999, 0.0], [-0.7108, -0.0113, -0.7033], [0.7032, 0.0112, -0.7109]]
    ).as_matrix()
    T = make_T(R, [-0.3033, -0.0352, 0.8523])
    with ObjectViewRenderer(asset, 640, 480) as renderer:
        view = renderer.render(T, random_background(np.random.default_rng(0), 480, 640, "random"))
    record = _registered(asset)
    est = RGBDEstimator()
    obs = observe(_query(view), record, est.config.mask_erosion_px)
    index = est.model_index(record)
    # The body's axis: object z, the body's radius in from its far side (the handle is +x).
    V = np.concatenate([m.vertices for m in asset.visual])
    axis_x = V[:, 0].min() + 0.5 * (V[:, 1].max() - V[:, 1].min())
    costs = []
    for deg in (0, 60, 90, 120, 180, 240, 270, 300):
        turn = make_T(Rotation.from_euler("z", deg, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
        shift = make_T(np.eye(3), [axis_x, 0.0, 0.0])
        Tt = T @ shift @ turn @ np.linalg.inv(shift)
        A, b = Tt[:3, :3].T[None], (-Tt[:3, :3].T @ Tt[:3, 3])[None]
        fine = fine_stage(obs, index, A, b, est.config)
        costs.append(fine.cost[0])
        if deg == 0:
            assert add(asset.model_points, T, to_T_cam_obj(fine.A[0], fine.b[0])) < 0.01 * diameter(
                V
            )
    assert min(costs[1:]) > est.config.tie_ratio * costs[0]


def test_a_turn_about_any_axis_is_found_again_from_the_two_poses_it_joins():
    rng = np.random.default_rng(3)
    R0 = Rotation.random(random_state=4).as_matrix()
    A, b = R0[None], rng.normal(0, 0.1, (1, 3))
    axis = np.array([0.36, 0.48, 0.8])
    pivot = np.array([0.01, -0.02, 0.03])
    At, bt = turned_poses(A, b, pivot, np.array([-25.0, 40.0]), axis[None])
    for k, deg in enumerate((-25.0, 40.0)):
        found, on_axis = turn_between(A[0], b[0], At[k], bt[k], np.zeros(3))
        assert abs(abs(found @ axis) - 1.0) < 1e-9  # the same axis, either way round
        assert np.linalg.norm(np.cross(on_axis - pivot, axis)) < 1e-9  # a point on it
        assert rotation_error_deg(to_T_cam_obj(A[0], b[0]), to_T_cam_obj(At[k], bt[k])) == (
            pytest.approx(abs(deg))
        )
    # Half a turn about the box axes is the special case the fine stage adds for boxes.
    centre = np.array([0.0, 0.01, -0.02])
    At, bt = turned_poses(A, b, centre, np.array([180.0]))
    Ah, bh = half_turns(A, b, centre)
    assert np.allclose(At, Ah) and np.allclose(bt, bh)


def test_where_the_depth_leaves_a_turn_free_the_search_turns_the_winner_along_it():
    # A printed mug seen with its handle hidden behind its body: the depth fits alike over a
    # range of turns about its axis, the grid samples them some 30 degrees apart, and ICP does
    # not move along them. Without the free turns (free_turn_deg=()),
    # the search settled 23 degrees off, 0.11 d (measured); with them, appearance finds the
    # turn that shows the print as the query does.
    asset = make_object("mug", TEST_SEEDS[6])
    record = _registered(asset)
    with ObjectViewRenderer(asset, 640, 480) as renderer:
        view = render_query(renderer, asset, np.random.default_rng([1, 4]), fill_range=(0.12, 0.2))
    d = diameter(asset.model_points)
    errors = {}
    for turns in ((), SearchConfig().free_turn_deg):
        out = RGBDEstimator(SearchConfig(free_turn_deg=turns)).estimate(_query(view), record)
        errors[turns] = (
            add(asset.model_points, view.T_cam_obj, out.T_cam_obj) / d,
            rotation_error_deg(view.T_cam_obj, out.T_cam_obj),
        )
    assert errors[()][0] > 0.1
    assert errors[SearchConfig().free_turn_deg][0] < 0.05
    assert errors[SearchConfig().free_turn_deg][1] < 8.0


def test_the_fine_stage_does_not_pair_points_with_the_far_side_of_a_thin_wall():
    # A wall 2 mm thick: two sheets whose normals point away from each other, seen from the
    # front. The observed front surface reads 0.6 mm too deep, so half its points lie nearer
    # the back sheet than the front one (as depth noise and a thin mug wall make them).
    g = np.stack(np.meshgrid(np.linspace(-0.03, 0.03, 13), np.linspace(-0.03, 0.03, 13)), -1)
    g = g.reshape(-1, 2)
    sheet = np.ones(len(g))
    points = np.concatenate(
        [np.column_stack([g, -0.001 * sheet]), np.column_stack([g, 0.001 * sheet])]
    )
    normals = np.concatenate(
        [np.tile([0.0, 0.0, -1.0], (len(g), 1)), np.tile([0.0, 0.0, 1.0], (len(g), 1))]
    )
    index = ModelIndex(
        None, None, cKDTree(points), points, normals, np.arange(len(points)), None,
        np.ascontiguousarray(points.T), np.ascontiguousarray(normals.T),
    )  # fmt: skip
    # The camera 1 m in front (x_obj = x_cam + b); observed points at object z -0.4 mm
    # (nearest the front sheet) and +0.4 mm (nearest the back one).
    A, b = np.eye(3)[None], np.array([[0.0, 0.0, -1.0]])
    z = np.where(np.arange(len(g)) % 2 == 0, -0.0004, 0.0004)
    q = np.column_stack([g, 1.0 + z])
    _, b_kept = gauss_newton_step(A, b, q, index, 0.01, grid=False, facing_cos=-0.2)
    _, b_loose = gauss_newton_step(A, b, q, index, 0.01, grid=False)
    # Pairs on the back sheet's outer face pull the points the other way and the step
    # stalls; without them, the points move onto the front sheet, 0.6 mm towards the camera.
    assert b_loose[0, 2] == pytest.approx(-1.0, abs=1e-4)
    assert b_kept[0, 2] == pytest.approx(-1.0006, abs=3e-5)


def test_the_depth_noise_estimate_reads_a_sensor_s_noise_and_not_a_surface_s_slope():
    v, u = np.mgrid[0:120, 0:160]
    plane = 0.8 + 0.002 * u + 0.001 * v  # a slanted plane, exact
    valid = np.ones(plane.shape, bool)
    assert depth_noise_m(plane, valid) == pytest.approx(0.0, abs=1e-9)
    noisy = plane + np.random.default_rng(0).normal(0.0, 0.003, plane.shape)
    assert depth_noise_m(noisy, valid) == pytest.approx(0.003, rel=0.1)
    assert depth_noise_m(noisy, np.zeros_like(valid)) == 0.0  # nothing to judge by


def test_noisy_depth_is_smoothed_on_the_target_and_a_render_is_read_as_it_is(lblock):
    asset, record, views = lblock
    view = views[0]
    exact = observe(_query(view), record, 1, smooth_above_m=0.001)
    np.testing.assert_array_equal(exact.points, observe(_query(view), record, 1).points)
    # 3 mm of sensor noise: averaged over 5 x 5 readings on the target it is some 5 x less.
    rng = np.random.default_rng(0)
    noisy = np.where(view.depth > 0, view.depth + rng.normal(0, 0.003, view.depth.shape), 0)
    raw = observe(_query(view, depth=noisy), record, 1)
    smooth = observe(_query(view, depth=noisy), record, 1, smooth_above_m=0.001)
    assert len(raw.points) == len(smooth.points) == len(exact.points)
    err_raw = np.abs(raw.points[:, 2] - exact.points[:, 2])
    err_smooth = np.abs(smooth.points[:, 2] - exact.points[:, 2])
    assert np.median(err_smooth) < 0.4 * np.median(err_raw)


def _plane_depth(n_cam: np.ndarray, d: float, K: np.ndarray, size=(160, 120)) -> np.ndarray:
    """Depth [H, W] of the plane n . x + d = 0 seen by a pinhole camera K."""
    v, u = np.mgrid[0 : size[1], 0 : size[0]]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
    return -d / (rays @ n_cam)


def test_the_support_plane_is_found_in_the_depth_around_the_target_and_nowhere_else():
    K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
    n = np.array([0.0, -0.8, -0.6])  # a table seen from above and in front, 1 m away
    depth = _plane_depth(n, 1.0, K)
    around = np.ones(depth.shape, bool)
    around[40:80, 60:100] = False  # the target's own pixels
    on_top = np.array([[0.0, 0.0, 0.9]])  # nearer the camera than the table
    plane = support_plane(depth, around, K, 0, 0, on_top)
    assert plane is not None
    assert np.degrees(np.arccos(abs(plane[:3] @ n))) < 0.1 and plane[3] == pytest.approx(1.0)
    assert plane[:3] @ on_top[0] + plane[3] > 0  # the camera's side is positive
    # A target behind the plane: the plane is a face in front of it, not its support.
    assert support_plane(depth, around, K, 0, 0, np.array([[0.0, 0.0, 2.0]])) is None
    # Depth that no plane explains (a tenth at most on any one): no support.
    rough = depth + np.random.default_rng(0).uniform(-0.05, 0.05, depth.shape)
    assert support_plane(rough, around, K, 0, 0, on_top) is None
    assert support_plane(depth, np.zeros_like(around), K, 0, 0, on_top) is None
    np.testing.assert_array_equal(plane, support_plane(depth, around, K, 0, 0, on_top))


def test_a_pose_sunk_into_the_table_is_space_the_model_may_not_fill():
    # A rendered tabletop: the observation's support plane is the table top (the true pose
    # rests on it), and the same pose moved 2 cm into the table puts model surface behind it.
    from scenes.builder import CameraConfig, SceneConfig, build_scene
    from sim.scene_render import SceneRenderer
    from sim.simulation import Simulation

    sim = Simulation(
        build_scene(SceneConfig(n_objects=1, camera=CameraConfig()), np.random.default_rng(5))
    )
    target = sim.objects[0]
    with SceneRenderer(sim) as renderer:
        query = query_from_camera(sim, renderer, "scene", target, None)
        asset = sim.scene.assets[target]
    record = _registered(asset)
    obs = observe(query, record, 1)
    assert obs.plane is not None
    up_cam = sim.T_world_cam("scene")[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(obs.plane[:3] @ up_cam)) < 1.0
    estimator = RGBDEstimator()
    index = estimator.model_index(record)
    T = sim.T_cam_obj("scene", target)
    lowest = (T[:3, :3] @ asset.model_points.T + T[:3, 3:]).T @ obs.plane[:3] + obs.plane[3]
    assert abs(lowest.min()) < 0.003  # resting on it
    A, b = T[:3, :3].T[None], (-T[:3, :3].T @ T[:3, 3])[None]
    sunk = b + (T[:3, :3].T @ (0.02 * obs.plane[:3]))[None]  # the object 2 cm down
    tol = (estimator.config.free_space_tol_m, estimator.config.silhouette_tol_m)
    assert free_space_share(obs, index, A, b, *tol)[0] == 0.0
    assert free_space_share(obs, index, A, sunk, *tol)[0] > 0.05


def test_a_seed_beside_the_grid_survives_the_first_round(lblock):
    """The first coarse round has nothing scored to cut by: a seed near the truth is searched
    beside a grid too coarse to find it (its first round's count is the grid's own size)."""
    asset, record, views = lblock
    view = views[2]  # half a turn from the grid's nearest rotation
    coarse = SearchConfig(
        subdivisions=0, inplane=1, rounds=((12, 64, 2), (4, 200, 2)), keep=2, free_turn_deg=()
    )
    est = RGBDEstimator(coarse)
    query = _query(view)
    alone = est.search(query, record)
    near = view.T_cam_obj @ make_T(Rotation.from_rotvec([0.15, -0.1, 0.1]).as_matrix(), [0, 0, 0])
    seeded = est.search(query, record, near[None])
    assert seeded.ok and rotation_error_deg(view.T_cam_obj, seeded.T_cam_obj) < 3.0
    # The grid alone lands elsewhere: the seed, not the grid, found the pose.
    assert not alone.ok or rotation_error_deg(view.T_cam_obj, alone.T_cam_obj) > 10.0
