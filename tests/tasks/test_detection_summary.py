"""detection_summary: the detector's recall by visible fraction and its false detections,
computed from the records alone (one frame per episode and target)."""

from __future__ import annotations

import pytest

from tasks.evaluation.detection_summary import (
    WRONG_OBJECT,
    detection_markdown,
    detection_summary,
)


def _facts(found=True, iou=1.0, overlaps="t", target_px=100) -> dict:
    return {
        "detector": "rgbd", "found": found, "n": int(found), "box": [0, 0, 5, 5] if found else None,
        "score": 0.9 if found else None, "iou": iou if found else None,
        "overlaps": overlaps if found else None, "target_px": target_px,
    }  # fmt: skip


def _rows(episode, visible, facts, target="t", grasp=(None, None)) -> list[dict]:
    """The records of one frame: two estimators share its detection."""
    return [
        {"episode": episode, "target": target, "estimator": name, "visible_fraction": visible,
         "detection": facts, "grasp_success": ok, "grasp_failure": why}
        for name, (ok, why) in zip(("a", "b"), (grasp, grasp), strict=True)
    ]  # fmt: skip


def test_recall_by_bin_and_false_detections_count_each_frame_once():
    records = [
        *_rows(0, 0.95, _facts(iou=0.9)),  # found
        *_rows(1, 0.95, _facts(iou=0.4)),  # too loose: a miss and a false detection
        *_rows(2, 0.95, _facts(found=False)),  # not found: a miss, not false
        *_rows(3, 0.2, _facts(iou=0.6)),  # found, heavily occluded
        *_rows(4, 0.2, _facts(iou=0.0, overlaps="neighbour")),  # a neighbour taken for it
        *_rows(5, 0.0, _facts(iou=0.0, overlaps="neighbour", target_px=0)),  # out of view
        {"episode": 6, "target": None, "estimator": "a", "visible_fraction": None,
         "detection": None, "grasp_success": None, "grasp_failure": None},  # crashed
    ]  # fmt: skip
    s = detection_summary(records)
    assert s["detector"] == "rgbd" and s["n_frames"] == 6
    assert s["recall"] == pytest.approx(2 / 5)  # of the 5 frames with the target in view
    assert s["by_visibility"]["0.9-1.0"] == {"recall": pytest.approx(1 / 3), "n": 3}
    assert s["by_visibility"]["0.0-0.3"] == {"recall": pytest.approx(1 / 2), "n": 2}
    assert s["by_visibility"]["0.5-0.7"] == {"recall": None, "n": 0}
    assert s["false_detection_rate"] == pytest.approx(3 / 6)
    assert s["not_found_rate"] == pytest.approx(1 / 6)
    assert s["mean_iou"] == pytest.approx((0.9 + 0.4 + 0.0 + 0.6 + 0.0) / 5)
    text = "\n".join(detection_markdown(s))
    assert "| recall % | 40.0 |" in text and "False detections 50.0 %" in text


def test_wrong_object_grasps_are_counted_per_estimator():
    records = [
        *_rows(0, 0.9, _facts(iou=0.0, overlaps="n"), grasp=(False, WRONG_OBJECT)),
        *_rows(1, 0.9, _facts(), grasp=(True, None)),
    ]
    s = detection_summary(records)
    assert s["wrong_object_grasps"] == {"a": 1, "b": 1}
    assert "`wrong object`): a 1, b 1." in "\n".join(detection_markdown(s))
    assert detection_summary([])["recall"] is None
