"""Where the corner network's error comes from, on the synthetic validation queries.

Run: python benchmarks/diagnose_corner_net.py --cache runs/data/cache [--objects 32]
     [--checkpoint perception/checkpoints/small.safetensors]
Prints a table and writes benchmarks/results/diagnose_corner_net.json.

With 5 references chosen as the estimator chooses them, the median corner error (crop pixels,
truth clamped into the crop) of: the network's corners; the same under the best of the box's
four 180-degree symmetries (the corners swapped as a rotated box would swap them); the same
under the best one-to-one assignment (placement, whatever the identity); the mean corner
layout of the training queries, ordered and as a set; other decodes of the same heatmaps
(arg-max, soft-argmax at other temperatures) and the median heatmap peak; and the network's
corners when the query crop is first shrunk by a factor and scaled back, as the crops of small
scene targets are.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
from _cli import BadArgument, Parser, at_least, user_errors

from perception.box import CORNER_SIGNS
from perception.corner_net import SOFT_ARGMAX_TEMPERATURE, load_weights
from perception.heatmap_torch import soft_argmax
from perception.reference_choice import select_references
from perception.training.data import ObjectPool
from perception.training.evaluate import _set_error, samples_reference_cache

RESULTS = Path(__file__).parent / "results" / "diagnose_corner_net.json"
DEFAULT_CHECKPOINT = Path(__file__).parents[1] / "perception" / "checkpoints" / "small.safetensors"
TEMPERATURES = (0.02, 0.05, 0.2, 0.5)
RESAMPLE = (0.7, 0.5, 0.35)


def box_symmetries() -> list[list[int]]:
    """Corner permutations of the box's 180-degree rotations about its axes (and identity)."""
    code = {tuple(r): i for i, r in enumerate(CORNER_SIGNS.tolist())}
    flips = ([0, 0, 0], [1, 1, 0], [1, 0, 1], [0, 1, 1])
    return [
        [code[tuple((CORNER_SIGNS[i] ^ np.array(f)).tolist())] for i in range(8)] for f in flips
    ]


def _err(truth: np.ndarray, uv: np.ndarray) -> float:
    return float(np.linalg.norm(uv - truth, axis=1).mean())


def _resample(images: np.ndarray, f: float) -> np.ndarray:
    s = images.shape[1]
    n = int(round(s * f))
    small = [cv2.resize(x, (n, n), interpolation=cv2.INTER_AREA) for x in images]
    return np.stack([cv2.resize(x, (s, s), interpolation=cv2.INTER_LINEAR) for x in small])


def mean_layout(cache: Path, size: int, every: int = 10) -> np.ndarray:
    """Mean true corners [8, 2] (clamped into the crop) over every `every`-th training object."""
    uv = []
    for path in sorted(cache.glob("train_*.npz"))[::every]:
        with np.load(path) as f:
            uv.append(np.clip(f["query_uv"], 0, size - 1))
    if not uv:
        raise BadArgument(f"no train_*.npz samples in {cache} for the mean layout")
    return np.concatenate(uv).mean(0)


@torch.no_grad()
def diagnose(net, objects: list, layout: np.ndarray) -> dict[str, float]:  # noqa: ANN001
    """Median of each error measure over all queries of `objects` (see the module docstring)."""
    s = net.cfg.image_size
    perms = box_symmetries()
    rows: dict[str, list[float]] = {}

    def add(key: str, value: float) -> None:
        rows.setdefault(key, []).append(float(value))

    for o in objects:
        cache = samples_reference_cache(net, o)
        for f in (1.0, *RESAMPLE):
            images = o.query_rgb if f == 1.0 else _resample(o.query_rgb, f)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                feats, desc = net.encode(torch.from_numpy(images))
                pooled = net.view_embedding(feats, desc, torch.from_numpy(o.query_mask))
            for i in range(len(feats)):
                truth = np.clip(o.query_uv[i], 0, s - 1)
                idx = select_references(cache.pooled, pooled[i], 5)
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    hm, uv = net.decode(feats[i : i + 1], desc[i : i + 1], cache.select(idx))
                uv = uv[0].float().numpy()
                if f != 1.0:
                    add(f"query resampled x{f}", _err(truth, uv))
                    continue
                add("network", _err(truth, uv))
                add("network, best box symmetry", min(_err(truth, uv[p]) for p in perms))
                add("network, as a set", _set_error(uv, truth))
                add("mean layout", _err(truth, layout))
                add("mean layout, as a set", _set_error(layout, truth))
                h = hm[0].float()
                am = h.flatten(1).argmax(1).numpy()
                add("arg-max decode", _err(truth, np.stack([am % s, am // s], 1).astype(float)))
                for t in TEMPERATURES:
                    add(f"soft-argmax T={t}", _err(truth, soft_argmax(h, t).numpy()))
                add("heatmap peak (of 1)", h.flatten(1).amax(1).mean())
    return {k: float(np.median(v)) for k, v in rows.items()}


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", type=Path, required=True, help="synthetic cache (train_, test_)")
    p.add_argument("--objects", type=int, default=32)
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    at_least(1, objects=args.objects, threads=args.threads)
    torch.set_num_threads(args.threads)
    net = load_weights(args.checkpoint).eval()
    pool = ObjectPool(args.cache, "test", limit=args.objects)
    if pool.refresh() == 0:
        raise BadArgument(f"no test_*.npz samples in {args.cache}; generate them first")
    layout = mean_layout(args.cache, net.cfg.image_size)
    result = diagnose(net, pool.objects, layout)
    n = sum(len(o.query_rgb) for o in pool.objects)
    print(f"{args.checkpoint.name}: {len(pool.objects)} test objects, {n} queries, 5 references")
    print(f"(the network decodes by soft-argmax at T={SOFT_ARGMAX_TEMPERATURE})")
    print(f"{'median corner error, crop px':40s} {'value':>7s}")
    for name, v in result.items():
        print(f"{name:40s} {v:7.2f}")
    payload = {"command": " ".join(sys.argv), "objects": len(pool.objects), "queries": n}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**payload, "median": result}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    with user_errors():
        raise SystemExit(main())
