"""The evaluation harness on real scenes, renders, registration and estimators (tiny images).

One serial run of two episodes is shared by the module; the other backends, a killed and
resumed run, and a re-run of one episode alone are compared with it record by record.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from perception.detectors import Detector
from tasks.evaluation.backends import PoolBackend
from tasks.evaluation.config import VISIBILITY_BINS, EvalConfig, episode_seed
from tasks.evaluation.episode import run_episode
from tasks.evaluation.episode_log import EpisodeLog, read_records
from tasks.evaluation.registration import clear_registrations
from tasks.evaluation.runner import run_eval
from tasks.evaluation.summary import METRIC_KEYS, PAIRED_KEYS, TIMING_KEYS, paired
from tasks.exceptions import TaskError

TINY = dict(
    estimators=("oracle", "matching"),
    episodes=2,
    seed=7,
    clutter=3,
    grasp=True,
    image_size=(320, 240),
    ref_size=128,
    overlays=1,
)


def _cli_args(out: Path, episodes: int) -> list[str]:
    return [
        "eval", "--estimator", "oracle,matching", "--episodes", str(episodes), "--seed", "7",
        "--clutter", "3", "--image-size", "320", "240", "--ref-size", "128",
        "--overlays", "1", "--quiet", "--out", str(out),
    ]  # fmt: skip


def _comparable(records: list[dict]) -> list[dict]:
    """Records without their timings, in (episode, estimator) order."""
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in records]
    return sorted(rows, key=lambda r: (r["episode"], r["target"] or "", r["estimator"]))


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> tuple[EvalConfig, list[dict], dict, Path]:
    out = tmp_path_factory.mktemp("serial")
    clear_registrations()  # registered here, not kept from an earlier test: its timings count
    config = EvalConfig(**TINY, out=str(out))
    result = run_eval(config, progress=False)
    records = read_records(out / "episodes.jsonl")
    return config, records, result.summary, out


def test_jsonl_has_one_valid_line_per_episode_target_and_estimator(serial):
    config, records, _, out = serial
    lines = (out / "episodes.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]  # strict JSON: no NaN or Infinity
    assert len(rows) == config.episodes * len(config.estimators)
    keys = {
        "episode", "seed", "target", "object", "estimator", "n_refs", "visible_fraction",
        "add_m", "adds_m", "proj2d_px", "rot_err_deg", "trans_err_cm", "add_01d", "adds_01d",
        "adds_or_add_01d", "proj2d_5px", "grasp_success", "failure", "timings",
    }  # fmt: skip
    for r in rows:
        assert keys <= set(r)
        assert r["seed"] == episode_seed(config.seed, r["episode"])
        assert 0.0 <= r["visible_fraction"] <= 1.0
        assert isinstance(r["grasp_success"], bool)
        if r["failure"] is not None:
            assert not r["grasp_success"] and r["grasp_failure"] == "no pose estimate"
        assert (r["add_m"] is None) == (r["failure"] is not None)
    pairs = {(r["episode"], r["target"], r["estimator"]) for r in rows}
    assert len(pairs) == len(rows)
    oracle = [r for r in rows if r["estimator"] == "oracle"]
    assert all(r["add_m"] < 1e-9 and r["adds_or_add_01d"] for r in oracle)


def test_timings_are_positive_and_the_episode_holds_its_parts(serial):
    """Every record carries each timing, finite; its detector and estimator took time; the
    reference renders are part of the registration (none for a record kept from an earlier
    episode); and an episode's wall time (the same on
    each of its records, as are its scene and render times) is at least the sum of what it
    did: scene, render, each object's registration once, each target's detection once, and
    every estimate and grasp attempt."""
    config, records, _, _ = serial
    assert all(r["error"] is None for r in records)  # no crashed episode: every estimator ran
    keys = {
        "scene_s", "render_s", "register_s", "register_render_s", "detect_ms", "estimate_ms",
        "grasp_plan_s", "grasp_exec_s", "episode_s",
    }  # fmt: skip
    for r in records:
        t = r["timings"]
        assert set(t) == keys
        assert all(np.isfinite(v) and v >= 0.0 for v in t.values()), t
        assert min(t["scene_s"], t["render_s"], t["detect_ms"], t["estimate_ms"]) > 0.0, t
        assert 0.0 <= t["register_render_s"] <= t["register_s"], t
    for episode in range(config.episodes):
        rows = [r for r in records if r["episode"] == episode]
        assert rows and len(rows) == rows[0]["n_records"]
        shared = {
            tuple(r["timings"][k] for k in ("episode_s", "scene_s", "render_s")) for r in rows
        }
        assert len(shared) == 1, shared
        episode_s, scene_s, render_s = shared.pop()
        register_s = {r["object"]: r["timings"]["register_s"] for r in rows}  # once per object
        detect_s = {r["target"]: 1e-3 * r["timings"]["detect_ms"] for r in rows}  # per target
        per_record_s = sum(
            1e-3 * r["timings"]["estimate_ms"] + r["timings"]["grasp_plan_s"]
            + r["timings"]["grasp_exec_s"]
            for r in rows
        )  # fmt: skip
        parts = (
            scene_s + render_s + sum(register_s.values()) + sum(detect_s.values()) + per_record_s
        )
        assert episode_s >= parts, (episode, episode_s, parts)
    first = {}  # object -> the episode that registered it (the run is serial, cache cleared)
    for r in sorted(records, key=lambda r: r["episode"]):
        first.setdefault(r["object"], r["episode"])
        rendered = r["timings"]["register_render_s"] > 0.0
        assert rendered == (r["episode"] == first[r["object"]]), r  # a kept record: no render


def _recompute(rows: list[dict]) -> dict:
    """The summary metrics from the JSONL columns, with plain loops."""
    inf = float("inf")

    def col(key):
        return [inf if r[key] is None else r[key] for r in rows]

    add, adds, proj = col("add_m"), col("adds_m"), col("proj2d_px")
    n = len(rows)
    hit = [a < 0.1 * r["diameter_m"] for a, r in zip(add, rows, strict=True)]
    hit_s = [a < 0.1 * r["diameter_m"] for a, r in zip(adds, rows, strict=True)]
    either = [hs if r["symmetric"] else h for h, hs, r in zip(hit, hit_s, rows, strict=True)]
    return {
        "ADD-0.1d": sum(hit) / n,
        "ADD-S-0.1d": sum(hit_s) / n,
        "ADD(S)-0.1d": sum(either) / n,
        "Proj2D@5px": sum(p < 5 for p in proj) / n,
        "ADD-AUC": sum(max(0.0, 1 - a / 0.1) for a in add) / n,
        "ADD-S-AUC": sum(max(0.0, 1 - a / 0.1) for a in adds) / n,
        "n_queries": n,
    }


def test_summary_matches_a_recomputation_from_the_jsonl(serial):
    config, records, summary, out = serial
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    assert on_disk["config"]["estimators"] == list(config.estimators)
    assert list(on_disk["estimators"]) == list(config.estimators)
    for name, est in on_disk["estimators"].items():
        assert set(est) == {"metrics", "by_visibility", "timing"}
        assert list(est["metrics"]) == list(METRIC_KEYS)
        assert set(est["timing"]) == set(TIMING_KEYS)
        assert list(est["by_visibility"]) == [b for b, _, _ in VISIBILITY_BINS]
        mine = [r for r in records if r["estimator"] == name]
        for key, value in _recompute(mine).items():
            assert est["metrics"][key] == pytest.approx(value), (name, key)
        rot = [np.inf if r["rot_err_deg"] is None else r["rot_err_deg"] for r in mine]
        median = float(np.median(rot))
        assert est["metrics"]["rot_err_deg_median"] == (
            pytest.approx(median) if np.isfinite(median) else None
        )
        grasps = [r["grasp_success"] for r in mine]
        assert est["metrics"]["grasp_success"] == pytest.approx(sum(grasps) / len(grasps))
        assert sum(b["n_queries"] for b in est["by_visibility"].values()) == len(mine)
        for b, lo, hi in VISIBILITY_BINS:
            inside = [
                r
                for r in mine
                if lo <= r["visible_fraction"] < hi or r["visible_fraction"] == hi == 1.0
            ]
            assert est["by_visibility"][b]["n_queries"] == len(inside)
            if inside:
                assert est["by_visibility"][b]["ADD-0.1d"] == pytest.approx(
                    _recompute(inside)["ADD-0.1d"]
                )
    oracle = on_disk["estimators"]["oracle"]["metrics"]
    assert oracle["ADD(S)-0.1d"] == 1.0 and oracle["ADD-AUC"] == pytest.approx(1.0)


def test_paired_differences_are_the_metric_differences_on_shared_queries(serial):
    config, records, summary, _ = serial
    assert list(summary["paired"]) == ["oracle - matching"]
    both = summary["paired"]["oracle - matching"]
    assert list(both) == ["all", *(b for b, _, _ in VISIBILITY_BINS)]
    oracle, matching = summary["estimators"]["oracle"], summary["estimators"]["matching"]
    assert both["all"]["n_queries"] == oracle["metrics"]["n_queries"]  # every query shared
    for key in PAIRED_KEYS:
        d = both["all"][key]
        assert d["difference"] == pytest.approx(oracle["metrics"][key] - matching["metrics"][key])
        assert d["ci95"] is None  # 2 episodes: too few for an interval (MIN_INTERVAL_CLUSTERS)
    for b, _, _ in VISIBILITY_BINS:
        assert both[b]["n_queries"] == oracle["by_visibility"][b]["n_queries"]
    # swapping the two negates the difference and mirrors its interval
    mine = {n: [r for r in records if r["estimator"] == n] for n in config.estimators}
    there, back = paired(mine["oracle"], mine["matching"]), paired(mine["matching"], mine["oracle"])
    for key in PAIRED_KEYS:
        assert back[key]["difference"] == pytest.approx(-there[key]["difference"])
        assert back[key]["ci95"] is None and there[key]["ci95"] is None
    assert paired(mine["oracle"], [])["n_queries"] == 0


def test_report_builds_with_tables_plots_and_overlays(serial):
    config, _, _, out = serial
    text = (out / "report.md").read_text()
    for heading in (
        "## Accuracy",
        "## By visibility",
        "## Paired differences",
        "## Per object",
        "## Grasp success against pose error",
        "## Overlays",
        "## One grasp",
    ):
        assert heading in text
    assert (out / "grasp.gif").read_bytes()[:3] == b"GIF"
    for plot in ("accuracy_vs_visibility.png", "accuracy_vs_refs.png", "grasp_vs_error.png"):
        data = (out / "plots" / plot).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    overlays = sorted((out / "overlays").glob("ep0000_*.png"))
    assert len(overlays) == len(config.estimators)
    for name in config.estimators:
        assert f"| {name} |" in text
    # Plain ADD beside ADD(S) wherever ADD(S) is tabulated: what the symmetric scoring forgives.
    assert "ADD(S)-0.1d / ADD-0.1d % (queries)" in text
    assert "ADD(S)-0.1d / ADD-0.1d % / references" in text
    assert "| ADD(S)-0.1d % | ADD-0.1d % |" in text  # the per-object table


def test_every_record_carries_its_detection_s_facts_and_the_summary_its_recall(serial):
    """The truth detector (the default) finds the target's visible mask itself: IoU 1 with it,
    score 1, overlapping the target most; recall 1, no false detection; the report says so."""
    config, records, summary, out = serial
    assert config.detector == "truth" and summary["config"]["detector"] == "truth"
    for r in records:
        facts = r["detection"]
        assert facts["detector"] == "truth" and facts["found"] and facts["n"] == 1
        assert facts["score"] == 1.0 and facts["iou"] == 1.0 and facts["overlaps"] == r["target"]
        u0, v0, u1, v1 = facts["box"]
        assert u1 > u0 and v1 > v0 and facts["target_px"] > 0
    det = summary["detection"]
    assert det["detector"] == "truth" and det["n_frames"] == config.episodes
    assert det["recall"] == 1.0 and det["false_detection_rate"] == 0.0
    assert det["not_found_rate"] == 0.0 and det["mean_iou"] == 1.0
    assert sum(b["n"] for b in det["by_visibility"].values()) == config.episodes
    assert set(det["wrong_object_grasps"]) == set(config.estimators)
    assert "## Detection" in (out / "report.md").read_text()


class Blind(Detector):
    """A detector that never finds anything (a real one, for the plumbing)."""

    name = "blind"

    def detect(self, frame, record, *, prior=None):
        return []


def test_a_detector_named_module_class_feeds_every_query(serial, tmp_path):
    """Any Detector by "pkg.module:Class": the truth detector by its class gives the serial
    run's estimates bit for bit; one that finds nothing gives "not detected" misses, recall 0."""
    config, records, _, _ = serial
    first = [r for r in records if r["episode"] == 0]
    by_class = EvalConfig(
        **{**TINY, "episodes": 1, "grasp": False, "overlays": 0},
        detector="perception.sim_query:TruthDetector", out=str(tmp_path / "class"),
    )  # fmt: skip
    run_eval(by_class, progress=False)
    again = read_records(tmp_path / "class" / "episodes.jsonl")
    assert len(again) == len(first)
    for a, b in zip(_comparable(again), _comparable(first), strict=True):
        assert a["T_cam_obj_est"] == b["T_cam_obj_est"] and a["add_m"] == b["add_m"]
        assert a["detection"] == {**b["detection"], "detector": "truth"}  # the class's name
    blind = by_class.with_(detector=f"{__name__}:Blind", out=str(tmp_path / "blind"))
    summary = run_eval(blind, progress=False).summary
    rows = read_records(tmp_path / "blind" / "episodes.jsonl")
    assert all(r["failure"] == "not detected" and r["add_m"] is None for r in rows)
    assert all(r["detection"]["found"] is False and r["detection"]["iou"] is None for r in rows)
    assert summary["detection"]["recall"] == 0.0 and summary["detection"]["not_found_rate"] == 1.0
    assert summary["detection"]["false_detection_rate"] == 0.0
    assert summary["config"]["detector"] == f"{__name__}:Blind"


