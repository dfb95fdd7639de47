"""Accuracy of a corner-network checkpoint on rendered test objects, per query and by bin.

    python -m perception.training.evaluate --checkpoint perception/checkpoints/small.safetensors
        --cache runs/small_v2/cache [--refs 1,2,3,5,8,16] [--attention cross,full]
        [--precision fp32|bf16|auto] [--database 5]

Queries are the validation samples of the test split of generator seeds (`ObjectSamples`):
random viewpoints, pasted occluders, truncation, masking, jittered detection boxes. For each
query the references are chosen and decoded as the estimator does (a neighbourhood of views
around the most similar one, then around the first pose: `decode_pose`), by default in the
estimator's attention and precision (cross, fp32); the soft-argmax corners go through PnP
with the crop intrinsics. Prints tables by visible-fraction bin (docs/architecture.md) and
writes JSON beside the checkpoint unless --json says where: a summary per variant, each
ADD(S)-0.1d with a 95 % bootstrap interval over objects (an object's queries are not
independent), and under "queries" every query's row, which `python -m
perception.training.compare A.json B.json` pairs to compare two checkpoints on the same
queries. The JSON is written only once every
variant is evaluated; bad input (a missing or damaged checkpoint, a cache without test
samples, an option out of range) is one line on stderr and exit code 2, and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from geometry import farthest_point_indices, project, viewing_directions
from perception.corner_net import ATTENTION_MODES, CornerNet
from perception.estimators.boxdreamer import decode_pose
from perception.exceptions import InvalidInputError, PerceptionError
from perception.heatmap_torch import heatmap_target
from perception.metrics import add, adds, auc, proj2d, rotation_error_deg, translation_error_cm
from perception.precision import PRECISION_CHOICES, PRECISIONS, autocast, resolve_precision
from perception.reference_choice import select_references
from perception.statistics import VISIBILITY_BINS, bootstrap_interval, visibility_bin

__all__ = [
    "evaluate_queries",
    "samples_reference_cache",
    "sparse_database",
    "summarise",
    "PRECISIONS",
]


def samples_reference_cache(  # noqa: ANN201
    model: CornerNet,
    samples,  # noqa: ANN001
    device: torch.device | None = None,
    precision: str = "bf16",
):
    """The network's ReferenceCache of the database views of one `ObjectSamples`, their
    heatmaps drawn from the box of its first query (validation boxes are not rotated, so every
    query shares it), under bf16 autocast (precision "bf16") or in fp32 ("fp32")."""
    device = device or next(model.parameters()).device
    corners = samples.corners_obj[0]
    ref_uv = np.stack(
        [project(K, T, corners) for K, T in zip(samples.ref_K, samples.ref_T, strict=True)]
    )
    with autocast(device, precision):
        return model.reference_cache(
            torch.from_numpy(samples.ref_rgb).to(device),
            heatmap_target(torch.from_numpy(ref_uv).float().to(device), model.cfg.image_size),
            torch.from_numpy(samples.ref_mask).to(device),
        )


def sparse_database(samples, n: int, seed: int) -> np.ndarray:  # noqa: ANN001
    """Indices [n] of n of the database views of one `ObjectSamples`, farthest-point sampled
    by viewing direction from a start drawn with `seed`: a sparse set like registration's."""
    dirs = viewing_directions(samples.ref_T, samples.corners_obj[0].mean(0))
    start = int(np.random.default_rng(seed).integers(len(dirs)))
    return farthest_point_indices(dirs, n, start)


def _spread(uv: np.ndarray) -> float:
    """RMS distance [px] of corners uv [8, 2] from their mean."""
    return float(np.sqrt(((uv - uv.mean(0)) ** 2).sum(1).mean()))


