"""The `boxdreamer` estimator: the corner network dreams the 8 box corners in the query crop,
PnP on them gives the pose (Yu et al., ICCV 2025).

Per object (once, cached in `record.features["boxdreamer"]` by registration, or on first use):
the network's reference tokens, heatmap embeddings and descriptors of every reference view in
the record (the "database" of M farthest-point views). Per query: crop from the detection box,
encode the query, choose K (default 5) references, decode the corner heatmaps, soft-argmax
(the decode the network is trained with), PnP with the crop intrinsics.

The references fed are a neighbourhood of views, as in training (where a query's references
are mostly the views nearest to it, the 5th at a median 66 degrees): the views within
`near_deg` (60) of a viewpoint estimate, nearest first, at most K, at least one. First pass:
around the view whose masked, mean-pooled view embedding is most similar (cosine) to the
query's. Second pass (passes=2, the default): around the first PnP pose; its pose is returned
(the first where the second PnP fails). With a sparse database (registration's 5
farthest-point views, 90 degrees or more apart) that is one or two views; with a dense one,
up to K. near_deg=180 feeds the K most similar, then the K nearest to the first pose.

`estimate(query, record)` as every estimator (`perception.estimators.base`); RGB only: the
query's depth is not used.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from geometry import project
from perception.corner_net import (
    CornerNet,
    CornerNetConfig,
    ReferenceCache,
    load_weights,
)
from perception.crop import CROP_SCALE, crop_image, crop_intrinsics, square_crop
from perception.estimators.base import Estimator, check_query, implausible_pose, stopwatch
from perception.exceptions import CheckpointError, InvalidInputError, RecordError
from perception.heatmap_torch import heatmap_target
from perception.pnp import PnPResult, solve_pnp
from perception.precision import autocast, resolve_precision
from perception.record import ObjectRecord
from perception.reference_choice import nearest_references, select_references
from perception.types import PoseEstimate, Query, ReferenceView

__all__ = [
    "BoxDreamerEstimator",
    "DEFAULT_CHECKPOINT",
    "decode_pose",
    "network_references",
    "zoom_crops",
]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "small.safetensors"
_CACHE_KEYS = ("tokens", "heat", "heat_raw", "desc", "pooled")


def zoom_crops(
    images: np.ndarray, Ks: np.ndarray, size: int, factor: float, interpolation: int
) -> tuple[np.ndarray, np.ndarray]:
    """Crops images [N, s, s(, C)] with intrinsics Ks [N, 3, 3] resampled to `size` and
    zoomed about their centre by `factor` (< 1 zooms out; the new border is zero): [N, size,
    size(, C)] and the new intrinsics [N, 3, 3]."""
    s_in = images.shape[1]
    f = size / s_in * factor
    t = 0.5 * (size - 1) - f * 0.5 * (s_in - 1)
    A = np.array([[f, 0.0, t], [0.0, f, t], [0.0, 0.0, 1.0]])
    is_bool = images.dtype == np.bool_
    src = images.astype(np.uint8) if is_bool else images
    out = np.stack(
        [cv2.warpAffine(im, A[:2], (size, size), flags=interpolation, borderValue=0) for im in src]
    )
    if out.ndim < images.ndim:
        out = out[..., None]
    return (out.astype(bool) if is_bool else out), A @ Ks


def network_references(
    crops: np.ndarray,
    masks: np.ndarray,
    Ks: np.ndarray,
    T_cam_obj: np.ndarray,
    corners: np.ndarray,
    cfg: CornerNetConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Registration's reference crops (square, CROP_SCALE x the mask box, any size) turned
    into the network's: size cfg.image_size, zoomed out to cfg.crop_scale x the box (the new
    border is black), so corners outside the registration crop still show in the heatmaps.

    crops [N, s, s, 3] uint8, masks [N, s, s] bool, Ks [N, 3, 3], T_cam_obj [N, 4, 4],
    corners [8, 3] (object frame) -> crops [N, S, S, 3], masks [N, S, S], Ks [N, 3, 3],
    corner pixels uv [N, 8, 2].
    """
    size, factor = cfg.image_size, CROP_SCALE / cfg.crop_scale
    interp = cv2.INTER_AREA if size * factor < crops.shape[1] else cv2.INTER_LINEAR
    out, Ks_new = zoom_crops(crops, Ks, size, factor, interp)
    m, _ = zoom_crops(masks, Ks, size, factor, cv2.INTER_NEAREST)
    uv = np.stack([project(K, T, corners) for K, T in zip(Ks_new, T_cam_obj, strict=True)])
    return out, m, Ks_new, uv


