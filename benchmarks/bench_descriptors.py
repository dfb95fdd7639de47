"""Patch correspondence between a query and its references: learned descriptors vs dense SIFT.

Run: python benchmarks/bench_descriptors.py --cache runs/data/cache [--objects 32]
     [--checkpoint perception/checkpoints/small.safetensors]
Prints a table and writes benchmarks/results/bench_descriptors.json.

For every validation query (test split of the synthetic cache) and each of its references,
every query patch with a ground-truth corresponding patch (from depth and the known poses,
`ObjectSamples.corr`) is matched to the reference patch of highest descriptor similarity;
the score is the fraction matched to the right patch (chance: 1 / patches per view). This is
the signal the corner network's correspondence transfer and attention need. Dense SIFT is
RootSIFT computed at every patch centre at three keypoint sizes (OpenCV); the learned
descriptors are the network encoder's (`CornerNet.encode`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from perception.corner_net import load_weights
from perception.training.data import ObjectPool

RESULTS = Path(__file__).parent / "results" / "bench_descriptors.json"
DEFAULT_CHECKPOINT = Path(__file__).parents[1] / "perception" / "checkpoints" / "small.safetensors"


def dense_rootsift(images: np.ndarray, patch: int, size: float) -> np.ndarray:
    """RootSIFT at every patch centre: images uint8 [N, S, S, 3] -> unit [N, P, 128]."""
    sift = cv2.SIFT_create()
    grid = images.shape[1] // patch
    kps = [
        cv2.KeyPoint(float(x * patch + patch / 2), float(y * patch + patch / 2), size)
        for y in range(grid)
        for x in range(grid)
    ]
    out = []
    for im in images:
        _, d = sift.compute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), kps)
        d = np.sqrt(d / (np.abs(d).sum(1, keepdims=True) + 1e-7))
        out.append(d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12))
    return np.stack(out)


def top1_hits(q_desc: np.ndarray, r_desc: np.ndarray, samples) -> list[bool]:  # noqa: ANN001
    """Per (query patch, reference) with a true correspondence: is the best match right?"""
    hits: list[bool] = []
    for q in range(len(q_desc)):
        for k, ref in enumerate(samples.ref_idx[q]):
            truth = samples.corr[q][:, k]
            ok = truth >= 0
            if ok.any():
                best = (q_desc[q] @ r_desc[ref].T).argmax(1)
                hits.extend((best[ok] == truth[ok]).tolist())
    return hits


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", type=Path, required=True, help="synthetic cache with test_*.npz")
    p.add_argument("--objects", type=int, default=32)
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    pool = ObjectPool(args.cache, "test")
    if pool.refresh() == 0:
        print(f"error: no test_*.npz samples in {args.cache}; generate them first", file=sys.stderr)
        return 2
    objects = pool.objects[: args.objects]
    net = load_weights(args.checkpoint).eval()
    patch = net.cfg.patch_size
    methods: dict[str, dict] = {}
    for size in (16.0, 24.0, 32.0):
        hits, t, n = [], 0.0, 0
        for o in objects:
            t0 = time.perf_counter()
            q, r = dense_rootsift(o.query_rgb, patch, size), dense_rootsift(o.ref_rgb, patch, size)
            t += time.perf_counter() - t0
            n += len(q) + len(r)
            hits += top1_hits(q, r, o)
        methods[f"dense RootSIFT, size {size:.0f} px"] = {
            "top1": float(np.mean(hits)),
            "pairs": len(hits),
            "ms_per_crop": 1e3 * t / n,
        }
    hits, t, n = [], 0.0, 0
    with torch.no_grad():
        for o in objects:
            t0 = time.perf_counter()
            q = net.encode(torch.from_numpy(o.query_rgb))[1].numpy()
            r = net.encode(torch.from_numpy(o.ref_rgb))[1].numpy()
            t += time.perf_counter() - t0
            n += len(q) + len(r)
            hits += top1_hits(q, r, o)
    methods[f"learned ({args.checkpoint.name})"] = {
        "top1": float(np.mean(hits)),
        "pairs": len(hits),
        "ms_per_crop": 1e3 * t / n,
    }
    chance = 1.0 / net.cfg.tokens_per_view
    payload = {"command": " ".join(sys.argv), "objects": len(objects), "chance": chance}
    payload["methods"] = methods
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"{'descriptor':40s} {'top-1':>7s} {'pairs':>7s} {'ms/crop':>8s}")
    for name, m in methods.items():
        print(f"{name:40s} {m['top1']:7.3f} {m['pairs']:7d} {m['ms_per_crop']:8.2f}")
    print(f"chance {chance:.3f}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
