"""Repairing an `episodes.jsonl` that two runs wrote at once (before runs locked their folder).

Each run appends an episode's lines with one write, so two runs on one folder leave whole
episodes, some of them twice, and perhaps a cut episode where one was killed. `repair_log`
keeps the first copy of each episode whose copies are the same record for record (their
`timings` aside: two runs never take the same time), drops cut episodes and lines that are not
records, and says what it dropped. Copies that differ in anything else mean two different runs
were mixed: it refuses and changes nothing, since no rule can say which is right. The original
file is kept beside the repaired one.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from tasks.evaluation.episode_log import EPISODES_FILE
from tasks.exceptions import ConfigError

__all__ = ["RepairResult", "RepairRefused", "repair_log", "BACKUP_SUFFIX"]

BACKUP_SUFFIX = ".before-repair"
_IGNORED = ("timings",)  # fields two identical runs may differ in


class RepairRefused(ConfigError):
    """Two copies of an episode differ: the log mixes two different runs."""


@dataclass(frozen=True)
class RepairResult:
    """What `repair_log` found and did: episodes kept, duplicate copies dropped (episode
    indices, one entry per dropped copy), cut episodes and stray lines dropped (line numbers,
    1-based), the backup of the original (None when nothing needed repair)."""

    kept: int
    duplicates: list[int]
    cut_episodes: list[int]
    stray_lines: list[int]
    backup: Path | None

    @property
    def changed(self) -> bool:
        """Whether anything was dropped."""
        return bool(self.duplicates or self.cut_episodes or self.stray_lines)


def repair_log(folder: str | os.PathLike) -> RepairResult:
    """Repair `folder`/episodes.jsonl in place (see the module docstring); raises
    RepairRefused when two copies of an episode differ, ConfigError when there is no log."""
    path = Path(folder) / EPISODES_FILE
    if not path.is_file():
        raise ConfigError(f"{folder} holds no {EPISODES_FILE}: not an eval output folder")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read {path} ({exc})") from exc
    groups, cut, stray = _episodes(data)
    kept: dict[int, tuple[int, list[bytes], list[dict]]] = {}  # episode: (line, lines, rows)
    duplicates: list[int] = []
    for line_no, lines, rows in groups:
        episode = rows[0]["episode"]
        if episode not in kept:
            kept[episode] = (line_no, lines, rows)
            continue
        first_line, _, first = kept[episode]
        if _comparable(first) != _comparable(rows):
            raise RepairRefused(
                f"{path}: episode {episode} at line {first_line} and again at line {line_no} "
                f"differs in {', '.join(_differing(first, rows))}: the file mixes two different "
                "runs; nothing was changed (keep one run's lines by hand, or rerun into a new "
                "--out)"
            )
        duplicates.append(episode)
    result = RepairResult(len(kept), duplicates, cut, stray, None)
    if not result.changed:
        return result
    backup = _free_name(path.with_name(path.name + BACKUP_SUFFIX))
    tmp = path.with_name(path.name + ".repair.tmp")
    try:
        with open(tmp, "wb") as f:
            for _, lines, _ in kept.values():
                f.write(b"".join(lines))
            f.flush()
            os.fsync(f.fileno())
        shutil.copyfile(path, backup)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write the repaired {path} ({exc}); nothing was changed") from exc
    return RepairResult(len(kept), duplicates, cut, stray, backup)


def _episodes(
    data: bytes,
) -> tuple[list[tuple[int, list[bytes], list[dict]]], list[int], list[int]]:
    """(whole episodes as (first line number, raw lines, rows), line numbers where cut
    episodes start, line numbers of lines that are not records)."""
    groups: list[tuple[int, list[bytes], list[dict]]] = []
    cut: list[int] = []
    stray: list[int] = []
    lines: list[bytes] = []
    rows: list[dict] = []
    start = 0
    for line_no, line in enumerate(data.splitlines(keepends=True), start=1):
        row = _record(line)
        if row is None:
            stray.append(line_no)
            continue
        if rows and (row["episode"] != rows[0]["episode"] or _key(row) in map(_key, rows)):
            cut.append(start)  # the episode being read ended before all its lines came
            lines, rows = [], []
        if not rows:
            start = line_no
        lines.append(line)
        rows.append(row)
        if len(rows) == rows[0]["n_records"]:
            groups.append((start, lines, rows))
            lines, rows = [], []
    if rows:
        cut.append(start)
    return groups, cut, stray


def _record(line: bytes) -> dict | None:
    """The record on a whole line, or None (a cut line, or not a record)."""
    if not line.endswith(b"\n"):
        return None
    try:
        row = json.loads(line)
    except ValueError:
        return None
    if not isinstance(row, dict):
        return None
    episode, n = row.get("episode"), row.get("n_records")
    if isinstance(episode, int) and isinstance(n, int) and episode >= 0 and n >= 1:
        return row
    return None


def _key(row: dict) -> tuple:
    """What tells the lines of one episode apart."""
    return row.get("target"), row.get("estimator")


def _comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in _IGNORED} for r in rows]


def _differing(a: list[dict], b: list[dict]) -> list[str]:
    if len(a) != len(b):
        return [f"its number of lines ({len(a)} and {len(b)})"]
    keys = set()
    for ra, rb in zip(_comparable(a), _comparable(b), strict=True):
        keys |= {k for k in set(ra) | set(rb) if ra.get(k) != rb.get(k)}
    return sorted(keys)


def _free_name(path: Path) -> Path:
    """`path`, or `path`.1, .2, ... : the first that does not exist."""
    if not path.exists():
        return path
    n = 1
    while path.with_name(f"{path.name}.{n}").exists():
        n += 1
    return path.with_name(f"{path.name}.{n}")
