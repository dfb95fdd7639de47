"""Train the corner network's view-retrieval head: which references to feed it.

    python -m perception.training.retrieval --checkpoint runs/small_v4/last.safetensors
        --cache runs/data/cache --out runs/small_v4r/retrieval.safetensors [--steps 1500]

The network is given K of an object's M reference views; it does much better with the K whose
viewpoints are nearest the query's (see the model card), and the masked mean of its patch
descriptors does not find them. This trains `RetrievalHead` alone (everything else frozen, so
the corner predictions do not change) on the cached synthetic samples of the train split: for
a query and all M database views of its object, the cosine of the head's embeddings, scaled by
1 / `TEMPERATURE`, is fitted by cross-entropy to a soft target, the softmax over the views of
the cosine between their true viewing directions and the query's, scaled by 1 / `VIEW_SHARPNESS`.
Seeded; writes the whole network (safetensors) with the trained head, only once trained: bad
input (a missing or damaged checkpoint, no samples, a count below 1) is one line on stderr and
exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from perception.corner_net import CONFIGS, CornerNet, load_weights, save_weights
from perception.exceptions import InvalidInputError, PerceptionError

__all__ = ["view_directions", "retrieval_loss", "train_retrieval", "TEMPERATURE"]

TEMPERATURE = 0.07
VIEW_SHARPNESS = 0.05


def view_directions(T_cam_obj: np.ndarray) -> np.ndarray:
    """Unit directions [..., 3] from the object origin to the cameras T_cam_obj [..., 4, 4]."""
    c = -np.einsum("...ji,...j->...i", T_cam_obj[..., :3, :3], T_cam_obj[..., :3, 3])
    return c / np.linalg.norm(c, axis=-1, keepdims=True)


def retrieval_loss(
    q_emb: torch.Tensor, r_emb: torch.Tensor, cos_view: torch.Tensor
) -> torch.Tensor:
    """Soft cross-entropy: q_emb [B, R], r_emb [B, M, R] unit; cos_view [B, M] cosine of the
    true viewing directions -> scalar."""
    logits = torch.einsum("br,bmr->bm", q_emb, r_emb) / TEMPERATURE
    target = torch.softmax(cos_view / VIEW_SHARPNESS, dim=-1)
    return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean()


def _batch(objects: list, rng: np.random.Generator, size: int) -> dict:
    picks = [objects[int(i)] for i in rng.integers(len(objects), size=size)]
    q = [int(rng.integers(len(o.query_rgb))) for o in picks]
    dirs_q = np.stack([view_directions(o.query_T[i]) for o, i in zip(picks, q, strict=True)])
    dirs_r = np.stack([view_directions(o.ref_T) for o in picks])
    return {
        "query": torch.from_numpy(
            np.stack([o.query_rgb[i] for o, i in zip(picks, q, strict=True)])
        ),
        "query_mask": torch.from_numpy(
            np.stack([o.query_mask[i] for o, i in zip(picks, q, strict=True)])
        ),
        "refs": torch.from_numpy(np.stack([o.ref_rgb for o in picks])),
        "ref_mask": torch.from_numpy(np.stack([o.ref_mask for o in picks])),
        "cos_view": torch.from_numpy(np.einsum("bc,bmc->bm", dirs_q, dirs_r)).float(),
    }


def train_retrieval(
    model: CornerNet,
    objects: list,
    steps: int,
    seed: int = 0,
    batch_size: int = 32,
    lr: float = 2e-3,
    log=print,  # noqa: ANN001
) -> list[float]:
    """Fit `model.retrieval` on `objects` (ObjectSamples); returns the loss per step."""
    if model.retrieval is None:
        raise PerceptionError(f"config {model.cfg.name!r} has no retrieval head (retrieval_dim 0)")
    if not objects:
        raise PerceptionError("no training objects for the retrieval head")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    for p in model.parameters():
        p.requires_grad_(False)
    head = model.retrieval
    for p in head.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=0.01)
    model.eval()
    losses, t0 = [], time.time()
    for step in range(steps):
        b = _batch(objects, rng, batch_size)
        n, m = b["refs"].shape[:2]
        s = model.cfg.image_size
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            feats, desc = model.encode(torch.cat([b["query"], b["refs"].reshape(n * m, s, s, 3)]))
        feats = feats.float()
        masks = torch.cat([b["query_mask"], b["ref_mask"].reshape(n * m, s, s)])
        emb = model.view_embedding(feats, desc, masks)
        loss = retrieval_loss(emb[:n], emb[n:].reshape(n, m, -1), b["cos_view"])
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1 + np.cos(np.pi * step / steps))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if log is not None and (step + 1) % 100 == 0:
            log(
                f"step {step + 1}/{steps}: loss {np.mean(losses[-100:]):.4f} "
                f"({time.time() - t0:.0f} s)"
            )
    for p in model.parameters():
        p.requires_grad_(True)
    return losses


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    from perception.training.data import ObjectPool, check_counts
    from perception.training.trainer import _init_from

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="trained corner network")
    ap.add_argument("--config", default="small", help="config with a retrieval head")
    ap.add_argument("--cache", type=Path, required=True, help="folder with train_*.npz samples")
    ap.add_argument("--objects", type=int, default=2000, help="train objects to use")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True, help="safetensors file to write")
    args = ap.parse_args(argv)
    try:
        if args.config not in CONFIGS:
            raise InvalidInputError(f"unknown config {args.config!r}; one of {sorted(CONFIGS)}")
        check_counts(objects=args.objects, steps=args.steps, threads=args.threads)
        torch.set_num_threads(args.threads)
        model = CornerNet(CONFIGS[args.config])
        _init_from(model, args.checkpoint)  # the head is new: everything else is copied
        pool = ObjectPool(args.cache, "train", limit=args.objects)
        if pool.refresh() == 0:
            raise PerceptionError(
                f"no train_*.npz samples in {args.cache}; pass the cache/ folder of a "
                "`boxgrasp train` run"
            )
        print(f"{len(pool.objects)} training objects")
        train_retrieval(model, pool.objects, args.steps, args.seed)
    except PerceptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + ".tmp")
    save_weights(model, tmp)
    tmp.replace(args.out)
    check = load_weights(args.out)
    print(f"wrote {args.out} ({check.cfg.name}, retrieval_dim {check.cfg.retrieval_dim})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
