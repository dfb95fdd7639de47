"""The BOP export's time: `boxgrasp export-bop` of --scenes scenes with --refs onboarding
views each, with each worker count of --workers, and where the time goes.

    python benchmarks/bench_bop_export.py [--scenes 100] [--refs 5] [--workers 1,2]
                                          [--clutter 5] [--seed 1] [--objects procedural]

For each worker count: the export's wall time (spawned workers' start included), seconds a
scene, the CPU seconds of this process and its workers (user + system: what the export
costs whatever else the machine runs; over 2 it is the wall time 2 idle cores would need),
and the seconds its scenes spent per stage summed over the workers (scene building and
settling, the frame's render with the renderer's upload, the amodal masks, the scene's
files, the onboarding views, the models). With more than one worker count, the datasets are
compared file by file (they must be the same, byte for byte). Writes
benchmarks/results/bench_bop_export.json (--tag adds a suffix).
"""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

from _cli import BadArgument, Parser, at_least, user_errors, write_run

from tasks.bop.export import export_bop
from tasks.evaluation.config import EvalConfig

RESULTS = Path(__file__).parent / "results"
STAGES = ("scene", "render", "masks", "write", "onboarding", "models")


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--refs", type=int, default=5)
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--clutter", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--objects", default="procedural")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    at_least(1, scenes=args.scenes, refs=args.refs, clutter=args.clutter)
    at_least(0, seed=args.seed)
    try:
        counts = [int(w) for w in args.workers.split(",")]
    except ValueError:
        raise BadArgument(f"--workers: comma-separated integers, got {args.workers!r}") from None
    at_least(1, workers=min(counts))
    t_start = time.perf_counter()
    config = EvalConfig(
        estimators=("oracle",), episodes=args.scenes, seed=args.seed, clutter=args.clutter,
        n_refs=args.refs, objects=args.objects, grasp=False, overlays=0,
    )  # fmt: skip
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench_bop_export_") as tmp:
        for w in counts:
            out = Path(tmp) / f"w{w}"
            cpu0 = _cpu_s()
            s = export_bop(config, out, workers=w)
            cpu = _cpu_s() - cpu0
            runs.append({
                "workers": w, "scenes": s["scenes"], "seconds": s["seconds"],
                "s_per_scene": s["seconds"] / s["scenes"], "cpu_s": cpu,
                "objects": s["objects"], "stage_s": s["stage_s"],
            })  # fmt: skip
            print(f"{w} workers: {s['scenes']} scenes in {s['seconds']:.1f} s ({cpu:.1f} CPU s)",
                  flush=True)  # fmt: skip
        same = None
        if len(counts) > 1:
            same = _same_files([Path(tmp) / f"w{w}" for w in counts])
    heads = ("workers", "scenes", "seconds", "s/scene", "CPU s", *(f"{k} s" for k in STAGES))
    print("".join(f"{h:>12}" for h in heads))
    for r in runs:
        cells = (r["workers"], r["scenes"], r["seconds"], r["s_per_scene"], r["cpu_s"],
                 *(r["stage_s"][k] for k in STAGES))  # fmt: skip
        print("".join(f"{c:>12.2f}" if isinstance(c, float) else f"{c:>12}" for c in cells))
    if same is not None:
        print(f"datasets the same file by file: {same}")
    out = RESULTS / f"bench_bop_export{('_' + args.tag) if args.tag else ''}.json"
    write_run(out, {"runs": runs, "same_files": same}, [], args, t_start)
    print(f"wrote {out}")


def _cpu_s() -> float:
    """User + system CPU seconds of this process and its finished children (the workers)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _same_files(roots: list[Path]) -> bool:
    """Whether every dataset holds the same files with the same bytes."""
    first = roots[0]
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    for r in roots[1:]:
        if files != sorted(p.relative_to(r) for p in r.rglob("*") if p.is_file()):
            return False
        if any((first / f).read_bytes() != (r / f).read_bytes() for f in files):
            return False
    return True


if __name__ == "__main__":
    with user_errors():
        main()
