"""query_from_camera: the query of a simulated camera, checked against the sim's own images."""

from __future__ import annotations

import numpy as np
import pytest

from perception.detection import detection_from_mask, mask_box
from perception.detectors import Detector, Frame, detector_names, make_detector
from perception.exceptions import DepthRequiredError, InvalidInputError
from perception.sim_query import (
    TruthDetector,
    camera_query,
    detection_facts,
    detector_for,
    query_from_camera,
    render_frame,
)
from perception.types import Query
from scenes.builder import CameraConfig, SceneConfig, build_scene
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation


@pytest.fixture(scope="module")
def scene():
    """A small scene with the arm, rendered at 160 x 120, and its visible objects."""
    config = SceneConfig(n_objects=3, camera=CameraConfig(width=160, height=120))
    sim = Simulation(build_scene(config, np.random.default_rng(3)))
    with SceneRenderer(sim) as renderer:
        seg = renderer.segmentation("scene")
        visible = [n for n in sim.objects if (seg == sim.object_id(n)).sum() >= 20]
        assert visible, "the test scene shows no object"
        yield sim, renderer, seg, visible


def test_the_query_is_the_cameras_images_with_the_targets_detection_and_depth(scene):
    sim, renderer, seg, visible = scene
    rgb, depth = renderer.rgb("scene"), renderer.depth("scene")
    for name in visible:
        q = query_from_camera(sim, renderer, "scene", name, None)
        assert isinstance(q, Query)
        mask = seg == sim.object_id(name)
        np.testing.assert_array_equal(q.detection.mask, mask)
        np.testing.assert_array_equal(q.detection.box_xyxy, mask_box(mask))
        np.testing.assert_array_equal(q.rgb, rgb)
        np.testing.assert_array_equal(q.depth, depth)
        np.testing.assert_array_equal(q.K, renderer.K("scene"))
        assert (q.depth[mask] > 0).all()  # the target's surface is hit at every pixel of it
        assert q.image_size == (160, 120)
        assert query_from_camera(sim, renderer, "scene", name, None, with_depth=False).depth is None


def test_box_noise_draws_from_the_rng_as_detection_from_mask_does(scene):
    sim, renderer, seg, visible = scene
    name = visible[0]
    mask = seg == sim.object_id(name)
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(2):  # the same stream, query after query
        q = query_from_camera(sim, renderer, "scene", name, rng_a, detection_noise=0.1)
        det = detection_from_mask(mask, rng_b, box_jitter=0.1)
        np.testing.assert_array_equal(q.detection.box_xyxy, det.box_xyxy)
        np.testing.assert_array_equal(q.detection.mask, mask)  # the mask stays exact
    assert rng_a.random() == rng_b.random()
    assert not np.array_equal(q.detection.box_xyxy, mask_box(mask))


def test_one_frame_serves_several_targets(scene):
    sim, renderer, seg, visible = scene
    frame = render_frame(renderer, "scene")
    for name in visible:
        shared = query_from_camera(sim, renderer, "scene", name, None, frame=frame)
        fresh = query_from_camera(sim, renderer, "scene", name, None)
        assert shared.rgb is frame.rgb
        for a, b in ((shared.rgb, fresh.rgb), (shared.depth, fresh.depth)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(shared.detection.box_xyxy, fresh.detection.box_xyxy)
    assert query_from_camera(sim, renderer, "scene", name, None, frame=frame, with_depth=False)
    no_depth = render_frame(renderer, "scene", with_depth=False)
    assert no_depth.depth is None
    assert query_from_camera(sim, renderer, "scene", name, None, frame=no_depth).depth is None


def test_a_hidden_target_has_no_query_and_draws_nothing(scene):
    sim, renderer, seg, visible = scene
    name = visible[0]
    qpos = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.body_id(name)]]
    saved = sim.data.qpos.copy()
    try:
        sim.data.qpos[qpos : qpos + 3] += (0.0, 0.0, -5.0)  # under the table, out of sight
        sim.forward()
        rng = np.random.default_rng(1)
        assert query_from_camera(sim, renderer, "scene", name, rng, detection_noise=0.1) is None
        assert rng.random() == np.random.default_rng(1).random()
    finally:
        sim.data.qpos[:] = saved
        sim.forward()


