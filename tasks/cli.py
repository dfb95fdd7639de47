"""The `boxgrasp` command line: one subcommand per module in `tasks.commands`.

Every subcommand module defines `NAME`, `HELP`, `add_arguments(parser)` and `run(args) -> int`.
Errors of the project's own exception roots, and bad arguments, become one line on stderr and
exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

# MuJoCo picks its GL backend when first imported: headless EGL unless the user chose one.
os.environ.setdefault("MUJOCO_GL", "egl")
# One BLAS/OpenMP thread unless the user chose more, as in every eval worker
# (`tasks.evaluation.worker.WORKER_ENV`): the arrays here are small, and OpenBLAS's idle
# threads spin beside the work (`boxgrasp eval --workers 1`, 6 episodes: 12.8 -> 11.5 CPU s).
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from perception.exceptions import PerceptionError
from scenes.exceptions import SceneError
from sim.exceptions import SimError
from tasks.exceptions import TaskError

__all__ = ["main"]

COMMANDS = ("demo", "render", "register", "train", "eval", "stress", "repair", "serve", "check")
COMMANDS += ("export_bop", "eval_bop")  # the BOP format both ways (tasks.bop)

_USER_ERRORS = (SceneError, SimError, PerceptionError, TaskError, FileNotFoundError)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line and exit 2, as argparse does, no usage
        sys.stderr.write(f"boxgrasp: error: {message}\n")
        raise SystemExit(2)


def _build_parser() -> tuple[argparse.ArgumentParser, dict]:
    parser = _Parser(prog="boxgrasp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    modules = {}
    for name in COMMANDS:
        module = importlib.import_module(f"tasks.commands.{name}")
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        modules[module.NAME] = module
    return parser, modules


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `boxgrasp` command; returns the exit code."""
    parser, modules = _build_parser()
    args = parser.parse_args(argv)
    try:
        return int(modules[args.command].run(args) or 0)
    except _USER_ERRORS as exc:
        sys.stderr.write(f"boxgrasp {args.command}: error: {exc}\n")
        return 2
    except OSError as exc:  # a full disk or a read-only folder the command did not foresee
        where = f": {exc.filename}" if exc.filename else ""
        sys.stderr.write(f"boxgrasp {args.command}: error: {exc.strerror or exc}{where}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"boxgrasp {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
