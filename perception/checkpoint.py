"""Weights on disk: a safetensors file of tensors with the model's config as its metadata.

The network's own `save_weights` / `load_weights` (`perception.corner_net`) are these
functions applied to a `CornerNet`; nothing here knows the network, so the file format, its
checks and their messages live in one place. Every failure to read is a CheckpointError that
says what is wrong with which file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from perception.exceptions import CheckpointError, InvalidInputError
from perception.files import new_file_mode

__all__ = [
    "write_checkpoint",
    "read_checkpoint",
    "config_from_meta",
    "check_config_matches",
    "check_state_matches",
]


def write_checkpoint(state: Mapping[str, torch.Tensor], config: Any, path: str | Path) -> None:
    """Write the tensors `state` and the dataclass `config` (each field as a string of
    metadata) to a safetensors file at `path`, with the mode `open()` would give it."""
    from safetensors.torch import save_file

    meta = {k: str(v) for k, v in asdict(config).items()}
    tensors = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    save_file(tensors, str(path), metadata=meta)
    os.chmod(path, new_file_mode())  # safetensors writes 0600; give what open() would


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and metadata of a safetensors checkpoint. Raises CheckpointError when the
    file is missing, is not safetensors, or holds a NaN or infinite value."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found; train one with `boxgrasp train`")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    except Exception as exc:  # safetensors raises its own error types for damaged files
        raise CheckpointError(f"checkpoint {path} is damaged or not safetensors: {exc}") from exc
    bad = [k for k, t in state.items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise CheckpointError(
            f"checkpoint {path} holds NaN or infinite weights ({len(bad)} tensors, first "
            f"{bad[0]}): it is damaged or its training diverged; use an earlier checkpoint"
        )
    return state, meta


def config_from_meta(meta: Mapping[str, str], base: Any, path: Path) -> Any:
    """The config stored in the metadata of checkpoint `path`: `base` (a frozen dataclass)
    with the fields the metadata has; CheckpointError when a field does not parse or the
    fields do not make a valid config."""
    kwargs = {}
    for key, default in asdict(base).items():
        if key not in meta:
            continue
        try:
            kwargs[key] = _meta_value(meta[key], default)
        except ValueError:
            raise CheckpointError(
                f"checkpoint {path} is damaged: its config field {key} is {meta[key]!r}, "
                f"not a {type(default).__name__}"
            ) from None
    try:
        return replace(base, **kwargs)
    except InvalidInputError as exc:
        raise CheckpointError(f"checkpoint {path} stores an impossible config: {exc}") from None


def check_config_matches(stored: Any, config: Any, path: Path, free: Iterable[str] = ()) -> None:
    """CheckpointError, listing the differences, when the config `stored` in checkpoint
    `path` differs from `config` in a field other than the `free` ones (those that do not
    change the weights)."""
    free = tuple(free)
    if stored != replace(config, **{k: getattr(stored, k) for k in free}):
        diffs = [
            f"{k}: file {v!r} vs config {getattr(config, k)!r}"
            for k, v in asdict(stored).items()
            if k not in free and getattr(config, k) != v
        ]
        raise CheckpointError(f"checkpoint {path} was trained with another config: {diffs}")


def check_state_matches(
    expected: Mapping[str, torch.Tensor], state: Mapping[str, torch.Tensor], path: Path, name: str
) -> None:
    """CheckpointError, naming the first mismatches, when the tensors `state` of checkpoint
    `path` do not have the names and shapes of `expected` (a model of config `name`)."""
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shape = [k for k in expected if k in state and expected[k].shape != state[k].shape]
    if missing or unexpected or shape:
        details = []
        if missing:
            details.append(f"missing {missing[:3]}")
        if unexpected:
            details.append(f"unexpected {unexpected[:3]}")
        if shape:
            k = shape[0]
            details.append(
                f"shape of {k}: file {tuple(state[k].shape)} vs config {tuple(expected[k].shape)}"
            )
        raise CheckpointError(f"checkpoint {path} does not match config {name!r}: {details}")


def _meta_value(raw: str, default: object) -> object:
    """A config field as `write_checkpoint` writes it, read as the type of its default; raises
    ValueError when raw is not one (or is a NaN or infinite float)."""
    if isinstance(default, bool):
        if raw not in ("True", "False"):
            raise ValueError(raw)
        return raw == "True"
    if isinstance(default, tuple):
        return tuple(int(x) for x in raw.strip("()").split(",") if x.strip())
    value = type(default)(raw)
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(raw)
    return value
