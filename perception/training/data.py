"""A disk cache of synthetic samples, filled by spawn worker processes, read by the trainer.

Each object's samples are one `.npz` file (`ObjectSamples` fields) in the cache folder, named
by split and object index, so a run that is stopped and resumed keeps what was generated and
generation can go on while training reads. Workers use the spawn start method and make their
renderer inside the worker (never fork after a renderer exists).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from geometry import check_int, farthest_point_indices, project, viewing_directions
from perception.exceptions import InvalidInputError, PerceptionError

__all__ = [
    "check_counts",
    "sparse_references",
    "neighbourhood_references",
    "save_samples",
    "load_samples",
    "ObjectPool",
    "start_workers",
    "generate_objects",
]


def save_samples(path: Path, samples) -> None:  # noqa: ANN001 (ObjectSamples, imported lazily)
    """Write one object's `ObjectSamples` to `path` (.npz, uncompressed), atomically."""
    fields = {f.name: np.asarray(getattr(samples, f.name)) for f in dataclasses.fields(samples)}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **fields)
    os.replace(tmp, path)


def load_samples(path: Path):  # noqa: ANN201
    """Read an `ObjectSamples` written by `save_samples`."""
    from perception.training.synthetic import ObjectSamples

    with np.load(path) as f:
        kw = {k: f[k] for k in f.files}
    kw["diameter"] = float(kw["diameter"])
    kw["symmetric"] = bool(kw["symmetric"])
    return ObjectSamples(**kw)


