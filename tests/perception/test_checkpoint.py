"""perception.checkpoint on its own: a config and tensors round trip, and each refusal."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from perception.checkpoint import (
    check_config_matches,
    check_state_matches,
    config_from_meta,
    read_checkpoint,
    write_checkpoint,
)
from perception.exceptions import CheckpointError


@dataclass(frozen=True)
class Sizes:
    name: str = "toy"
    dim: int = 8
    scale: float = 0.5
    shared: bool = False
    blocks: tuple[int, ...] = (1, 2)
    mode: str = "fast"


def test_tensors_and_config_round_trip_through_a_file(tmp_path: Path) -> None:
    state = {"w": torch.arange(6.0).reshape(2, 3), "n": torch.tensor([3])}
    cfg = Sizes(dim=16, scale=0.25, shared=True, blocks=(3,))
    path = tmp_path / "toy.safetensors"
    write_checkpoint(state, cfg, path)
    read, meta = read_checkpoint(path)
    assert set(read) == set(state) and all(torch.equal(read[k], state[k]) for k in state)
    assert config_from_meta(meta, Sizes(), path) == cfg


def test_a_field_that_does_not_parse_names_itself(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="config field dim is 'eight'"):
        config_from_meta({"dim": "eight"}, Sizes(), tmp_path / "x")
    with pytest.raises(CheckpointError, match="config field scale"):
        config_from_meta({"scale": "nan"}, Sizes(), tmp_path / "x")


def test_configs_that_differ_only_in_a_free_field_match(tmp_path: Path) -> None:
    check_config_matches(Sizes(mode="slow"), Sizes(), tmp_path, free=("mode",))
    with pytest.raises(CheckpointError, match="dim: file 4 vs config 8"):
        check_config_matches(Sizes(dim=4, mode="slow"), Sizes(), tmp_path, free=("mode",))


def test_tensors_that_do_not_match_are_named(tmp_path: Path) -> None:
    expected = {"a": torch.zeros(2), "b": torch.zeros(3)}
    check_state_matches(expected, {"a": torch.ones(2), "b": torch.ones(3)}, tmp_path, "toy")
    with pytest.raises(CheckpointError, match=r"missing \['b'\]"):
        check_state_matches(expected, {"a": torch.ones(2)}, tmp_path, "toy")
    with pytest.raises(CheckpointError, match=r"shape of b: file \(4,\) vs config \(3,\)"):
        check_state_matches(expected, {"a": torch.ones(2), "b": torch.ones(4)}, tmp_path, "toy")


def test_a_missing_file_says_how_to_make_one(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found; train one"):
        read_checkpoint(tmp_path / "absent.safetensors")