def decode_pose(
    model: CornerNet,
    feats: torch.Tensor,
    desc: torch.Tensor,
    cache: ReferenceCache,
    ref_T_cam_obj: np.ndarray,
    ranked: torch.Tensor,
    corners: np.ndarray,
    K_crop: np.ndarray,
    *,
    n_refs: int,
    near_deg: float,
    passes: int,
    attention: str | None,
    timings: dict[str, float] | None = None,
) -> tuple[torch.Tensor, np.ndarray, PnPResult]:
    """The references chosen and decoded, and PnP, for one query (see the module docstring):
    heatmaps [1, 8, S, S], corners uv [8, 2] (crop pixels) and the PnP result of the pass
    kept. feats, desc: the query's encoding [1, ...]; cache: the record's references, whose
    poses are ref_T_cam_obj [M, 4, 4]; ranked: reference indices, most similar first;
    corners [8, 3] of the box; K_crop the query crop's intrinsics. Runs under the caller's
    autocast; timings gets "decoder", "pnp", and "decoder_2", "pnp_2" when a second pass runs.
    """
    timings = {} if timings is None else timings
    center = corners.mean(0)

    def run(idx: torch.Tensor, suffix: str) -> tuple[torch.Tensor, np.ndarray, PnPResult]:
        with stopwatch(timings, "decoder" + suffix):
            heat, uv = model.decode(feats, desc, cache.select(idx), attention)
        uv = uv[0].float().cpu().numpy().astype(np.float64)
        with stopwatch(timings, "pnp" + suffix):
            return heat, uv, solve_pnp(corners, uv, K_crop)

    idx = ranked[:n_refs]
    if near_deg < 180.0:
        anchor = ref_T_cam_obj[int(ranked[0])]
        idx = nearest_references(ref_T_cam_obj, anchor, center, n_refs, near_deg)
    heat, uv, res = run(idx, "")
    if passes == 2 and res.ok:
        idx = nearest_references(ref_T_cam_obj, res.T_cam_obj, center, n_refs, near_deg)
        second = run(idx, "_2")
        if second[2].ok:
            heat, uv, res = second
    return heat, uv, res


