"""The files of an eval run folder, and reading a run back.

A run folder holds `config.json` (the `EvalConfig`), `episodes.jsonl` (the records,
`tasks.evaluation.episode_log`), `errors.jsonl` (failed attempts), `summary.json`,
`report.md` with `plots/`, `overlays/` and `grasp.gif`. `load_run` reads the configuration
and the records; the runner writes the folder and the report reads it, each through here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tasks.evaluation.config import EvalConfig
from tasks.evaluation.episode_log import EPISODES_FILE, read_records
from tasks.exceptions import ConfigError

__all__ = [
    "CONFIG_FILE",
    "SUMMARY_FILE",
    "ERRORS_FILE",
    "OVERLAY_DIR",
    "VIDEO_FILE",
    "REPORT_FILE",
    "load_run",
]

CONFIG_FILE = "config.json"
SUMMARY_FILE = "summary.json"
ERRORS_FILE = "errors.jsonl"
OVERLAY_DIR = "overlays"
VIDEO_FILE = "grasp.gif"
REPORT_FILE = "report.md"


def load_run(out: str | os.PathLike) -> tuple[EvalConfig, list[dict]]:
    """The configuration and the records (episodes below config.episodes) of a run folder."""
    out = Path(out)
    cfg_path = out / CONFIG_FILE
    if not cfg_path.is_file():
        raise ConfigError(f"{out} holds no {CONFIG_FILE}: not an eval output folder")
    try:
        config = EvalConfig.from_dict(json.loads(cfg_path.read_text()))
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigError(f"{cfg_path} is unreadable ({exc})") from exc
    records = [r for r in read_records(out / EPISODES_FILE) if r["episode"] < config.episodes]
    records.sort(key=lambda r: (r["episode"], config.estimators.index(r["estimator"])))
    return config, records