def _set_error(uv: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance [px] between corners uv [8, 2] and truth [8, 2] under the one-to-one
    assignment that minimises it."""
    from scipy.optimize import linear_sum_assignment

    cost = np.linalg.norm(uv[:, None] - truth[None], axis=2)
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].mean())


@torch.no_grad()
def evaluate_queries(
    model: CornerNet,
    objects: list,
    n_refs: int = 5,
    attention: str | None = None,
    device: torch.device | None = None,
    image_K: np.ndarray | None = None,
    passes: int = 2,
    database: int | None = None,
    near_deg: float = 60.0,
    precision: str = "bf16",
) -> list[dict]:
    """One dict per query of `objects` (ObjectSamples with axis-aligned boxes): object and query
    (indices into `objects` and its queries), visible, add01d (bool), adds_or_add_m, adds_m,
    proj2d_px (with image_K, else crop pixels), corner_px (mean over corners, crop pixels, truth
    clamped into the crop), corner_set_px (the same under the best one-to-one assignment of
    predicted to true corners: how well the 8 points are placed regardless of which corner is
    which), rot_err_deg, trans_err_cm. Runs under bf16 autocast, the training precision, or in
    fp32 (precision "fp32", the estimator's default). The references are chosen by the pooled
    descriptors' similarity and decoded exactly as the estimator does
    (`perception.estimators.boxdreamer.decode_pose`, with passes and near_deg). database:
    choose from only this many of the object's views, farthest-point sampled by viewing
    direction (`sparse_database`), as registration gives a sparse set (None: all)."""
    if passes not in (1, 2):
        raise ValueError(f"passes must be 1 or 2, got {passes!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    s = model.cfg.image_size
    rows = []
    for n, o in enumerate(objects):
        corners = o.corners_obj[0]
        db = np.arange(len(o.ref_T)) if database is None else sparse_database(o, database, n)
        cache = samples_reference_cache(model, o, device, precision).select(db)
        ref_T = o.ref_T[db]
        with autocast(device, precision):
            feats, desc = model.encode(torch.from_numpy(o.query_rgb).to(device))
            pooled = model.view_embedding(feats, desc, torch.from_numpy(o.query_mask).to(device))
            for i in range(len(feats)):
                ranked = select_references(cache.pooled, pooled[i], len(cache.pooled))
                _, uv, res = decode_pose(
                    model, feats[i : i + 1], desc[i : i + 1], cache, ref_T, ranked, corners,
                    o.query_K[i], n_refs=n_refs, near_deg=near_deg, passes=passes,
                    attention=attention,
                )  # fmt: skip
                truth = np.clip(o.query_uv[i], 0, s - 1)
                T_est = res.T_cam_obj if res.ok else None
                T_gt = o.query_T[i]
                R_est = None if T_est is None else T_est[:3, :3]
                t_est = None if T_est is None else T_est[:3, 3]
                e_add = float(add(o.points, T_gt, T_est))
                e_adds = float(adds(o.points, T_gt, T_est))
                e = e_adds if o.symmetric else e_add
                K_img = image_K if image_K is not None else o.query_K[i]
                rows.append(
                    {
                        "object": n,
                        "query": i,
                        "visible": float(o.visible[i]),
                        "add01d": bool(e < 0.1 * o.diameter),
                        "plain_add01d": bool(e_add < 0.1 * o.diameter),
                        "adds_or_add_m": e,
                        "adds_m": e_adds,
                        "proj2d_px": float(proj2d(o.points, K_img, T_gt, T_est)),
                        "corner_px": float(np.linalg.norm(uv - truth, axis=1).mean()),
                        "corner_set_px": _set_error(uv, truth),
                        "rot_err_deg": float(rotation_error_deg(T_gt[:3, :3], R_est)),
                        "trans_err_cm": float(translation_error_cm(T_gt[:3, 3], t_est)),
                        "spread_ratio": _spread(uv) / _spread(o.query_uv[i]),
                        "depth_ratio": np.nan if t_est is None else float(t_est[2] / T_gt[2, 3]),
                    }
                )
    model.train(was_training)
    return rows


def _nanmedian(xs: list[float]) -> float | None:
    """Median of the finite values of xs (None if there are none)."""
    a = np.asarray(xs, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(np.median(a)) if len(a) else None


def summarise(rows: list[dict]) -> dict:
    """ADD(S)-0.1d with its 95 % bootstrap interval (over objects where the rows name them,
    else over queries), plain ADD-0.1d, Proj2D@5px, ADD-S-AUC, median rotation / translation
    error, median corner error, and the median spread of the predicted corners and PnP depth
    as multiples of the truth's (below 1 and above 1: the box shrinks and is placed too far),
    for all queries and per visible-fraction bin."""

    def stats(rs: list[dict]) -> dict:
        if not rs:
            return {"n": 0}
        hits = np.array([r["add01d"] for r in rs], dtype=np.float64)
        groups = [r.get("object") for r in rs]
        return {
            "n": len(rs),
            "ADD(S)-0.1d": float(hits.mean()),
            "ADD(S)-0.1d_ci95": list(
                bootstrap_interval(hits, None if None in groups else np.array(groups))
            ),
            # Plain ADD, no symmetry forgiven (rows from before it was kept: as ADD(S)).
            "ADD-0.1d": float(np.mean([r.get("plain_add01d", r["add01d"]) for r in rs])),
            "Proj2D@5px": float(np.mean([r["proj2d_px"] < 5.0 for r in rs])),
            "ADD-S-AUC": auc(np.array([r["adds_m"] for r in rs])),
            "rot_err_deg_median": float(np.median([r["rot_err_deg"] for r in rs])),
            "trans_err_cm_median": float(np.median([r["trans_err_cm"] for r in rs])),
            "corner_px_median": float(np.median([r["corner_px"] for r in rs])),
            "corner_set_px_median": float(np.median([r["corner_set_px"] for r in rs])),
            "spread_ratio_median": float(np.median([r["spread_ratio"] for r in rs])),
            "depth_ratio_median": _nanmedian([r["depth_ratio"] for r in rs]),
        }

    out = {"all": stats(rows)}
    for name, lo, hi in VISIBILITY_BINS:
        out[f"[{lo}, {hi}]"] = stats([r for r in rows if visibility_bin(r["visible"]) == name])
    return out


def _percent_interval(ci: list[float]) -> str:
    return f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def _options(args: argparse.Namespace) -> tuple[list[str], list[int]]:
    """The attention modes and reference counts asked for; InvalidInputError when an option
    is out of range."""
    attentions = args.attention.split(",")
    if bad := [a for a in attentions if a not in ATTENTION_MODES]:
        raise InvalidInputError(f"--attention: unknown {bad}; a comma list of {ATTENTION_MODES}")
    try:
        refs = [int(x) for x in args.refs.split(",")]
    except ValueError:
        refs = []
    if not refs or min(refs) < 1:
        raise InvalidInputError(f"--refs must be a comma list of counts >= 1, got {args.refs!r}")
    from perception.training.data import check_counts

    check_counts(objects=args.objects, threads=args.threads, database=args.database)
    if not 0.0 < args.near_deg <= 180.0:  # also refuses NaN
        raise InvalidInputError(f"--near-deg must be in (0, 180] degrees, got {args.near_deg}")
    return attentions, refs


def _evaluate(
    args: argparse.Namespace, model: CornerNet, objects: list, attentions: list, refs: list
) -> tuple[dict, dict]:
    """Summaries and per-query rows by variant, each variant's table printed."""
    from perception.training.synthetic import SyntheticConfig
    from sim.camera import intrinsics_from_fovy

    syn = SyntheticConfig()
    image_K = intrinsics_from_fovy(syn.fovy_deg, syn.render_size, syn.render_size)
    results: dict = {}
    queries: dict = {}
    for attention in attentions:
        for k in refs:
            rows = evaluate_queries(
                model,
                objects,
                k,
                attention,
                image_K=image_K,
                passes=args.passes,
                database=args.database,
                near_deg=args.near_deg,
                precision=args.precision,
            )
            summary = summarise(rows)
            # the variant's key as the JSONs of every earlier evaluation name it
            choice = f"similarity, {args.passes} pass{'es' if args.passes > 1 else ''}"
            if args.database is not None:
                choice += f", of {args.database} farthest-point views"
            if args.precision != "bf16":  # keys of bf16 runs as before --precision existed
                choice += f", {args.precision}"
            variant = f"{attention}/refs={k}/{choice}"
            results[variant], queries[variant] = summary, rows
            print(
                f"\n{attention} attention, {k} references ({choice}), {len(objects)} test objects"
            )
            print(
                f"{'visible':>12} {'n':>5} {'ADD(S)-0.1d':>12} {'95 % interval':>14} "
                f"{'ADD-0.1d':>9} {'Proj2D@5px':>11} {'ADD-S-AUC':>10} {'rot deg':>8} "
                f"{'trans cm':>9} "
                f"{'corner px':>10} {'as set':>7} "
                f"{'spread':>7} {'depth':>6}"
            )
            for name, st in summary.items():
                if st["n"] == 0:
                    continue
                print(
                    f"{name:>12} {st['n']:5d} {100 * st['ADD(S)-0.1d']:11.1f}% "
                    f"{_percent_interval(st['ADD(S)-0.1d_ci95']):>14} "
                    f"{100 * st['ADD-0.1d']:8.1f}% {100 * st['Proj2D@5px']:10.1f}% "
                    f"{100 * st['ADD-S-AUC']:9.1f}% "
                    f"{st['rot_err_deg_median']:8.1f} {st['trans_err_cm_median']:9.2f} "
                    f"{st['corner_px_median']:10.1f} {st['corner_set_px_median']:7.1f} "
                    f"{st['spread_ratio_median']:7.2f} {st['depth_ratio_median'] or np.nan:6.2f}"
                )
    return results, queries


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring); returns the exit code."""
    from perception.corner_net import load_weights
    from perception.training.data import ObjectPool

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True, help="folder with test_*.npz samples")
    ap.add_argument("--objects", type=int, default=32)
    ap.add_argument("--refs", default="5")
    ap.add_argument(
        "--attention",
        default="cross",
        help="comma list of full, cross (default cross, the estimator's)",
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--passes",
        type=int,
        default=2,
        choices=(1, 2),
        help="2: decode again with the references nearest to the first pose (the estimator's)",
    )
    ap.add_argument(
        "--near-deg",
        type=float,
        default=60.0,
        help="feed the views within this angle of the most similar view, then of the first "
        "pose (60; 180: the K most similar, then the K nearest)",
    )
    ap.add_argument(
        "--database",
        type=int,
        default=None,
        help="choose from M farthest-point views only, as registration gives (default: all 16)",
    )
    ap.add_argument(
        "--precision",
        default="fp32",
        choices=PRECISION_CHOICES,
        help="fp32 (default, the estimator's on a CPU without native bf16), bf16 autocast (the "
        "training precision) or auto (the machine's `default_precision`, as the estimator)",
    )
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    args.precision = resolve_precision(args.precision)  # "auto" -> this machine's
    try:
        attentions, refs = _options(args)
        torch.set_num_threads(args.threads)
        model = load_weights(args.checkpoint)
        pool = ObjectPool(args.cache, "test", limit=args.objects)
        if pool.refresh() == 0:
            raise PerceptionError(
                f"no test_*.npz samples in {args.cache}; pass the cache/ folder of a "
                "`boxgrasp train` run"
            )
        results, queries = _evaluate(args, model, pool.objects, attentions, refs)
    except PerceptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    path = args.json or args.checkpoint.with_suffix(".eval.json")
    results["queries"] = queries
    tmp = path.with_name(path.name + ".tmp")  # a file cut short never looks complete
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(results, indent=1))
        tmp.replace(path)
    except OSError as exc:
        print(f"error: cannot write {path}: {exc.strerror}", file=sys.stderr)
        return 2
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
