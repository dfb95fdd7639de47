"""Time per episode by stage, from the records' timings: each stage counted once where the
records repeat it, estimates and grasps summed, crashed episodes left out."""

from __future__ import annotations

import pytest

from tasks.evaluation.summary import STAGES, stage_times


def _row(episode, target, obj, estimator, estimate_ms, **extra):
    timings = {
        "scene_s": 2.0 + episode, "render_s": 0.5, "register_s": 1.0, "detect_ms": 100.0,
        "estimate_ms": estimate_ms, "episode_s": 10.0,
    }  # fmt: skip
    timings.update(extra)
    return {"episode": episode, "target": target, "object": obj, "estimator": estimator,
            "timings": timings}  # fmt: skip


def test_stages_count_repeated_timings_once_and_sum_estimates():
    rows = [
        # episode 0: two estimators on one target; two targets of one object in episode 1
        _row(0, "obj0_a", "a", "oracle", 10.0, grasp_plan_s=0.2, grasp_exec_s=1.0),
        _row(0, "obj0_a", "a", "rgbd", 250.0, grasp_plan_s=0.3, grasp_exec_s=2.0),
        _row(1, "obj0_a", "a", "oracle", 10.0),
        _row(1, "obj1_a", "a", "oracle", 20.0),
        {"episode": 2, "target": None, "object": None, "estimator": "oracle", "timings": {}},
    ]
    s = stage_times(rows)
    assert s["n_episodes"] == 2  # the crashed episode has no timings
    assert s["scene"]["total_s"] == pytest.approx(2.0 + 3.0)
    assert s["render"]["total_s"] == pytest.approx(1.0)
    assert s["register"]["total_s"] == pytest.approx(2.0)  # once per object and episode
    assert s["detect"]["total_s"] == pytest.approx(0.1 + 0.2)  # once per target
    assert s["estimate"]["total_s"] == pytest.approx(0.26 + 0.03)
    assert s["grasp_exec"]["total_s"] == pytest.approx(3.0)
    stage_sum = sum(s[name]["total_s"] for name, _ in STAGES) + s["other"]["total_s"]
    assert stage_sum == pytest.approx(s["episode"]["total_s"]) == pytest.approx(20.0)
    assert s["episode"]["share"] == pytest.approx(1.0)
    assert s["scene"]["median_s"] == pytest.approx(2.5)


def test_no_timed_episode_gives_nulls():
    s = stage_times([{"episode": 0, "target": None, "object": None, "timings": {}}])
    assert s["n_episodes"] == 0 and s["scene"] == {"median_s": None, "total_s": None,
                                                   "share": None}  # fmt: skip
