"""`boxgrasp check NAME`: does an estimator keep the Estimator contract (`check_estimator`)?

Builds the estimator (any name `--estimator` takes, with `--estimator-arg` settings), runs
`perception.check.check_estimator` on rendered queries and prints its report: exit code 0
when the contract holds, 1 when a check failed (each problem said in plain words).
"""

from __future__ import annotations

import argparse

__all__ = ["NAME", "HELP", "add_arguments", "run"]

NAME = "check"
HELP = "check that an estimator (built-in, plug-in or ws://) keeps the estimator contract"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The estimator's name, --estimator-arg, --queries, --seed."""
    parser.add_argument("estimator", metavar="NAME", help="a name as --estimator takes it")
    parser.add_argument(
        "--estimator-arg",
        action="append",
        default=[],
        metavar="NAME.KEY=VALUE",
        help="a setting for the estimator's constructor, as in `boxgrasp eval` (repeatable)",
    )
    parser.add_argument("--queries", type=int, default=3, help="rendered queries (3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the object and views (0)")


def run(args: argparse.Namespace) -> int:
    """Run the check and print its report; 0 when it passes, 1 when not."""
    from perception.check import check_estimator
    from perception.estimators.base import split_refinements
    from tasks.commands.eval import parse_estimator_args
    from tasks.exceptions import ConfigError

    if args.queries < 1:
        raise ConfigError(f"--queries must be at least 1, got {args.queries}")
    base = split_refinements(args.estimator)[0]
    settings = parse_estimator_args(args.estimator_arg)
    if set(settings) - {base}:
        raise ConfigError(f"--estimator-arg names {sorted(settings)}; this checks {base!r}")
    report = check_estimator(
        args.estimator,
        n_queries=args.queries,
        seed=args.seed,
        raise_on_problem=False,
        **settings.get(base, {}),
    )
    print(report)
    return 0 if report.ok else 1
