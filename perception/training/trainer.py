"""Training loop of the corner network: AdamW, warm-up + cosine, validation with real PnP,
resumable checkpoints, CSV log and a loss-curve PNG.

Run it with `boxgrasp train --config small --steps N --out DIR [--resume]`. Files in DIR:
`last.safetensors` (weights), `last_optim.pt` (optimiser state, tensors and numbers only,
loaded with weights_only=True), `progress.json` (step, wall time), `best.safetensors` (best
validation ADD(S)-0.1d), `log.csv`, `val.csv`, `curve.png`, and `cache/` with the generated
samples (train objects are made by worker processes while training runs).

Kills: the three checkpoint files change together or not at all (`save_checkpoint` of
`perception.training.run_state`), every `ckpt_minutes` and every `ckpt_every` steps; a resumed
run starts from the last whole checkpoint, drops the log and validation rows written after
it, and, since each step draws its batch from an RNG seeded by (seed, step), trains the same
weights as a run never killed (bit for bit on the same machine and thread count). A kill while
the objects are generated loses nothing either: each object depends only on its seed and the
run's occluder bank (`perception.training.data.generate_objects`), so the resumed workers make
the same files. Not repeatable, killed or not: with more train objects than `min_objects`,
training starts before they are all made and takes in new ones every 50 steps, so which
objects a step sees depends on how fast they were made.

Precision (`TrainConfig.precision`, `--precision`): "auto" (default) trains under bf16
autocast where the machine has native bf16 and in fp32 elsewhere (`default_precision`: bf16
autocast is ten times slower on a CPU without it); "bf16" / "fp32" force one. The precision
the run trains (and validates) in is written to config.json ("train": "precision") and
printed at the start. `resume` keeps the run's recorded precision unless one is asked for
("bf16" / "fp32"), so a resumed run continues as it began, also on another machine; a run
recorded before precision was chosen trained in bf16 and resumes in bf16.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from perception.checkpoint import read_checkpoint
from perception.corner_net import CornerNet, CornerNetConfig, load_weights, save_weights
from perception.exceptions import CheckpointError, PerceptionError
from perception.heatmap_torch import heatmap_target
from perception.metrics import proj2d_5px
from perception.precision import PRECISIONS, autocast, default_precision, default_precision_reason
from perception.training.data import ObjectPool, generate_objects, start_workers
from perception.training.evaluate import evaluate_queries
from perception.training.losses import LossWeights, corner_losses
from perception.training.run_state import (
    finish_checkpoint,
    load_optimizer,
    load_progress,
    save_checkpoint,
    trim_csv,
    write_atomic,
)

__all__ = ["TrainConfig", "train", "validate", "make_batch_tensors"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs besides the network config."""

    steps: int = 20000
    batch_size: int = 16
    lr: float = 1e-3
    min_lr_frac: float = 0.05
    warmup: int = 300
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    cross_prob: float = 0.5  # steps trained with "cross" attention (weights shared)
    sparse_ref_prob: float = 0.0  # queries given a sparse (farthest-point) reference set
    # vary_refs: each step feeds 1..n_refs references (uniform), those nearest a noisy
    # viewpoint estimate, as the estimator chooses them (`neighbourhood_references`)
    vary_refs: bool = False
    n_refs: int = 5
    # curriculum: (until step, minimum visible fraction of the queries drawn)
    curriculum: tuple[tuple[int, float], ...] = ((800, 0.85), (1600, 0.5))
    val_every: int = 500
    val_objects: int = 48
    ckpt_minutes: float = 4.0
    ckpt_every: int = 0  # also checkpoint every this many steps (0: by time alone)
    train_objects: int = 4000
    workers: int = 1
    min_objects: int = 24
    seed: int = 0
    threads: int = 2
    # "auto": bf16 autocast where native, else fp32 (`default_precision`); "bf16"; "fp32"
    precision: str = "auto"
    losses: LossWeights = field(default_factory=LossWeights)
    synthetic: dict = field(default_factory=dict)


def make_batch_tensors(batch: dict[str, np.ndarray], size: int, device: torch.device) -> dict:
    """numpy batch from `ObjectPool.batch` -> tensors on `device`, with reference heatmaps
    [B, K, 8, S, S] in [-1, 1]."""
    t = {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}
    t["ref_heatmaps"] = heatmap_target(t["ref_uv"].float(), size)
    t["corr"] = t["corr"].long()
    return t


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate at `step`: linear warm-up, then cosine down to min_lr_frac x lr."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min((step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1), 1.0)
    return cfg.lr * (cfg.min_lr_frac + (1 - cfg.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * t)))


