import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry import make_T
from perception import metrics
from perception.exceptions import InvalidInputError


def _random_T(rng, n=None):
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.normal(0, 0.1, (3,) if n is None else (n, 3)) + [0, 0, 0.6]
    T = np.zeros((*R.shape[:-2], 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def test_metrics_match_hand_computed_cases():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    T_gt = np.eye(4)
    shifted = make_T(np.eye(3), [0.03, 0.04, 0.0])
    assert metrics.add(pts, T_gt, shifted) == pytest.approx(0.05)
    assert metrics.translation_error_cm(T_gt[:3, 3], shifted[:3, 3]) == pytest.approx(5.0)
    rz90 = make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0, 0, 0])
    assert metrics.rotation_error_deg(T_gt[:3, :3], rz90[:3, :3]) == pytest.approx(90.0)
    # 90 degrees about z moves (1,0,0) and (0,1,0) by sqrt(2) each.
    assert metrics.add(pts, T_gt, rz90) == pytest.approx((np.sqrt(2) + np.sqrt(2)) / 4)
    assert metrics.adds(pts, T_gt, rz90) == pytest.approx(1 / 4)  # only (1,0,0) moves off
    assert metrics.diameter(pts) == pytest.approx(np.sqrt(2))
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    T_gt2 = make_T(np.eye(3), [0, 0, 2.0])
    T_est2 = make_T(np.eye(3), [0.02, 0, 2.0])
    # 2 cm at depth 2 m is 1 px; the point at depth 3 m moves 2/3 px.
    assert metrics.proj2d(pts, K, T_gt2, T_est2) == pytest.approx((3 + 2 / 3) / 4)
    assert metrics.auc(np.array([0.0, 0.05, 0.2, np.inf])) == pytest.approx((1 + 0.5) / 4)
    assert metrics.add_01d(np.array([0.009, 0.011, np.inf]), 0.1) == pytest.approx(1 / 3)
    assert metrics.proj2d_5px(np.array([4.9, 5.1])) == 0.5


def test_batched_metrics_agree_with_a_slow_loop():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 0.05, (300, 3))
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    T_gt, T_est = _random_T(rng, 25), _random_T(rng, 25)
    add, adds = metrics.add(pts, T_gt, T_est), metrics.adds(pts, T_gt, T_est)
    p2d = metrics.proj2d(pts, K, T_gt, T_est)
    rot = metrics.rotation_error_deg(T_gt[:, :3, :3], T_est[:, :3, :3])
    for i in range(25):
        a = pts @ T_gt[i, :3, :3].T + T_gt[i, :3, 3]
        b = pts @ T_est[i, :3, :3].T + T_est[i, :3, 3]
        assert add[i] == pytest.approx(
            np.mean([np.linalg.norm(x - y) for x, y in zip(a, b, strict=True)])
        )
        closest = [min(np.linalg.norm(x - y) for y in b) for x in a]
        assert adds[i] == pytest.approx(np.mean(closest))
        ua, ub = a @ K.T, b @ K.T
        ua, ub = ua[:, :2] / ua[:, 2:], ub[:, :2] / ub[:, 2:]
        assert p2d[i] == pytest.approx(np.linalg.norm(ua - ub, axis=1).mean())
        R = T_gt[i, :3, :3].T @ T_est[i, :3, :3]
        assert rot[i] == pytest.approx(np.degrees(Rotation.from_matrix(R).magnitude()), abs=1e-6)
    brute = max(np.linalg.norm(p - q) for p in pts for q in pts)
    assert metrics.diameter(pts) == pytest.approx(brute)


def test_adds_of_symmetric_object_under_its_symmetry_is_zero():
    # A cylinder's points, symmetric about z: any rotation about z maps the set to itself.
    angles = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    ring = np.stack([0.03 * np.cos(angles), 0.03 * np.sin(angles), np.zeros(72)], 1)
    pts = np.concatenate([ring + [0, 0, z] for z in (-0.05, 0.0, 0.05)])
    T_gt = _random_T(np.random.default_rng(1))
    sym = make_T(Rotation.from_euler("z", 35, degrees=True).as_matrix(), [0, 0, 0])
    sym[:3, :3] = Rotation.from_euler("z", 5 * 35, degrees=True).as_matrix()  # on the grid
    T_est = T_gt @ sym
    assert metrics.adds(pts, T_gt, T_est) == pytest.approx(0.0, abs=1e-12)
    assert metrics.add(pts, T_gt, T_est) > 0.01


