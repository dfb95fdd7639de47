"""Bad input to a benchmark: one line on stderr saying what was wrong, and exit code 2.

Each benchmark checks its arguments before any work or any write, and runs inside
`user_errors`, which turns BadArgument and the project's own errors into that line:

    def main() -> None:
        args = Parser(description=...).parse_args()
        at_least(1, objects=args.objects)
        ...

    if __name__ == "__main__":
        with user_errors():
            main()

Importing this module makes MuJoCo render headless (EGL) unless MUJOCO_GL says otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

# MuJoCo picks its GL backend when first imported (below): headless EGL unless the user chose one.
os.environ.setdefault("MUJOCO_GL", "egl")

from geometry import check_int
from perception.exceptions import PerceptionError
from scenes.exceptions import SceneError
from sim.exceptions import SimError
from tasks.exceptions import TaskError

PROG = Path(sys.argv[0]).stem


class BadArgument(Exception):
    """A command-line value the benchmark cannot run with."""


USER_ERRORS = (BadArgument, PerceptionError, SceneError, SimError, TaskError)


def fail(message: str) -> NoReturn:
    """Print `PROG: error: message` as one line on stderr and exit with code 2."""
    print(f"{PROG}: error: {' '.join(message.splitlines())}", file=sys.stderr)
    sys.exit(2)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose own errors (a bad int, an unknown option) are one line too."""

    def error(self, message: str) -> NoReturn:
        fail(message)


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn BadArgument and the project's own errors raised inside into `fail`."""
    try:
        yield
    except USER_ERRORS as exc:
        fail(str(exc))


def add_episode_args(
    parser: argparse.ArgumentParser,
    *,
    episodes: int = 30,
    seed: int = 21,
    visible: tuple[float, float] = (0.9, 1.0),
) -> None:
    """Add the seeded evaluation scenes' options: --episodes, --seed and --visible MIN MAX
    (an `EvalConfig`'s episodes, seed and visible); `check_episode_args` checks them."""
    parser.add_argument("--episodes", type=int, default=episodes, help=f"episodes ({episodes})")
    parser.add_argument("--seed", type=int, default=seed, help=f"run seed ({seed})")
    parser.add_argument(
        "--visible",
        type=float,
        nargs=2,
        default=visible,
        metavar=("MIN", "MAX"),
        help=f"occlude the target to a visible fraction in [MIN, MAX] ({visible[0]} {visible[1]})",
    )


def check_episode_args(args: argparse.Namespace) -> None:
    """Raise BadArgument unless --episodes >= 1 and --seed >= 0 (`add_episode_args`'s options;
    --visible is checked by `EvalConfig`)."""
    at_least(1, episodes=args.episodes)
    at_least(0, seed=args.seed)


def at_least(minimum: int, **options: int) -> None:
    """Raise BadArgument naming the first option (keyword `grasp_scenes`: --grasp-scenes)
    whose value is not an integer >= `minimum` (`geometry.check_int`)."""
    for name, value in options.items():
        check_int(value, f"--{name.replace('_', '-')}", minimum, error=BadArgument)


def write_run(
    path: Path, summary: dict, records: list[dict], args: argparse.Namespace, t_start: float
) -> None:
    """A benchmark run's JSON at `path`, written through a temporary file: the command, its
    arguments, the load average, the seconds since `t_start`, the summary and the records."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    payload = {
        "command": " ".join(sys.argv),
        "commit": commit(),
        "args": {k: str(v) for k, v in vars(args).items()},
        "load_average": os.getloadavg(),
        "elapsed_s": time.perf_counter() - t_start,
        "summary": summary,
        "records": records,
    }
    tmp.write_text(json.dumps(payload, indent=1, default=str))
    tmp.replace(path)


def commit() -> str | None:
    """The repository's commit (with "-dirty" where the tree has changes), or None outside git:
    what a committed result was measured with."""
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=10"],
            cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10, check=True,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def write_result(out: Path, result: dict) -> None:
    """Write `result` as JSON to `out` through a temporary file, with the commit it was
    measured at, and say so."""
    result = {**result, "commit": commit()}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out)
    print(f"wrote {out} (load average {result['load_average'][0]:.1f})")
