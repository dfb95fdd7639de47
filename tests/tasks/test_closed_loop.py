"""Closed loop during the approach, on real physics: the push and the slide that stress a
grasp, the corrections `execute_grasp` takes from its waypoint callback, `attempt_grasp`
re-planning from re-estimates, and the perturb sweep's records and report."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from perception.detectors import Detector
from perception.references import register
from perception.sim_query import TruthDetector, camera_query
from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from sim.arm import ArmController
from sim.simulation import Simulation
from tasks.evaluation.closed_loop import BACKOUT_S, LEG_S, TargetWatch
from tasks.evaluation.config import EvalConfig
from tasks.evaluation.grasping import TargetSlide, attempt_grasp, push_object
from tasks.evaluation.stress import run_stress
from tasks.exceptions import ConfigError
from tasks.grasp_execution import ExecutionConfig, execute_grasp
from tasks.grasp_planner import OracleGraspPlanner


def one_object(family: str, seed: int = 1) -> tuple[Simulation, str]:
    config = SceneConfig(n_objects=1, objects=ProceduralObjects(split="test", families=(family,)))
    sim = Simulation(build_scene(config, np.random.default_rng(seed)))
    return sim, sim.objects[0]


def xy(sim: Simulation, name: str) -> np.ndarray:
    return sim.T_world_obj(name)[:2, 3].copy()


def test_a_push_moves_the_object_the_distance_asked_in_the_table_plane():
    sim, name = one_object("box")
    for distance in (0.01, 0.03, 0.05):
        sim.reset()
        before = sim.T_world_obj(name)
        moved = push_object(sim, name, distance, np.random.default_rng(0))
        after = sim.T_world_obj(name)
        assert moved == pytest.approx(distance, abs=0.003)
        assert np.linalg.norm(after[:2, 3] - before[:2, 3]) == pytest.approx(moved)
        assert after[2, 3] == pytest.approx(before[2, 3], abs=0.005)  # still on the table


def test_a_slide_carries_the_object_at_its_speed_until_the_hand_touches_it():
    sim, name = one_object("box")
    sim.reset()
    arm = ArmController(sim.model, sim.data)
    slide = TargetSlide(sim, name, 0.02, 0.5 * np.pi, arm.arm_geoms)
    arm.on_tick = slide
    start = xy(sim, name)
    arm.hold(0.5)
    assert np.linalg.norm(xy(sim, name) - start) < 1e-3  # not started: it rests
    slide.start()
    arm.hold(1.0)
    step = xy(sim, name) - start
    assert step[1] == pytest.approx(0.02, abs=0.002) and abs(step[0]) < 0.002
    assert slide.distance_m == pytest.approx(np.linalg.norm(step), abs=5e-4)
    # Touch it: the belt stops for good.
    grasp = OracleGraspPlanner(sim, arm).plan_object(name)[0]
    out = execute_grasp(sim, arm, grasp.T_world_grasp, grasp.opening_m, name)
    assert not slide.running
    assert out.motions["close"].status == "stalled"  # closed on it, not on air


def test_execute_grasp_takes_a_correction_at_a_waypoint_and_backs_out_first():
    sim, name = one_object("box")
    sim.reset()
    arm = ArmController(sim.model, sim.data)
    good = OracleGraspPlanner(sim, arm).plan_object(name)[0]
    wrong = good.T_world_grasp.copy()
    wrong[:3, 3] += 0.04 * wrong[:3, 0]  # 4 cm along the closing axis: one pad on top
    asked: list[tuple[str, float]] = []

    def waypoint(stage: str, approached_m: float):
        asked.append((stage, round(approached_m, 6)))
        if stage == "approach" and len(asked) == 2:
            return good.T_world_grasp, good.opening_m
        return None

    out = execute_grasp(sim, arm, wrong, good.opening_m, name, waypoint=waypoint)
    assert asked[:2] == [("pregrasp", 0.0), ("approach", 0.05)]  # pre-grasp, then half way
    assert asked[2:] == [("pregrasp", 0.0), ("approach", 0.05)]  # again, from the new grasp
    assert out.corrections == 1 and "retreat" in out.motions
    assert out.success, out.summary()


def test_corrections_stop_at_the_limit_and_bad_settings_are_refused():
    sim, name = one_object("box")
    sim.reset()
    arm = ArmController(sim.model, sim.data)
    good = OracleGraspPlanner(sim, arm).plan_object(name)[0]
    calls = []

    def always(stage: str, approached_m: float):
        calls.append(stage)
        return good.T_world_grasp, good.opening_m

    config = ExecutionConfig(max_corrections=2)
    out = execute_grasp(sim, arm, good.T_world_grasp, good.opening_m, name, config, waypoint=always)
    assert out.corrections == 2 and len(calls) == 2
    assert out.success
    with pytest.raises(ConfigError, match="approach_checks must be an integer >= 0"):
        ExecutionConfig(approach_checks=-1)
    with pytest.raises(ConfigError, match="opening"):
        execute_grasp(
            sim, arm, good.T_world_grasp, good.opening_m, name,
            waypoint=lambda stage, d: (good.T_world_grasp, 0.5),
        )  # fmt: skip


def test_closed_loop_plans_again_after_a_push_and_open_loop_cannot():
    sim, name = one_object("box", seed=3)
    record = register(sim.asset(name), 5, np.random.default_rng(1), features=())
    T0 = sim.T_world_obj(name)
    seen: list[np.ndarray] = []

    def truth() -> np.ndarray:  # a perfect tracker: the pose where the object is now
        seen.append(sim.T_world_obj(name))
        return seen[-1]

    closed = attempt_grasp(
        sim, name, T0, record, np.random.default_rng(4), reestimate=truth, perturb_m=0.04
    )
    opened = attempt_grasp(sim, name, T0, record, np.random.default_rng(4), perturb_m=0.04)
    for outcome in (closed, opened):
        assert outcome.info["perturbation_m"] == pytest.approx(0.04, abs=0.003)
    # The first re-estimate sees the object pushed 4 cm: it plans again and grasps.
    assert np.linalg.norm(seen[0][:2, 3] - T0[:2, 3]) == pytest.approx(0.04, abs=0.003)
    assert closed.info["replans"] >= 1 and closed.info["reestimates"] >= 2
    assert closed.success, closed.failure
    assert not opened.success  # 4 cm off, the fingers close beside it or on top of it
    assert "reestimates" not in opened.info


def test_the_perturb_sweep_runs_each_push_in_every_loop_mode_on_the_same_episodes(tmp_path):
    base = EvalConfig(estimators=("oracle",), episodes=1, seed=5, clutter=2, overlays=0)
    base = base.with_(video=False, image_size=(160, 120))
    report = run_stress("perturb", base, tmp_path, values=(0.03,), progress=False)
    result = json.loads((tmp_path / "stress.json").read_text())
    assert set(result["runs"]["3cm"]) == {"open", "closed-wrist", "closed-scene"}
    objects = set()
    for mode in ("open", "closed-wrist", "closed-scene"):
        lines = (tmp_path / "3cm" / mode / "episodes.jsonl").read_text().splitlines()
        (rec,) = [json.loads(line) for line in lines]
        assert rec["grasp_info"]["loop"] == mode and rec["grasp_info"]["push_m"] == 0.03
        objects.add(rec["object"])
        if mode != "open":
            log = rec["grasp_info"]["reestimate_log"]
            assert log and all(entry["camera"] == mode.split("-")[1] for entry in log)
    assert len(objects) == 1  # the same scene in every mode
    assert "closed-wrist - open" in result["paired"]["3cm"]
    assert "| 3cm | closed-wrist |" in report.read_text()
    with pytest.raises(ConfigError, match="not one of them"):
        run_stress("perturb", base, tmp_path / "x", values=(0.04,), progress=False)


def _at(x: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, 0.0, 0.05]
    return T


def test_a_still_target_whose_re_estimates_jitter_is_not_read_as_moving():
    watch = TargetWatch(_at(0.5))
    assert watch.replan_pose("pregrasp", 1.0, _at(0.5)) is None
    # 2.8 mm between re-estimates an approach leg apart is 6.2 mm/s, above MOVING_M_S, but
    # within what re-estimates of a target at rest scatter: no motion, no new plan.
    assert watch.replan_pose("approach", 1.0 + LEG_S, _at(0.5028)) is None


def test_a_sliding_target_is_planned_for_where_it_will_be_when_the_fingers_close():
    watch = TargetWatch(_at(0.5))
    assert watch.replan_pose("pregrasp", 1.0, _at(0.5)) is None
    # 1 cm/s for a leg: 4.5 mm, under pose_moved's 5 mm, but by the closing a leg later it
    # would be 9 mm off the plan: planned again, for a back-out and two legs ahead.
    T = watch.replan_pose("approach", 1.0 + LEG_S, _at(0.5 + 0.01 * LEG_S))
    assert T is not None
    assert T[0, 3] == pytest.approx(0.5 + 0.01 * LEG_S + 0.01 * (2 * LEG_S + BACKOUT_S))


class _PrefersSmall(Detector):
    """The truth detector scored 1 / pixels^2, its priors kept: a real detector whose
    confidence makes the view with fewer target pixels the better one (score x pixels)."""

    name = "prefers-small"
    reads_truth = True  # it answers from the segmentation

    def __init__(self) -> None:
        self.truth, self.priors = TruthDetector(), []

    def detect(self, frame, record, *, prior=None):
        self.priors.append(prior)
        return [
            dataclasses.replace(d, score=1.0 / float(d.mask.sum()) ** 2)
            for d in self.truth.detect(frame, record)
        ]


def test_re_detection_takes_the_last_pose_as_prior_and_the_camera_its_detections_show_best():
    from perception.estimators import make_estimator
    from sim.scene_render import SceneRenderer
    from tasks.evaluation.closed_loop import reestimator, view_quality

    sim, name = one_object("box", seed=3)
    record = register(sim.asset(name), 5, np.random.default_rng(1), features=())
    config = EvalConfig(estimators=("oracle",), closed_loop=True, closed_loop_camera="best")
    T_est = sim.T_world_obj(name) @ _at(0.01)  # the open-loop estimate, 1 cm off
    with SceneRenderer(sim, 160, 120) as renderer:
        cams = ("panda/wrist", sim.scene.camera)
        by_mask = {c: view_quality(camera_query(sim, renderer, c, name, None)) for c in cams}
        detector = _PrefersSmall()
        by_detector = {
            c: view_quality(camera_query(sim, renderer, c, name, None, detector=detector))
            for c in cams
        }
        assert min(by_mask.values()) > 0  # both cameras see it
        chosen = max(by_detector, key=by_detector.get)
        assert chosen != max(by_mask, key=by_mask.get)  # the detections decide, not the mask
        detector.priors.clear()
        log: list[dict] = []
        oracle = make_estimator("oracle")
        again = reestimator(sim, renderer, name, oracle, record, config, None, T_est, log, detector)
        T_new = again()
        assert T_new is not None
        assert log[0]["camera"] == ("scene" if chosen == sim.scene.camera else "wrist")
        assert log[0]["detection"]["detector"] == "prefers-small"
        assert log[0]["detection"]["iou"] == 1.0 and log[0]["failure"] is None
        for prior, c in zip(detector.priors, cams, strict=True):  # the last pose in each camera
            np.testing.assert_allclose(prior, np.linalg.inv(sim.T_world_cam(c)) @ T_est)
        again()
        np.testing.assert_allclose(
            detector.priors[-1], np.linalg.inv(sim.T_world_cam(cams[1])) @ T_new, atol=1e-9
        )


def test_a_real_detector_s_re_detection_counts_only_near_the_track():
    """`gated`: of the detections, the one whose box overlaps most the target's box projected
    at the last pose counts; one away from it (a neighbour, the fingers) does not."""
    from perception.types import Detection
    from sim.scene_render import SceneRenderer
    from tasks.evaluation.closed_loop import gated

    sim, name = one_object("box", seed=3)
    record = register(sim.asset(name), 2, np.random.default_rng(1), features=())
    camera = sim.scene.camera
    with SceneRenderer(sim, 160, 120) as renderer:
        cq = camera_query(sim, renderer, camera, name, None)
    true = cq.detection
    u0, v0, u1, v1 = true.box_xyxy
    far = Detection(np.array([0.0, 0.0, 4.0, 4.0]) if u0 > 20 else np.array([150, 110, 160, 120.0]))
    both = dataclasses.replace(
        cq, query=dataclasses.replace(cq.query, detection=far), detections=(far, true)
    )
    T = sim.T_cam_obj(camera, name)
    kept = gated(both, record, T)
    assert kept.query.detection is true and kept.detections == (true, far)
    assert gated(cq, record, T) is cq  # the best is near: nothing changes
    away = T.copy()
    away[0, 3] += 0.4  # 40 cm along the camera's x axis
    lost = gated(both, record, away)  # the track 40 cm to the side: neither is near it
    assert lost.query is None and lost.detections == ()
    only_far = dataclasses.replace(both, detections=(far,))
    assert gated(only_far, record, T).query is None
