"""What a fresh 2.4 MB buffer costs against a kept one: the page faults behind a remote query.

    python benchmarks/bench_copy_faults.py               # 60 rounds of each
    python benchmarks/bench_copy_faults.py --mb 22 --rounds 20

glibc serves a block this large from its own mmap and unmaps it when it is freed, so each
message's fresh buffers fault their pages in again (and the kernel zeroes them). Times, per
round, with the minor page faults counted: a copy into a fresh buffer (`bytes(bytearray(b))`,
what `tobytes`, msgpack's `packb` and websockets' framing each do per message), websockets'
masked client frame (`Frame.serialize(mask=True)`), msgpack's `packb` of a query-sized map,
and a copy into a buffer kept from round to round; then the same after
`perception.remote.protocol.keep_freed_memory()` (process-wide, so last). Prints a table,
writes benchmarks/results/bench_copy_faults.json.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
from _cli import Parser, at_least, user_errors, write_result
from websockets.frames import Frame, Opcode

from perception.remote.protocol import keep_freed_memory

RESULTS = Path(__file__).parent / "results"


def _measure(fn, rounds: int) -> dict:  # noqa: ANN001
    ms, faults = [], []
    for _ in range(rounds):
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t = time.perf_counter()
        out = fn()
        ms.append(1e3 * (time.perf_counter() - t))
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
        del out
    return {
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "faults_median": float(np.median(faults)),
    }


def main(argv: list[str] | None = None) -> None:
    p = Parser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mb", type=float, default=2.34, help="buffer size, MiB (2.34: a query)")
    p.add_argument("--rounds", type=int, default=60, help="rounds of each (60)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_copy_faults.json")
    args = p.parse_args(argv)
    at_least(1, rounds=args.rounds)
    t_start, load_start = time.perf_counter(), os.getloadavg()
    n = int(args.mb * 2**20)
    payload = os.urandom(n)
    rng = np.random.default_rng(0)
    query = {  # the arrays of a 640 x 480 RGB-D query, as bytes
        "rgb": rng.integers(0, 255, (480, 640, 3), dtype=np.uint8).tobytes(),
        "depth": rng.random((480, 640), dtype=np.float32).tobytes(),
        "mask": (rng.random((480, 640)) > 0.5).tobytes(),
    }
    kept = bytearray(n)

    def into_kept() -> None:
        kept[:] = payload

    cases = {
        "fresh copy": lambda: bytes(bytearray(payload)),
        "websockets masked frame": lambda: Frame(Opcode.BINARY, payload).serialize(mask=True),
        "msgpack packb (query)": lambda: msgpack.packb(query, use_bin_type=True),
        "copy into a kept buffer": into_kept,
    }
    rows = {}
    for phase in ("default allocator", "keep_freed_memory()"):
        if phase != "default allocator":
            rows["keep_freed_memory took"] = keep_freed_memory()
        for name, fn in cases.items():
            rows[f"{phase}: {name}"] = _measure(fn, args.rounds)
    print(f"\n{args.mb:.2f} MiB, {args.rounds} rounds, load {load_start[0]:.1f} at start")
    print(f"{'':<50}{'median ms':>10}{'p90 ms':>9}{'faults':>8}")
    for name, r in rows.items():
        if isinstance(r, dict):
            print(f"{name:<50}{r['median_ms']:>10.3f}{r['p90_ms']:>9.3f}{r['faults_median']:>8.0f}")
    result = {
        "command": " ".join(["python", *sys.argv]),
        "load_average": os.getloadavg(),
        "load_average_start": load_start,
        "elapsed_s": time.perf_counter() - t_start,
        "mb": args.mb,
        "rows": rows,
    }
    write_result(args.out, result)


if __name__ == "__main__":
    with user_errors():
        main()
