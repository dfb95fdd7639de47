import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry import make_T
from perception.detection import detection_from_mask
from perception.estimators import estimator_names, make_estimator
from perception.estimators.base import Estimator, implausible_pose
from perception.exceptions import (
    InvalidInputError,
    PerceptionError,
    UnknownEstimatorError,
)
from perception.metrics import add, add_01d, diameter
from perception.references import register, render_query
from perception.types import Detection, PoseEstimate, Query
from scenes.procedural import FAMILIES, TEST_SEEDS, make_object
from sim.object_view import ObjectViewRenderer


def _query(view, detection=None, *, depth=True):
    """The Query of a view rendered by render_query: its detection from its mask (unless
    given), its depth (unless depth=False)."""
    det = detection_from_mask(view.mask) if detection is None else detection
    return Query(view.rgb, view.K, det, view.depth if depth else None)


def test_unknown_estimator_lists_the_valid_names():
    with pytest.raises(UnknownEstimatorError, match="matching") as info:
        make_estimator("sift")
    assert set(estimator_names()) <= set(info.value.valid)
    assert "matching+rgbd" in info.value.valid


@pytest.fixture(scope="module")
def mug():
    asset = make_object("mug", TEST_SEEDS[3])
    record = register(asset, 16, np.random.default_rng(0), features=("matching", "rgbd"))
    with ObjectViewRenderer(asset, 256, 256) as r:
        queries = [render_query(r, asset, np.random.default_rng([1, i])) for i in range(4)]
    return asset, record, queries


def test_oracle_returns_ground_truth_once_per_query(mug):
    asset, record, queries = mug
    q = queries[0]
    oracle = make_estimator("oracle", T_cam_obj=q.T_cam_obj)
    est = oracle.estimate(_query(q), record)
    assert est.ok and est.confidence == 1.0
    np.testing.assert_array_equal(est.T_cam_obj, q.T_cam_obj)
    assert est.corners_uv.shape == (8, 2) and "total" in est.timings_ms
    with pytest.raises(PerceptionError, match="set_ground_truth"):
        oracle.estimate(_query(q), record)


def test_estimators_reject_what_is_not_a_query(mug):
    asset, record, queries = mug
    q = queries[0]
    for name in ("matching", "oracle+rgbd"):
        with pytest.raises(InvalidInputError, match="must be a perception.types.Query"):
            make_estimator(name).estimate((q.rgb, q.K, detection_from_mask(q.mask)), record)


def test_matching_fails_with_a_reason_instead_of_a_garbage_pose(mug):
    asset, record, queries = mug
    q = queries[0]
    blank = np.full_like(q.rgb, 128)
    est = make_estimator("matching").estimate(
        Query(blank, q.K, detection_from_mask(q.mask)), record
    )
    assert not est.ok and est.T_cam_obj is None and "keypoints" in est.failure


def test_matching_reaches_90_percent_add_01d_with_16_references():
    """Unoccluded textured procedural objects (test seeds, every family), 16 references;
    queries at a random viewpoint and roll with the object about as large as in the
    references (its bounding sphere spans 60 to 90 % of a 256 x 256 view)."""
    matching = make_estimator("matching")
    errors, diameters = [], []
    for k, family in enumerate(FAMILIES):
        asset = make_object(family, TEST_SEEDS[10 + k])
        record = register(asset, 16, np.random.default_rng(k), features=("matching",))
        rng = np.random.default_rng([2, k])
        with ObjectViewRenderer(asset, 256, 256) as r:
            for _ in range(4):
                q = render_query(r, asset, rng, fill_range=(0.6, 0.9))
                est = matching.estimate(_query(q), record)
                errors.append(add(asset.model_points, q.T_cam_obj, est.T_cam_obj))
                diameters.append(diameter(asset.model_points))
    assert add_01d(np.array(errors), np.array(diameters)) >= 0.9