def validate(
    model: CornerNet,
    objects: list,
    n_refs: int = 5,
    attention: str | None = None,
    device: torch.device | None = None,
    image_K: np.ndarray | None = None,
    database: int | None = None,
    precision: str = "bf16",
) -> dict[str, float]:
    """Accuracy on validation objects (see `perception.training.evaluate.evaluate_queries`):
    add01d (ADD(S)-0.1d), proj2d5 (Proj2D@5px in the full render), corner_px (median corner
    error in the crop, true corners clamped into it), n, and add01d by visibility. One pass
    of session 3's reference choice (the n_refs most similar views), as every training curve
    so far was measured; database: choose from that many farthest-point views only (the
    sparse setting of registration); precision: "bf16" autocast or "fp32" (the trainer passes
    the run's)."""
    rows = evaluate_queries(
        model, objects, n_refs, attention, device, image_K, passes=1, database=database,
        near_deg=180.0, precision=precision,
    )  # fmt: skip
    hits = np.array([r["add01d"] for r in rows])
    vis = np.array([r["visible"] for r in rows])
    out = {
        "add01d": float(hits.mean()),
        "proj2d5": proj2d_5px(np.array([r["proj2d_px"] for r in rows])),
        "corner_px": float(np.median([r["corner_px"] for r in rows])),
        "n": len(rows),
    }
    for name, lo, hi in (("vis_lt_0.5", 0.0, 0.5), ("vis_ge_0.9", 0.9, 1.01)):
        sel = (vis >= lo) & (vis < hi)
        out[f"add01d_{name}"] = float(hits[sel].mean()) if sel.any() else float("nan")
    return out


def _init_from(model: CornerNet, path: Path) -> None:
    """Copy every tensor of checkpoint `path` whose name and shape match (an earlier attempt,
    perhaps without newer parameters); the rest keep their initialisation."""
    state, _ = read_checkpoint(path)
    own = model.state_dict()
    same = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if not same:
        raise CheckpointError(f"no tensor of checkpoint {path} fits config {model.cfg.name!r}")
    model.load_state_dict(same, strict=False)


