"""The detector's part of `summary.json` and report.md: a pure function of the records.

Each record carries its query's detection facts (`perception.sim_query.detection_facts`:
found, box, score, iou with the target's visible mask, the object it overlaps most,
target_px). One frame is one (episode, target): the estimators of a target share its query,
so each frame counts once. Schema of `detection_summary(records)`:

    {"detector": NAME, "n_frames": n, "recall": R, "by_visibility": {BIN: {"recall": R, "n": n}},
     "false_detection_rate": F, "not_found_rate": N, "mean_iou": I,
     "wrong_object_grasps": {ESTIMATOR: n}}

recall: the share of frames where the target is in view (target_px > 0) whose best detection
has IoU >= `DETECTED_IOU` (0.5) with the target's visible mask, all and by visible-fraction
bin (`perception.statistics.VISIBILITY_BINS`); false_detection_rate: the share of all frames
whose best detection is not the target (IoU < 0.5, or of another object: a neighbour taken
for it, or a detection where the target is out of view); not_found_rate: frames with no
detection; mean_iou: over frames with the target in view, 0 for no detection. A value with
no frame to count is null. wrong_object_grasps: grasps that lifted a neighbour instead of the
target (`grasp_failure` == `WRONG_OBJECT`), per estimator. Crashed episodes (no facts) are
left out.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from perception.statistics import VISIBILITY_BINS, visibility_bin

__all__ = [
    "DETECTED_IOU",
    "WRONG_OBJECT",
    "detection_summary",
    "detection_markdown",
    "is_hit",
    "is_false",
]

#: A detection is of the target when its IoU with the target's visible mask is at least this.
DETECTED_IOU = 0.5
#: The grasp failure of a grasp that lifted a neighbour instead of its target.
WRONG_OBJECT = "wrong object"


def is_hit(facts: dict) -> bool:
    """Whether a frame's best detection is of its target: IoU >= DETECTED_IOU with the
    target's visible mask (which makes the target the object it overlaps most)."""
    return bool(facts["found"]) and (facts["iou"] or 0.0) >= DETECTED_IOU


def is_false(facts: dict) -> bool:
    """Whether a frame has a best detection that is not of its target."""
    return bool(facts["found"]) and not is_hit(facts)


def _rate(flags: Sequence[bool]) -> float | None:
    return float(np.mean(flags)) if len(flags) else None


def detection_summary(records: Iterable[dict]) -> dict:
    """The detector's summary of `records` (see the module docstring)."""
    rows = list(records)
    frames: dict[tuple, dict] = {}
    for r in rows:
        if r.get("detection") and r.get("target") is not None:
            frames.setdefault((r["episode"], r["target"]), r)
    every = list(frames.values())
    detectors = sorted({r["detection"]["detector"] for r in every})
    seen = [r for r in every if r["detection"]["target_px"] > 0]
    by_bin: dict = {}
    for name, _, _ in VISIBILITY_BINS:
        mine = [r for r in seen if visibility_bin(r["visible_fraction"]) == name]
        by_bin[name] = {
            "recall": _rate([is_hit(r["detection"]) for r in mine]),
            "n": len(mine),
        }
    wrong: dict[str, int] = {}
    for r in rows:
        if r.get("estimator") is not None and r.get("grasp_success") is not None:
            wrong.setdefault(r["estimator"], 0)
            wrong[r["estimator"]] += r.get("grasp_failure") == WRONG_OBJECT
    return {
        "detector": ",".join(detectors) if detectors else None,
        "n_frames": len(frames),
        "recall": _rate([is_hit(r["detection"]) for r in seen]),
        "by_visibility": by_bin,
        "false_detection_rate": _rate([is_false(r["detection"]) for r in every]),
        "not_found_rate": _rate([not r["detection"]["found"] for r in every]),
        "mean_iou": _rate([r["detection"]["iou"] or 0.0 for r in seen]),
        "wrong_object_grasps": wrong,
    }


def detection_markdown(summary: dict) -> list[str]:
    """The report's lines for a `detection_summary`."""

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100.0 * v:.1f}"

    bins = summary["by_visibility"]
    lines = [
        f"Detector `{summary['detector']}`, {summary['n_frames']} frames (one per episode and "
        f"target). Recall: the best detection's IoU with the target's visible mask >= "
        f"{DETECTED_IOU:g}; false detections: a best detection of something else (a neighbour, "
        "or anything where the target is out of view), of all frames.",
        "",
        "| | all | " + " | ".join(bins) + " |",
        "| --- | --- | " + " | ".join("---" for _ in bins) + " |",
        f"| recall % | {pct(summary['recall'])} | "
        + " | ".join(pct(b["recall"]) for b in bins.values())
        + " |",
        "| frames | "
        + str(sum(b["n"] for b in bins.values()))
        + " | "
        + " | ".join(str(b["n"]) for b in bins.values())
        + " |",
        "",
        f"False detections {pct(summary['false_detection_rate'])} %, not found "
        f"{pct(summary['not_found_rate'])} %, mean IoU "
        + ("-" if summary["mean_iou"] is None else f"{summary['mean_iou']:.2f}")
        + " (0 for a frame without a detection).",
        "",
    ]
    wrong = {e: n for e, n in summary["wrong_object_grasps"].items() if n}
    if summary["wrong_object_grasps"]:
        lines += [
            "Grasps that lifted a neighbour instead of the target (`wrong object`): "
            + (", ".join(f"{e} {n}" for e, n in wrong.items()) if wrong else "none")
            + ".",
            "",
        ]
    return lines
