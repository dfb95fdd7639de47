"""The corner network: BoxDreamer's box-corner "dreaming" transformer, at CPU scale.

Reading guide (Yu et al., ICCV 2025, Sec. 3.2; docs/architecture.md "The corner network"):

    views [B, V, 3, S, S] --ConvEncoder--> patch features [B, V, P, D] (+ descriptors [.., C])
    reference tokens = features + Linear(patchified 8-channel corner heatmap) + 2D sin-cos pos
    query tokens     = features + one learned token + 2D sin-cos pos
                       (+ correspondence transfer: the heatmap embeddings of the reference
                        patches most similar to each query patch, see `decode`)
    decoder: pre-LN blocks with QK-norm, either
        "full":  self-attention over all (N + 1) x P tokens (the published model), or
        "cross": reference tokens attend within their own view only (so every layer of them is
                 cached once per object), query tokens attend to [query; references]
    head: Linear(D -> p x p x 8), unpatchify, + gain x transferred reference heatmaps (the
          prior), 2 sigmoid - 1  -> heatmaps [B, 8, S, S] in [-1, 1]

No pretrained backbone is available here, so the image encoder is trained with the decoder.
The descriptors are trained by an auxiliary InfoNCE loss on ground-truth patch correspondences
(perception.training.losses): the signal DINOv2 gives the published model for free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from perception.checkpoint import (
    check_config_matches,
    check_state_matches,
    config_from_meta,
    read_checkpoint,
    write_checkpoint,
)
from perception.exceptions import CheckpointError, InvalidInputError
from perception.heatmap_torch import soft_argmax

__all__ = [
    "CornerNetConfig",
    "CornerNet",
    "CornerNetOutput",
    "ReferenceCache",
    "CONFIGS",
    "pool_descriptors",
    "mask_weights",
    "RetrievalHead",
    "SOFT_ARGMAX_TEMPERATURE",
    "save_weights",
    "load_weights",
]

N_CORNERS = 8
ATTENTION_MODES = ("full", "cross")
SOFT_ARGMAX_TEMPERATURE = 0.1  # on [-1, 1] maps: the decode used in training and at inference


@dataclass(frozen=True)
class CornerNetConfig:
    """Every size of the corner network. `image_size` must be a multiple of `patch_size`."""

    name: str = "small"
    image_size: int = 96
    crop_scale: float = 1.5
    patch_size: int = 16
    dim: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 2.0
    stem_channels: tuple[int, ...] = (48, 96)
    # ConvNeXt-style blocks per encoder resolution: at stride 4, after each further stem
    # stage, and on the token grid (len(stem_channels) + 1 entries; all 0 = none)
    mix_blocks: tuple[int, ...] = (0, 0, 0)
    desc_dim: int = 64
    heat_pool: int = 4
    attention: str = "full"
    transfer: bool = True
    retrieval_dim: int = 0  # > 0: a view-retrieval head chooses the references (0: pooled desc)

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise InvalidInputError(
                f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}"
            )
        if self.patch_size != 4 * 2 ** len(self.stem_channels):
            raise InvalidInputError(
                f"patch_size {self.patch_size} must be 4 * 2^len(stem_channels) = "
                f"{4 * 2 ** len(self.stem_channels)} (see ConvEncoder)"
            )
        if len(self.mix_blocks) != len(self.stem_channels) + 1 or min(self.mix_blocks) < 0:
            raise InvalidInputError(
                f"mix_blocks {self.mix_blocks} needs {len(self.stem_channels) + 1} counts >= 0, "
                "one per encoder resolution (stride 4, each stem stage, the token grid)"
            )
        if self.attention not in ATTENTION_MODES:
            raise InvalidInputError(
                f"attention must be one of {ATTENTION_MODES}, got {self.attention!r}"
            )
        if self.patch_size % self.heat_pool:
            raise InvalidInputError(
                f"heat_pool {self.heat_pool} must divide patch_size {self.patch_size}"
            )
        if self.dim % self.heads:
            raise InvalidInputError(f"dim {self.dim} must be divisible by heads {self.heads}")

    @property
    def grid(self) -> int:
        """Patches per side of a view."""
        return self.image_size // self.patch_size

    @property
    def tokens_per_view(self) -> int:
        """Patches (tokens) per view, P."""
        return self.grid**2


CONFIGS: dict[str, CornerNetConfig] = {
    "tiny": CornerNetConfig(
        name="tiny", image_size=64, patch_size=16, dim=64, depth=2, heads=2, desc_dim=32
    ),
    "small": CornerNetConfig(retrieval_dim=64),
    "base": CornerNetConfig(
        name="base",
        image_size=128,
        patch_size=16,
        dim=256,
        depth=8,
        heads=8,
        mlp_ratio=4.0,
        stem_channels=(64, 128),
        desc_dim=128,
    ),
}


def sincos_position_embedding(grid: int, dim: int) -> torch.Tensor:
    """Fixed 2D sin-cos position embedding [grid * grid, dim] (MAE's), row-major patches."""
    if dim % 4:
        raise InvalidInputError(f"position embedding dim must be a multiple of 4, got {dim}")
    omega = 1.0 / (10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim // 4)))
    ys, xs = torch.meshgrid(
        torch.arange(grid, dtype=torch.float64),
        torch.arange(grid, dtype=torch.float64),
        indexing="ij",
    )
    parts = []
    for coord in (xs.reshape(-1), ys.reshape(-1)):
        angle = coord[:, None] * omega[None]
        parts += [torch.sin(angle), torch.cos(angle)]
    return torch.cat(parts, dim=1).float()


def patchify(x: torch.Tensor, p: int) -> torch.Tensor:
    """[B, C, S, S] -> [B, (S/p)^2, p*p*C], row-major patches, (py, px, c) inside a patch."""
    b, c, h, w = x.shape
    x = x.reshape(b, c, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def unpatchify(x: torch.Tensor, p: int, c: int) -> torch.Tensor:
    """[B, G*G, p*p*C] -> [B, C, G*p, G*p], the inverse of `patchify`."""
    b, n, _ = x.shape
    g = math.isqrt(n)
    x = x.reshape(b, g, g, p, p, c).permute(0, 5, 1, 3, 2, 4)
    return x.reshape(b, c, g * p, g * p)


class ConvEncoder(nn.Module):
    """Image -> patch features. A stride-4 patchifying conv to stem_channels[0], then per
    further stage a stride-2 conv and a residual 3x3 conv, then a stride-2 conv to `dim`:
    total stride 4 * 2^len(stem_channels) = patch_size. Cheap on purpose: training encodes
    every view of every sample (for `small` on 2 CPU cores about 40 % of a step: 0.09 s of
    0.24 s, forward and backward). `cfg.mix_blocks` adds ConvNeXt blocks
    (7x7 depthwise, pointwise MLP) at each resolution; their last layer starts at zero, so
    added to trained weights (`boxgrasp train --init`) they start as the identity."""

    def __init__(self, cfg: CornerNetConfig) -> None:
        super().__init__()
        c0 = cfg.stem_channels[0]
        layers: list[nn.Module] = [nn.Conv2d(3, c0, 4, stride=4), nn.GroupNorm(1, c0), nn.GELU()]
        for c_in, c in zip(cfg.stem_channels[:-1], cfg.stem_channels[1:], strict=True):
            layers += [nn.Conv2d(c_in, c, 2, stride=2), nn.GroupNorm(1, c), nn.GELU()]
            layers.append(_ResidualConv(c))
        self.stem = nn.Sequential(*layers)
        self.to_tokens = nn.Conv2d(cfg.stem_channels[-1], cfg.dim, 2, stride=2)
        self.norm = nn.LayerNorm(cfg.dim)
        # the stem's layers at each resolution: the stride-4 conv, then 4 layers per stage
        self._stages = [(0, 3)] + [
            (3 + 4 * i, 7 + 4 * i) for i in range(len(cfg.stem_channels) - 1)
        ]
        widths = (*cfg.stem_channels, cfg.dim)
        self.mix = nn.ModuleList(
            nn.Sequential(*(_MixBlock(c) for _ in range(n)))
            for c, n in zip(widths, cfg.mix_blocks, strict=True)
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images [B, 3, S, S] normalised floats -> features [B, P, D]."""
        x = images
        for (start, stop), mix in zip(self._stages, self.mix[:-1], strict=True):
            x = mix(self.stem[start:stop](x))
        x = self.mix[-1](self.to_tokens(x))
        return self.norm(x.flatten(2).transpose(1, 2))


class _ResidualConv(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, padding=1)
        self.norm = nn.GroupNorm(1, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C, H, W] -> [B, C, H, W]."""
        return x + F.gelu(self.norm(self.conv(x)))


class _MixBlock(nn.Module):
    """ConvNeXt block: x + pw(gelu(pw(norm(dw7x7(x))))), the MLP 2x wide, last layer zero."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.dw = nn.Conv2d(c, c, 7, padding=3, groups=c)
        self.norm = nn.GroupNorm(1, c)
        self.up = nn.Conv2d(c, 2 * c, 1)
        self.down = nn.Conv2d(2 * c, c, 1)
        nn.init.zeros_(self.down.weight)
        nn.init.zeros_(self.down.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C, H, W] -> [B, C, H, W]."""
        return x + self.down(F.gelu(self.up(self.norm(self.dw(x)))))


class Attention(nn.Module):
    """Multi-head attention with QK-norm (LayerNorm on queries and keys per head)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim)
        self.k_norm = nn.LayerNorm(self.head_dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, T, D] attends to context [B, T', D] (None: to itself) -> [B, T, D]."""
        b, t, d = x.shape
        src = x if context is None else context
        q = self.q(x).reshape(b, t, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(src).reshape(b, src.shape[1], 2, self.heads, self.head_dim).unbind(2)
        q, k = self.q_norm(q), self.k_norm(k.transpose(1, 2))
        y = F.scaled_dot_product_attention(q, k, v.transpose(1, 2))
        return self.out(y.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(LN x [, LN context]), then x + MLP(LN x)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, T, D], context [B, T', D] or None -> [B, T, D]."""
        h = self.norm1(x)
        ctx = h if context is None else torch.cat([h, self.norm1(context)], dim=1)
        x = x + self.attn(h, ctx)
        return x + self.mlp(self.norm2(x))


class RetrievalHead(nn.Module):
    """Masked patch features -> a unit view embedding whose cosine ranks references by how
    close their viewpoint is to the query's (trained by `perception.training.retrieval`).

    Unlike a mean over patches it keeps the layout: each token is projected to 32 channels,
    background patches are zeroed by the mask, and the 6 x 6 x 32 grid goes through an MLP."""

    def __init__(self, cfg: CornerNetConfig) -> None:
        super().__init__()
        self.reduce = nn.Linear(cfg.dim, 32)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.tokens_per_view * 32, 256), nn.GELU(), nn.Linear(256, cfg.retrieval_dim)
        )

    def forward(self, feats: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """feats [B, P, D], weights [B, P] (patch fraction inside the mask) -> unit [B, R]."""
        x = self.reduce(feats.float()) * weights[..., None].to(feats.device, torch.float32)
        return F.normalize(self.mlp(x.flatten(1)), dim=-1)


@dataclass
class ReferenceCache:
    """What the network needs of N reference views, computed once per object.

    tokens [N, P, D]: encoder features + heatmap embedding + positions (the decoder input);
    heat [N, P, D]: the heatmap embeddings alone (for the correspondence transfer);
    heat_raw [N, P, 8 (p / heat_pool)^2]: the pooled heatmaps, patchified (for the prior);
    desc [N, P, C]: unit patch descriptors; pooled [N, C']: the view embeddings that choose
    references (`CornerNet.view_embedding`); layers [depth, N, P, D] or None: the reference
    tokens entering each block in "cross" mode (per view, so any subset of views can be taken).
    """

    tokens: torch.Tensor
    heat: torch.Tensor
    heat_raw: torch.Tensor
    desc: torch.Tensor
    pooled: torch.Tensor
    layers: torch.Tensor | None = None

    def select(self, idx: torch.Tensor | list[int]) -> ReferenceCache:
        """The cache of the views `idx` [K], in that order."""
        idx = torch.as_tensor(idx, dtype=torch.long)
        return ReferenceCache(
            tokens=self.tokens[idx],
            heat=self.heat[idx],
            heat_raw=self.heat_raw[idx],
            desc=self.desc[idx],
            pooled=self.pooled[idx],
            layers=None if self.layers is None else self.layers[:, idx],
        )


@dataclass
class CornerNetOutput:
    """heatmaps [B, 8, S, S] in [-1, 1]; corners [B, 8, 2] crop pixels (soft-argmax);
    query_desc [B, P, C] and ref_desc [B, N, P, C] unit descriptors (for the auxiliary loss)."""

    heatmaps: torch.Tensor
    corners: torch.Tensor
    query_desc: torch.Tensor
    ref_desc: torch.Tensor | None


class CornerNet(nn.Module):
    """BoxDreamer corner network (see the module docstring for the data flow)."""

    def __init__(self, cfg: CornerNetConfig = CONFIGS["small"]) -> None:
        super().__init__()
        self.cfg = cfg
        p = cfg.patch_size
        self.encoder = ConvEncoder(cfg)
        self.to_desc = nn.Linear(cfg.dim, cfg.desc_dim)
        self.heat_embed = nn.Linear(N_CORNERS * (p // cfg.heat_pool) ** 2, cfg.dim)
        self.query_token = nn.Parameter(torch.zeros(cfg.dim))
        self.transfer_scale = nn.Parameter(torch.tensor(10.0))
        self.prior_gain = nn.Parameter(torch.tensor(3.0))
        self.register_buffer("pos", sincos_position_embedding(cfg.grid, cfg.dim), persistent=False)
        self.blocks = nn.ModuleList(
            Block(cfg.dim, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.dim)
        self.head = nn.Linear(cfg.dim, p * p * N_CORNERS)
        self.retrieval = RetrievalHead(cfg) if cfg.retrieval_dim > 0 else None
        nn.init.normal_(self.query_token, std=0.02)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    # -- pieces, usable one by one (the estimator caches references) ---------------------

    @staticmethod
    def preprocess(images: torch.Tensor) -> torch.Tensor:
        """uint8 [..., S, S, 3] RGB -> normalised float [..., 3, S, S]."""
        x = images.movedim(-1, -3).float()
        return (x / 255.0 - 0.5) / 0.25

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images uint8 [B, S, S, 3] -> features [B, P, D], unit descriptors [B, P, C]."""
        s = self.cfg.image_size
        if images.shape[-3:] != (s, s, 3):
            raise InvalidInputError(
                f"images must be [..., {s}, {s}, 3] uint8 crops, got {tuple(images.shape)}"
            )
        feats = self.encoder(self.preprocess(images))
        return feats, F.normalize(self.to_desc(feats).float(), dim=-1)

    def pool_heatmaps(self, heatmaps: torch.Tensor) -> torch.Tensor:
        """Reference heatmaps [B, 8, S, S] in [-1, 1] -> pooled patches [B, P, 8 (p/k)^2].

        The maps are smooth, so they are average-pooled by k = `heat_pool` before
        patchifying: 16x less work than the full-resolution Linear, for the same information."""
        k = self.cfg.heat_pool
        pooled = F.avg_pool2d(heatmaps, k) if k > 1 else heatmaps
        return patchify(pooled, self.cfg.patch_size // k)

    def reference_cache(
        self,
        images: torch.Tensor,
        heatmaps: torch.Tensor,
        masks: torch.Tensor | None = None,
    ) -> ReferenceCache:
        """Cache of N views of one object: images uint8 [N, S, S, 3], heatmaps [N, 8, S, S] in
        [-1, 1], masks bool [N, S, S] (None: whole crop) for the pooled descriptors."""
        feats, desc = self.encode(images)
        heat_raw = self.pool_heatmaps(heatmaps)
        heat = self.heat_embed(heat_raw)
        tokens = feats + heat + self.pos
        pooled = self.view_embedding(feats, desc, masks)
        layers = None
        if self.cfg.attention == "cross":
            layers = torch.stack(self._reference_stream(tokens))
        return ReferenceCache(tokens, heat, heat_raw, desc, pooled, layers)

    def view_embedding(
        self, feats: torch.Tensor, desc: torch.Tensor, masks: torch.Tensor | None
    ) -> torch.Tensor:
        """The unit embedding [B, C'] whose cosine chooses references: the retrieval head's
        when the config has one, else the masked mean of the descriptors desc [B, P, C].
        feats [B, P, D]; masks bool [B, S, S] or None (whole crop)."""
        if self.retrieval is None:
            return pool_descriptors(desc, masks, self.cfg.patch_size)
        return self.retrieval(feats, mask_weights(masks, feats.shape[:2], self.cfg.patch_size))

    def _reference_stream(self, ref_tokens: torch.Tensor) -> list[torch.Tensor]:
        """ref_tokens [M, P, D] (views independent) -> the tokens entering each block, depth x
        [M, P, D]."""
        out, x = [], ref_tokens
        for blk in self.blocks:
            out.append(x)
            x = blk(x)
        return out

    def _transfer_weights(self, q_desc: torch.Tensor, r_desc: torch.Tensor) -> torch.Tensor:
        """Correspondence weights: softmax over all N x P reference patches of the descriptor
        similarity. q_desc [B, P, C], r_desc [B, N*P, C] -> [B, P, N*P]."""
        sim = q_desc @ r_desc.transpose(1, 2)
        return torch.softmax(self.transfer_scale * sim, dim=-1)

    def decode(
        self,
        q_feats: torch.Tensor,
        q_desc: torch.Tensor,
        refs: list[ReferenceCache] | ReferenceCache,
        attention: str | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Query features [B, P, D] and descriptors [B, P, C] with B reference caches of N
        views each (one cache: shared by the batch) -> heatmaps [B, 8, S, S] in [-1, 1] and
        soft-argmax corners [B, 8, 2] (crop pixels)."""
        mode = attention or self.cfg.attention
        b, p, d = q_feats.shape
        if isinstance(refs, ReferenceCache):
            refs = [refs] * b
        r_tokens = torch.stack([r.tokens for r in refs])  # [B, N, P, D]
        n = r_tokens.shape[1]
        x = q_feats + self.query_token + self.pos
        prior = None
        if self.cfg.transfer:
            # Each query patch takes the heatmap embedding (as a token) and the pooled heatmap
            # (as a prior added to the output logits) of the reference patches it matches:
            # a pose-free "copy the matching reference" guess that the decoder corrects.
            r_desc = torch.stack([r.desc for r in refs]).reshape(b, n * p, -1)
            w = self._transfer_weights(q_desc, r_desc)
            r_heat = torch.stack([r.heat for r in refs]).reshape(b, n * p, d)
            x = x + w.to(r_heat.dtype) @ r_heat
            r_raw = torch.stack([r.heat_raw for r in refs]).reshape(b, n * p, -1).float()
            k = self.cfg.heat_pool
            prior = unpatchify(w.float() @ r_raw, self.cfg.patch_size // k, N_CORNERS)
            if k > 1:
                prior = F.interpolate(prior, scale_factor=k, mode="bilinear", align_corners=False)
        if mode == "full":
            x = torch.cat([x, r_tokens.reshape(b, n * p, d)], dim=1)
            for blk in self.blocks:
                x = blk(x)
            x = x[:, :p]
        elif mode == "cross":
            if all(r.layers is not None for r in refs):
                layers = torch.stack([r.layers for r in refs], dim=1)  # [depth, B, N, P, D]
                streams = list(layers.reshape(len(self.blocks), b, n * p, d))
            else:
                flat = self._reference_stream(r_tokens.reshape(b * n, p, d))
                streams = [s.reshape(b, n * p, d) for s in flat]
            for blk, ctx in zip(self.blocks, streams, strict=True):
                x = blk(x, ctx)
        else:
            raise InvalidInputError(f"attention must be one of {ATTENTION_MODES}, got {mode!r}")
        logits = unpatchify(self.head(self.norm(x)), self.cfg.patch_size, N_CORNERS).float()
        if prior is not None:
            logits = logits + self.prior_gain * prior
        heatmaps = 2.0 * torch.sigmoid(logits) - 1.0
        return heatmaps, soft_argmax(heatmaps, SOFT_ARGMAX_TEMPERATURE)

    # -- training-time forward -----------------------------------------------------------

    def forward(
        self,
        query: torch.Tensor,
        ref_images: torch.Tensor,
        ref_heatmaps: torch.Tensor,
        attention: str | None = None,
    ) -> CornerNetOutput:
        """query uint8 [B, S, S, 3], ref_images uint8 [B, N, S, S, 3], ref_heatmaps
        [B, N, 8, S, S] in [-1, 1] -> CornerNetOutput (heatmaps [B, 8, S, S], corners
        [B, 8, 2], query_desc [B, P, C], ref_desc [B, N, P, C])."""
        if ref_images.ndim != 5 or ref_heatmaps.ndim != 5:
            raise InvalidInputError(
                "ref_images must be [B, N, S, S, 3] and ref_heatmaps [B, N, 8, S, S], got "
                f"{tuple(ref_images.shape)} and {tuple(ref_heatmaps.shape)}"
            )
        b, n = ref_images.shape[:2]
        if query.shape[0] != b or ref_heatmaps.shape[:3] != (b, n, N_CORNERS):
            raise InvalidInputError(
                f"batch/view sizes disagree: query {tuple(query.shape)}, refs "
                f"{tuple(ref_images.shape)}, heatmaps {tuple(ref_heatmaps.shape)}"
            )
        s = self.cfg.image_size
        feats, desc = self.encode(torch.cat([query, ref_images.reshape(b * n, s, s, 3)]))
        q_feats, q_desc = feats[:b], desc[:b]
        r_feats = feats[b:].reshape(b, n, *feats.shape[1:])
        r_desc = desc[b:].reshape(b, n, *desc.shape[1:])
        heat_raw = self.pool_heatmaps(ref_heatmaps.reshape(b * n, N_CORNERS, s, s))
        heat = self.heat_embed(heat_raw)
        heat_raw = heat_raw.reshape(b, n, *heat_raw.shape[1:])
        heat = heat.reshape(b, n, *heat.shape[1:])
        tokens = r_feats + heat + self.pos
        refs = [
            ReferenceCache(tokens[i], heat[i], heat_raw[i], r_desc[i], r_desc[i, :, 0])
            for i in range(b)
        ]
        heatmaps, corners = self.decode(q_feats, q_desc, refs, attention)
        return CornerNetOutput(heatmaps, corners, q_desc, r_desc)


def mask_weights(
    masks: torch.Tensor | None, shape: tuple[int, int] | torch.Size, patch_size: int
) -> torch.Tensor:
    """Per-patch weights [B, P]: the fraction of each patch's pixels inside masks bool
    [B, S, S]; all ones where masks is None or a mask is empty."""
    if masks is None:
        return torch.ones(tuple(shape))
    w = patchify(masks[:, None].float(), patch_size).mean(-1)
    return torch.where(w.sum(1, keepdim=True) > 0, w, torch.ones_like(w))


def pool_descriptors(
    desc: torch.Tensor, masks: torch.Tensor | None, patch_size: int
) -> torch.Tensor:
    """Masked mean of patch descriptors desc [B, P, C] with masks bool [B, S, S] (a patch
    counts by the fraction of its pixels inside) -> unit [B, C]. None: plain mean."""
    w = mask_weights(masks, desc.shape[:2], patch_size).to(desc.dtype).to(desc.device)
    pooled = (w[..., None] * desc).sum(1) / w.sum(1, keepdim=True)
    return F.normalize(pooled, dim=-1)


# -- weights on disk -------------------------------------------------------------------------


def save_weights(model: CornerNet, path: str | Path) -> None:
    """Write the model's weights and its config (as metadata) to a safetensors file
    (`perception.checkpoint.write_checkpoint`)."""
    write_checkpoint(model.state_dict(), model.cfg, path)


def load_weights(path: str | Path, cfg: CornerNetConfig | None = None) -> CornerNet:
    """A CornerNet with the weights of a safetensors file written by `save_weights`.

    cfg None: the config stored in the file. Raises CheckpointError when the file is missing,
    damaged (not safetensors, non-finite weights, unreadable config), or when its tensors do
    not match `cfg` (naming the first mismatches); `perception.checkpoint` does the checks.
    """
    path = Path(path)
    state, meta = read_checkpoint(path)
    stored = config_from_meta(meta, CornerNetConfig(), path) if meta else None
    cfg = cfg or stored
    if cfg is None:
        raise CheckpointError(f"checkpoint {path} stores no config; pass cfg explicitly")
    if stored is not None:
        # The attention mode is how the decoder runs, not what its weights are.
        check_config_matches(stored, cfg, path, free=("attention",))
    model = CornerNet(cfg)
    check_state_matches(model.state_dict(), state, path, cfg.name)
    model.load_state_dict(state)
    return model