def test_an_episode_rerun_alone_gives_the_same_records(serial):
    config, records, _, _ = serial
    alone = run_episode(config, 1)
    assert _comparable(list(alone.records)) == _comparable(
        [r for r in records if r["episode"] == 1]
    )


def test_seeded_rgbd_estimators_get_the_object_model_at_registration(tmp_path):
    config = EvalConfig(
        **{**TINY, "estimators": ("oracle+rgbd", "matching+rgbd"), "grasp": False, "overlays": 0},
        out=str(tmp_path),
    )
    records = list(run_episode(config, 0).records)
    assert {r["estimator"] for r in records} == {"oracle+rgbd", "matching+rgbd"}
    for r in records:
        assert not r.get("error"), r
        assert "object model" not in (r["failure"] or ""), r["failure"]
    oracle = [r for r in records if r["estimator"] == "oracle+rgbd"]
    assert oracle and all(r["adds_or_add_01d"] for r in oracle)  # a true seed stays true


def test_sift_refined_estimators_get_the_matching_features_at_registration(tmp_path):
    names = ("oracle+sift", "oracle+sift+rgbd")
    config = EvalConfig(
        **{**TINY, "estimators": names, "grasp": False, "overlays": 0}, out=str(tmp_path)
    )
    records = list(run_episode(config, 0).records)
    assert {r["estimator"] for r in records} == set(names)
    for r in records:
        assert r["failure"] is None and not r.get("error"), r
        assert r["adds_or_add_01d"]  # a true pose refined stays within ADD(S)-0.1d


