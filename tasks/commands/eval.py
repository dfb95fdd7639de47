"""`boxgrasp eval`: a logged experiment of pose estimation (and grasping) over seeded episodes.

Writes `config.json`, `episodes.jsonl` (one line per episode, target and estimator, appended
as each episode finishes), `summary.json`, `report.md` with `plots/`, `overlays/` and a grasp
video into --out. The same command run again resumes where it stopped; a second command on
a folder in use is refused at once (the folder's lock, `tasks.run_folder`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tasks.obstacles import DEFAULT_OBSTACLES, OBSTACLES

__all__ = [
    "NAME", "HELP", "add_arguments", "add_rerun_argument", "run", "config_from_args",
    "print_summary",
]  # fmt: skip

NAME = "eval"
HELP = "evaluate pose estimators (and grasps from their poses) over seeded episodes"


def add_arguments(
    parser: argparse.ArgumentParser, *, out_required: bool = True, rerun: bool = True
) -> None:
    """Options of `boxgrasp eval` (shared by `boxgrasp stress`, which passes rerun=False:
    its many runs would overwrite one recording, or one --bop-results file)."""
    parser.add_argument(
        "--objects",
        default="procedural",
        metavar="procedural|PATH",
        help="'procedural' (test split of generator seeds) or a folder of objects",
    )
    parser.add_argument(
        "--estimator",
        default="matching",
        metavar="NAME[,NAME...]",
        help="boxdreamer, matching, oracle, rgbd (RGB-D hypothesis search; each also "
        "NAME+rgbd: the search seeded by NAME's pose, NAME+sift: SIFT matching guided by "
        f"NAME's pose){_plugin_names()}, pkg.module:Class (your Estimator subclass, imported "
        "where it runs), ws://HOST:PORT or tcp://HOST:PORT (an estimator served by "
        "`boxgrasp serve`), "
        "bop:RESULTS.csv (poses from a BOP results file, on the scenes `boxgrasp export-bop` "
        "wrote with these options), comma-separated",
    )
    parser.add_argument(
        "--estimator-arg",
        action="append",
        default=[],
        metavar="NAME.KEY=VALUE",
        help="a setting given to estimator NAME's constructor as KEY=VALUE (VALUE read as "
        "JSON where it parses: 3, 0.5, true, [1, 2], else a string); repeatable, recorded "
        "in config.json. E.g. boxdreamer.checkpoint=run/best.safetensors, "
        "ws://127.0.0.1:8765.timeout_s=5",
    )
    parser.add_argument("--refs", type=int, default=5, help="reference views per object (5)")
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="corner-network weights for boxdreamer (default: the shipped checkpoint); the "
        "same as --estimator-arg boxdreamer.checkpoint=PATH",
    )
    parser.add_argument("--episodes", type=int, default=20, help="episodes (20)")
    parser.add_argument("--seed", type=int, default=0, help="run seed (0)")
    parser.add_argument(
        "--visible",
        type=float,
        nargs=2,
        metavar=("MIN", "MAX"),
        default=None,
        help="occlude the target to a visible fraction in [MIN, MAX] (default: no occluders)",
    )
    parser.add_argument("--clutter", type=int, default=5, help="objects on the table (5)")
    parser.add_argument(
        "--detection-noise",
        type=float,
        default=0.0,
        metavar="F",
        help="std of each detection box edge as a fraction of the box size (0)",
    )
    parser.add_argument(
        "--depth-noise",
        type=float,
        default=0.0,
        metavar="S",
        help="degrade depth as a real sensor does, S times a RealSense D435 at 640x480: noise "
        "growing with distance squared, no reading at depth edges, on grazing surfaces and in "
        "random holes (0: exact depth)",
    )
    parser.add_argument(
        "--mask-noise",
        type=float,
        default=0.0,
        metavar="PX",
        help="move the detection mask's boundary in and out by PX pixels on average, bleeding "
        "onto touching neighbours, as a real detector's mask errs (0: the exact mask)",
    )
    from tasks.evaluation.config import DEFAULT_DETECTOR

    parser.add_argument(
        "--detector",
        default=DEFAULT_DETECTOR,
        metavar="truth|rgbd|MODULE:CLASS",
        help="what finds the target in each query and closed-loop re-estimate: truth (the "
        "simulator's segmentation, with --detection-noise and --mask-noise: the ablation), "
        "rgbd (from the target's references alone) or a perception.detectors.Detector "
        f"subclass as pkg.module:Class, importable in every worker ({DEFAULT_DETECTOR})",
    )
    parser.add_argument("--no-grasp", action="store_true", help="evaluate poses only")
    parser.add_argument(
        "--closed-loop",
        action="store_true",
        help="track the pose at the pre-grasp pose and half way along the approach, and plan "
        "the grasp again where it moved",
    )
    parser.add_argument(
        "--closed-loop-camera",
        choices=("wrist", "scene", "best"),
        default="wrist",
        help="camera closed loop re-estimates from; best: the one that sees more of the "
        "target (wrist)",
    )
    parser.add_argument(
        "--obstacles",
        default=DEFAULT_OBSTACLES,
        metavar="|".join(OBSTACLES),
        help="what the grasp's clearance check tests against: depth (what the cameras saw) or "
        f"truth (the true scene, an ablation) ({DEFAULT_OBSTACLES})",
    )
    parser.add_argument(
        "--perturb",
        type=float,
        default=0.0,
        metavar="D",
        help="push the object D metres, in a random direction, when the hand reaches the "
        "pre-grasp pose (0)",
    )
    parser.add_argument(
        "--slide-speed",
        type=float,
        default=0.0,
        metavar="V",
        help="from the pre-grasp pose on, slide the object along the table at V m/s until the "
        "hand touches it (0)",
    )
    parser.add_argument(
        "--targets",
        choices=("target", "all"),
        default="target",
        help="evaluate the scene's occluded target, or every object (target)",
    )
    parser.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        default=(640, 480),
        help="scene camera image size (640 480)",
    )
    parser.add_argument("--ref-size", type=int, default=256, help="reference render size (256)")
    parser.add_argument(
        "--box-source",
        choices=("depth", "rgb", "true"),
        default="depth",
        help="how registration finds the box (depth)",
    )
    parser.add_argument(
        "--box-noise",
        type=float,
        default=0.0,
        help="std of each registered box bound, fraction of the extent (0)",
    )
    parser.add_argument(
        "--lighting", default="default", help="default, dim, bright or grazing (default)"
    )
    tex = parser.add_mutually_exclusive_group()
    tex.add_argument("--textured", dest="textured", action="store_const", const=True)
    tex.add_argument("--textureless", dest="textured", action="store_const", const=False)
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (1)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local", help="(local)")
    parser.add_argument(
        "--overlays", type=int, default=4, help="episodes whose overlay images are kept (4)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    if rerun:  # one run's outputs (stress's many runs and export-bop have none)
        add_rerun_argument(parser)
        parser.add_argument(
            "--bop-results",
            default=None,
            metavar="FILE.csv|DIR",
            help="also write each estimator's first estimates in BOP's results format "
            "(scene_id,im_id,obj_id,score,R,t,time; the scenes as `boxgrasp export-bop` with "
            "these options numbers them): FILE.csv for one estimator, else "
            "DIR/METHOD_DATASET-test.csv each. Replay one with --estimator bop:FILE.csv",
        )
    parser.add_argument(
        "--out", required=out_required, default=None, metavar="DIR", help="output folder"
    )


def add_rerun_argument(parser: argparse.ArgumentParser, *, backends: bool = True) -> None:
    """`--rerun FILE.rrd` (shared by `boxgrasp demo`, which has no --workers or --backend)."""
    where = "works with any --workers and --backend (logged by the parent process); "
    parser.add_argument(
        "--rerun",
        default=None,
        metavar="FILE.rrd",
        help="log each episode run now (scene image, camera, true boxes green and estimates "
        "blue, the arm's motion over simulated time) to a Rerun recording; "
        f"{where if backends else ''}a resumed run's file holds only the episodes it ran. "
        "Needs pip install 'boxgrasp[rerun]'",
    )


def check_checkpoint(config) -> None:  # noqa: ANN001 (EvalConfig)
    """Load the config's corner-network weights once, so that a damaged file fails with one
    line before any episode runs (CheckpointError)."""
    if config.checkpoint is not None:
        from perception.corner_net import load_weights

        load_weights(config.checkpoint)


def parse_estimator_args(items: list[str]) -> dict[str, dict[str, object]]:
    """{name: {key: value}} of `--estimator-arg NAME.KEY=VALUE` strings: NAME is all before
    the last "." of the part before "=" (so "pkg.mod:Cls.k=1" and "ws://h:1.timeout_s=5"
    work), VALUE is JSON where it parses, else the string. ConfigError for a malformed one."""
    import json

    from tasks.exceptions import ConfigError

    out: dict[str, dict[str, object]] = {}
    for item in items:
        head, eq, text = item.partition("=")
        name, dot, key = head.rpartition(".")
        if not (eq and dot and name and key.isidentifier()):
            raise ConfigError(
                f"--estimator-arg {item!r}: give NAME.KEY=VALUE, e.g. "
                "boxdreamer.checkpoint=best.safetensors"
            )
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        out.setdefault(name, {})[key] = value
    return out


def _plugin_names() -> str:
    """ ", NAME, ..." of the estimators installed packages declare (entry-point group
    boxgrasp.estimators), for --help."""
    from perception.estimators.base import ENTRY_POINT_GROUP
    from perception.plugins import entry_points

    names = sorted(entry_points(ENTRY_POINT_GROUP))
    return f", installed: {', '.join(names)}" if names else ""


def config_from_args(args: argparse.Namespace, **overrides: object):
    """The EvalConfig of parsed `args` (ConfigError for invalid values)."""
    from tasks.evaluation.config import EvalConfig

    estimators = tuple(e.strip() for e in args.estimator.split(",") if e.strip())
    estimator_args = parse_estimator_args(getattr(args, "estimator_arg", []))
    checkpoint = None if args.checkpoint is None else str(args.checkpoint)
    if "checkpoint" in estimator_args.get("boxdreamer", {}):  # the same as --checkpoint
        checkpoint = str(estimator_args["boxdreamer"].pop("checkpoint"))
        if not estimator_args["boxdreamer"]:
            del estimator_args["boxdreamer"]
    kw = dict(
        estimator_args=estimator_args,
        objects=args.objects,
        estimators=estimators,
        n_refs=args.refs,
        checkpoint=checkpoint,
        episodes=args.episodes,
        seed=args.seed,
        visible=None if args.visible is None else tuple(args.visible),
        clutter=args.clutter,
        detection_noise=args.detection_noise,
        depth_noise=args.depth_noise,
        mask_noise=args.mask_noise,
        detector=args.detector,
        grasp=not args.no_grasp,
        closed_loop=args.closed_loop,
        closed_loop_camera=args.closed_loop_camera,
        perturb=args.perturb,
        slide_speed=args.slide_speed,
        targets=args.targets,
        image_size=tuple(args.image_size),
        ref_size=args.ref_size,
        box_source=args.box_source,
        box_noise=args.box_noise,
        lighting=args.lighting,
        textured=args.textured,
        workers=args.workers,
        backend=args.backend,
        out=str(args.out) if args.out is not None else "eval-out",
        overlays=args.overlays,
        rerun=getattr(args, "rerun", None),
        bop_results=getattr(args, "bop_results", None),
        obstacles=args.obstacles,
    )
    kw.update(overrides)
    return EvalConfig(**kw)


def print_summary(summary: dict) -> None:
    """A short table of the main metrics per estimator on stdout."""
    keys = ("ADD(S)-0.1d", "ADD-0.1d", "Proj2D@5px", "ADD-AUC", "rot_err_deg_median",
            "trans_err_cm_median", "grasp_success", "n_queries")  # fmt: skip
    print(f"{'estimator':<14}" + "".join(f"{k:>20}" for k in keys))
    for name, est in summary["estimators"].items():
        cells = []
        for k in keys:
            v = est["metrics"][k]
            if v is None:
                cells.append("-")
            elif k == "n_queries":
                cells.append(str(v))
            elif k.endswith("median"):
                cells.append(f"{v:.2f}")
            else:
                cells.append(f"{100 * v:.1f}%")
        print(f"{name:<14}" + "".join(f"{c:>20}" for c in cells))
    det = summary.get("detection")
    if det and det["n_frames"]:
        recall = "-" if det["recall"] is None else f"{100 * det['recall']:.1f}%"
        print(
            f"detector {det['detector']}: recall {recall} (IoU >= 0.5, {det['n_frames']} "
            f"frames), false detections {100 * det['false_detection_rate']:.1f}%"
        )
    for pair, by in summary["paired"].items():
        for key in ("ADD(S)-0.1d", "ADD-0.1d"):
            d = by["all"].get(key)
            if d is None:
                continue
            if d["ci95"] is None:
                print(
                    f"{pair}: {key} {100 * d['difference']:+.1f} points ({by['all']['n_queries']}"
                    f" shared queries: too few episodes for a 95 % interval)"
                )
            else:
                lo, hi = (100 * x for x in d["ci95"])
                print(
                    f"{pair}: {key} {100 * d['difference']:+.1f} points "
                    f"(95 % interval over episodes {lo:+.1f} to {hi:+.1f})"
                )


def run(args: argparse.Namespace) -> int:
    """Run or resume the evaluation; print the summary and where the outputs are."""
    from tasks.run_folder import RunFolderLock

    config = config_from_args(args)
    with RunFolderLock(config.out_dir):  # first: a folder in use is refused at once
        from tasks.evaluation.runner import run_eval

        check_checkpoint(config)
        result = run_eval(config, progress=not args.quiet)
    if result.skipped:
        print(f"resumed: {result.skipped} episodes were already done, ran {result.ran}")
    if result.errors:
        print(f"{result.errors} episodes failed twice (see {result.out}/errors.jsonl)")
    print_summary(result.summary)
    print(f"wrote {result.out}/summary.json, report.md, episodes.jsonl ({result.seconds:.0f} s)")
    if config.bop_results is not None:
        from tasks.bop.eval_link import results_paths

        for p in results_paths(config).values():
            print(f"wrote {p} (BOP results)")
    return 0
