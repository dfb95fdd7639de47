"""`episodes.jsonl`: one JSON line per (episode, target, estimator), appended as each episode
finishes, and read back for resuming and reporting.

Each episode's lines are written together with one `write`, flushed and fsynced, and each
carries `n_records`, the number of lines its episode has. A run killed mid-write can leave
only the trailing episode incomplete (a cut last line, or fewer lines than `n_records`);
`EpisodeLog.open` detects that, truncates the file back to the last complete episode, and
reports which episodes are done, so resuming never loses a finished episode and never writes
one twice.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from tasks.exceptions import ConfigError

__all__ = ["EpisodeLog", "read_records", "EPISODES_FILE"]

EPISODES_FILE = "episodes.jsonl"


class EpisodeLog:
    """Appends episodes to `path` (created if missing); `done` holds the finished indices."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.done: set[int] = set()
        self.dropped_bytes = 0
        self._file = None

    def open(self) -> EpisodeLog:
        """Read what is there, drop an incomplete tail, and open the file for appending."""
        records, good_end, size = _scan(self.path)
        if good_end < size:
            with open(self.path, "r+b") as f:
                f.truncate(good_end)
                f.flush()
                os.fsync(f.fileno())
            self.dropped_bytes = size - good_end
        self.done = {int(r["episode"]) for r in records}
        try:
            self._file = open(self.path, "ab")  # noqa: SIM115  (closed by close())
        except OSError as exc:
            raise ConfigError(f"cannot write {self.path} ({exc}); choose another --out") from exc
        return self

    def append(self, records: Iterable[dict]) -> None:
        """Write one episode's records (all with the same `episode`) durably."""
        rows = list(records)
        if not rows:
            return
        episode = int(rows[0]["episode"])
        if episode in self.done:
            raise ConfigError(f"episode {episode} is already in {self.path}: not writing it twice")
        data = b"".join(
            json.dumps(row, allow_nan=False, separators=(",", ":")).encode() + b"\n" for row in rows
        )
        self._file.write(data)
        self._file.flush()
        os.fsync(self._file.fileno())
        self.done.add(episode)

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> EpisodeLog:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(path: str | os.PathLike) -> list[dict]:
    """The records of every complete episode in `path` (an incomplete tail is ignored)."""
    records, _, _ = _scan(Path(path))
    return records


def _scan(path: Path) -> tuple[list[dict], int, int]:
    """(records of complete episodes, byte offset where they end, file size)."""
    if not path.exists():
        return [], 0, 0
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read {path} ({exc}); choose another --out") from exc
    records: list[dict] = []
    good_end = 0
    group: list[dict] = []  # lines of the episode being read
    seen: set[int] = set()
    pos = 0
    line_no = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break  # a cut last line: dropped
        line_no += 1
        line = data[pos:nl]
        pos = nl + 1
        try:
            row = json.loads(line)
            episode, n = int(row["episode"]), int(row["n_records"])
        except (ValueError, KeyError, TypeError) as exc:
            if pos >= len(data):
                break  # a garbled last line: dropped with its episode
            raise ConfigError(
                f"{path} line {line_no} is not an episode record ({exc}); it was not written "
                "by boxgrasp eval or was edited: choose another --out"
            ) from exc
        if group and int(group[0]["episode"]) != episode:
            raise ConfigError(
                f"{path} line {line_no}: episode {int(group[0]['episode'])} has "
                f"{len(group)} of its {int(group[0]['n_records'])} lines before episode "
                f"{episode} starts; the file was edited: choose another --out"
            )
        if episode in seen:
            raise ConfigError(
                f"{path} line {line_no}: episode {episode} appears twice; the file was edited "
                "or written by two runs at once: choose another --out"
            )
        group.append(row)
        if len(group) == n:
            seen.add(episode)
            records.extend(group)
            group = []
            good_end = pos
    return records, good_end, len(data)