def test_boxdreamer_runs_with_the_checkpoint_it_is_given(tmp_path):
    import torch

    from perception.corner_net import load_weights, save_weights
    from perception.estimators.boxdreamer import DEFAULT_CHECKPOINT

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint")
    model = load_weights(DEFAULT_CHECKPOINT)
    with torch.no_grad():
        g = torch.Generator().manual_seed(0)
        model.head.weight.add_(0.05 * torch.randn(model.head.weight.shape, generator=g))
    other = tmp_path / "other.safetensors"
    save_weights(model, other)
    base = {**TINY, "estimators": ("boxdreamer",), "grasp": False, "overlays": 0}
    poses = []
    for checkpoint in (None, str(DEFAULT_CHECKPOINT), str(other)):
        config = EvalConfig(**base, out=str(tmp_path / "o"), checkpoint=checkpoint)
        records = [r for i in (0, 1) for r in run_episode(config, i).records]
        # a pose, or a failure that names its PnP residual: either differs between weights
        poses.append([(r["T_cam_obj_est"], r["failure"]) for r in records])
    assert poses[0] == poses[1]  # the default is the shipped file
    assert poses[2] != poses[0]  # and another file is used when named


def crash_first_attempt_of_episode_1(config: EvalConfig, index: int):
    """A worker function that kills its process the first time it is given episode 1."""
    from tasks.evaluation.worker import execute

    marker = Path(config.out) / f".crashed-{index}"
    if index == 1 and not marker.exists():
        marker.write_text("")
        os._exit(3)
    return execute(config, index)