def test_mask_and_depth_noise_draw_after_the_box_from_the_same_rng(scene):
    from sim.depth_noise import DepthNoise, degrade_depth

    sim, renderer, seg, visible = scene
    name = visible[0]
    mask = seg == sim.object_id(name)
    frame = render_frame(renderer, "scene")
    exact_depth = frame.depth.copy()
    noise = DepthNoise()
    rng_a, rng_b = np.random.default_rng(8), np.random.default_rng(8)
    q = query_from_camera(
        sim, renderer, "scene", name, rng_a, detection_noise=0.1, frame=frame,
        depth_noise=noise, mask_noise_px=2.0,
    )  # fmt: skip
    det = detection_from_mask(mask, rng_b, box_jitter=0.1, mask_noise_px=2.0)
    depth = degrade_depth(exact_depth, frame.K, rng_b, noise)
    np.testing.assert_array_equal(q.detection.box_xyxy, det.box_xyxy)
    np.testing.assert_array_equal(q.detection.mask, det.mask)
    np.testing.assert_array_equal(q.depth, depth)
    assert rng_a.random() == rng_b.random()
    np.testing.assert_array_equal(frame.depth, exact_depth)  # the shared frame is untouched
    assert not np.array_equal(q.depth, exact_depth)


def test_no_sensor_noise_draws_nothing_and_changes_nothing(scene):
    from sim.depth_noise import DepthNoise

    sim, renderer, seg, visible = scene
    name = visible[0]
    rng = np.random.default_rng(9)
    state = rng.bit_generator.state
    q = query_from_camera(
        sim, renderer, "scene", name, rng, depth_noise=DepthNoise.off(), mask_noise_px=0.0
    )
    plain = query_from_camera(sim, renderer, "scene", name, None)
    assert rng.bit_generator.state == state
    np.testing.assert_array_equal(q.depth, plain.depth)
    np.testing.assert_array_equal(q.detection.mask, plain.detection.mask)
    with pytest.raises(InvalidInputError, match="rng"):
        query_from_camera(sim, renderer, "scene", name, None, depth_noise=DepthNoise())


def test_a_simulated_query_carries_its_truth_and_the_oracle_answers_from_it(scene):
    from perception.estimators import make_estimator
    from perception.exceptions import PerceptionError
    from perception.references import register

    sim, renderer, seg, visible = scene
    name = visible[0]
    q = query_from_camera(sim, renderer, "scene", name, None)
    np.testing.assert_array_equal(q.truth, sim.T_cam_obj("scene", name))
    record = register(sim.asset(name), 2, np.random.default_rng(0), features=())
    oracle = make_estimator("oracle")
    est = oracle.estimate(q, record)  # no set_ground_truth: the query says it
    np.testing.assert_array_equal(est.T_cam_obj, q.truth)
    # A real camera's query has no truth: the oracle says how to give it one.
    real = Query(q.rgb, q.K, q.detection, q.depth)
    with pytest.raises(PerceptionError, match="no ground truth"):
        oracle.estimate(real, record)
    with pytest.raises(InvalidInputError, match="query truth"):
        Query(q.rgb, q.K, q.detection, q.depth, truth=np.full((4, 4), np.nan))


class _Neighbour(Detector):
    """A real detector that answers another object's visible pixels (a neighbour taken for
    the target), and the depth it was given, to check what camera_query passes it."""

    name = "neighbour"
    needs_depth = True
    reads_truth = True  # it answers from the segmentation

    def __init__(self, other_id: int) -> None:
        self.other_id, self.seen = other_id, []

    def detect(self, frame, record, *, prior=None):
        self.seen.append((frame.depth, prior))
        return [detection_from_mask(frame.segmentation == self.other_id, None)]


