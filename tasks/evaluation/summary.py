"""`summary.json` from the records of `episodes.jsonl`: a pure function of the records.

Schema: `{"config": {...}, "estimators": {NAME: {"metrics": M, "by_visibility": {BIN: M},
"timing": {...}}}, "paired": {"A - B": {"all": D, BIN: D}}, "detection": {...}, "stages":
S}` (the detector's recall and false detections: `tasks.evaluation.detection_summary`; S the
time per episode by stage, `stage_times`). M has the keys of
`METRIC_KEYS` (fractions in [0, 1], errors in degrees and centimetres, `n_queries` a count); a
value that cannot be computed (no queries, no grasp, or an infinite median) is null. A failed
estimate counts as a miss with infinite error, never skipped; so does a crashed episode (it is
in `metrics`, but not in any visibility bin, since its target's visibility is unknown).

"paired" compares every two estimators (A listed before B) on the queries both answered (the
same episode and object): D is `{"n_queries": n, KEY: {"difference": A - B, "ci95": [lo,
hi]}}` for each of `PAIRED_KEYS`, the interval a bootstrap over episodes
(`perception.statistics.bootstrap_interval`), since the queries of one scene are not
independent. An interval that excludes 0 says the difference is more than the luck of the
episodes drawn; null where there are no shared queries.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from geometry import finite_or_none
from perception.metrics import add_01d, add_or_adds, auc, proj2d_5px
from perception.statistics import VISIBILITY_BINS, interval_or_none, visibility_bin
from tasks.evaluation.detection_summary import detection_summary

__all__ = [
    "METRIC_KEYS",
    "PAIRED_KEYS",
    "TIMING_KEYS",
    "summarize",
    "metrics",
    "paired",
    "write_summary",
    "visibility_bin",
    "errors",
]

METRIC_KEYS = (
    "ADD-0.1d",
    "ADD-S-0.1d",
    "ADD(S)-0.1d",
    "Proj2D@5px",
    "ADD-AUC",
    "ADD-S-AUC",
    "rot_err_deg_median",
    "trans_err_cm_median",
    "grasp_success",
    "n_queries",
)
TIMING_KEYS = ("estimate_ms_median", "estimate_ms_p90", "register_s_median")
PAIRED_KEYS = ("ADD(S)-0.1d", "ADD-0.1d", "ADD-S-AUC")
AUC_MAX_M = 0.1  # the AUCs integrate accuracy over 0-10 cm


def errors(rows: Sequence[dict], key: str) -> np.ndarray:
    """Column `key` [N] of `rows` as floats, null (a failure) read as inf."""
    return np.array([np.inf if r[key] is None else float(r[key]) for r in rows], np.float64)


def _pose_errors(rows: Sequence[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ADD, ADD-S and ADD(S) errors [N] (m, inf for a failure) and diameters [N] of rows."""
    e_add, e_adds = errors(rows, "add_m"), errors(rows, "adds_m")
    diam = np.array([r["diameter_m"] or 0.0 for r in rows], np.float64)
    symmetric = np.array([bool(r["symmetric"]) for r in rows])
    return e_add, e_adds, add_or_adds(e_add, e_adds, symmetric), diam


def metrics(rows: Sequence[dict]) -> dict:
    """The `METRIC_KEYS` of a set of records (see the module docstring)."""
    out: dict = dict.fromkeys(METRIC_KEYS)
    out["n_queries"] = len(rows)
    if not rows:
        return out
    e_add, e_adds, e_either, diam = _pose_errors(rows)
    out["ADD-0.1d"] = add_01d(e_add, diam)
    out["ADD-S-0.1d"] = add_01d(e_adds, diam)
    out["ADD(S)-0.1d"] = add_01d(e_either, diam)
    out["Proj2D@5px"] = proj2d_5px(errors(rows, "proj2d_px"))
    out["ADD-AUC"] = auc(e_add, AUC_MAX_M)
    out["ADD-S-AUC"] = auc(e_adds, AUC_MAX_M)
    out["rot_err_deg_median"] = finite_or_none(np.median(errors(rows, "rot_err_deg")))
    out["trans_err_cm_median"] = finite_or_none(np.median(errors(rows, "trans_err_cm")))
    grasps = [r["grasp_success"] for r in rows if r.get("grasp_success") is not None]
    out["grasp_success"] = float(np.mean(grasps)) if grasps else None
    return out


def _scores(rows: Sequence[dict]) -> dict[str, np.ndarray]:
    """Per-query scores [N] whose means are the `PAIRED_KEYS` metrics of `rows`."""
    e_add, e_adds, e_either, diam = _pose_errors(rows)
    return {
        "ADD(S)-0.1d": (e_either < 0.1 * diam).astype(np.float64),
        "ADD-0.1d": (e_add < 0.1 * diam).astype(np.float64),
        "ADD-S-AUC": np.clip(1.0 - e_adds / AUC_MAX_M, 0.0, 1.0),
    }


