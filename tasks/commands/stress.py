"""`boxgrasp stress NAME`: a sweep of one factor, each value an eval run, one combined report.

Sweeps: visibility (visible-fraction bins from heavy occlusion to none), refs (1, 2, 3, 5, 8,
16 references), detection-noise, depth-noise (0, 0.5, 1, 2, 4 times a D435's depth noise),
mask-noise (0, 1, 2, 4, 8 px of detection-mask error), lighting, texture (textured against
textureless objects), box-noise (noise on the registered box). Every other option is the
eval's, applied to each run; the swept option is set by the sweep. Writes --out/<value>/ (one
eval run each, resumable) and --out/report.md, stress.json and plots/.
"""

from __future__ import annotations

import argparse

from tasks.commands import eval as eval_command

__all__ = ["NAME", "HELP", "add_arguments", "run"]

NAME = "stress"
HELP = (
    "sweep one stress factor (visibility, refs, detection-noise, depth-noise, mask-noise, "
    "lighting, texture, box-noise; perturb and slide, open against closed loop)"
)

# The names of tasks.evaluation.stress.SWEEPS (a test keeps them equal), here so that parsing
# the command line does not import the evaluation.
_SWEEPS = (
    "visibility", "refs", "detection-noise", "depth-noise", "mask-noise", "lighting", "texture",
    "perturb", "slide", "box-noise",
)  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The sweep name, then the options of `boxgrasp eval` (--out defaults to stress-NAME)."""
    parser.add_argument("sweep", metavar="NAME", choices=_SWEEPS, help=", ".join(_SWEEPS))
    parser.add_argument(
        "--values",
        type=float,
        nargs="+",
        metavar="V",
        help="run only these of a numeric sweep's values (default: all; the report covers "
        "every value the folder holds)",
    )
    eval_command.add_arguments(parser, out_required=False, rerun=False)
    parser.set_defaults(episodes=10)


def run(args: argparse.Namespace) -> int:
    """Run every value of the sweep, then print where the combined report is."""
    from tasks.run_folder import RunFolderLock

    out = args.out if args.out is not None else f"stress-{args.sweep}"
    base = eval_command.config_from_args(args, out=str(out))
    with RunFolderLock(out):  # first: the sweep's folder (each value's run locks its own too)
        from tasks.evaluation.stress import run_stress

        eval_command.check_checkpoint(base)
        report = run_stress(args.sweep, base, out, values=args.values, progress=not args.quiet)
    print(f"wrote {report}")
    return 0