def test_the_truth_detector_by_name_is_the_default_query_bit_for_bit(scene):
    from sim.depth_noise import DepthNoise

    sim, renderer, seg, visible = scene
    name = visible[0]
    kw = dict(depth_noise=DepthNoise())
    default = camera_query(
        sim, renderer, "scene", name, np.random.default_rng(3), detection_noise=0.1,
        mask_noise_px=2.0, **kw,
    )  # fmt: skip
    named = camera_query(
        sim, renderer, "scene", name, np.random.default_rng(3),
        detector=detector_for("truth", 0.1, 2.0), **kw,
    )  # fmt: skip
    np.testing.assert_array_equal(default.query.detection.box_xyxy, named.query.detection.box_xyxy)
    np.testing.assert_array_equal(default.query.detection.mask, named.query.detection.mask)
    np.testing.assert_array_equal(default.query.depth, named.query.depth)
    assert default.detector == named.detector == "truth"
    assert named.detections == (named.query.detection,) and named.detection.score == 1.0
    facts = detection_facts(named, sim, name)
    assert facts["overlaps"] == name and 0.5 < facts["iou"] < 1.0  # the noise moved the mask
    exact = detection_facts(camera_query(sim, renderer, "scene", name, None), sim, name)
    assert exact["iou"] == 1.0 and exact["target_px"] == int((seg == sim.object_id(name)).sum())
    with pytest.raises(InvalidInputError, match="truth detector alone"):
        detector_for("perception.sim_query:TruthDetector", 0.1)
    with pytest.raises(InvalidInputError, match="has its own"):
        camera_query(
            sim, renderer, "scene", name, None, detector=detector_for("truth"), mask_noise_px=1
        )


def test_a_detection_of_a_neighbour_is_recorded_as_such(scene):
    sim, renderer, seg, visible = scene
    if len(visible) < 2:
        pytest.skip("the test scene shows one object")
    target, other = visible[:2]
    neighbour = _Neighbour(sim.object_id(other))
    prior = np.eye(4)
    cq = camera_query(sim, renderer, "scene", target, None, detector=neighbour, prior=prior)
    assert cq.query is not None and cq.detector == "neighbour"
    np.testing.assert_array_equal(cq.query.detection.mask, seg == sim.object_id(other))
    depth, given_prior = neighbour.seen[-1]
    np.testing.assert_array_equal(depth, renderer.depth("scene"))
    assert given_prior is prior
    facts = detection_facts(cq, sim, target)
    assert facts["found"] and facts["overlaps"] == other and facts["iou"] == 0.0
    assert facts["score"] == 1.0 and len(facts["box"]) == 4
    with pytest.raises(DepthRequiredError, match="needs depth"):
        camera_query(sim, renderer, "scene", target, None, detector=neighbour, with_depth=False)
    assert issubclass(DepthRequiredError, InvalidInputError)


class _Looks(Detector):
    """A real detector that keeps the frames it was given and finds nothing."""

    name = "looks"

    def __init__(self) -> None:
        self.frames = []

    def detect(self, frame, record, *, prior=None):
        self.frames.append(frame)
        return []


def test_a_detector_that_does_not_read_the_truth_gets_a_plain_frame(scene):
    sim, renderer, seg, visible = scene
    looks = _Looks()
    cq = camera_query(sim, renderer, "scene", visible[0], None, detector=looks)
    assert cq.query is None and cq.detections == () and cq.detection is None
    (frame,) = looks.frames
    assert type(frame) is Frame and not hasattr(frame, "segmentation")
    np.testing.assert_array_equal(frame.rgb, renderer.rgb("scene"))
    facts = detection_facts(cq, sim, visible[0])
    assert not facts["found"] and facts["iou"] is None and facts["target_px"] > 0


def test_a_truth_detector_needs_the_simulator_s_frame(scene):
    sim, renderer, seg, visible = scene
    frame = render_frame(renderer, "scene")
    with pytest.raises(InvalidInputError, match="SimFrame"):
        TruthDetector().detect(Frame(frame.rgb, frame.K, frame.depth), None)
    assert make_detector("truth").name == "truth" and "rgbd" in detector_names()
