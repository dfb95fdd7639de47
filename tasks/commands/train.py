"""`boxgrasp train`: train the corner network on synthetic procedural objects (resumable)."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from dataclasses import replace
from pathlib import Path

from geometry import check_int
from tasks.exceptions import ConfigError
from tasks.run_folder import RunFolderLock

NAME = "train"
HELP = "train the BoxDreamer corner network on rendered procedural objects (resumable)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `boxgrasp train`."""
    parser.add_argument("--config", default="small", help="network config: tiny, small, base")
    parser.add_argument("--steps", type=int, default=20000, help="total optimiser steps")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate")
    parser.add_argument("--warmup", type=int, default=300, help="warm-up steps")
    parser.add_argument("--val-every", type=int, default=500, help="steps between validations")
    parser.add_argument("--val-objects", type=int, default=48, help="test-split objects")
    parser.add_argument("--train-objects", type=int, default=4000, help="objects to generate")
    parser.add_argument("--workers", type=int, default=1, help="data generation processes")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--precision",
        default="auto",
        help="auto (default: bf16 autocast where the machine has native bf16, else fp32, which "
        "is ten times faster on a CPU without it; --resume keeps the run's), bf16 or fp32",
    )
    parser.add_argument("--init", type=Path, default=None, help="start from these weights")
    parser.add_argument(
        "--sparse-refs",
        type=float,
        default=0.0,
        help="share of queries trained with a sparse farthest-point reference set, as "
        "registration gives (default 0: the views nearest the query, mostly)",
    )
    parser.add_argument(
        "--vary-refs",
        action="store_true",
        help="feed 1-5 references per step (uniform), those nearest a noisy viewpoint estimate, "
        "as the estimator feeds them (default: always the 5 stored with the query)",
    )
    parser.add_argument(
        "--curriculum",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="start on easy, visible queries (--no-curriculum: the full task from step 0, "
        "for a continuation from --init)",
    )
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="wall-clock budget: validate, checkpoint and stop when it is spent (resumable)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        metavar="STEPS",
        help="also checkpoint every this many steps (default 0: every 4 minutes)",
    )
    parser.add_argument(
        "--spread-weight",
        type=float,
        default=0.0,
        help="weight of the corner-spread term (|log| of predicted over true spread; default 0)",
    )
    parser.add_argument(
        "--nce-weight",
        type=float,
        default=None,
        help="weight of the correspondence InfoNCE term (default: LossWeights, 0.5)",
    )


@contextlib.contextmanager
def _write_errors(out: Path):  # noqa: ANN202
    """A failed write into the run folder (a full disk, a read-only filesystem) as one line
    that says which checkpoint is left and how to go on."""
    try:
        yield
    except OSError as exc:
        try:
            step = f"step {json.loads((out / 'progress.json').read_text())['step']}"
        except (OSError, ValueError, KeyError, TypeError):
            step = "none yet"
        where = f": {exc.filename}" if exc.filename else ""
        raise ConfigError(
            f"cannot write into {out} ({exc.strerror or exc}{where}); the last whole checkpoint "
            f"({step}) is intact: free space and run the same command with --resume"
        ) from exc


def run(args: argparse.Namespace) -> int:
    """Build the configs from the arguments and train; prints the last validation."""
    with RunFolderLock(args.out):  # first: a folder in use is refused at once
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from perception.corner_net import CONFIGS
    from perception.precision import PRECISION_CHOICES
    from perception.training.losses import LossWeights
    from perception.training.trainer import TrainConfig, train

    if args.config not in CONFIGS:
        raise ConfigError(f"unknown config {args.config!r}; valid: {', '.join(CONFIGS)}")
    nce = LossWeights().correspondence if args.nce_weight is None else args.nce_weight
    if not (math.isfinite(nce) and nce >= 0):
        raise ConfigError(f"--nce-weight must be a finite number >= 0, got {nce}")
    if not (math.isfinite(args.spread_weight) and args.spread_weight >= 0):
        raise ConfigError(f"--spread-weight must be a finite number >= 0, got {args.spread_weight}")
    if not 0.0 <= args.sparse_refs <= 1.0:
        raise ConfigError(f"--sparse-refs must be a share in [0, 1], got {args.sparse_refs}")
    if args.steps <= 0 or args.batch_size <= 0:
        raise ConfigError(
            f"--steps and --batch-size must be positive, got {args.steps}, {args.batch_size}"
        )
    if args.max_minutes is not None and not (
        math.isfinite(args.max_minutes) and args.max_minutes > 0
    ):
        raise ConfigError(f"--max-minutes must be a finite number > 0, got {args.max_minutes}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ConfigError(f"--lr must be a finite number > 0, got {args.lr}")
    for flag, value, low in (
        ("--warmup", args.warmup, 0),
        ("--val-every", args.val_every, 1),
        ("--val-objects", args.val_objects, 1),
        ("--workers", args.workers, 0),
        ("--threads", args.threads, 1),
        ("--train-objects", args.train_objects, 1),
        ("--seed", args.seed, 0),
        ("--checkpoint-every", args.checkpoint_every, 0),
    ):
        check_int(value, flag, low, error=ConfigError)
    if args.precision not in PRECISION_CHOICES:
        raise ConfigError(
            f"--precision must be one of {', '.join(PRECISION_CHOICES)}, got {args.precision!r}"
        )
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out} is a file, not a folder; choose another --out")
    cfg = replace(
        TrainConfig(),
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup=args.warmup,
        val_every=args.val_every,
        val_objects=args.val_objects,
        train_objects=args.train_objects,
        workers=args.workers,
        threads=args.threads,
        seed=args.seed,
        losses=replace(LossWeights(), correspondence=nce, spread=args.spread_weight),
        sparse_ref_prob=args.sparse_refs,
        vary_refs=args.vary_refs,
        precision=args.precision,
        ckpt_every=args.checkpoint_every,
    )
    if not args.curriculum:
        cfg = replace(cfg, curriculum=())
    with _write_errors(args.out):
        train(
            CONFIGS[args.config],
            cfg,
            args.out,
            resume=args.resume,
            init=args.init,
            max_minutes=args.max_minutes,
        )
    print(f"wrote {args.out / 'last.safetensors'} (the last validation is above)")
    return 0