class BoxDreamerEstimator(Estimator):
    """Corner-network pose estimator (see the module docstring).

    checkpoint: a safetensors file from `boxgrasp train` (default: the shipped `small`); n_refs:
    references fed to the network (K); attention: "cross" (default: query tokens attend to the
    cached reference tokens) or "full" (self-attention over all tokens, the published form and
    the training mode; None: the checkpoint's); precision "auto" (default:
    `default_precision()`, fp32 unless the CPU has native bf16), "fp32" or "bf16" (the training
    precision); passes: 1 (references by similarity only) or 2 (then again around the first
    pose's viewpoint); near_deg: the neighbourhood of views fed (see the module docstring). The
    defaults are the fastest of the four attention x precision variants on a CPU, and as
    accurate as the others (model card, "Speed"; measured on CPUs without native bf16, where
    "auto" is fp32; bf16 autocast is about ten times slower there).
    """

    name = "boxdreamer"

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        n_refs: int = 5,
        attention: str | None = "cross",
        model: CornerNet | None = None,
        precision: str = "auto",
        passes: int = 2,
        near_deg: float = 60.0,
    ) -> None:
        precision = resolve_precision(precision)  # InvalidInputError naming the choices
        if passes not in (1, 2):
            raise InvalidInputError(f"passes must be 1 or 2, got {passes!r}")
        if not 0.0 < near_deg <= 180.0:  # also refuses NaN
            raise InvalidInputError(f"near_deg must be in (0, 180] degrees, got {near_deg!r}")
        self.passes, self.near_deg = passes, float(near_deg)
        self.precision = precision
        if n_refs < 1:
            raise InvalidInputError(f"n_refs must be >= 1, got {n_refs}")
        path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        if model is None:
            if not path.is_file():
                raise CheckpointError(
                    f"corner-network checkpoint {path} is missing; reinstall boxgrasp or pass "
                    "checkpoint= a file written by `boxgrasp train`"
                )
            model = load_weights(path)
            self.checkpoint_id = hashlib.sha1(path.read_bytes()).hexdigest()[:16]
        else:
            self.checkpoint_id = f"model-{id(model)}"
        self.model = model.eval()
        self.n_refs = n_refs
        self.attention = attention or model.cfg.attention
        self._memo: dict[int, tuple[ObjectRecord, ReferenceCache]] = {}

    # -- per object ----------------------------------------------------------------------

    @torch.no_grad()
    def _compute_cache(self, record: ObjectRecord) -> ReferenceCache:
        cfg = self.model.cfg
        s = cfg.image_size
        crops, masks, _, uv = network_references(
            record.crops, record.masks, record.K_crops, record.T_cam_obj, record.box.corners(), cfg
        )
        heat = heatmap_target(torch.from_numpy(uv).float(), s)
        return self.model.reference_cache(torch.from_numpy(crops), heat, torch.from_numpy(masks))

    def prepare(self, views: list[ReferenceView], record: ObjectRecord) -> dict[str, np.ndarray]:
        """Reference features of every view in `record`, to cache in the record."""
        cache = self._compute_cache(record)
        out = {k: getattr(cache, k).float().numpy() for k in _CACHE_KEYS}
        out["checkpoint_id"] = np.array(self.checkpoint_id)
        return out

    def load(self, record: ObjectRecord) -> None:
        """Encode the record's references now (`reference_cache`), not in its first estimate."""
        self.reference_cache(record)

    def reference_cache(self, record: ObjectRecord) -> ReferenceCache:
        """The record's reference cache: from `record.features` when it was made with this
        checkpoint, else computed now (and remembered for this record object)."""
        memo = self._memo.get(id(record))
        if memo is not None and memo[0] is record:
            return memo[1]
        feats = record.features.get(self.name, {})
        if feats and str(feats.get("checkpoint_id", "")) == self.checkpoint_id:
            bad = [k for k in _CACHE_KEYS if np.shape(feats.get(k))[:1] != (record.n_views,)]
            if bad:
                raise RecordError(
                    f"record {record.name!r} has missing or damaged boxdreamer features {bad} "
                    f"(each needs one row per reference view, {record.n_views}); register it "
                    "again with features=('boxdreamer',)"
                )
            arrays = {k: torch.from_numpy(np.asarray(feats[k])) for k in _CACHE_KEYS}
            cache = ReferenceCache(**arrays)
        else:
            cache = self._compute_cache(record)
        if self.attention == "cross" and cache.layers is None:
            with torch.no_grad(), autocast("cpu", self.precision):
                cache.layers = torch.stack(self.model._reference_stream(cache.tokens))
        if len(self._memo) > 64:
            self._memo.clear()
        self._memo[id(record)] = (record, cache)
        return cache

    # -- per query -----------------------------------------------------------------------

    @torch.no_grad()
    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """Pose of the query's detected object (see the module docstring). timings_ms has
        "crop", "references" (cache lookup / first-use computation), "encoder", "decoder",
        "pnp", "decoder_2" and "pnp_2" (the second pass, when it ran), "total"."""
        t0 = time.perf_counter()
        check_query(query, record)
        rgb, K, detection = query.rgb, query.K, query.detection
        timings: dict[str, float] = {}
        s = self.model.cfg.image_size
        with stopwatch(timings, "crop"):
            crop = square_crop(detection.box_xyxy, s, self.model.cfg.crop_scale)
            q = crop_image(rgb, crop)
            K_crop = crop_intrinsics(K, crop)
            mask = None
            if detection.mask is not None:
                mask = torch.from_numpy(crop_image(detection.mask, crop, cv2.INTER_NEAREST))[None]
        with stopwatch(timings, "references"):
            cache = self.reference_cache(record)
        with stopwatch(timings, "encoder"), autocast("cpu", self.precision):
            feats, desc = self.model.encode(torch.from_numpy(q)[None])
            pooled = self.model.view_embedding(feats, desc, mask)
        with autocast("cpu", self.precision):
            ranked = select_references(cache.pooled, pooled[0], len(cache.pooled))
            heat, uv_crop, res = decode_pose(
                self.model, feats, desc, cache, record.T_cam_obj, ranked, record.box.corners(),
                K_crop, n_refs=self.n_refs, near_deg=self.near_deg, passes=self.passes,
                attention=self.attention, timings=timings,
            )  # fmt: skip
        corners_uv = crop.to_image(uv_crop)
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        if not res.ok:
            return PoseEstimate.failed(
                f"PnP on the dreamed corners: {res.failure}", timings, corners_uv
            )
        reason = implausible_pose(res.T_cam_obj, K, detection, record)
        if reason is not None:
            return PoseEstimate.failed(reason, timings, corners_uv)
        peak = ((heat[0].flatten(1).amax(1) + 1.0) / 2.0).mean().item()
        confidence = float(np.clip(peak * np.exp(-res.reproj_error_px / s * 10.0), 0.0, 1.0))
        return PoseEstimate(res.T_cam_obj, confidence, corners_uv, timings)