def test_box_half_turns_map_the_box_onto_itself():
    from perception.box import Box3D
    from perception.estimators.guided import box_half_turns

    box = Box3D(np.array([-0.02, 0.01, -0.05]), np.array([0.04, 0.03, 0.01]))
    corners = box.corners()
    turns = box_half_turns(box.min, box.max)
    assert turns.shape == (4, 4, 4)
    np.testing.assert_array_equal(turns[0], np.eye(4))
    for S in turns:
        R = S[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        moved = corners @ R.T + S[:3, 3]
        # the same 8 points, in another order (a half turn swaps faces)
        dist = np.linalg.norm(moved[:, None] - corners[None], axis=-1)
        assert np.allclose(dist.min(axis=1), 0.0, atol=1e-12)
    assert len({tuple(np.round(S.ravel(), 9)) for S in turns}) == 4


def test_guided_sift_makes_near_poses_precise_and_undoes_half_turns(mug):
    from perception.estimators.guided import Guided, box_half_turns

    asset, record, queries = mug
    pts, d = asset.model_points, diameter(asset.model_points)
    turns = box_half_turns(record.box.min, record.box.max)
    before, plain, turned = [], [], []
    for i, q in enumerate(queries):
        rng = np.random.default_rng(i)
        axis, shift = rng.normal(size=(2, 3))
        delta = make_T(  # 10 degrees about the object's origin and 1.5 cm, random directions
            Rotation.from_rotvec(np.radians(10.0) * axis / np.linalg.norm(axis)).as_matrix(),
            0.015 * shift / np.linalg.norm(shift),
        )
        T0 = q.T_cam_obj @ delta
        before.append(add(pts, q.T_cam_obj, T0) / d)
        # the near pose, and the same turned half about one of the box's axes: the corners of
        # a box cannot tell these apart, its texture can
        for T, out in ((T0, plain), (T0 @ turns[1 + i % 3], turned)):
            est = Guided(make_estimator("oracle", T_cam_obj=T)).estimate(_query(q), record)
            assert est.ok and "sift" in est.timings_ms
            out.append(add(pts, q.T_cam_obj, est.T_cam_obj) / d)
    assert min(before) > 0.1  # none within ADD-0.1d
    assert (np.array(plain) < 0.1).sum() >= 3, plain
    assert (np.array(turned) < 0.1).sum() >= 3, turned


def test_guided_sift_keeps_the_inner_pose_when_the_texture_gives_nothing(mug):
    from perception.estimators.guided import Guided

    asset, record, queries = mug
    q = queries[0]
    blank = np.full_like(q.rgb, 128)
    est = Guided(make_estimator("oracle", T_cam_obj=q.T_cam_obj)).estimate(
        Query(blank, q.K, detection_from_mask(q.mask)), record
    )
    np.testing.assert_array_equal(est.T_cam_obj, q.T_cam_obj)  # unchanged, not a failure


def test_guided_sift_falls_back_to_plain_matching_where_the_inner_pose_is_far_off(mug):
    from perception.estimators.guided import Guided

    asset, record, queries = mug
    matching = make_estimator("matching")
    for q in queries:
        plain = matching.estimate(_query(q), record)
        if plain.ok and add(asset.model_points, q.T_cam_obj, plain.T_cam_obj) < 0.1 * diameter(
            asset.model_points
        ):
            break
    else:
        pytest.fail("plain matching found no precise pose among the test's queries")
    # 90 degrees and 20 cm away: no reference keypoint projects near any query keypoint
    far = q.T_cam_obj @ make_T(Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]).as_matrix(), [0.2, 0, 0])
    outcomes = {}
    for fallback in (True, False):
        guided = Guided(make_estimator("oracle", T_cam_obj=far), unguided=False, fallback=fallback)
        outcomes[fallback] = guided.estimate(_query(q), record)
    np.testing.assert_allclose(outcomes[True].T_cam_obj, plain.T_cam_obj, atol=1e-9)
    np.testing.assert_array_equal(outcomes[False].T_cam_obj, far)  # the inner pose, unchanged

    class Fails(Estimator):  # any estimator that finds nothing, as a user might write one
        def estimate(self, query, record):
            return PoseEstimate.failed("found nothing")

    rescued = Guided(Fails()).estimate(_query(q), record)
    np.testing.assert_allclose(rescued.T_cam_obj, plain.T_cam_obj, atol=1e-9)
    assert not Guided(Fails(), fallback=False).estimate(_query(q), record).ok


def test_refinements_chain_by_name():
    from perception.estimators.base import split_refinements
    from perception.estimators.guided import Guided
    from perception.estimators.rgbd import Seeded

    assert split_refinements("boxdreamer+sift+rgbd") == ("boxdreamer", ("+sift", "+rgbd"))
    assert split_refinements("matching") == ("matching", ())
    est = make_estimator("matching+sift+rgbd")
    assert isinstance(est, Seeded) and isinstance(est.inner, Guided)
    assert est.name == "matching+sift+rgbd"
    assert make_estimator("oracle+sift").feature_key == "matching"  # shares its features
    with pytest.raises(UnknownEstimatorError) as info:
        make_estimator("nothing+sift")
    assert "boxdreamer+sift" in info.value.valid
    with pytest.raises(InvalidInputError, match="radii_px"):
        Guided(make_estimator("matching"), radii_px=(40.0, 0.0))


@pytest.fixture(scope="module")
def estimators():
    return {n: make_estimator(n) for n in ("oracle", "matching", "boxdreamer", "boxdreamer+sift")}


