"""`boxgrasp demo` end to end on a small scene: the table, the report and every output file."""

from __future__ import annotations

import json

from tasks.cli import main
from tasks.commands.demo import CHECKPOINT


def test_demo_prints_a_per_object_table_and_writes_its_outputs(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--objects", "2"]) == 0
    stdout = capsys.readouterr().out
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    estimators = ["rgbd", *["boxdreamer"] * CHECKPOINT.is_file(), "oracle"]
    targets = sorted({r["target"] for r in rows})
    assert len(targets) == 2
    assert sorted((r["target"], r["estimator"]) for r in rows) == sorted(
        (t, e) for t in targets for e in estimators
    )
    for t in targets:
        assert t in stdout
    assert all(isinstance(r["grasp_success"], bool) for r in rows)
    assert "rot err" in stdout and "grasp" in stdout
    assert "ADD(S)<0.1d" in stdout and "ADD<0.1d" in stdout
    if not CHECKPOINT.is_file():
        assert "skipping boxdreamer" in stdout
    report = (out / "report.md").read_text()
    assert "## Grasp success against pose error" in report and "grasp.gif" in report
    assert (out / "grasp.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert len(list((out / "overlays").glob("*.png"))) == 2 * len(estimators)
    assert (out / "plots" / "grasp_vs_error.png").is_file()
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["estimators"]) == estimators