def paired(rows_a: Sequence[dict], rows_b: Sequence[dict]) -> dict:
    """D (see the module docstring) of estimator A's records against B's, matched by
    (episode, object)."""
    b_by_key = {(r["episode"], r["object"]): r for r in rows_b}
    pairs = [(a, b_by_key[k]) for a in rows_a if (k := (a["episode"], a["object"])) in b_by_key]
    out: dict = {"n_queries": len(pairs), **dict.fromkeys(PAIRED_KEYS)}
    if not pairs:
        return out
    sa, sb = _scores([a for a, _ in pairs]), _scores([b for _, b in pairs])
    episodes = np.array([a["episode"] for a, _ in pairs])
    for key in PAIRED_KEYS:
        diff = sa[key] - sb[key]
        ci = interval_or_none(diff, episodes)
        out[key] = {"difference": float(diff.mean()), "ci95": None if ci is None else list(ci)}
    return out


def _timing(rows: Sequence[dict]) -> dict:
    est = [r["timings"]["estimate_ms"] for r in rows if "estimate_ms" in r.get("timings", {})]
    reg: dict[tuple, float] = {}
    for r in rows:
        if "register_s" in r.get("timings", {}):
            reg[(r["episode"], r["object"])] = r["timings"]["register_s"]
    return {
        "estimate_ms_median": float(np.median(est)) if est else None,
        "estimate_ms_p90": float(np.percentile(est, 90)) if est else None,
        "register_s_median": float(np.median(list(reg.values()))) if reg else None,
    }


#: Stages of an episode, in order, with the record timing each is read from.
STAGES = (
    ("scene", "scene_s"),
    ("render", "render_s"),
    ("register", "register_s"),
    ("detect", "detect_ms"),
    ("estimate", "estimate_ms"),
    ("grasp_plan", "grasp_plan_s"),
    ("grasp_exec", "grasp_exec_s"),
)

# Stages a record repeats: once per episode (None), or once per the record field named.
_ONCE = {"scene": None, "render": None, "register": "object", "detect": "target"}


def stage_times(records: Sequence[dict]) -> dict:
    """Seconds per episode by stage: `{"n_episodes": n, STAGE: {"median_s", "total_s",
    "share"}}` for each of `STAGES`, then "other" (the episode's time the stages leave out)
    and "episode". Per episode: the scene and its render once, a registration once per
    object, a detection once per target, estimates and grasps summed over the estimators;
    share: the stage's total over the episodes' total. Episodes without timings (crashed)
    are left out; with none, every value is null."""
    per: dict[int, dict[str, float]] = {}
    seen: set[tuple] = set()
    for r in records:
        t = r.get("timings") or {}
        if "episode_s" not in t:
            continue
        e = per.setdefault(r["episode"], {"episode": t["episode_s"]})
        for stage, key in STAGES:
            if key not in t:
                continue
            if stage in _ONCE:  # repeated in the episode's records: count it once
                tag = (r["episode"], stage, _ONCE[stage] and r[_ONCE[stage]])
                if tag in seen:
                    continue
                seen.add(tag)
            e[stage] = e.get(stage, 0.0) + (t[key] / 1e3 if key.endswith("_ms") else t[key])
    names = [s for s, _ in STAGES] + ["other", "episode"]
    for e in per.values():
        e["other"] = max(0.0, e["episode"] - sum(e.get(s, 0.0) for s, _ in STAGES))
    total_episode = sum(e["episode"] for e in per.values())
    out: dict = {"n_episodes": len(per)}
    for name in names:
        values = [e.get(name, 0.0) for e in per.values()]
        total = float(sum(values))
        out[name] = {
            "median_s": float(np.median(values)) if values else None,
            "total_s": total if values else None,
            "share": total / total_episode if values and total_episode > 0 else None,
        }
    return out


def summarize(records: Iterable[dict], config: dict, estimators: Sequence[str]) -> dict:
    """The summary of `records` for `estimators` (in that order); `config` is stored as is."""
    rows = list(records)
    out: dict = {"config": config, "estimators": {}}
    for name in estimators:
        mine = [r for r in rows if r["estimator"] == name]
        bins = {b: [] for b, _, _ in VISIBILITY_BINS}
        for r in mine:
            b = visibility_bin(r["visible_fraction"])
            if b is not None:
                bins[b].append(r)
        out["estimators"][name] = {
            "metrics": metrics(mine),
            "by_visibility": {b: metrics(rs) for b, rs in bins.items()},
            "timing": _timing(mine),
        }
    out["paired"] = {}
    for i, a in enumerate(estimators):
        for b in estimators[i + 1 :]:
            mine_a = [r for r in rows if r["estimator"] == a]
            mine_b = [r for r in rows if r["estimator"] == b]
            comparison = {"all": paired(mine_a, mine_b)}
            for name, _, _ in VISIBILITY_BINS:
                comparison[name] = paired(
                    [r for r in mine_a if visibility_bin(r["visible_fraction"]) == name], mine_b
                )
            out["paired"][f"{a} - {b}"] = comparison
    out["detection"] = detection_summary(rows)
    out["stages"] = stage_times(rows)
    return out


def write_summary(summary: dict, path: str | os.PathLike) -> Path:
    """Write `summary` as JSON to `path` atomically (a temporary file renamed into place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path
