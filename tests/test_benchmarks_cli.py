"""Every benchmark turns bad input into one line on stderr and exit code 2, writing nothing.

Each case fails before any heavy work, so a run costs about its imports.
"""

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
RESULTS = ROOT / "benchmarks" / "results"

# (command line in benchmarks/, a text the error line must hold, the file the script writes in
# benchmarks/results/; None: it takes --out, and is given one under tmp_path). {cache} is an
# empty folder, {bad} a file of garbage bytes.
CASES = [
    ("bench_eval.py --episodes 0", "episodes", "bench_eval.json"),
    ("bench_eval.py --estimators bogus", "'bogus'", "bench_eval.json"),
    ("bench_eval.py --seed -1", "seed", "bench_eval.json"),
    ("bench_eval.py --scenes /nonexistent", "--scenes", "bench_eval_scenes.json"),
    ("bench_eval.py --scenes {cache} --episodes 0", "episodes", "bench_eval_scenes.json"),
    ("scene_digests.py --objects /nonexistent", "--objects", None),
    ("bench_rerun_log.py --episodes 0", "episodes", "bench_rerun_log.json"),
    ("bench_corner_net.py --checkpoint {bad}", "damaged", "bench_corner_net.json"),
    ("bench_corner_net.py --checkpoint /nonexistent", "--random-init", "bench_corner_net.json"),
    ("bench_corner_net.py --queries 0", "--queries", "bench_corner_net.json"),
    ("bench_descriptors.py --cache {cache} --checkpoint {bad}", "damaged", None),
    ("bench_descriptors.py --cache {cache} --objects 0", "--objects", None),
    ("bench_descriptors.py --cache {cache}", "no test_*.npz", None),
    ("diagnose_corner_net.py --cache {cache} --checkpoint {bad}", "damaged", None),
    ("diagnose_corner_net.py --cache {cache} --objects 0", "--objects", None),
    ("bench_matching.py --objects 0", "--objects", "matching.json"),
    ("bench_registration.py --objects 0", "--objects", "registration.json"),
    ("bench_sim.py --seeds 0 --frames 0 --steps 0", "--seeds", "bench_sim.json"),
    ("bench_sim.py --frames x", "invalid int value", "bench_sim.json"),
    ("bench_envs.py --rounds 0", "--rounds", None),
    ("arm_control.py --picks -1 --scenes 0", "--picks", "arm_control.json"),
    ("bench_grasp_quality.py --estimators bogus", "'bogus'", None),
    ("bench_grasp_quality.py --planners bogus", "'bogus'", None),
    ("bench_grasp_quality.py --single -1 --width 0", "--single", None),
    ("bench_grasp_quality.py --planners box --estimators ''", "--estimators", None),
    ("bench_grasp_quality.py --obstacles lidar", "'lidar'", None),
    ("bench_grasp_quality.py --shadow-m -1", "shadow_m", None),
    ("bench_grasp_quality.py --detector nope", "'nope'", None),
    ("bench_detection.py --prior --push -1", "--push", None),
    ("bench_obstacles.py --scenes 0", "--scenes", None),
    ("bench_refinements.py --objects 0", "--objects", None),
    ("bench_refinements.py --seed -1", "--seed", None),
    ("bench_pointcloud.py --objects 0", "--objects", "pointcloud.json"),
    ("bench_pointcloud.py --libraries bogus", "'bogus'", "pointcloud.json"),
    ("bench_pointcloud.py --extra-path /nonexistent", "--extra-path", "pointcloud.json"),
    ("bench_pointcloud.py --rot-deg 15 5", "--rot-deg", "pointcloud.json"),
    ("bench_symmetric_grasps.py --scenes 0", "--scenes", None),
    ("bench_rgbd.py --episodes 0", "--episodes", "rgbd.json"),
    ("bench_rgbd.py --variants bogus", "'bogus'", "rgbd.json"),
    ("bench_rgbd.py --depth-noise -1", "--depth-noise", "rgbd.json"),
    ("bench_tracking.py --rot-deg 200", "--rot-deg", "tracking.json"),
    ("bench_tracking.py --episodes 0", "--episodes", "tracking.json"),
    ("bench_symmetry.py --per-family -1", "--per-family", None),
    ("bench_symmetry.py --objects /nonexistent", "--objects", None),
    ("bench_soak.py --workers 0", "--workers", "bench_soak.json"),
    ("bench_soak.py --warmup 1", "--warmup", "bench_soak.json"),
    ("bench_soak.py --sample-s 0", "--sample-s", "bench_soak.json"),
    ("bench_soak.py --seed -1", "--seed", "bench_soak.json"),
    ("bench_scene_cpu.py --objects /nonexistent --trees .", "--objects", None),
    ("bench_scene_cpu.py --objects {cache} --trees . --scenes 0", "--scenes", None),
    ("bench_scene_cpu.py --objects {cache} --trees /nonexistent", "--trees", None),
    ("bench_pool_memory.py --objects /nonexistent", "/nonexistent", None),
    ("bench_pool_memory.py --objects {cache} --sets 0", "--sets", None),
    ("bench_remote.py --rounds 0", "--rounds", None),
    ("bench_remote.py --estimator bogus", "'bogus'", None),
    ("bench_remote_faults.py --kills 5 2", "--kills", None),
    ("bench_remote_faults.py --down 0", "--down", None),
    ("bench_remote_ab.py --baseline /nonexistent", "--baseline", None),
    ("bench_remote_ab.py --baseline {cache} --rounds 0", "--rounds", None),
    ("bench_copy_faults.py --rounds 0", "--rounds", None),
    ("bench_bop_export.py --scenes 0", "--scenes", "bench_bop_export.json"),
    ("bench_bop_export.py --workers 2,x", "--workers", "bench_bop_export.json"),
    ("bench_bop_export.py --workers 0", "--workers", "bench_bop_export.json"),
    ("bench_bop.py --only-eval-replay", "--eval-replay-episodes", "bench_bop.json"),
    ("bench_bop.py --workers 0", "--workers", "bench_bop.json"),
]


def _stamp(path: Path) -> int | None:
    return path.stat().st_mtime_ns if path.exists() else None


@pytest.mark.parametrize(("command", "names", "result"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line_exit_2_and_no_result(tmp_path, command, names, result):
    cache, bad, out = tmp_path / "cache", tmp_path / "bad.safetensors", tmp_path / "out"
    cache.mkdir()
    bad.write_bytes(b"garbage!" * 64)
    script, *args = shlex.split(command.format(cache=cache, bad=bad))
    if result is None:
        args += ["--out", str(out / "result.json")]
    before = _stamp(RESULTS / str(result))
    proc = subprocess.run(
        [sys.executable, f"benchmarks/{script}", *args],
        cwd=ROOT,
        env={**os.environ, "MUJOCO_GL": "egl"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "error:" in lines[0] and names in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
    assert _stamp(RESULTS / str(result)) == before
