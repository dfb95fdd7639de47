"""`boxgrasp eval-bop DATASET_DIR`: estimators on a BOP dataset's test images, pose only
(`tasks.bop.eval_bop`): ADD(S)-0.1d, MSSD, MSPD and AR per estimator (and object), with
timing. `--estimator bop:FILE.csv` grades a results file computed elsewhere.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

__all__ = ["NAME", "HELP", "add_arguments", "run", "print_table"]

NAME = "eval-bop"
HELP = "evaluate pose estimators (or a BOP results file) on a BOP dataset's test images"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The dataset, estimators, detections, registration and output options."""
    parser.add_argument("dataset", type=Path, metavar="DATASET_DIR", help="a BOP dataset folder")
    parser.add_argument(
        "--estimator",
        default="rgbd",
        metavar="NAME[,NAME...]",
        help="estimator names as for `boxgrasp eval`, or bop:RESULTS.csv to grade a BOP "
        "results file (comma-separated)",
    )
    parser.add_argument("--split", default="test", help="the folder of test images (test)")
    parser.add_argument(
        "--targets", default="bop19", choices=("bop19", "bop24"),
        help="which test_targets_*.json lists the targets (bop19)",
    )  # fmt: skip
    parser.add_argument(
        "--detections", default=None, metavar="FILE.json",
        help="BOP 2D detections (e.g. CNOS's) instead of the dataset's mask_visib",
    )  # fmt: skip
    parser.add_argument(
        "--detector", default=None, metavar="NAME",
        help="find each target with this detector (a registered name or pkg.module:Class)",
    )  # fmt: skip
    parser.add_argument(
        "--detections-out", default=None, metavar="FILE.json",
        help="write the detections used as BOP 2D detections (COCO RLE masks)",
    )  # fmt: skip
    parser.add_argument(
        "--refs", type=int, default=5,
        help="model renders per object where the dataset has no onboarding views (5)",
    )  # fmt: skip
    parser.add_argument("--ref-size", type=int, default=256, help="render size of those (256)")
    parser.add_argument("--box-source", default="depth", choices=("depth", "rgb", "true"))
    parser.add_argument(
        "--vsd", action="store_true",
        help="compute VSD too (two MuJoCo depth renders of the model per estimate) and BOP "
        "2019's AR over VSD, MSSD and MSPD",
    )  # fmt: skip
    parser.add_argument("--max-targets", type=int, default=None, help="the first N targets only")
    parser.add_argument(
        "--bop-results", default=None, metavar="DIR",
        help="write each estimator's estimates as DIR/METHOD_DATASET-test.csv",
    )  # fmt: skip
    parser.add_argument(
        "--grasp", action="store_true",
        help="grade bop:RESULTS.csv poses by grasping on the scenes of a `boxgrasp export-bop` "
        "dataset (rebuilt from its dataset_info.json; open loop)",
    )  # fmt: skip
    parser.add_argument(
        "--grasp-stream", type=int, default=0, metavar="K",
        help="grasp with the random draws of the eval's K-th estimator (0)",
    )  # fmt: skip
    parser.add_argument(
        "--from-run", default=None, metavar="RUN_DIR",
        help="instead of estimating: write a `boxgrasp eval` run's estimates on the scenes "
        "this dataset was exported from as BOP results (into --bop-results) and grade them",
    )  # fmt: skip
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="write records.jsonl and summary.json here"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def print_table(summary: dict) -> None:
    """One line per estimator: n, ADD(S)-0.1d, AR_MSSD, AR_MSPD, their mean, BOP24 MSSD."""
    keys = ("n", "adds_or_add_01d", "AR_MSSD", "AR_MSPD", "AR_MSSD_MSPD", "AR_MSSD_bop24",
            "AR_VSD", "AR", "median_ms")  # fmt: skip
    heads = ("n", "ADD(S)-0.1d", "AR_MSSD", "AR_MSPD", "AR(MSSD,MSPD)", "AR_MSSD_24", "AR_VSD",
             "AR", "ms")  # fmt: skip
    print(f"{'estimator':<24}" + "".join(f"{h:>14}" for h in heads))
    for name, s in summary.items():
        a = s["all"]
        cells = []
        for k in keys:
            v = a.get(k)
            if v is None or (isinstance(v, float) and v != v):
                cells.append("-")
            elif k == "n":
                cells.append(str(v))
            elif k == "median_ms":
                cells.append(f"{v:.1f}")
            else:
                cells.append(f"{v:.3f}")
        print(f"{name[:24]:<24}" + "".join(f"{c:>14}" for c in cells))


