"""A training run's resumable state on disk: the checkpoint whose three files change together.

`save_checkpoint` writes the weights (`last.safetensors`), the optimiser state
(`last_optim.pt`) and `progress.json` so that a kill or a full disk at any moment leaves the
previous checkpoint or this one, never a mix: .tmp files, synced, then a commit marker, then
the renames (`finish_checkpoint`, which a resumed run repeats where a kill cut them short).
`load_progress` and `load_optimizer` read a run back, naming a missing or damaged file;
`trim_csv` drops the log rows written after the checkpoint a resumed run starts from;
`write_atomic` writes a small file whole or not at all.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from perception.corner_net import CornerNet, save_weights
from perception.exceptions import CheckpointError

__all__ = [
    "CHECKPOINT_FILES",
    "save_checkpoint",
    "finish_checkpoint",
    "load_progress",
    "load_optimizer",
    "trim_csv",
    "write_atomic",
]


def _damaged(path: Path, why: str) -> CheckpointError:
    return CheckpointError(
        f"{path} is {why}: delete the run folder, or start without --resume in another --out"
    )


def load_progress(out: Path) -> dict:
    """progress.json of run folder `out`: step, wall_s, samples."""
    path = out / "progress.json"
    try:
        state = json.loads(path.read_text())
    except FileNotFoundError:
        raise _damaged(path, "missing") from None
    except (OSError, ValueError):  # ValueError: not JSON, or not text
        raise _damaged(path, "damaged") from None
    number = (int, float)
    if not (
        isinstance(state, dict)
        and isinstance(state.get("step"), int)
        and all(isinstance(state.get(k), number) for k in ("wall_s", "samples"))
    ):
        raise _damaged(path, "damaged")
    return state


def load_optimizer(opt: torch.optim.Optimizer, out: Path) -> None:
    path = out / "last_optim.pt"
    try:
        opt.load_state_dict(torch.load(path, weights_only=True))
    except FileNotFoundError:
        raise _damaged(path, "missing") from None
    except Exception:  # unpickling, zip and state-shape errors have no common type
        raise _damaged(path, "damaged") from None


CHECKPOINT_FILES = ("last.safetensors", "last_optim.pt", "progress.json")
_COMMIT = "checkpoint.commit"  # present: the .tmp files are a whole checkpoint, to rename in


def save_checkpoint(out: Path, model: CornerNet, opt: torch.optim.Optimizer, state: dict) -> None:
    """Write a checkpoint so that a kill or a full disk at any moment leaves the previous
    checkpoint or this one, never a mix of the two: the three files are written to .tmp files
    and synced, a commit marker then says they are whole, and they are renamed into place
    (`finish_checkpoint`, which a resumed run repeats when a kill cut the renames short)."""
    tmp = {name: out / f"{name}.tmp" for name in CHECKPOINT_FILES}
    try:
        save_weights(model, tmp["last.safetensors"])
        torch.save(opt.state_dict(), tmp["last_optim.pt"])
        tmp["progress.json"].write_text(json.dumps(state, indent=1))
        for path in tmp.values():
            _fsync(path)
        write_atomic(out / _COMMIT, str(state["step"]))
    except Exception as exc:  # a full disk is OSError here, SafetensorError or RuntimeError there
        for path in tmp.values():
            path.unlink(missing_ok=True)
        why = getattr(exc, "strerror", None) or str(exc).strip().splitlines()[0]
        raise CheckpointError(
            f"cannot write the checkpoint of step {state['step']} in {out} ({why}); the last "
            "whole checkpoint there is intact: free space "
            "and run the same command with --resume"
        ) from exc
    finish_checkpoint(out)


def finish_checkpoint(out: Path) -> None:
    """Rename a committed checkpoint's .tmp files into place and drop the marker; without a
    marker, delete the .tmp files of a checkpoint cut short (the previous one stands)."""
    if (out / _COMMIT).exists():
        for name in CHECKPOINT_FILES:
            if (out / f"{name}.tmp").exists():
                os.replace(out / f"{name}.tmp", out / name)
        (out / _COMMIT).unlink()
    else:
        for name in CHECKPOINT_FILES:
            (out / f"{name}.tmp").unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` whole or not at all (a synced temporary file renamed in)."""
    tmp = path.with_name(f"{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def trim_csv(path: Path, step: int) -> None:
    """Drop the rows of `path` after `step` (written after the checkpoint a resumed run
    starts from, so they would be written again) and a cut last line."""
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    if not lines:
        return
    keep = [lines[0]]
    for line in lines[1:]:
        if not line.endswith("\n"):
            break
        try:
            row_step = int(line.split(",", 1)[0])
        except ValueError:
            break
        if row_step > step:
            break
        keep.append(line)
    if len(keep) < len(lines):
        write_atomic(path, "".join(keep))
