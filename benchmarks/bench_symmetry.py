"""How often the symmetry a registration infers agrees with the asset's flag.

    python benchmarks/bench_symmetry.py                          # 5 seeds a family, objects_dev
    python benchmarks/bench_symmetry.py --per-family 8 --objects none
    python benchmarks/bench_symmetry.py --per-family 0 --registrations 3   # objects_dev 3 times

Each object is registered as the evaluation registers it (5 rendered RGB-D views, 256 px,
crops of 128) and `perception.symmetry.infer_symmetry` runs on the record (as
`build_record` does). The asset's flag `symmetric` says the *shape* turns onto itself about
an axis (what ADD-S forgives); the inferred symmetry agrees with it where the record's shape
has a continuous axis (`Symmetry.axis`) exactly when the flag is set. Procedural objects: the
first `--per-family` test-split seeds of each family, each textured and plain (one shape, two
looks); `--objects`: every object of a folder (default the never-seen objects_dev). Beside
the flag: the look's axis (a printed can has none), the shape's turns and those that keep
the look, the mesh's own turns (`object_symmetries` on its vertices, a complete surface) and
the time to infer. Prints a table per object, the agreement per set, and writes
benchmarks/results/bench_symmetry.json.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
from _cli import BadArgument, Parser, at_least, user_errors, write_result

from perception.box import Box3D
from perception.references import register
from perception.symmetry import infer_symmetry, object_symmetries
from scenes.importer import load_objects
from scenes.procedural import FAMILIES, TEST_SEEDS, make_object

RESULTS = Path(__file__).resolve().parent / "results"
DEV = Path("/work/shared/assets/objects_dev")


def measure(asset, seed: int, **kwargs) -> dict:  # noqa: ANN001
    """One object's row: the registration's inferred symmetry beside the asset's flag."""
    record = register(asset, 5, np.random.default_rng(seed), features=())
    t = time.perf_counter()
    sym = infer_symmetry(record, **kwargs)
    infer_ms = 1e3 * (time.perf_counter() - t)
    axis, look_axis = sym.axis(record.box), sym.axis(record.box, looks=True)
    pts = asset.model_points
    mesh = object_symmetries(pts, Box3D(pts.min(axis=0), pts.max(axis=0)))
    return {
        "name": asset.name,
        "textured": bool(asset.textured),
        "asset_symmetric": bool(asset.symmetric),
        "axis": None if axis is None else axis.tolist(),
        "look_axis": None if look_axis is None else look_axis.tolist(),
        "turns": len(sym.turns),
        "looks_same": int(sym.looks_same.sum()),
        "mesh_turns": len(mesh),
        "agrees": bool(asset.symmetric) == (axis is not None),
        "infer_ms": infer_ms,
        "register_ms": float(record.meta["timings_ms"]["total"]),
    }


def _axis_name(axis: list[float] | None) -> str:
    return "-" if axis is None else "xyz"[int(np.argmax(np.abs(axis)))]


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--per-family", type=int, default=5, help="test-split seeds per family (5)")
    p.add_argument("--objects", default=str(DEV), help="a folder of objects, or none")
    p.add_argument("--seed", type=int, default=0, help="first registration seed (0)")
    p.add_argument(
        "--registrations", type=int, default=1, help="registrations per object, seeds on (1)"
    )
    p.add_argument(
        "--min-agreement", type=float, default=None, help="object_symmetries' (its default)"
    )
    p.add_argument("--out", type=Path, default=RESULTS / "bench_symmetry.json")
    args = p.parse_args(argv)
    at_least(0, per_family=args.per_family, seed=args.seed)
    at_least(1, registrations=args.registrations)
    folder = None if args.objects == "none" else Path(args.objects)
    if folder is not None and not folder.is_dir():
        raise BadArgument(f"--objects: no folder {folder} (give a folder of objects, or none)")
    t0 = time.perf_counter()
    work: list[tuple[str, object]] = []
    for family in FAMILIES:
        for i in range(args.per_family):
            for textured in (True, False):
                work.append(
                    (f"procedural/{family}", make_object(family, TEST_SEEDS[i], textured=textured))
                )
    if folder is not None:
        work += [(folder.name, asset) for asset in load_objects(folder)]
    rows = []
    head = (
        f"{'set':<22} {'object':<44} {'tex':>3} {'flag':>4} {'axis':>4} {'look':>4} "
        f"{'turns':>5} {'same':>4} {'mesh':>4} {'ok':>3} {'ms':>6}"
    )
    print(head)
    for group, asset in work:
        kwargs = {} if args.min_agreement is None else {"min_agreement": args.min_agreement}
        for k in range(args.registrations):
            row = {"set": group, "seed": args.seed + k, **measure(asset, args.seed + k, **kwargs)}
            rows.append(row)
            print(
                f"{group:<22} {row['name'][:44]:<44} {'y' if row['textured'] else 'n':>3} "
                f"{'y' if row['asset_symmetric'] else 'n':>4} {_axis_name(row['axis']):>4} "
                f"{_axis_name(row['look_axis']):>4} {row['turns']:>5} {row['looks_same']:>4} "
                f"{row['mesh_turns']:>4} {'' if row['agrees'] else 'NO':>3} "
                f"{row['infer_ms']:>6.0f}",
                flush=True,
            )
    summary = {}
    for name, keep in (
        ("procedural", lambda r: r["set"].startswith("procedural/")),
        ("objects", lambda r: not r["set"].startswith("procedural/")),
        ("all", lambda r: True),
    ):
        sel = [r for r in rows if keep(r)]
        if sel:
            summary[name] = {
                "objects": len(sel),
                "agree": sum(r["agrees"] for r in sel),
                "agreement": sum(r["agrees"] for r in sel) / len(sel),
                "infer_ms_median": float(np.median([r["infer_ms"] for r in sel])),
            }
    print()
    print(f"{'set':<12} {'objects':>7} {'agree':>5} {'share':>6} {'infer ms (median)':>18}")
    for name, s in summary.items():
        print(
            f"{name:<12} {s['objects']:>7} {s['agree']:>5} {100 * s['agreement']:>5.1f}% "
            f"{s['infer_ms_median']:>18.0f}"
        )
    result = {
        "command": " ".join(sys.argv),
        "args": {k: str(v) for k, v in vars(args).items()},
        "load_average": os.getloadavg(),
        "elapsed_s": time.perf_counter() - t0,
        "summary": summary,
        "records": rows,
    }
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
