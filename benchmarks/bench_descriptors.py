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

Second table, reference choice: the K = 5 of each object's 16 database views fed to the
network, chosen by (a) the network's view embedding, what the estimator uses (the retrieval
head's when the checkpoint has one, else the cosine of masked mean-pooled descriptors),
(b) the mean over masked query patches of their best match in the reference's masked patches,
(c) pooled encoder features, (d) re-choosing the views nearest to the viewing direction of the
pose that PnP gives for the corners predicted with (a), (e, f) the network's own answer with
each database view alone as the reference: the views whose one-reference heatmaps peak
highest (e), or whose one-reference corners PnP explains best (f: reprojection residual over
the corners' spread), and (g) the oracle: the views nearest to the true viewing direction.
Scored by how many of the true 5 nearest it picks and by the median corner error of the
network's prediction with that choice.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from _cli import BadArgument, Parser, at_least, user_errors

from perception.corner_net import load_weights, patchify, pool_descriptors
from perception.training.data import ObjectPool
from perception.training.evaluate import samples_reference_cache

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


def score(objects: list, describe) -> dict:  # noqa: ANN001
    """Top-1 correspondence rate of `describe` (uint8 crops [N, S, S, 3] -> unit descriptors
    [N, P, C]) over the queries of `objects`, the number of pairs, and its time per crop."""
    hits, t, n = [], 0.0, 0
    for o in objects:
        t0 = time.perf_counter()
        q, r = describe(o.query_rgb), describe(o.ref_rgb)
        t += time.perf_counter() - t0
        n += len(q) + len(r)
        hits += top1_hits(q, r, o)
    return {"top1": float(np.mean(hits)), "pairs": len(hits), "ms_per_crop": 1e3 * t / n}


def _predict(net, feats, desc, cache, i: int, idx: torch.Tensor) -> np.ndarray:  # noqa: ANN001
    """Corners [8, 2] the network predicts for query i with the references idx of cache."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, uv = net.decode(feats[i : i + 1], desc[i : i + 1], cache.select(idx))
    return uv[0].float().numpy().astype(np.float64)


def _single_reference_scores(net, feats, desc, cache, i, corners, K):  # noqa: ANN001, ANN202
    """For each of the M cached views used alone as the reference: the mean heatmap peak
    [M] and the PnP reprojection residual of the predicted corners over their spread [M]."""
    m = len(cache.tokens)
    singles = [cache.select([j]) for j in range(m)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        hm, uv = net.decode(
            feats[i : i + 1].expand(m, -1, -1), desc[i : i + 1].expand(m, -1, -1), singles
        )
    peak = hm.float().flatten(2).amax(-1).mean(-1).numpy()
    residual = np.full(m, np.inf)
    for j, uv_j in enumerate(uv.float().numpy().astype(np.float64)):
        ok, rvec, tvec = cv2.solvePnP(corners, uv_j, K, None, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            proj, _ = cv2.projectPoints(corners, rvec, tvec, K, None)
            spread = np.sqrt(((uv_j - uv_j.mean(0)) ** 2).sum(1).mean())
            residual[j] = np.linalg.norm(proj[:, 0] - uv_j, axis=1).mean() / max(spread, 1.0)
    return peak, residual


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _view_dirs(T_cam_obj: np.ndarray) -> np.ndarray:
    """Unit directions [N, 3] from the object origin to the cameras T_cam_obj [N, 4, 4]."""
    return _unit(-np.einsum("nji,nj->ni", T_cam_obj[:, :3, :3], T_cam_obj[:, :3, 3]))


@torch.no_grad()
def reference_choice(net, objects: list, k: int = 5) -> dict:  # noqa: ANN001
    """Nearest-view overlap and median corner error per way of choosing k references."""
    s, p = net.cfg.image_size, net.cfg.patch_size
    first = "retrieval head" if net.retrieval is not None else "pooled descriptors"
    names = (
        first,
        "patch best-match",
        "pooled features",
        "PnP view",
        "one-reference peak",
        "one-reference PnP",
        "oracle",
    )
    overlap: dict[str, list] = {n: [] for n in names}
    err: dict[str, list] = {n: [] for n in names}
    for o in objects:
        corners = o.corners_obj[0]
        masks_r, masks_q = torch.from_numpy(o.ref_mask), torch.from_numpy(o.query_mask)
        cache = samples_reference_cache(net, o)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feats, desc = net.encode(torch.from_numpy(o.query_rgb))
            r_feats, _ = net.encode(torch.from_numpy(o.ref_rgb))
        q_pooled = net.view_embedding(feats, desc, masks_q)
        unit_f = torch.nn.functional.normalize
        r_fpool = pool_descriptors(unit_f(r_feats.float(), dim=-1), masks_r, p)
        q_fpool = pool_descriptors(unit_f(feats.float(), dim=-1), masks_q, p)
        q_w = patchify(masks_q[:, None].float(), p).mean(-1) > 0.3
        r_w = patchify(masks_r[:, None].float(), p).mean(-1) > 0.3
        r_dirs, q_dirs = _view_dirs(o.ref_T), _view_dirs(o.query_T)

        for i in range(len(feats)):
            top = lambda score: torch.argsort(torch.as_tensor(score), descending=True)[:k]  # noqa: E731
            sim = torch.einsum("pc,mqc->mpq", desc[i].float(), cache.desc.float())
            sim = sim.masked_fill(~r_w[:, None, :], -2.0)
            qm = q_w[i] if q_w[i].any() else torch.ones_like(q_w[i])
            pooled = top(cache.pooled.float() @ q_pooled[i].float())
            uv0 = _predict(net, feats, desc, cache, i, pooled)
            ok, rvec, tvec = cv2.solvePnP(
                corners, uv0, o.query_K[i], None, flags=cv2.SOLVEPNP_SQPNP
            )
            if ok:
                R, _ = cv2.Rodrigues(rvec)
                pnp_view = top(r_dirs @ _unit(-R.T @ tvec.ravel()))
            else:
                pnp_view = pooled
            peak, residual = _single_reference_scores(
                net, feats, desc, cache, i, corners, o.query_K[i]
            )
            choices = {
                first: pooled,
                "patch best-match": top(sim[:, qm].max(-1).values.mean(-1)),
                "pooled features": top(r_fpool @ q_fpool[i]),
                "PnP view": pnp_view,
                "one-reference peak": top(peak),
                "one-reference PnP": top(-residual),
                "oracle": top(r_dirs @ q_dirs[i]),
            }
            nearest = set(np.argsort(-(r_dirs @ q_dirs[i]))[:k].tolist())
            truth = np.clip(o.query_uv[i], 0, s - 1)
            for name, idx in choices.items():
                uv = uv0 if name == first else _predict(net, feats, desc, cache, i, idx)
                overlap[name].append(len(nearest & set(idx.tolist())))
                err[name].append(float(np.linalg.norm(uv - truth, axis=1).mean()))
    return {
        n: {"nearest_overlap": float(np.mean(overlap[n])), "corner_px": float(np.median(err[n]))}
        for n in names
    }


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", type=Path, required=True, help="synthetic cache with test_*.npz")
    p.add_argument("--objects", type=int, default=32)
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    at_least(1, objects=args.objects)
    net = load_weights(args.checkpoint).eval()
    pool = ObjectPool(args.cache, "test", limit=args.objects)
    if pool.refresh() == 0:
        raise BadArgument(f"no test_*.npz samples in {args.cache}; generate them first")
    objects = pool.objects
    patch = net.cfg.patch_size
    methods: dict[str, dict] = {}
    for size in (16.0, 24.0, 32.0):
        methods[f"dense RootSIFT, size {size:.0f} px"] = score(
            objects, lambda images, size=size: dense_rootsift(images, patch, size)
        )
    with torch.no_grad():
        methods[f"learned ({args.checkpoint.name})"] = score(
            objects, lambda images: net.encode(torch.from_numpy(images))[1].numpy()
        )
    chance = 1.0 / net.cfg.tokens_per_view
    payload = {"command": " ".join(sys.argv), "objects": len(objects), "chance": chance}
    payload["methods"] = methods
    payload["reference_choice"] = choice = reference_choice(net, objects)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"{'descriptor':40s} {'top-1':>7s} {'pairs':>7s} {'ms/crop':>8s}")
    for name, m in methods.items():
        print(f"{name:40s} {m['top1']:7.3f} {m['pairs']:7d} {m['ms_per_crop']:8.2f}")
    print(
        f"chance {chance:.3f}\n\n{'reference choice (K = 5 of 16)':40s} {'nearest':>8s} {'px':>6s}"
    )
    for name, c in choice.items():
        print(f"{name:40s} {c['nearest_overlap']:8.2f} {c['corner_px']:6.1f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    with user_errors():
        raise SystemExit(main())
