"""Multi-view correspondence pretraining of the corner network's encoder, on our own renders.

The published model gets descriptors that match across views from DINOv2; ours must learn
them. Joint training sees 5 query -> reference view pairs per sample; every cached object has
16 database views, so 240 ordered view pairs, and pretraining uses them all: multi-positive
InfoNCE (`losses.correspondence_nce`) of each view's patch descriptors against the patches of
the object's other views, plus the query -> reference term of joint training (queries are
occluded and augmented; database views are clean). Only the encoder and the descriptor
projection learn; the rest of the network is carried over unchanged, to be fine-tuned by
`boxgrasp train --init`.

    python -m perception.training.pretrain --init perception/checkpoints/small.safetensors \\
        --cache runs/data/cache --steps 3000 --out runs/pretrain/encoder.safetensors

Positives between two database views come from the object's model points, the cache holding
no reference depth (`view_correspondences`: the surface point at a patch centre, from the
nearby visible points, projected into the other view; on the objects with MIN_POINTS or more
among the first 70 cached training objects it names the same query -> reference patch as the
rendered depth for 70 % of the patches where both give one, that patch or its neighbour for
95 %: `--check-correspondences 70`). Objects with fewer than MIN_POINTS model points (mesh
vertices: boxes and other low-poly families) are left out, too sparse for this rule.
Validation: top-1 patch matching on the test split, the score of
`benchmarks/bench_descriptors.py`.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np
import torch

from perception.corner_net import CornerNet, load_weights, save_weights
from perception.exceptions import CheckpointError, InvalidInputError, PerceptionError
from perception.training.data import ObjectPool, check_counts
from perception.training.losses import correspondence_nce

__all__ = [
    "view_correspondences",
    "correspondence_agreement",
    "patch_match_top1",
    "pretrain_step",
    "main",
]

CELL_PX = 8
MIN_POINTS = 300


def _project(xyz: np.ndarray, K: np.ndarray, T: np.ndarray, size: int) -> tuple:
    """Pixels uv [N, 2] (clipped into the crop), depth z [N], whether each point lands in the
    crop [N], and its CELL_PX cell index [N]."""
    p = xyz @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    uv = (p @ K.T)[:, :2] / np.maximum(z[:, None], 1e-9)
    inside = (z > 0) & (uv >= 0).all(1) & (uv < size).all(1)
    uv = np.clip(uv, 0, size - 1)
    g = size // CELL_PX
    cell = (uv[:, 1] // CELL_PX).astype(int) * g + (uv[:, 0] // CELL_PX).astype(int)
    return uv, z, inside, cell


def _depth_tolerance(z: np.ndarray) -> np.ndarray:
    """How far behind the nearest surface a point may lie and still count as seen: 1 cm + 3 %
    of its depth, as `synthetic.patch_correspondences` checks against rendered depth."""
    return 0.01 + 0.03 * z


def view_correspondences(
    points: np.ndarray,
    K: np.ndarray,
    T: np.ndarray,
    masks: np.ndarray,
    patch: int,
    max_px: float | None = None,
) -> np.ndarray:
    """Patch correspondences between every pair of M views of one object, from its model
    points: [M, P, M] int16, entry (a, i, b) the patch of view b that sees the surface point at
    the centre of patch i of view a (-1: none). (a, i, a) is i, or at a patch border its
    neighbour, where patch i of view a is on the object.

    Per view, a point is visible when it lies within `_depth_tolerance` of the nearest point in
    its CELL_PX cell (a depth buffer made of the points); the surface point at a patch centre is
    the inverse-distance mean of the (up to 4) nearest visible points within max_px (default
    patch / 2) of it, on the mask; it is seen from view b when it passes b's depth buffer and
    lands on b's mask. points [N, 3] (object frame), K [M, 3, 3], T [M, 4, 4] (T_cam_obj),
    masks bool [M, S, S].
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InvalidInputError(f"points must be [N, 3] with N > 0, got {points.shape}")
    m, size = masks.shape[0], masks.shape[1]
    if K.shape != (m, 3, 3) or T.shape != (m, 4, 4):
        raise InvalidInputError(
            f"K must be [{m}, 3, 3] and T [{m}, 4, 4] for {m} masks, got {K.shape}, {T.shape}"
        )
    g = size // patch
    max_px = patch / 2 if max_px is None else max_px
    c = (np.arange(g) + 0.5) * patch - 0.5
    centres = np.stack(np.meshgrid(c, c), -1).reshape(-1, 2)  # [P, 2] (u, v), row-major
    ic = np.round(centres).astype(int)
    zbuf, centre_xyz = [], np.full((m, g * g, 3), np.nan)  # NaN: no surface point
    for a in range(m):
        uv, z, inside, cell = _project(points, K[a], T[a], size)
        zmin = np.full((size // CELL_PX) ** 2, np.inf)
        np.minimum.at(zmin, cell[inside], z[inside])
        zbuf.append(zmin)
        idx = np.flatnonzero(inside & (z <= zmin[cell] + _depth_tolerance(z)))
        if len(idx) == 0:
            continue
        d = np.linalg.norm(centres[:, None] - uv[idx][None], axis=2)  # [P, n]
        near = np.argsort(d, axis=1)[:, :4]
        dn = np.take_along_axis(d, near, 1)
        w = np.where(dn <= max_px, 1.0 / (dn + 1.0), 0.0)
        ok = masks[a][ic[:, 1], ic[:, 0]] & (w.sum(1) > 0)
        xyz = (w[..., None] * points[idx[near]]).sum(1) / np.maximum(w.sum(1), 1e-9)[:, None]
        centre_xyz[a, ok] = xyz[ok]
    has = np.isfinite(centre_xyz[..., 0]).reshape(-1)
    flat = np.where(has[:, None], centre_xyz.reshape(-1, 3), 0.0)
    out = np.full((m, g * g, m), -1, dtype=np.int16)
    for b in range(m):
        uv, z, inside, cell = _project(flat, K[b], T[b], size)
        seen = has & inside & (z <= zbuf[b][cell] + _depth_tolerance(z))
        seen &= masks[b][uv[:, 1].astype(int), uv[:, 0].astype(int)]
        patch_b = (uv[:, 1] // patch).astype(int) * g + (uv[:, 0] // patch).astype(int)
        out[:, :, b] = np.where(seen, patch_b, -1).reshape(m, g * g)
    return out


def correspondence_agreement(objects: list, patch: int) -> dict[str, float]:
    """How `view_correspondences` compares with the depth-based query -> reference
    correspondences the cache holds (`ObjectSamples.corr`), over every query of `objects`:
    same (the same patch where both give one), neighbour (that patch or one of its 8
    neighbours), recall (of the depth-based ones, the share the point rule gives too)."""
    same = near = both = depth = 0
    for o in objects:
        g = o.query_rgb.shape[1] // patch
        for q in range(len(o.query_rgb)):
            idx = o.ref_idx[q].astype(int)
            rule = view_correspondences(
                o.points,
                np.concatenate([o.query_K[q : q + 1], o.ref_K[idx]]),
                np.concatenate([o.query_T[q : q + 1], o.ref_T[idx]]),
                np.concatenate([o.query_mask[q : q + 1], o.ref_mask[idx]]),
                patch,
            )[0, :, 1:]
            truth = o.corr[q]
            m = (rule >= 0) & (truth >= 0)
            both, depth = both + int(m.sum()), depth + int((truth >= 0).sum())
            same += int((rule[m] == truth[m]).sum())
            du, dv = np.abs(rule[m] % g - truth[m] % g), np.abs(rule[m] // g - truth[m] // g)
            near += int(((du <= 1) & (dv <= 1)).sum())
    return {"same": same / max(both, 1), "neighbour": near / max(both, 1),
            "recall": both / max(depth, 1)}  # fmt: skip


def patch_match_top1(
    query_desc: torch.Tensor, ref_desc: torch.Tensor, corr: torch.Tensor
) -> tuple[int, int]:
    """(hits, pairs): how many query patches with a correspondence have it as their most
    similar patch of that reference. query_desc [B, P, C], ref_desc [B, N, P, C], corr
    [B, P, N] long (-1: none)."""
    sim = torch.einsum("bpc,bnqc->bpnq", query_desc.float(), ref_desc.float())
    best = sim.argmax(-1)  # [B, P, N]
    valid = corr >= 0
    return int(((best == corr) & valid).sum()), int(valid.sum())


def _encoder_parameters(model: CornerNet) -> list[torch.nn.Parameter]:
    return [*model.encoder.parameters(), *model.to_desc.parameters()]


def _object_batch(objects: list, corr_cache: dict, rng: np.random.Generator, n_obj: int,
                  n_query: int, patch: int) -> dict[str, np.ndarray]:  # fmt: skip
    """Database views, view-pair correspondences and a few queries of n_obj random objects."""
    out: dict[str, list] = {k: [] for k in ("refs", "ref_corr", "query", "ref_idx", "corr")}
    for _ in range(n_obj):
        j = int(rng.integers(len(objects)))
        o = objects[j]
        if j not in corr_cache:
            corr_cache[j] = view_correspondences(o.points, o.ref_K, o.ref_T, o.ref_mask, patch)
        q = rng.choice(len(o.query_rgb), size=min(n_query, len(o.query_rgb)), replace=False)
        out["refs"].append(o.ref_rgb)
        out["ref_corr"].append(corr_cache[j])
        out["query"].append(o.query_rgb[q])
        out["ref_idx"].append(o.ref_idx[q])
        out["corr"].append(o.corr[q])
    return {k: np.stack(v) for k, v in out.items()}


def pretrain_loss(model: CornerNet, batch: dict[str, np.ndarray], temperature: float) -> dict:
    """InfoNCE over every ordered pair of database views ("views") and of each query with its
    references ("queries"); their mean is "total". batch from `_object_batch`: refs
    [B, M, S, S, 3], ref_corr [B, M, P, M], query [B, Q, S, S, 3], ref_idx [B, Q, K],
    corr [B, Q, P, K]."""
    refs = torch.from_numpy(batch["refs"])
    query = torch.from_numpy(batch["query"])
    b, m, s = refs.shape[:3]
    q = query.shape[1]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, desc = model.encode(
            torch.cat([refs.reshape(b * m, s, s, 3), query.reshape(b * q, s, s, 3)])
        )
    r_desc = desc[: b * m].reshape(b, m, *desc.shape[1:])  # [B, M, P, C]
    q_desc = desc[b * m :].reshape(b, q, *desc.shape[1:])
    p = r_desc.shape[2]
    # every view a against the other M - 1 views of its object
    others = torch.tensor([[j for j in range(m) if j != a] for a in range(m)])  # [M, M-1]
    ref_corr = torch.from_numpy(batch["ref_corr"]).long()  # [B, M, P, M]
    pair_corr = torch.gather(ref_corr, 3, others[None, :, None, :].expand(b, m, p, m - 1))
    pair_ref = r_desc[:, others]  # [B, M, M-1, P, C]
    views = correspondence_nce(
        r_desc.reshape(b * m, p, -1),
        pair_ref.reshape(b * m, m - 1, p, -1),
        pair_corr.reshape(b * m, p, m - 1),
        temperature,
    )
    ref_idx = torch.from_numpy(batch["ref_idx"]).long()  # [B, Q, K]
    k = ref_idx.shape[2]
    q_ref = torch.stack([r_desc[i, ref_idx[i]] for i in range(b)])  # [B, Q, K, P, C]
    queries = correspondence_nce(
        q_desc.reshape(b * q, p, -1),
        q_ref.reshape(b * q, k, p, -1),
        torch.from_numpy(batch["corr"]).long().reshape(b * q, p, k),
        temperature,
    )
    return {"views": views, "queries": queries, "total": 0.5 * (views + queries)}


def pretrain_step(
    model: CornerNet, opt: torch.optim.Optimizer, batch: dict, temperature: float
) -> dict[str, float]:
    """One AdamW step on `pretrain_loss`; returns the loss terms (before the step)."""
    terms = pretrain_loss(model, batch, temperature)
    opt.zero_grad(set_to_none=True)
    terms["total"].backward()
    torch.nn.utils.clip_grad_norm_(_encoder_parameters(model), 1.0)
    opt.step()
    return {k: float(v.detach()) for k, v in terms.items()}


@torch.no_grad()
def validate_top1(model: CornerNet, objects: list) -> float:
    """Top-1 patch matching of every validation query against its references."""
    hits = pairs = 0
    for o in objects:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            _, r_desc = model.encode(torch.from_numpy(o.ref_rgb))
            _, q_desc = model.encode(torch.from_numpy(o.query_rgb))
        idx = torch.from_numpy(o.ref_idx.astype(np.int64))
        h, n = patch_match_top1(q_desc, r_desc[idx], torch.from_numpy(o.corr).long())
        hits, pairs = hits + h, pairs + n
    return hits / max(pairs, 1)


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--init", type=Path, required=True, help="corner-network checkpoint")
    ap.add_argument("--cache", type=Path, required=True, help="folder with train_/test_*.npz")
    ap.add_argument("--out", type=Path, required=True, help="output .safetensors")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--objects-per-step", type=int, default=4)
    ap.add_argument("--queries-per-object", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--val-objects", type=int, default=32)
    ap.add_argument("--train-objects", type=int, default=None, help="limit (default: all)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--check-correspondences",
        type=int,
        metavar="N",
        default=0,
        help="only compare the point rule with rendered depth on the first N training objects",
    )
    args = ap.parse_args(argv)
    try:
        check_counts(
            steps=args.steps,
            objects_per_step=args.objects_per_step,
            queries_per_object=args.queries_per_object,
            val_every=args.val_every,
            val_objects=args.val_objects,
            train_objects=args.train_objects,
            threads=args.threads,
        )
        if not 0.0 < args.lr < float("inf"):  # also refuses NaN
            raise InvalidInputError(f"--lr must be a positive number, got {args.lr}")
        if args.check_correspondences < 0:
            raise InvalidInputError(
                f"--check-correspondences must be 0 (off) or more, got {args.check_correspondences}"
            )
        if args.out.suffix != ".safetensors":
            raise PerceptionError(f"--out must end in .safetensors, got {args.out}")
        if not args.init.is_file():
            raise CheckpointError(f"--init: no checkpoint at {args.init}")
        torch.set_num_threads(args.threads)
        torch.manual_seed(args.seed)
        model = load_weights(args.init)
        train_pool = ObjectPool(args.cache, "train", limit=args.train_objects)
        val_pool = ObjectPool(args.cache, "test", limit=args.val_objects)
        if train_pool.refresh() == 0 or val_pool.refresh() == 0:
            raise PerceptionError(
                f"{args.cache} needs train_*.npz and test_*.npz samples (boxgrasp train makes them)"
            )
        train_objects = [o for o in train_pool.objects if len(o.points) >= MIN_POINTS]
        if args.check_correspondences:
            first = train_pool.objects[: args.check_correspondences]
            dense = [o for o in first if len(o.points) >= MIN_POINTS]
            agreement = correspondence_agreement(dense, model.cfg.patch_size)
            print(
                f"{len(dense)} objects: " + ", ".join(f"{k} {v:.3f}" for k, v in agreement.items())
            )
            return 0
        if not train_objects:
            raise PerceptionError(
                f"no training object in {args.cache} has {MIN_POINTS} model points or more"
            )
    except PerceptionError as exc:
        print(f"pretrain: error: {exc}", file=sys.stderr)
        return 2
    opt = torch.optim.AdamW(_encoder_parameters(model), lr=args.lr, weight_decay=0.05)
    temperature = 0.1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    log_path = args.out.with_suffix(".csv")
    rng = np.random.default_rng(args.seed)
    corr_cache: dict = {}
    patch = model.cfg.patch_size
    top1 = validate_top1(model, val_pool.objects)
    print(
        f"{len(train_objects)} of {len(train_pool.objects)} training objects have >= "
        f"{MIN_POINTS} points; step 0: val top-1 {top1:.4f}",
        flush=True,
    )
    rows = [{"step": 0, "views": "", "queries": "", "val_top1": top1, "wall_s": 0}]
    t0, recent = time.time(), []
    for step in range(1, args.steps + 1):
        for g in opt.param_groups:  # warm-up then cosine
            warm = min(step / 100, 1.0)
            g["lr"] = args.lr * warm * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * step / args.steps)))
        batch = _object_batch(train_objects, corr_cache, rng, args.objects_per_step,
                              args.queries_per_object, patch)  # fmt: skip
        recent.append(pretrain_step(model, opt, batch, temperature))
        if step % args.val_every == 0 or step == args.steps:
            top1 = validate_top1(model, val_pool.objects)
            mean = {k: float(np.mean([r[k] for r in recent])) for k in ("views", "queries")}
            rows.append({"step": step, **mean, "val_top1": top1, "wall_s": round(time.time() - t0)})
            print(
                f"step {step}: nce views {mean['views']:.3f} queries {mean['queries']:.3f} "
                f"val top-1 {top1:.4f} ({time.time() - t0:.0f} s)",
                flush=True,
            )
            recent = []
            tmp = args.out.with_name(args.out.name + ".tmp")
            save_weights(model, tmp)
            tmp.replace(args.out)
            with open(log_path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