@pytest.mark.parametrize(
    ("query", "match"),
    [
        (lambda q, d, r: (q.K, Detection([10, 10, 10.01, 10.01]), r), "too small"),
        (lambda q, d, r: (q.K, Detection([1000, 1000, 1100, 1100]), r), "does not overlap"),
        (lambda q, d, r: (q.K, Detection([-1e9, -1e9, 1e9, 1e9]), r), "more than 4x"),
        (lambda q, d, r: (q.K, d, None), "must be an ObjectRecord"),
        (lambda q, d, r: (q.K, d, "mug.npz"), "must be an ObjectRecord"),
    ],
)
def test_estimators_refuse_degenerate_boxes_and_records(mug, estimators, query, match):
    asset, record, queries = mug
    q = queries[0]
    K, det, rec = query(q, detection_from_mask(q.mask), record)
    for est in estimators.values():
        est_T = getattr(est, "set_ground_truth", None)
        if est_T is not None:
            est_T(q.T_cam_obj)
        with pytest.raises(InvalidInputError, match=match):
            est.estimate(Query(q.rgb, K, det, q.depth), rec)


def test_a_one_pixel_detection_from_a_mask_is_still_a_query(mug, estimators):
    asset, record, queries = mug
    q = queries[0]
    v, u = np.argwhere(q.mask)[len(np.argwhere(q.mask)) // 2]
    one = np.zeros_like(q.mask)
    one[v, u] = True  # all but one pixel of the target hidden: a 1 x 1 px box
    det = detection_from_mask(one)
    for name in ("matching", "boxdreamer"):
        est = estimators[name].estimate(_query(q, det), record)
        assert est.ok or est.failure  # an answer, not an exception


def test_true_poses_are_plausible_however_little_is_seen_and_far_poses_are_not(mug):
    asset, record, queries = mug
    for q in queries:
        det = detection_from_mask(q.mask)
        (u0, v0, u1, v1), (cu, cv) = det.box_xyxy, 0.5 * (det.box_xyxy[:2] + det.box_xyxy[2:])
        sliver = Detection([cu - 1.5, cv - 1.5, cu + 1.5, cv + 1.5])  # 3 px of it visible
        grown = Detection([1.5 * u0 - 0.5 * u1, v0, 1.5 * u1 - 0.5 * u0, v1])  # 2x wider box
        for d in (det, sliver, grown):
            assert implausible_pose(q.T_cam_obj, q.K, d, record) is None
        far, behind = q.T_cam_obj.copy(), q.T_cam_obj.copy()
        far[:3, 3] *= 30.0  # the same image position, 30x too far for the box seen
        behind[:3, 3] *= -1.0
        for T in (far, behind):
            assert "implausible pose" in implausible_pose(T, q.K, det, record)


@pytest.mark.parametrize(
    ("name", "kwargs", "match", "listed"),
    [
        ("matching", {"foo": 1}, "unknown MatchingConfig setting", "ratio"),
        ("oracle", {"foo": 1}, "does not take", "T_cam_obj"),
        ("boxdreamer+rgbd", {"foo": 1}, "does not take", "n_refs"),
        (123, {}, "must be a str", "boxdreamer+sift"),
        (None, {}, "must be a str", "boxdreamer+sift"),
    ],
)
def test_make_estimator_refuses_unknown_settings_and_names_that_are_no_string(
    name, kwargs, match, listed
):
    with pytest.raises(InvalidInputError, match=match) as info:
        make_estimator(name, **kwargs)
    assert listed in str(info.value)  # names the valid settings or estimators


@pytest.mark.parametrize("name", ["oracle+rgbd", "matching+sift+rgbd"])
def test_seeded_search_without_usable_depth_fails_with_a_reason_instead_of_raising(mug, name):
    asset, record, queries = mug
    q = queries[0]
    est = make_estimator(name)
    det = detection_from_mask(q.mask)
    # zeros are valid input (no reading anywhere), and so is depth seen only off the target
    no_depth = Query(q.rgb, q.K, det)
    zeros = Query(q.rgb, q.K, det, np.zeros_like(q.depth))
    off_target = Query(q.rgb, q.K, det, np.where(q.mask, 0.0, 1.0))
    box_only = Query(q.rgb, q.K, Detection(det.box_xyxy), q.depth)
    for query, says in (
        (no_depth, "needs depth"),
        (zeros, "no depth inside the detection mask"),
        (off_target, "no depth inside the detection mask"),
        (box_only, "needs a detection mask"),
    ):
        if name == "oracle+rgbd":
            est.set_ground_truth(q.T_cam_obj)  # the seed: one per query
        out = est.estimate(query, record)
        assert not out.ok and out.T_cam_obj is None and says in out.failure
        assert "total" in out.timings_ms


def test_load_does_a_first_estimate_s_per_object_work_once(mug):
    # The corner network encodes the references in `load`, so the estimate that follows finds
    # them encoded (its "references" stage a lookup) and gives the pose it gives without.
    _, record, views = mug
    query = _query(views[0])
    cold = make_estimator("boxdreamer").estimate(query, record)
    warm = make_estimator("boxdreamer+sift")
    warm.load(record)  # a refinement passes it on to its inner estimator
    cache = warm.inner.reference_cache(record)
    assert warm.inner.reference_cache(record) is cache
    est = warm.inner.estimate(query, record)
    assert np.allclose(est.T_cam_obj, cold.T_cam_obj, atol=1e-6)
    make_estimator("oracle").load(record)  # the default does nothing, and raises nothing
