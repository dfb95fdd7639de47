"""`boxgrasp register`: register an object from N rendered reference views into a record.

The object is a mesh or MuJoCo object folder (PATH) or a procedural one
(procedural:FAMILY:SEED). Writes DIR/NAME.npz (an `ObjectRecord`) and prints the time taken.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from geometry import check_int
from perception.references import register
from perception.registration import BOX_SOURCES
from scenes.asset import ObjectAsset
from tasks.exceptions import ConfigError

__all__ = ["NAME", "HELP", "add_arguments", "run", "load_asset"]

NAME = "register"
HELP = "register an object from N rendered reference views; write its ObjectRecord (.npz)"


def load_asset(spec: str) -> ObjectAsset:
    """The object named by `spec`: "procedural:FAMILY:SEED" or a path to a mesh or a MuJoCo
    object folder. Raises ConfigError for a malformed procedural spec."""
    if spec.startswith("procedural:"):
        parts = spec.split(":")
        if len(parts) != 3 or not parts[2].isdigit():
            raise ConfigError(
                f"procedural objects are named procedural:FAMILY:SEED (SEED an integer >= 0), "
                f"got {spec!r}"
            )
        from scenes.procedural import make_object

        return make_object(parts[1], int(parts[2]))
    from scenes.importer import load_object

    return load_object(spec)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `boxgrasp register`."""
    parser.add_argument(
        "--object", required=True, metavar="PATH|procedural:FAMILY:SEED", help="what to register"
    )
    parser.add_argument("--views", type=int, default=5, metavar="N", help="reference views (1-64)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument(
        "--box", choices=BOX_SOURCES, default="depth", help="how the 3D box is recovered"
    )
    parser.add_argument("--crop-size", type=int, default=128, help="reference crop side, px")
    parser.add_argument("--seed", type=int, default=0, help="seed of viewpoints and backgrounds")
    parser.add_argument(
        "--pose-noise",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("DEG", "M"),
        help="std of rotation (degrees) and translation (metres) noise on the reference poses",
    )
    parser.add_argument("--hemisphere", action="store_true", help="views from above only")


def run(args: argparse.Namespace) -> int:
    """Register the object and write DIR/NAME.npz; prints the time it took."""
    check_int(args.crop_size, "--crop-size", 16, hint="pixels", error=ConfigError)
    check_int(args.seed, "--seed", 0, error=ConfigError)
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise ConfigError(f"--out {args.out} is a file, not a folder; choose another --out")
    t0 = time.perf_counter()
    asset = load_asset(args.object)
    t_load = time.perf_counter()
    # Matching features and rgbd's fused model need depth; an RGB-only registration caches none.
    features = ("matching", "rgbd") if args.box != "rgb" else ()
    record = register(
        asset,
        args.views,
        np.random.default_rng(args.seed),
        box_source=args.box,
        crop_size=args.crop_size,
        pose_noise=tuple(args.pose_noise),
        hemisphere=args.hemisphere,
        features=features,
    )
    path = record.save(Path(args.out) / f"{asset.name}.npz")
    t_end = time.perf_counter()
    ext = np.round(1e3 * record.box.extents, 1).tolist()
    steps = ", ".join(f"{k} {v:.0f} ms" for k, v in record.meta["timings_ms"].items())
    print(f"registered {asset.name} from {record.n_views} views, box {ext} mm ({args.box})")
    reg_s = 1e-3 * record.meta["timings_ms"]["total"]
    print(f"time: {t_end - t0:.2f} s in all; registration {reg_s:.2f} s ({steps})")
    print(f"      loading the object {t_load - t0:.2f} s, writing {t_end - t_load - reg_s:.2f} s")
    print(f"wrote {path}")
    return 0