def generate_objects(
    cache: Path, split: str, start: int, stop: int, step: int, seed: int, cfg_dict: dict
) -> None:
    """Worker body: render objects start, start + step, ... < stop of `split` into `cache`.

    Object i uses rng seed (seed, i, split) and the run's occluders (`occluder_bank` of seed
    (seed, 999, split)), so its samples do not depend on how many workers made the data, nor
    on which objects a worker made before (a run killed while generating and resumed makes
    the same objects). Existing files are skipped (resume).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["LP_NUM_THREADS"] = "1"
    from perception.training.synthetic import (
        SyntheticConfig,
        occluder_bank,
        render_object_samples,
        sample_training_object,
    )

    cache.mkdir(parents=True, exist_ok=True)
    todo = [i for i in range(start, stop, step) if not (cache / f"{split}_{i:06d}.npz").exists()]
    if not todo:
        return
    cfg = SyntheticConfig(**cfg_dict)
    split_id = 0 if split == "train" else 1
    bank = occluder_bank(cfg, np.random.default_rng([seed, 999, split_id]), split)
    for i in todo:
        path = cache / f"{split}_{i:06d}.npz"
        rng = np.random.default_rng([seed, i, split_id])
        asset = sample_training_object(rng, split)
        # A copy: the object's own cut-outs may occlude its queries, never a later object's.
        samples = render_object_samples(asset, cfg, rng, bank.copy(), augment=split == "train")
        if samples is not None:
            save_samples(path, samples)


def start_workers(
    cache: Path, split: str, n_objects: int, workers: int, seed: int, cfg_dict: dict
) -> list[mp.Process]:
    """Start `workers` spawn processes that fill `cache` with `n_objects` objects of
    `split`; returns them (daemonic: they end with the trainer)."""
    cache.mkdir(parents=True, exist_ok=True)
    ctx = mp.get_context("spawn")
    procs = []
    for w in range(workers):
        p = ctx.Process(
            target=generate_objects,
            args=(cache, split, w, n_objects, workers, seed, cfg_dict),
            daemon=True,
        )
        p.start()
        procs.append(p)
    return procs


class ObjectPool:
    """The objects of one split found in a cache folder, held in memory; `refresh()` picks up
    files the workers wrote since (at most `limit` objects in all, None: no limit)."""

    def __init__(self, cache: Path, split: str, limit: int | None = None) -> None:
        self.cache, self.split, self.limit = Path(cache), split, limit
        self.objects: list = []
        self._seen: set[str] = set()

    def refresh(self) -> int:
        """Load new files; returns the number of objects held."""
        for path in sorted(self.cache.glob(f"{self.split}_*.npz")):
            if self.limit is not None and len(self.objects) >= self.limit:
                break
            if path.name in self._seen or path.name.endswith(".tmp.npz"):
                continue
            try:
                self.objects.append(load_samples(path))
            except (OSError, ValueError, KeyError) as exc:
                raise PerceptionError(f"cache file {path} is damaged ({exc}); delete it") from exc
            self._seen.add(path.name)
        return len(self.objects)

    @property
    def n_queries(self) -> int:
        """Number of query samples held."""
        return sum(len(o.query_rgb) for o in self.objects)

    def batch(
        self,
        rng: np.random.Generator,
        size: int,
        min_visible: float = 0.0,
        sparse_prob: float = 0.0,
        n_refs: int | None = None,
    ) -> dict[str, np.ndarray]:
        """A random batch of `size` queries with their references: query [B, S, S, 3],
        refs [B, K, S, S, 3], query_uv [B, 8, 2], ref_uv [B, K, 8, 2], corr [B, P, K].

        min_visible: draw only queries at least this visible (the curriculum), where the
        object has any. sparse_prob: the share of queries given a sparse reference set, as
        registration gives one (`sparse_references`), instead of the views stored with it
        (mostly the nearest to the query). n_refs: feed this many references, chosen as the
        estimator chooses them (`neighbourhood_references`, of a sparse database for the
        `sparse_prob` share), instead of the stored ones."""
        if not self.objects:
            raise PerceptionError(f"no {self.split} samples in {self.cache} yet")
        out: dict[str, list] = {k: [] for k in ("query", "refs", "query_uv", "ref_uv", "corr")}
        for _ in range(size):
            o = self.objects[int(rng.integers(len(self.objects)))]
            easy = np.flatnonzero(o.visible >= min_visible)
            q = int(rng.choice(easy)) if len(easy) else int(rng.integers(len(o.query_rgb)))
            sparse = sparse_prob > 0 and rng.random() < sparse_prob
            if n_refs is not None:
                idx, ref_uv, corr = neighbourhood_references(o, q, rng, n_refs, sparse)
            elif sparse:
                idx, ref_uv, corr = sparse_references(o, q, rng)
            else:
                idx, ref_uv, corr = o.ref_idx[q], o.ref_uv[q], o.corr[q]
            perm = rng.permutation(len(idx))  # the network must not rely on order
            out["query"].append(o.query_rgb[q])
            out["refs"].append(o.ref_rgb[idx[perm]])
            out["query_uv"].append(o.query_uv[q])
            out["ref_uv"].append(ref_uv[perm])
            out["corr"].append(corr[:, perm])
        return {k: np.stack(v) for k, v in out.items()}


def sparse_references(o, q: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:  # noqa: ANN001
    """A sparse reference set for query q of ObjectSamples o, as registration makes one: K of
    the object's database views by farthest-point sampling of their viewing directions from
    a random start, whatever the query's viewpoint. Returns the view indices [K], their corner
    pixels [K, 8, 2] (of the query's box) and patch correspondences [P, K], which are known
    only for views stored with the query (-1 elsewhere: no correspondence term there)."""
    dirs = viewing_directions(o.ref_T, o.corners_obj[q].mean(0))
    idx = farthest_point_indices(dirs, o.ref_idx.shape[1], int(rng.integers(len(dirs))))
    return (idx, *_reference_targets(o, q, idx))


def neighbourhood_references(
    o,  # noqa: ANN001 (ObjectSamples)
    q: int,
    rng: np.random.Generator,
    k: int,
    sparse: bool,
    anchor_noise_deg: float = 20.0,
    wrong_anchor_prob: float = 0.2,
) -> tuple[np.ndarray, ...]:
    """The k references the estimator would feed for query q of ObjectSamples o: the database
    views nearest in viewing direction to a viewpoint estimate, nearest first. The database is
    all the object's views, or (sparse) as many as are stored per query by farthest-point
    sampling, as registration gives; the estimate is the query's true direction turned by
    |N(0, anchor_noise_deg)| degrees, or for `wrong_anchor_prob` of queries a random database
    view (a first guess that retrieval got wrong). Returns what `sparse_references` does."""
    center = o.corners_obj[q].mean(0)
    dirs = viewing_directions(o.ref_T, center)
    if sparse:
        database = farthest_point_indices(dirs, o.ref_idx.shape[1], int(rng.integers(len(dirs))))
    else:
        database = np.arange(len(dirs))
    if rng.random() < wrong_anchor_prob:
        anchor = dirs[int(rng.choice(database))]
    else:
        anchor = _turn(viewing_directions(o.query_T[q], center)[0], anchor_noise_deg, rng)
    order = np.argsort(-(dirs[database] @ anchor), kind="stable")[: min(k, len(database))]
    return (database[order], *_reference_targets(o, q, database[order]))


def _turn(u: np.ndarray, sigma_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vector u [3] turned by |N(0, sigma_deg)| degrees towards a random direction."""
    w = rng.normal(size=3)
    w -= (w @ u) * u
    w /= np.linalg.norm(w)
    a = np.radians(abs(rng.normal(0.0, sigma_deg)))
    return np.cos(a) * u + np.sin(a) * w


def _reference_targets(o, q: int, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Corner pixels [K, 8, 2] of query q's box in database views idx [K], and the patch
    correspondences [P, K] from the query, known only for views stored with it (-1 elsewhere)."""
    corners = o.corners_obj[q]
    ref_uv = np.stack([project(o.ref_K[j], o.ref_T[j], corners) for j in idx])
    corr = np.full((o.corr.shape[1], len(idx)), -1, dtype=o.corr.dtype)
    stored = {int(j): c for c, j in enumerate(o.ref_idx[q])}
    for c, j in enumerate(idx):
        if int(j) in stored:
            corr[:, c] = o.corr[q][:, stored[int(j)]]
    return ref_uv.astype(o.ref_uv.dtype), corr


def check_counts(**counts: int | None) -> None:
    """Raise InvalidInputError naming the first command-line count that is not an integer >= 1
    (None: not given; `geometry.check_int`); keyword objects_per_step stands for
    --objects-per-step. The training command lines share it."""
    for name, value in counts.items():
        if value is not None:
            check_int(value, f"--{name.replace('_', '-')}", 1, error=InvalidInputError)
