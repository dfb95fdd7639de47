"""Corner-network speed: latency per query with 5 references (end to end from the RGB image and
detection to the pose), its breakdown (crop, encoder, decoder, PnP, and the second pass's
decoder and PnP), for full self-attention and query-to-cached-reference cross-attention, bf16
and fp32, one and two passes of reference choice; and training samples/s.

    python benchmarks/bench_corner_net.py [--checkpoint PATH | --random-init] [--threads 2]
        [--queries 60]

Prints a table and writes benchmarks/results/bench_corner_net.json. Uses the shipped checkpoint
unless told another, or --random-init (a randomly initialised `small` network: same cost).
"""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from _cli import BadArgument, Parser, at_least, user_errors

WARMUP = 5  # queries estimated once before the timed ones


def _percentiles(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90))}


def main() -> None:
    from perception.corner_net import CONFIGS, CornerNet, load_weights
    from perception.detection import mask_box
    from perception.estimators.boxdreamer import DEFAULT_CHECKPOINT, BoxDreamerEstimator
    from perception.precision import autocast
    from perception.references import register, render_query
    from perception.types import Detection, Query
    from scenes.procedural import make_object
    from sim.object_view import ObjectViewRenderer

    ap = Parser(description=__doc__.splitlines()[0])
    weights = ap.add_mutually_exclusive_group()
    weights.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    weights.add_argument("--random-init", action="store_true", help="random `small` weights")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--queries", type=int, default=60)
    ap.add_argument("--train-steps", type=int, default=6)
    args = ap.parse_args()
    at_least(1, threads=args.threads, queries=args.queries, train_steps=args.train_steps)
    if not args.random_init and not args.checkpoint.is_file():
        raise BadArgument(
            f"--checkpoint {args.checkpoint}: no such file; give a .safetensors checkpoint, "
            "or --random-init to time a randomly initialised network"
        )
    model = CornerNet(CONFIGS["small"]) if args.random_init else load_weights(args.checkpoint)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    asset = make_object("mug", 1_000_003)
    record = register(asset, 16, rng, features=())
    with ObjectViewRenderer(asset, 640, 480, 45.0) as r:
        queries = [render_query(r, asset, rng) for _ in range(args.queries)]
    results: dict = {
        "threads": args.threads,
        "checkpoint": "random init (small)" if args.random_init else str(args.checkpoint),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }
    rows = []
    cfg = model.cfg  # also the config whose training throughput is measured below
    for attention, precision, passes in itertools.product(
        ("full", "cross"), ("bf16", "fp32"), (1, 2)
    ):
        kw = dict(n_refs=5, attention=attention, precision=precision, passes=passes)
        est = BoxDreamerEstimator(model=model, **kw)
        est.reference_cache(record)  # registration-time work, not per query
        timings: dict[str, list[float]] = {}
        warmup = queries[:WARMUP]
        for i, q in enumerate(warmup + queries):
            out = est.estimate(Query(q.rgb, q.K, Detection(mask_box(q.mask), q.mask)), record)
            if i < len(warmup):
                continue
            for k, v in out.timings_ms.items():
                timings.setdefault(k, []).append(v)
        stats = {k: _percentiles(v) for k, v in timings.items()}
        results[f"{attention}_{precision}_passes{passes}"] = stats
        rows.append((attention, precision, passes, stats))
    # training throughput (one process, random batch of the shipped size and config)
    trainee = CornerNet(cfg)  # fresh weights: the cost of a step does not depend on them
    opt = torch.optim.AdamW(trainee.parameters(), 1e-3)
    from perception.heatmap_torch import heatmap_target
    from perception.training.losses import corner_losses

    b, s = 16, cfg.image_size
    g = torch.Generator().manual_seed(0)
    query = torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8, generator=g)
    refs = torch.randint(0, 256, (b, 5, s, s, 3), dtype=torch.uint8, generator=g)
    ref_uv, query_uv = torch.rand(b, 5, 8, 2) * s, torch.rand(b, 8, 2) * s
    corr = torch.randint(-1, cfg.tokens_per_view, (b, cfg.tokens_per_view, 5))
    step_s = []
    for i in range(args.train_steps + 1):
        t = time.perf_counter()
        with autocast("cpu", "bf16"):
            out = trainee(query, refs, heatmap_target(ref_uv, s), attention="full")
        loss = corner_losses(out, query_uv, corr)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i:
            step_s.append(time.perf_counter() - t)
    results["train_samples_per_s"] = b / float(np.median(step_s))
    results["params"] = sum(p.numel() for p in trainee.parameters())
    results["config"] = cfg.name

    print(
        f"corner network, 5 references, {args.threads} threads, load {results['load_avg_1min']:.1f}"
    )
    print(
        f"{'attention':>9} {'prec':>5} {'passes':>6} | {'total med':>9} {'p90':>7} | {'crop':>6} "
        f"{'encoder':>8} {'decoder':>8} {'pnp':>6} {'decoder 2':>9} {'pnp 2':>6}  (ms)"
    )
    for attention, precision, passes, st in rows:
        second = {k: st.get(k, {"median": 0.0})["median"] for k in ("decoder_2", "pnp_2")}
        print(
            f"{attention:>9} {precision:>5} {passes:6d} | {st['total']['median']:9.2f} "
            f"{st['total']['p90']:7.2f} | "
            f"{st['crop']['median']:6.2f} {st['encoder']['median']:8.2f} "
            f"{st['decoder']['median']:8.2f} {st['pnp']['median']:6.2f} "
            f"{second['decoder_2']:9.2f} {second['pnp_2']:6.2f}"
        )
    print(f"training: {results['train_samples_per_s']:.1f} samples/s (batch {b}, bf16 autocast)")
    out_dir = Path(__file__).parent / "results"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "bench_corner_net.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    with user_errors():
        main()