def always_crash(config: EvalConfig, index: int):
    """A worker function whose process dies on every episode."""
    os.kill(os.getpid(), signal.SIGKILL)


def always_crash_episode_0(config: EvalConfig, index: int):
    """A worker function whose process dies whenever it is given episode 0."""
    from tasks.evaluation.worker import execute

    if index == 0:
        os.kill(os.getpid(), signal.SIGKILL)
    return execute(config, index)


def test_parallel_run_matches_serial_and_a_crashed_worker_costs_one_retry(serial, tmp_path):
    config, records, _, _ = serial
    parallel = config.with_(out=str(tmp_path), workers=2)
    backend = PoolBackend(parallel, 2, run=crash_first_attempt_of_episode_1)
    result = run_eval(parallel, progress=False, report=False, backend=backend)
    assert result.errors == 0
    assert _comparable(read_records(tmp_path / "episodes.jsonl")) == _comparable(records)
    errors = [json.loads(x) for x in (tmp_path / "errors.jsonl").read_text().splitlines()]
    assert [(e["episode"], e["attempt"]) for e in errors] == [(1, 1)]
    assert "WorkerCrashed" in errors[0]["error"]


def test_an_episode_that_crashes_twice_is_recorded_with_its_error(tmp_path):
    config = EvalConfig(**{**TINY, "grasp": False}, out=str(tmp_path), workers=1)
    backend = PoolBackend(config, 1, run=always_crash_episode_0)
    result = run_eval(config, progress=False, report=False, backend=backend)
    assert result.errors == 1
    rows = [r for r in read_records(tmp_path / "episodes.jsonl") if r["episode"] == 0]
    assert [r["estimator"] for r in rows] == list(config.estimators)
    assert all(r["error"] and r["failure"].startswith("episode error") for r in rows)
    oracle = result.summary["estimators"]["oracle"]["metrics"]
    assert oracle["n_queries"] == 2 and oracle["ADD(S)-0.1d"] == 0.5  # the crash is a miss
    assert len((tmp_path / "errors.jsonl").read_text().splitlines()) == 2


