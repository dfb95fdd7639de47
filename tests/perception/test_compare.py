"""Paired comparison of two checkpoints on the same rendered queries (evaluate -> compare)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from perception.corner_net import CONFIGS, CornerNet, save_weights
from perception.exceptions import InvalidInputError
from perception.training import compare, evaluate
from perception.training.data import generate_objects
from tests.perception.test_train import SYN


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Evaluation JSONs of two differently initialised tiny networks on the same 2 objects."""
    root = tmp_path_factory.mktemp("compare")
    generate_objects(root / "cache", "test", 0, 2, 1, 1, SYN)
    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        save_weights(CornerNet(CONFIGS["tiny"]), root / f"net{seed}.safetensors")
        out = root / f"net{seed}.eval.json"
        evaluate.main([
            "--checkpoint", str(root / f"net{seed}.safetensors"), "--cache", str(root / "cache"),
            "--objects", "2", "--threads", "1", "--json", str(out),
        ])  # fmt: skip
        paths.append(out)
    return paths


def test_evaluation_json_holds_every_query_and_intervals_around_its_rates(two_runs):
    data = json.loads(two_runs[0].read_text())
    (variant,) = data["queries"]
    rows = data["queries"][variant]
    assert len(rows) == 2 * SYN["queries_per_object"]
    assert sorted({r["object"] for r in rows}) == [0, 1]
    for st in data[variant].values():
        if st["n"]:
            lo, hi = st["ADD(S)-0.1d_ci95"]
            assert 0.0 <= lo <= st["ADD(S)-0.1d"] <= hi <= 1.0


def test_paired_difference_is_the_difference_of_rates_and_zero_against_itself(two_runs, capsys):
    qa, qb = (compare.load_queries(p) for p in two_runs)
    (variant,) = qa
    rows_a, rows_b = qa[variant], qb[variant]
    d = compare.paired_difference(rows_a, rows_b)["all"]
    hits_a = np.mean([r["add01d"] for r in rows_a])
    hits_b = np.mean([r["add01d"] for r in rows_b])
    assert d["difference"] == pytest.approx(hits_a - hits_b)
    assert d["ci95"][0] <= d["difference"] <= d["ci95"][1]
    same = compare.paired_difference(rows_a, rows_a)["all"]
    assert same["difference"] == 0.0 and same["ci95"] == [0.0, 0.0]
    # the rows are paired by (object, query), not by their order in the file
    assert compare.paired_difference(rows_a, rows_b[::-1]) == compare.paired_difference(
        rows_a, rows_b
    )
    assert compare.main([str(p) for p in two_runs]) == 0
    assert "A - B" in capsys.readouterr().out


def test_runs_on_different_queries_are_refused(two_runs):
    (rows,) = compare.load_queries(two_runs[0]).values()
    with pytest.raises(InvalidInputError, match="different queries"):
        compare.paired_difference(rows, rows[1:])
    moved = [r | {"visible": r["visible"] + 0.5} for r in rows]
    with pytest.raises(InvalidInputError, match="visible fraction"):
        compare.paired_difference(rows, moved)


def test_bad_files_are_one_line_and_exit_code_2(two_runs, tmp_path, capsys):
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"cross/refs=5": {"all": {"n": 3}}}))  # written before rows were
    broken = tmp_path / "broken.json"
    broken.write_text('{"queries": ')
    for bad, says in ((tmp_path / "nothing.json", "cannot read"), (old, "no per-query rows"),
                      (broken, "not JSON")):  # fmt: skip
        assert compare.main([str(two_runs[0]), str(bad)]) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and "\n" not in err


@pytest.mark.parametrize(
    "queries",
    [
        {"v": [{"query": 0, "visible": 1.0, "add01d": True}]},  # no object
        {"v": "abc"},
        {"v": []},
        {"v": ["row"]},
        {"v": [{"object": 0, "query": 0, "visible": "abc", "add01d": True}]},
    ],
)
def test_malformed_rows_are_refused_with_one_line(tmp_path, capsys, queries) -> None:
    path = tmp_path / "q.json"
    path.write_text(json.dumps({"queries": queries}))
    with pytest.raises(InvalidInputError, match="not a list of per-query rows"):
        compare.load_queries(path)
    assert compare.main([str(path), str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "q.json" in err and "\n" not in err
