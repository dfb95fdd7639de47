"""`boxgrasp demo`: the whole system on one cluttered scene, in one command, with no download.

Builds a cluttered scene of built-in procedural objects (test split), registers every object
from 5 rendered RGB-D reference views, finds each one in the scene image with --detector
(`truth`: the simulator's segmentation, the ablation; `rgbd`: from its references alone),
estimates each one's pose with `rgbd` (the model-free
RGB-D hypothesis search: the poses that grasp), with the shipped `boxdreamer` checkpoint (when
`perception/checkpoints/small.safetensors` exists: the corner network, RGB only, for what it
is) and with `oracle` (the ground truth, the upper bound), grasps each object from each
estimate with the Panda (every grasp from the same settled scene), prints a table of pose
error and grasp success per object, and writes report.md, episodes.jsonl, overlays (true box
green, estimate blue) and a GIF of one grasp to --out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["NAME", "HELP", "add_arguments", "run", "demo_config", "CHECKPOINT"]

NAME = "demo"
HELP = "register, estimate and grasp every object of a cluttered scene; write a report"

CHECKPOINT = (
    Path(__file__).resolve().parents[2] / "perception" / "checkpoints" / "small.safetensors"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `boxgrasp demo` (all optional)."""
    parser.add_argument(
        "--out", default="boxgrasp-demo", metavar="DIR", help="output folder (./boxgrasp-demo)"
    )
    parser.add_argument("--seed", type=int, default=0, help="scene seed (0)")
    parser.add_argument("--objects", type=int, default=5, help="objects on the table (5)")
    parser.add_argument("--no-grasp", action="store_true", help="estimate poses only")
    from tasks.evaluation.config import DEFAULT_DETECTOR

    parser.add_argument(
        "--detector",
        default=DEFAULT_DETECTOR,
        metavar="truth|rgbd|MODULE:CLASS",
        help="what finds each object in the scene image: truth (the simulator's segmentation, "
        "the ablation), rgbd (from the object's references alone) or a "
        f"perception.detectors.Detector subclass as pkg.module:Class ({DEFAULT_DETECTOR})",
    )
    from tasks.commands.eval import add_rerun_argument

    add_rerun_argument(parser, backends=False)


def demo_config(
    out: str,
    seed: int,
    n_objects: int,
    grasp: bool,
    rerun: str | None = None,
    detector: str | None = None,
):
    """The demo's EvalConfig: one scene, every object a target, 5 references (rerun: a .rrd
    file to log the episode to, or None; detector: what finds each object, a
    `perception.detectors.make_detector` name, None: `DEFAULT_DETECTOR`)."""
    from tasks.evaluation.config import DEFAULT_DETECTOR, EvalConfig

    estimators = ["rgbd", *(["boxdreamer"] if CHECKPOINT.is_file() else []), "oracle"]
    return EvalConfig(
        objects="procedural",
        estimators=tuple(estimators),
        n_refs=5,
        episodes=1,
        seed=seed,
        clutter=n_objects,
        targets="all",
        grasp=grasp,
        out=out,
        overlays=1,
        rerun=rerun,
        detector=DEFAULT_DETECTOR if detector is None else detector,
    )


def _table(records: list[dict], estimators: tuple[str, ...]) -> str:
    head = (
        f"{'object':<24} {'visible':>7}  {'estimator':<11} {'rot err':>9} {'trans err':>9} "
        f"{'ADD(S)<0.1d':>11} {'ADD<0.1d':>8}  grasp"
    )
    lines = [head, "-" * len(head)]
    targets = sorted({r["target"] for r in records if r["target"] is not None})
    for t in targets:
        first = True
        for name in estimators:
            r = next((x for x in records if x["target"] == t and x["estimator"] == name), None)
            if r is None:
                continue
            lead = f"{t:<24} {r['visible_fraction']:>7.2f}" if first else " " * 32
            first = False
            if r["rot_err_deg"] is None:
                err = f"{'failed':>9} {'':>9}"
            else:
                err = f"{r['rot_err_deg']:>5.1f} deg {r['trans_err_cm']:>6.1f} cm"
            if r["grasp_success"] is None:
                grasp = "-"
            else:
                grasp = "success" if r["grasp_success"] else f"fail ({r['grasp_failure']})"
            ok = "yes" if r["adds_or_add_01d"] else "no"
            plain = "yes" if r["add_01d"] else "no"
            lines.append(f"{lead}  {name:<11} {err} {ok:>11} {plain:>8}  {grasp}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the demo and print the per-object table."""
    from tasks.run_folder import RunFolderLock

    grasp = not args.no_grasp
    config = demo_config(str(args.out), args.seed, args.objects, grasp, args.rerun, args.detector)
    if not CHECKPOINT.is_file():
        print(
            f"note: no boxdreamer checkpoint at {CHECKPOINT.relative_to(CHECKPOINT.parents[2])}; "
            "skipping boxdreamer (estimating with rgbd and the oracle)"
        )
    with RunFolderLock(args.out):  # before the progress bar: a refusal is one line
        return _run(args, config)


def _run(args: argparse.Namespace, config) -> int:  # noqa: ANN001 (EvalConfig)
    from tqdm import tqdm

    from tasks.commands.eval import print_summary
    from tasks.evaluation.backends import SerialBackend
    from tasks.evaluation.run_files import load_run
    from tasks.evaluation.runner import run_eval

    per_target = 1 + (len(config.estimators) if config.grasp else 0)
    bar = tqdm(total=2 + args.objects * per_target, unit="step", desc="demo", dynamic_ncols=True)

    def on_step(msg: str) -> None:
        bar.update(1)
        bar.set_postfix_str(msg)

    try:
        result = run_eval(config, progress=False, backend=SerialBackend(config, on_step=on_step))
    finally:
        bar.close()
    _, records = load_run(result.out)
    print()
    print(_table(records, config.estimators))
    print()
    print_summary(result.summary)
    out = Path(result.out)
    video = " and grasp.gif" if (out / "grasp.gif").exists() else ""
    print(
        f"\nwrote {out}/report.md, episodes.jsonl, summary.json, overlays/{video} "
        f"({result.seconds:.0f} s)"
    )
    return 0
