"""The evaluation harness: episodes as pure functions of (config, seed), run in-process, on a
local pool of spawned workers or as Ray tasks, logged to `episodes.jsonl`, summarised into
`summary.json` and `report.md`.

Names are imported on first use, so a spawned worker can import `tasks.evaluation.worker` and
limit its threads before anything heavy (MuJoCo, Mesa) is loaded.
"""

from __future__ import annotations

import importlib

__all__ = [
    "EvalConfig",
    "EpisodeResult",
    "RunResult",
    "run_episode",
    "run_eval",
    "summarize",
    "write_report",
    "episode_seed",
]

_WHERE = {
    "EvalConfig": "tasks.evaluation.config",
    "episode_seed": "tasks.evaluation.config",
    "EpisodeResult": "tasks.evaluation.episode",
    "run_episode": "tasks.evaluation.episode",
    "RunResult": "tasks.evaluation.runner",
    "run_eval": "tasks.evaluation.runner",
    "summarize": "tasks.evaluation.summary",
    "write_report": "tasks.evaluation.report",
}


def __getattr__(name: str) -> object:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'tasks.evaluation' has no attribute {name!r}")
