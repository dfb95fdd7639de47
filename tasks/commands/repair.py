"""`boxgrasp repair RUN_FOLDER`: make an eval folder that two runs wrote at once resumable.

Keeps one copy of each episode whose copies are identical (timings aside), drops cut episodes
and lines that are not records, says what it dropped, and keeps the original file as
`episodes.jsonl.before-repair`. Copies that differ mean two different runs were mixed: it
refuses (exit 2) and changes nothing. Then the same eval command resumes the run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["NAME", "HELP", "add_arguments", "run"]

NAME = "repair"
HELP = "repair an eval folder's episodes.jsonl written by two runs at once (duplicates)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The run folder."""
    parser.add_argument("folder", metavar="RUN_FOLDER", type=Path, help="an eval output folder")


def _episodes(indices: list[int]) -> str:
    shown = ", ".join(str(i) for i in indices[:20])
    return shown + (f", ... ({len(indices)} in all)" if len(indices) > 20 else "")


def run(args: argparse.Namespace) -> int:
    """Repair the folder under its lock; print what was dropped."""
    from tasks.evaluation.repair import repair_log
    from tasks.exceptions import ConfigError
    from tasks.run_folder import RunFolderLock

    if not args.folder.is_dir():
        raise ConfigError(f"{args.folder} is not a folder; give an eval output folder")
    with RunFolderLock(args.folder, flag="RUN_FOLDER"):  # never under a run that is writing
        result = repair_log(args.folder)
    log = args.folder / "episodes.jsonl"
    if not result.changed:
        print(f"{log}: nothing to repair ({result.kept} episodes, each once)")
        return 0
    if result.duplicates:
        print(
            f"dropped {len(result.duplicates)} duplicate copies of identical episodes: "
            f"{_episodes(sorted(result.duplicates))}"
        )
    if result.cut_episodes:
        lines = _episodes(result.cut_episodes)
        print(
            f"dropped {len(result.cut_episodes)} cut episodes (from lines {lines}): they run again"
        )
    if result.stray_lines:
        lines = _episodes(result.stray_lines)
        print(f"dropped {len(result.stray_lines)} lines that are not records (lines {lines})")
    print(
        f"kept {result.kept} episodes in {log}; the original is {result.backup}; run the same "
        "eval command to resume"
    )
    return 0