def _write(out: Path, files: dict[str, str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for fname, text in files.items():
        tmp = out / (fname + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, out / fname)
    print(f"wrote {', '.join(str(out / f) for f in files)}")


def _run_grasp(args: argparse.Namespace, names: tuple[str, ...]) -> int:
    """--grasp: each bop:FILE's poses grasped on the exported scenes (tasks.bop.grasp_replay)."""
    from tasks.bop.grasp_replay import grasp_replay
    from tasks.exceptions import ConfigError

    bad = [n for n in names if not n.startswith("bop:")]
    if bad:
        raise ConfigError(f"--grasp grades results files (bop:FILE.csv), not estimators {bad}")
    step = None if args.quiet else (lambda m: print(m, flush=True))
    records = []
    for name in names:
        rows = grasp_replay(
            args.dataset, name[4:], grasp_stream=args.grasp_stream, label=name, on_step=step
        )
        ok = [r["adds_or_add_01d"] for r in rows]
        grasped = [bool(r["grasp_success"]) for r in rows]
        print(
            f"{name}: {len(rows)} targets, ADD(S)-0.1d {sum(ok) / len(rows):.3f}, "
            f"grasp success {sum(grasped) / len(rows):.3f}"
        )
        records.extend(rows)
    if args.out is not None:
        _write(Path(args.out), {"episodes.jsonl": "".join(json.dumps(r) + "\n" for r in records)})
    return 0


def run(args: argparse.Namespace) -> int:
    """Evaluate; print the table; write what was asked."""
    from perception.bop.dataset import BopDataset
    from tasks.bop.eval_bop import eval_bop, summarize, write_bop_results
    from tasks.evaluation.config import check_estimators
    from tasks.exceptions import ConfigError

    names = tuple(e.strip() for e in args.estimator.split(",") if e.strip())
    if args.from_run is not None:
        from tasks.bop.results_out import run_to_bop_results

        if args.bop_results is None:
            raise ConfigError("--from-run writes BOP results: give --bop-results DIR")
        files = run_to_bop_results(args.from_run, args.dataset, args.bop_results)
        for p in files:
            print(f"wrote {p}")
        names = tuple(f"bop:{p}" for p in files)
        args.bop_results = None  # written already
    if not names:
        raise ConfigError("--estimator: give at least one estimator name")
    check_estimators(tuple(n for n in names if not n.startswith("bop:")))
    if args.grasp:
        return _run_grasp(args, names)
    if args.max_targets is not None and args.max_targets < 1:
        raise ConfigError(f"--max-targets must be at least 1, got {args.max_targets}")
    step = None if args.quiet else (lambda m: print(m, flush=True))
    rows = eval_bop(
        args.dataset, names, split=args.split, targets=args.targets, detections=args.detections,
        detector=args.detector, detections_out=args.detections_out,
        n_refs=args.refs, ref_size=args.ref_size, box_source=args.box_source,
        max_targets=args.max_targets, vsd=args.vsd, on_step=step,
    )  # fmt: skip
    summary = summarize(rows)
    print_table(summary)
    if args.bop_results is not None:
        name = BopDataset(args.dataset, args.split).name
        for p in write_bop_results(rows, args.bop_results, name, args.split):
            print(f"wrote {p}")
    if args.out is not None:
        _write(Path(args.out), {
            "records.jsonl": "".join(json.dumps(r) + "\n" for r in rows),
            "summary.json": json.dumps(summary, indent=1) + "\n",
        })  # fmt: skip
    return 0
