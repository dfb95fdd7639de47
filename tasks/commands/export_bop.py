"""`boxgrasp export-bop`: an eval's scenes written as a BOP dataset (`tasks.bop.export`).

Takes the eval's scene options (--objects, --episodes, --seed, --visible, --clutter, --refs,
--image-size, --lighting, --depth-noise, ...); each exported image is the first frame of the
episode of the same index, which `boxgrasp eval` with those options rebuilds. --workers
(default 2) spawned processes write the scenes, the same files as one process writes.
"""

from __future__ import annotations

import argparse

__all__ = ["NAME", "HELP", "add_arguments", "run"]

NAME = "export-bop"
HELP = "write an eval's scenes as a BOP dataset (test images, models, onboarding views)"
EXPORT_WORKERS = 2  # the 2-core machine's cores: one renderer each


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The eval's options (those that make the scenes count), --depth-scale, --no-onboarding."""
    from tasks.commands import eval as eval_cmd

    eval_cmd.add_arguments(parser, out_required=True, rerun=False)
    parser.add_argument(
        "--depth-scale",
        type=float,
        default=0.1,
        metavar="MM",
        help="millimetres per unit of the depth PNGs (0.1: BOP's usual, depths up to 6.5 m)",
    )
    parser.add_argument(
        "--no-onboarding", action="store_true", help="write no onboarding_static/ views"
    )
    # Scenes are written by spawned workers in parallel (the same files as one process writes).
    parser.set_defaults(workers=EXPORT_WORKERS)
    for action in parser._actions:
        if action.dest == "workers":
            action.help = f"spawned processes writing scenes in parallel ({EXPORT_WORKERS})"


def run(args: argparse.Namespace) -> int:
    """Export; print what was written and how long it took."""
    from tasks.bop.export import export_bop
    from tasks.commands.eval import config_from_args

    config = config_from_args(
        args, grasp=False, closed_loop=False, perturb=0.0, slide_speed=0.0, out=str(args.out)
    )
    step = None if args.quiet else (lambda m: print(m, flush=True))
    s = export_bop(config, args.out, depth_scale=args.depth_scale,
                   onboarding=not args.no_onboarding, on_step=step)  # fmt: skip
    print(
        f"wrote BOP dataset {s['dataset']} to {s['path']}: {s['scenes']} scenes, "
        f"{s['objects']} models, {s['targets']} targets ({s['seconds']:.1f} s)"
    )
    return 0
