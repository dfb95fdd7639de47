"""Two checkpoints on the same synthetic queries: paired differences with bootstrap intervals.

    python -m perception.training.compare A.eval.json B.eval.json

A and B are JSON files written by `perception.training.evaluate` (which store every query's
row under "queries"). For each variant both evaluated, on the same queries (the same objects
and queries of the cache, checked by their visible fractions), prints A - B in points of
ADD(S)-0.1d for all queries and per visible-fraction bin, with a 95 % interval from a
bootstrap over objects: the queries of one object are not independent, and with a few
hundred queries a difference of a few points is often luck. Bad input (a missing or
unreadable file, a file without per-query rows or with malformed ones, queries that differ)
is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from perception.exceptions import InvalidInputError
from perception.statistics import VISIBILITY_BINS, bootstrap_interval, visibility_bin

__all__ = ["load_queries", "paired_difference"]

# what `paired_difference` reads of each row, and its type (add01d: a bool, a kind of int)
_ROW_TYPES = {"object": int, "query": int, "visible": (int, float), "add01d": (int, float)}


def _is_row(row: object) -> bool:
    return isinstance(row, dict) and all(isinstance(row.get(k), t) for k, t in _ROW_TYPES.items())


def load_queries(path: str | Path) -> dict[str, list[dict]]:
    """The per-query rows of an evaluation JSON, by variant. Raises InvalidInputError when the
    file is missing, is not JSON, or holds no per-query rows (written before they were) or
    malformed ones (each variant must be a non-empty list of rows with `_ROW_TYPES`)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise InvalidInputError(f"cannot read {path}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{path} is not JSON ({exc.msg}, line {exc.lineno})") from None
    queries = data.get("queries") if isinstance(data, dict) else None
    if not isinstance(queries, dict) or not queries:
        raise InvalidInputError(
            f"{path} has no per-query rows; evaluate again with "
            "`python -m perception.training.evaluate ... --json PATH` to write them"
        )
    for variant, rows in queries.items():
        if not (isinstance(rows, list) and rows and all(_is_row(r) for r in rows)):
            raise InvalidInputError(
                f"{path}: the rows of {variant!r} are not a list of per-query rows with "
                "object, query (integers), visible and add01d (numbers); evaluate again"
            )
    return queries


def paired_difference(rows_a: list[dict], rows_b: list[dict]) -> dict[str, dict]:
    """A - B of ADD(S)-0.1d over the same queries, for "all" and each visible-fraction bin
    with queries: {"n", "a", "b", "difference", "ci95"} (fractions; the interval from a
    bootstrap over objects). Raises InvalidInputError when the rows are not the same queries."""
    key = lambda r: (r["object"], r["query"])  # noqa: E731
    b_by_key = {key(r): r for r in rows_b}
    if len(rows_a) != len(rows_b) or set(b_by_key) != {key(r) for r in rows_a}:
        raise InvalidInputError(
            f"the two runs have different queries ({len(rows_a)} and {len(rows_b)}): "
            "evaluate both with the same --cache and --objects"
        )
    pairs = [(a, b_by_key[key(a)]) for a in rows_a]
    if any(abs(a["visible"] - b["visible"]) > 1e-6 for a, b in pairs):
        raise InvalidInputError(
            "the two runs' queries differ in visible fraction: they come from different caches"
        )
    out = {}
    for name in ["all", *(b for b, _, _ in VISIBILITY_BINS)]:
        sel = [(a, b) for a, b in pairs if name == "all" or visibility_bin(a["visible"]) == name]
        if not sel:
            continue
        hit_a = np.array([a["add01d"] for a, _ in sel], dtype=np.float64)
        hit_b = np.array([b["add01d"] for _, b in sel], dtype=np.float64)
        objects = np.array([a["object"] for a, _ in sel])
        out[name] = {
            "n": len(sel),
            "a": float(hit_a.mean()),
            "b": float(hit_b.mean()),
            "difference": float((hit_a - hit_b).mean()),
            "ci95": list(bootstrap_interval(hit_a - hit_b, objects)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring); returns the exit code."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="evaluation JSON of checkpoint A")
    ap.add_argument("b", type=Path, help="evaluation JSON of checkpoint B")
    args = ap.parse_args(argv)
    try:
        qa, qb = load_queries(args.a), load_queries(args.b)
        shared = [k for k in qa if k in qb]
        if not shared:
            raise InvalidInputError(
                f"{args.a} and {args.b} share no variant (attention, references, choice): "
                f"{sorted(qa)} against {sorted(qb)}"
            )
        results = {k: paired_difference(qa[k], qb[k]) for k in shared}
    except InvalidInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for variant, by in results.items():
        print(f"\n{variant}: ADD(S)-0.1d, A = {args.a}, B = {args.b}")
        print(f"{'visible':>10} {'n':>5} {'A':>7} {'B':>7} {'A - B':>7} {'95 % interval':>16}")
        for name, d in by.items():
            lo, hi = (100 * x for x in d["ci95"])
            print(
                f"{name:>10} {d['n']:5d} {100 * d['a']:6.1f}% {100 * d['b']:6.1f}% "
                f"{100 * d['difference']:+7.1f} {f'[{lo:+.1f}, {hi:+.1f}]':>16}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