def test_failed_estimates_count_as_infinite_error():
    pts = np.random.default_rng(2).normal(size=(10, 3))
    T_gt = np.stack([np.eye(4)] * 3)
    T_est = T_gt.copy()
    T_est[1] = np.nan
    for fn in (metrics.add, metrics.adds):
        e = fn(pts, T_gt, T_est)
        assert np.isfinite(e[[0, 2]]).all() and np.isinf(e[1])
        assert np.isinf(fn(pts, np.eye(4), None))
    assert np.isinf(metrics.rotation_error_deg(np.eye(3), None))
    assert np.isinf(metrics.translation_error_cm(np.zeros(3), None))
    assert metrics.auc(np.array([np.inf])) == 0.0
    assert metrics.add_or_adds(
        np.array([1.0, 1.0]), np.array([0.5, 0.5]), [True, False]
    ).tolist() == [
        0.5,
        1.0,
    ]


_EYES = np.stack([np.eye(3)] * 3)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: metrics.rotation_error_deg(np.eye(3), 5 * np.eye(3)), "rotation matrices"),
        (lambda: metrics.rotation_error_deg(np.diag([1.0, 1, -1]), np.eye(3)), "det"),
        (lambda: metrics.rotation_error_deg(np.eye(3), np.eye(4)), "two rotations"),
        (lambda: metrics.rotation_error_deg(_EYES[:3], _EYES[:2]), "do not match"),
        (lambda: metrics.translation_error_cm(np.zeros(3), np.zeros(2)), r"\[\.\.\., 3\]"),
        (lambda: metrics.translation_error_cm(np.zeros((3, 3)), np.zeros((2, 3))), "do not match"),
        (lambda: metrics.auc(np.array([0.01]), max_m=0.0), "max_m"),
        (lambda: metrics.auc(np.array([0.01]), max_m=np.nan), "max_m"),
        (lambda: metrics.accuracy(np.array([np.nan, 0.1]), 0.5), "mark failures with inf"),
        (lambda: metrics.accuracy(np.ones(3), np.ones(2)), "one per error"),
        (lambda: metrics.accuracy(np.ones(3), np.nan), "threshold holds NaN"),
        (lambda: metrics.add_01d(np.array([0.01]), np.nan), "diameters"),
        (lambda: metrics.add_01d(np.array([0.01]), -1.0), "diameters"),
        (lambda: metrics.add_or_adds(np.ones(3), np.ones(2), True), "must match"),
        (lambda: metrics.add_or_adds(np.ones(3), np.ones(3), [True, False]), "must match"),
    ],
)
def test_metrics_refuse_bad_input_with_a_clear_error(call, match):
    with pytest.raises(InvalidInputError, match=match):
        call()


def test_metrics_keep_the_encodings_callers_use():
    # a failure is None or NaN in the estimate, or inf in the errors: an infinite error
    assert np.isinf(metrics.rotation_error_deg(np.eye(4), None))
    assert np.isinf(metrics.rotation_error_deg(np.eye(3), np.full((3, 3), np.nan)))
    assert metrics.rotation_error_deg(np.eye(4), np.eye(4)) == 0.0  # poses, both [4, 4]
    assert metrics.accuracy(np.array([np.inf, 0.1]), 0.5) == 0.5
    # diameter 0 stands for an unknown object (tasks/evaluation/summary.py): never a hit
    assert metrics.add_01d(np.array([0.0, 0.001]), np.array([0.0, 0.1])) == 0.5


def test_proj2d_is_infinite_or_an_error_where_the_truth_is_behind_the_camera():
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]])
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    straddling = make_T(np.eye(3), [0.0, 0.0, -0.05])  # one point in front, three behind
    assert np.isinf(metrics.proj2d(pts, K, straddling, straddling))
    behind = make_T(np.eye(3), [0.0, 0.0, -0.6])  # an OpenGL-convention pose, say
    with pytest.raises(InvalidInputError, match="OpenCV"):
        metrics.proj2d(pts, K, behind, make_T(np.eye(3), [0.0, 0.0, 0.6]))
    K[2, 2] = 0.0
    with pytest.raises(InvalidInputError, match="pinhole"):
        metrics.proj2d(pts, K, np.eye(4), np.eye(4))


def test_add_up_to_a_symmetry_scores_a_plain_box_s_half_turn_as_the_true_pose():
    from perception.metrics import add, add_up_to
    from perception.symmetry import rotation_about

    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (200, 3)) * [0.05, 0.03, 0.01]  # a box's points, centred
    half = rotation_about(np.array([0.0, 0.0, 1.0]), np.pi, np.zeros(3))
    T_gt = np.eye(4)
    T_gt[:3, 3] = [0.1, 0.0, 0.8]
    turned = T_gt @ half
    group = np.stack([np.eye(4), half])
    assert add(pts, T_gt, turned) > 0.02
    assert add_up_to(pts, T_gt, turned, group) == pytest.approx(0.0, abs=1e-12)
    assert add_up_to(pts, T_gt, turned, np.eye(4)[None]) == pytest.approx(add(pts, T_gt, turned))
    assert add_up_to(pts, T_gt, None, group) == np.inf
    for bad in (np.zeros((0, 4, 4)), np.eye(3)[None], 2 * np.eye(4)[None]):
        with pytest.raises(InvalidInputError):
            add_up_to(pts, T_gt, turned, bad)