def _plot(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    step = np.array([float(r["step"]) for r in rows])
    for key in ("heatmap", "corners", "correspondence"):
        if key in rows[0] and rows[0][key] != "":
            y = np.array([float(r[key]) for r in rows])
            k = max(len(y) // 50, 1)
            ys = np.convolve(y, np.ones(k) / k, mode="valid")
            axes[0 if key != "correspondence" else 1].plot(step[k - 1 :], ys, label=key)
    axes[0].set_yscale("log")
    axes[0].set_title("training loss (smoothed)")
    axes[1].set_title("correspondence InfoNCE")
    for ax in axes[:2]:
        ax.set_xlabel("step")
        ax.legend()
    if (out / "val.csv").exists():
        with open(out / "val.csv") as f:
            vrows = list(csv.DictReader(f))
        if vrows:
            vs = [float(r["step"]) for r in vrows]
            for key in ("add01d", "proj2d5", "add01d_vis_ge_0.9", "add01d_vis_lt_0.5"):
                axes[2].plot(vs, [float(r[key]) for r in vrows], marker="o", label=key)
            ax2 = axes[2].twinx()
            ax2.plot(vs, [float(r["corner_px"]) for r in vrows], "k--", label="corner px")
            ax2.set_ylabel("median corner error (crop px)")
            axes[2].set_title("validation (test seeds, 5 refs)")
            axes[2].legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=80)
    plt.close(fig)


def _val_objects(out: Path, cfg: TrainConfig, synthetic: dict) -> list:
    """The validation objects (test split), generated once into out/cache in-process."""
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    pool = ObjectPool(cache, "test")
    if pool.refresh() < cfg.val_objects:
        # a spawn child, so this process never holds a renderer before workers start
        import multiprocessing as mp

        p = mp.get_context("spawn").Process(
            target=generate_objects,
            args=(cache, "test", 0, cfg.val_objects, 1, cfg.seed + 1, synthetic),
        )
        p.start()
        p.join()
        pool.refresh()
    return pool.objects[: cfg.val_objects]


def _recorded_precision(out: Path) -> tuple[str, str]:
    """(precision, why) of the run in folder `out`, from its config.json; "bf16" for a run
    that recorded none (bf16 autocast was the only precision before it was chosen)."""
    try:
        recorded = json.loads((out / "config.json").read_text())["train"].get("precision")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        recorded = None
    if recorded in PRECISIONS:
        return recorded, "auto: kept from the resumed run; --precision changes it"
    return (
        "bf16",
        "auto: the resumed run recorded none, so bf16 as it trained; --precision changes it",
    )


def run_precision(cfg: TrainConfig, out: Path, resume: bool, device: torch.device) -> tuple:
    """(precision, why) a run trains in: the asked "bf16" / "fp32"; for "auto" the resumed
    run's recorded one, or for a new run `default_precision(device)`."""
    if cfg.precision in PRECISIONS:
        return cfg.precision, "asked"
    if cfg.precision != "auto":
        raise PerceptionError(
            f"precision must be one of auto, {', '.join(PRECISIONS)}, got {cfg.precision!r}"
        )
    if resume:
        return _recorded_precision(out)
    return default_precision(device), f"auto: {default_precision_reason(device)}"


def train(
    net_cfg: CornerNetConfig,
    cfg: TrainConfig,
    out: Path,
    resume: bool = False,
    log=print,  # noqa: ANN001
    until_step: int | None = None,
    init: Path | None = None,
    max_minutes: float | None = None,
) -> dict:
    """Train (or resume) a corner network into folder `out`; returns the last validation.

    until_step: stop (with a checkpoint) at this step, keeping the schedule of cfg.steps, so
    a run can be done in pieces with `resume`. init: start a new run from these weights.
    max_minutes: wall-clock budget from this call on; when it is spent the run validates,
    checkpoints and stops (the schedule of cfg.steps is kept, so `resume` continues it)."""
    from tqdm import tqdm

    deadline = None if max_minutes is None else time.time() + 60.0 * max_minutes

    out = Path(out)
    if out.is_dir():
        finish_checkpoint(out)  # a kill may have cut the last checkpoint's renames short
    torch.set_num_threads(cfg.threads)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    precision, why = run_precision(cfg, out, resume and (out / "last.safetensors").exists(), device)
    synthetic = dict(cfg.synthetic)
    synthetic.setdefault("image_size", net_cfg.image_size)
    synthetic.setdefault("patch_size", net_cfg.patch_size)
    synthetic.setdefault("crop_scale", net_cfg.crop_scale)
    if resume and (out / "last.safetensors").exists():
        model = load_weights(out / "last.safetensors", net_cfg).to(device)
        state = load_progress(out)
    elif resume:
        raise CheckpointError(f"--resume: no checkpoint in {out}; start without --resume")
    else:
        if (out / "last.safetensors").exists():
            raise PerceptionError(f"{out} already holds a run; pass --resume or another --out")
        torch.manual_seed(cfg.seed)
        model = CornerNet(net_cfg)
        if init is not None:
            _init_from(model, Path(init))
        model = model.to(device)
        state = {"step": 0, "wall_s": 0.0, "samples": 0}
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2]
    no_decay = [p for n, p in model.named_parameters() if p.ndim < 2]
    opt = torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": cfg.weight_decay},
            {"params": no_decay, "weight_decay": 0},
        ],
        lr=cfg.lr,
    )
    if resume:
        load_optimizer(opt, out)
    out.mkdir(parents=True, exist_ok=True)  # only now: a refused run leaves no folder behind
    run_config = {"net": asdict(net_cfg), "train": asdict(replace(cfg, precision=precision))}
    write_atomic(out / "config.json", json.dumps(run_config, indent=1, default=str))
    if resume:  # rows logged after the checkpoint are logged again from it
        trim_csv(out / "log.csv", state["step"])
        trim_csv(out / "val.csv", state["step"])
    log(f"precision: {precision} ({why})")
    val_objs = _val_objects(out, cfg, synthetic)
    from perception.training.synthetic import SyntheticConfig
    from sim.camera import intrinsics_from_fovy

    syn = SyntheticConfig(**synthetic)
    image_K = intrinsics_from_fovy(syn.fovy_deg, syn.render_size, syn.render_size)
    workers = start_workers(
        out / "cache", "train", cfg.train_objects, cfg.workers, cfg.seed, synthetic
    )
    pool = ObjectPool(out / "cache", "train")
    while pool.refresh() < min(cfg.min_objects, cfg.train_objects):
        if not any(p.is_alive() for p in workers):
            break
        time.sleep(2.0)
    log(f"training on {device}: {pool.refresh()} objects so far, {len(val_objs)} val objects")
    new_log = not (out / "log.csv").exists()
    log_f = open(out / "log.csv", "a", newline="")
    log_w = csv.writer(log_f)
    if new_log:
        log_w.writerow(
            [
                "step",
                "lr",
                "total",
                "heatmap",
                "corners",
                "correspondence",
                "mode",
                "objects",
                "samples_per_s",
                "wall_s",
            ]
        )
    best = -1.0
    if (out / "val.csv").exists():
        with open(out / "val.csv") as f:
            for r in csv.DictReader(f):
                best = max(best, float(r["add01d"]))
    s = net_cfg.image_size
    last_ckpt = time.time()
    t_start = time.time() - state["wall_s"]
    bar = tqdm(
        total=cfg.steps,
        initial=state["step"],
        file=sys.stderr,
        mininterval=5.0 if sys.stderr.isatty() else 60.0,
        dynamic_ncols=True,
    )
    rate_t, rate_n = time.time(), 0
    result: dict = {}
    step = state["step"]
    stop = cfg.steps if until_step is None else min(until_step, cfg.steps)
    try:
        while step < stop:
            rng = np.random.default_rng([cfg.seed, step])
            if step % 50 == 0:
                pool.refresh()
            min_vis = next((v for until, v in cfg.curriculum if step < until), 0.0)
            k = int(rng.integers(1, cfg.n_refs + 1)) if cfg.vary_refs else None
            batch = make_batch_tensors(
                pool.batch(rng, cfg.batch_size, min_vis, cfg.sparse_ref_prob, k), s, device
            )
            mode = "cross" if rng.random() < cfg.cross_prob else "full"
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            with autocast(device, precision):
                o = model(batch["query"], batch["refs"], batch["ref_heatmaps"], attention=mode)
            terms = corner_losses(o, batch["query_uv"], batch["corr"], cfg.losses)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            rate_n += cfg.batch_size
            state["samples"] += cfg.batch_size
            rate = rate_n / max(time.time() - rate_t, 1e-6)
            if rate_n >= 20 * cfg.batch_size:
                rate_t, rate_n = time.time(), 0
            vals = {k: float(v.detach()) for k, v in terms.items()}
            log_w.writerow(
                [
                    step,
                    f"{lr_at(step - 1, cfg):.3g}",
                    f"{vals['total']:.5f}",
                    f"{vals['heatmap']:.5f}",
                    f"{vals['corners']:.5f}",
                    f"{vals.get('correspondence', float('nan')):.4f}",
                    mode,
                    len(pool.objects),
                    f"{rate:.1f}",
                    f"{time.time() - t_start:.0f}",
                ]
            )
            bar.set_postfix(
                loss=f"{vals['total']:.4f}",
                c=f"{vals['corners'] * s:.1f}px",
                nce=f"{vals.get('correspondence', 0):.2f}",
                sps=f"{rate:.1f}",
                obj=len(pool.objects),
            )
            bar.update(1)
            state.update(step=step, wall_s=time.time() - t_start)
            out_of_time = deadline is not None and time.time() > deadline
            if step % cfg.val_every == 0 or step == cfg.steps or out_of_time:
                result = validate(
                    model,
                    val_objs,
                    attention="full",
                    device=device,
                    image_K=image_K,
                    precision=precision,
                )
                cross = validate(
                    model,
                    val_objs,
                    attention="cross",
                    device=device,
                    image_K=image_K,
                    precision=precision,
                )
                result.update({f"cross_{k}": v for k, v in cross.items() if k != "n"})
                sparse = validate(
                    model,
                    val_objs,
                    attention="full",
                    device=device,
                    image_K=image_K,
                    database=5,  # all five fed, as registration gives them
                    precision=precision,
                )
                result.update({f"sparse_{k}": v for k, v in sparse.items() if k != "n"})
                new_val = not (out / "val.csv").exists()
                with open(out / "val.csv", "a", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=["step", "wall_s", *result])
                    if new_val:
                        w.writeheader()
                    w.writerow({"step": step, "wall_s": round(state["wall_s"]), **result})
                log(f"step {step}: val {json.dumps({k: round(v, 4) for k, v in result.items()})}")
                if result["add01d"] >= best:
                    best = result["add01d"]
                    save_weights(model, out / "best.safetensors.tmp")
                    os.replace(out / "best.safetensors.tmp", out / "best.safetensors")
                log_f.flush()
                _plot(out)
            due = time.time() - last_ckpt > 60 * cfg.ckpt_minutes
            due = due or (cfg.ckpt_every > 0 and step % cfg.ckpt_every == 0)
            if due or step == stop or out_of_time:
                log_f.flush()
                save_checkpoint(out, model, opt, state)
                _plot(out)
                last_ckpt = time.time()
            if out_of_time and step < stop:
                log(f"stopped at step {step} of {cfg.steps}: {max_minutes} minutes spent")
                break
    finally:  # also on an error: the bar's line ends before the message
        bar.close()
        log_f.close()
        for p in workers:
            p.terminate()
    return result