def test_a_run_whose_every_episode_fails_raises_and_writes_no_summary(tmp_path):
    config = EvalConfig(**{**TINY, "episodes": 1}, out=str(tmp_path), workers=1)
    with pytest.raises(TaskError, match="all 1 episodes failed, e.g. WorkerCrashed"):
        run_eval(config, progress=False, backend=PoolBackend(config, 1, run=always_crash))
    assert not (tmp_path / "summary.json").exists() and not (tmp_path / "report.md").exists()


def test_ray_backend_gives_the_same_records_as_local(serial, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is optional: pip install 'boxgrasp[ray]'")
    config, records, _, _ = serial
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_eval(config.with_(out=str(tmp_path), backend="ray"), progress=False, report=False)
    finally:
        ray.shutdown()
    assert _comparable(read_records(tmp_path / "episodes.jsonl")) == _comparable(records)


def test_a_killed_run_resumes_without_losing_or_duplicating_episodes(serial, tmp_path):
    _, records, _, _ = serial
    log = tmp_path / "episodes.jsonl"
    cmd = [sys.executable, "-m", "tasks.cli", *_cli_args(tmp_path, episodes=3)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and read_records(log):
            break
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    done_before = {r["episode"] for r in read_records(log)}
    assert 1 <= len(done_before) < 3, "the run was killed after its first episode"
    with open(log, "ab") as f:  # as if killed in the middle of writing a line
        f.write(b'{"episode": 2, "seed": 12, "tar')
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "resumed" in rerun.stdout
    rows = read_records(log)
    lines = log.read_text().splitlines()
    assert len(lines) == len(rows) == 3 * 2  # nothing dropped, nothing twice, no cut line
    assert sorted({r["episode"] for r in rows}) == [0, 1, 2]
    first = [r for r in rows if r["episode"] < 2]
    assert _comparable(first) == _comparable(records)


def test_resuming_with_another_configuration_is_refused(serial, capsys):
    from tasks.cli import main

    _, _, _, out = serial
    args = _cli_args(out, episodes=2)
    args[args.index("--seed") + 1] = "8"
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another configuration" in err[0] and "seed" in err[0]


def test_episode_log_drops_an_incomplete_last_episode(tmp_path):
    path = tmp_path / "episodes.jsonl"
    full = [{"episode": 0, "n_records": 2, "x": 1}, {"episode": 0, "n_records": 2, "x": 2}]
    with EpisodeLog(path) as log:
        log.append(full)
    with open(path, "ab") as f:  # one of two lines of episode 1, then a cut line
        f.write(b'{"episode":1,"n_records":2,"x":1}\n{"episode":1,"n_re')
    with EpisodeLog(path) as log:
        assert log.done == {0} and log.dropped_bytes > 0
        log.append([{"episode": 1, "n_records": 1, "x": 3}])
    assert [r["x"] for r in read_records(path)] == [1, 2, 3]
    assert len(path.read_text().splitlines()) == 3
