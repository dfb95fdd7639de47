"""CPU seconds of a registration's fused model and symmetry, side by side for source trees
(issue 35).

Run: python benchmarks/bench_registration_cpu.py --trees .,/tmp/base [--episodes 10] [--rounds 3]

Each tree runs in its own process with that tree first on PYTHONPATH and an eval worker's
thread limits (`_trees.tree_env`), the trees taking turns round by round. A
process runs episodes 0..N-1 of `EvalConfig(estimators=("oracle", "rgbd"), clutter=5)`
(procedural objects, seed 0, no grasps: registration comes before them), keeping the inputs
of every `fuse_object_model` (rgbd's prepare) and `infer_symmetry` (the registration's) call,
then times each function again on all those inputs `--repeats` times (`time.process_time`,
mean per registration). It reports a digest of the outputs (every array of the fused models,
the symmetries' turns and looks): equal digests, identical results. Prints a table and writes
benchmarks/results/bench_registration_cpu.json (or --out).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

from _trees import run_child

RESULTS = Path(__file__).parent / "results" / "bench_registration_cpu.json"


def child(episodes: int, repeats: int) -> dict:
    """This process's tree: CPU s per registration of the fused model and the symmetry, and
    the digest of their outputs."""
    import numpy as np

    import perception.estimators.rgbd as rgbd
    import perception.registration as registration
    from tasks.evaluation import episode as ep
    from tasks.evaluation.config import EvalConfig

    fuse, infer = rgbd.fuse_object_model, registration.infer_symmetry
    fuse_calls, sym_calls = [], []

    def kept_fuse(*args, **kwargs):
        fuse_calls.append((args, kwargs))
        return fuse(*args, **kwargs)

    def kept_infer(*args, **kwargs):
        sym_calls.append((args, kwargs))
        return infer(*args, **kwargs)

    rgbd.fuse_object_model, registration.infer_symmetry = kept_fuse, kept_infer
    config = EvalConfig(estimators=("oracle", "rgbd"), clutter=5)
    for i in range(episodes):
        ep.run_episode(config, i)
    digest = hashlib.sha256()
    t_fuse = t_sym = 0.0
    for _ in range(repeats):
        c = time.process_time()
        models = [fuse(*a, **k).to_arrays() for a, k in fuse_calls]
        t_fuse += time.process_time() - c
        c = time.process_time()
        symmetries = [infer(*a, **k) for a, k in sym_calls]
        t_sym += time.process_time() - c
    for m in models:
        for key in sorted(m):
            a = np.ascontiguousarray(m[key])
            digest.update(f"{key}{a.dtype}{a.shape}".encode() + a.tobytes())
    for s in symmetries:
        digest.update(s.turns.tobytes() + s.looks_same.tobytes())
    return {
        "fuse_s": t_fuse / (repeats * len(fuse_calls)),
        "symmetry_s": t_sym / (repeats * len(sym_calls)),
        "registrations": [len(fuse_calls), len(sym_calls)],
        "turns": [len(s.turns) for s in symmetries],
        "digest": digest.hexdigest()[:16],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trees", default=".", help="source trees, comma-separated")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", help=f"results JSON (default {RESULTS})")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.repeats)))
        return
    trees = args.trees.split(",")
    runs: dict[str, list[dict]] = {t: [] for t in trees}
    for r in range(args.rounds):
        for tree in trees:
            load = os.getloadavg()[0]
            run = run_child(
                tree,
                [sys.executable, str(Path(__file__).resolve()), "--child", str(args.episodes),
                 "--repeats", str(args.repeats)],
            )  # fmt: skip
            run["load_before"] = load
            runs[tree].append(run)
            print(
                f"round {r} {tree}: fuse {run['fuse_s']:.4f} s, symmetry {run['symmetry_s']:.4f}"
                f" s per registration, load {load:.1f}, outputs {run['digest']}",
                flush=True,
            )
    print(f"\n{'CPU s per registration':<24}" + "".join(f"{t:>24}" for t in trees))
    for key in ("fuse_s", "symmetry_s"):
        means = [sum(x[key] for x in runs[t]) / len(runs[t]) for t in trees]
        print(f"{key:<24}" + "".join(f"{m:>24.4f}" for m in means))
    out_path = Path(args.out) if args.out else RESULTS
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps({"args": vars(args), "runs": runs}, indent=1))
    print(f"\nwrote {out_path}")


if __name__ == "__main__":
    main()
