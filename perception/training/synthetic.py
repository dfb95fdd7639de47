"""Synthetic training and validation samples for the corner network, rendered with `sim`.

One object at a time: a database of M reference views (farthest-point viewpoints on a sphere,
object +z up, random plain or textured background, cropped at 1.1 x as registration does, then
zoomed out to the network's crop as the estimator does) and Q query views (random
viewpoint, roll, distance, light; composited on random backgrounds; occluded by pasted
renders of other objects and random shapes; truncated by the image border; randomly masked;
colour jitter, blur and noise). The query crop comes from the jittered 2D box of the *visible*
mask, as a detector would give it, never from the true pose.

Each query keeps the K reference views nearest to it in viewing direction (with a random
choice now and then), the projected box corners in every crop, and the ground-truth patch
correspondences between query and references (from depth and the known poses) that train the
network's descriptors. The box is rotated by a random rotation about a random axis in part of
the samples (BoxDreamer's augmentation): its corners are the box of the object's points in a
rotated frame, so the corner order cannot be read off the object's shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geometry import invert, look_at, project
from perception.box import Box3D
from perception.crop import CROP_SCALE, crop_image, crop_intrinsics, square_crop
from perception.detection import mask_box
from perception.estimators.boxdreamer import zoom_crops
from perception.exceptions import InvalidInputError
from perception.metrics import diameter
from perception.references import random_background
from perception.registration import reference_poses
from scenes.asset import ObjectAsset
from scenes.procedural import sample_object
from sim.object_view import ObjectViewRenderer

__all__ = [
    "SyntheticConfig",
    "ObjectSamples",
    "render_object_samples",
    "rotated_box_corners",
    "random_rotation",
    "patch_correspondences",
    "OccluderPool",
    "occluder_bank",
    "sample_training_object",
]


@dataclass(frozen=True)
class SyntheticConfig:
    """How training samples are drawn. Sizes in pixels, probabilities in [0, 1]."""

    image_size: int = 96
    crop_scale: float = 1.5
    patch_size: int = 16
    render_size: int = 128
    fovy_deg: float = 30.0
    n_database: int = 16
    n_refs: int = 5
    queries_per_object: int = 16
    nearest_ref_prob: float = 0.8
    occlusion_prob: float = 0.5
    occlusion_range: tuple[float, float] = (0.1, 0.7)
    truncation_prob: float = 0.1
    masking_prob: float = 0.15
    background_prob: float = 0.8
    box_rotation_prob: float = 0.25
    upright_prob: float = 0.6  # queries whose image "up" is near object +z, as the references
    roll_jitter_deg: float = 25.0
    box_jitter: float = 0.08
    ref_fill: float = 0.8  # as perception.references.render_references

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise InvalidInputError(
                f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}"
            )
        if not 1 <= self.n_refs <= self.n_database:
            raise InvalidInputError(
                f"n_refs must be between 1 and n_database ({self.n_database}), got {self.n_refs}"
            )
        if self.queries_per_object < 0 or self.render_size <= 0:
            raise InvalidInputError(
                "queries_per_object must be >= 0 and render_size > 0, got "
                f"{self.queries_per_object} and {self.render_size}"
            )
        probs = {k: v for k, v in vars(self).items() if k.endswith("_prob")}
        bad = {k: v for k, v in probs.items() if not 0.0 <= v <= 1.0}
        if bad:
            raise InvalidInputError(f"probabilities must lie in [0, 1], got {bad}")


@dataclass(frozen=True, eq=False)
class ObjectSamples:
    """Samples of one object. M database views, Q queries, K references per query, P patches.

    ref_rgb [M, S, S, 3] uint8, ref_mask [M, S, S] bool, ref_K [M, 3, 3], ref_T [M, 4, 4];
    query_rgb [Q, S, S, 3] uint8, query_mask [Q, S, S] bool (visible part), query_K [Q, 3, 3],
    query_T [Q, 4, 4], ref_idx [Q, K] database views per query (nearest first);
    corners_obj [Q, 8, 3] box corners in the object frame (rotated box where augmented);
    query_uv [Q, 8, 2], ref_uv [Q, K, 8, 2] crop pixels; corr [Q, P, K] int16: for each
    query patch, the corresponding patch index in each chosen reference (-1: none);
    visible [Q] visible fraction; points [N, 3] model points; diameter (m); symmetric.
    """

    ref_rgb: np.ndarray
    ref_mask: np.ndarray
    ref_K: np.ndarray
    ref_T: np.ndarray
    query_rgb: np.ndarray
    query_mask: np.ndarray
    query_K: np.ndarray
    query_T: np.ndarray
    ref_idx: np.ndarray
    corners_obj: np.ndarray
    query_uv: np.ndarray
    ref_uv: np.ndarray
    corr: np.ndarray
    visible: np.ndarray
    points: np.ndarray
    diameter: float
    symmetric: bool


def random_rotation(rng: np.random.Generator, max_angle: float = np.pi) -> np.ndarray:
    """Rotation [3, 3] by an angle uniform in [-max_angle, max_angle] about a random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R, _ = cv2.Rodrigues(axis * rng.uniform(-max_angle, max_angle))
    return R


def rotated_box_corners(points: np.ndarray, R: np.ndarray | None) -> np.ndarray:
    """Corners [8, 3] (object frame) of the box of `points` [N, 3] in the frame rotated by R
    (None: the axis-aligned box), in the docs/architecture.md order of that frame."""
    if R is None:
        return Box3D.from_points(points).corners()
    return Box3D.from_points(points @ R.T).corners() @ R


def patch_correspondences(
    query_depth: np.ndarray,
    query_valid: np.ndarray,
    query_K: np.ndarray,
    query_T: np.ndarray,
    ref_depth: np.ndarray,
    ref_K: np.ndarray,
    ref_T: np.ndarray,
    patch: int,
) -> np.ndarray:
    """For each query patch centre, the index of the reference patch that sees the same
    surface point, per reference: [P, K] int16 (-1: not visible in that reference or not on
    the object in the query).

    query_depth [S, S] metres (0 off the object), query_valid [S, S] bool (visible pixels),
    query_K [3, 3], query_T [4, 4]; ref_depth [K, S, S], ref_K [K, 3, 3], ref_T [K, 4, 4].
    """
    s = query_depth.shape[0]
    g = s // patch
    c = (np.arange(g) + 0.5) * patch - 0.5
    uu, vv = np.meshgrid(c, c)
    iu, iv = np.round(uu).astype(int), np.round(vv).astype(int)
    z = query_depth[iv, iu].reshape(-1).astype(np.float64)
    ok = (z > 0) & query_valid[iv, iu].reshape(-1)
    pix = np.stack([uu.reshape(-1), vv.reshape(-1), np.ones(g * g)], axis=1)
    xyz_cam = (pix @ np.linalg.inv(query_K).T) * z[:, None]
    xyz_obj = (xyz_cam - query_T[:3, 3]) @ query_T[:3, :3]
    out = np.full((g * g, len(ref_T)), -1, dtype=np.int16)
    for k in range(len(ref_T)):
        p = xyz_obj @ ref_T[k, :3, :3].T + ref_T[k, :3, 3]
        uv = project(ref_K[k], ref_T[k], xyz_obj)
        ju, jv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        inside = ok & (ju >= 0) & (ju < s) & (jv >= 0) & (jv < s)
        d_ref = np.zeros(g * g)
        d_ref[inside] = ref_depth[k][jv[inside], ju[inside]]
        seen = inside & (d_ref > 0) & (np.abs(d_ref - p[:, 2]) < 0.01 + 0.03 * p[:, 2])
        out[seen, k] = (jv[seen] // patch) * g + ju[seen] // patch
    return out


def _camera(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_cam_obj [4, 4] of a camera at `eye` looking at `target` with `up` (object frame)."""
    return invert(look_at(eye, target, up))


class OccluderPool:
    """A pool of rendered object cut-outs (rgb, mask) pasted over queries as occluders."""

    def __init__(self, capacity: int = 64) -> None:
        self.items: list[tuple[np.ndarray, np.ndarray]] = []
        self.capacity = capacity

    def copy(self) -> OccluderPool:
        """A pool holding the same cut-outs (shared, never written), whose own adds leave
        this one as it is."""
        pool = OccluderPool(self.capacity)
        pool.items = list(self.items)
        return pool

    def add(self, rgb: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> None:
        box = mask_box(mask)
        if box is None:
            return
        u0, v0, u1, v1 = (int(round(x + 0.5)) for x in box)
        item = (rgb[v0:v1, u0:u1].copy(), mask[v0:v1, u0:u1].copy())
        if len(self.items) < self.capacity:
            self.items.append(item)
        else:
            self.items[int(rng.integers(self.capacity))] = item

    def occlude(
        self,
        rgb: np.ndarray,
        mask: np.ndarray,
        target_frac: float,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Paste occluders over rgb [S, S, 3] until about `target_frac` of mask [S, S] is
        hidden; returns the new image and the occluder mask."""
        s = rgb.shape[0]
        occ = np.zeros(mask.shape, bool)
        area = max(int(mask.sum()), 1)
        box = mask_box(mask)
        for _ in range(4):
            if occ[mask].sum() >= target_frac * area or box is None:
                break
            if self.items and rng.random() < 0.7:
                patch, pmask = self.items[int(rng.integers(len(self.items)))]
                scale = rng.uniform(0.5, 1.3) * (box[3] - box[1]) / max(patch.shape[0], 1)
                hw = (max(int(patch.shape[1] * scale), 2), max(int(patch.shape[0] * scale), 2))
                patch = cv2.resize(patch, hw, interpolation=cv2.INTER_LINEAR)
                pmask = cv2.resize(pmask.astype(np.uint8), hw, interpolation=cv2.INTER_NEAREST)
                pmask = pmask.astype(bool)
            else:
                h = int(rng.uniform(0.3, 0.9) * (box[3] - box[1])) + 2
                w = int(rng.uniform(0.3, 0.9) * (box[2] - box[0])) + 2
                patch = np.empty((h, w, 3), np.uint8)
                patch[:] = rng.integers(0, 256, 3)
                pmask = np.zeros((h, w), np.uint8)
                pts = rng.uniform(0, 1, (int(rng.integers(3, 7)), 2)) * [w, h]
                cv2.fillPoly(pmask, [cv2.convexHull(pts.astype(np.int32))], 1)
                pmask = pmask.astype(bool)
            # place its centre at a random pixel of the object (so it does cover something)
            ys, xs = np.nonzero(mask & ~occ)
            if len(xs) == 0:
                break
            j = int(rng.integers(len(xs)))
            ph, pw = pmask.shape
            top, left = ys[j] - ph // 2 + int(rng.integers(-ph // 3, ph // 3 + 1)), xs[j] - pw // 2
            y0, x0 = max(top, 0), max(left, 0)
            y1, x1 = min(top + ph, s), min(left + pw, s)
            if y1 <= y0 or x1 <= x0:
                continue
            sub = pmask[y0 - top : y1 - top, x0 - left : x1 - left]
            region = rgb[y0:y1, x0:x1]
            region[sub] = patch[y0 - top : y1 - top, x0 - left : x1 - left][sub]
            occ[y0:y1, x0:x1] |= sub
        return rgb, occ


def occluder_bank(
    cfg: SyntheticConfig, rng: np.random.Generator, split: str, donors: int = 8, views: int = 4
) -> OccluderPool:
    """An `OccluderPool` of `views` renders of each of `donors` objects of `split` (random
    viewpoints and backgrounds as the reference database's): the occluders of a run, drawn
    from `rng` alone, so that every object's samples depend on its own seed and this bank,
    not on which objects a worker rendered before it."""
    pool = OccluderPool(capacity=max(donors * views, 1))
    R = cfg.render_size
    for _ in range(donors):
        asset = sample_training_object(rng, split)
        points = asset.model_points
        centre = 0.5 * (points.min(0) + points.max(0))
        half_diag = 0.5 * float(np.linalg.norm(points.max(0) - points.min(0)))
        poses = reference_poses(views, rng, radius_m=half_diag, fovy_deg=cfg.fovy_deg)
        poses[:, :3, 3] -= poses[:, :3, :3] @ centre
        light = tuple(rng.normal(size=3) * [0.5, 0.5, 0.3] + [0, 0, -1.0])
        with ObjectViewRenderer(asset, R, R, cfg.fovy_deg, light_dir=light) as renderer:
            for T in poses:
                view = renderer.render(T, random_background(rng, R, R, "random"))
                pool.add(view.rgb, view.mask, rng)
    return pool


def _photometric(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Colour jitter, blur and noise on a uint8 image [S, S, 3]."""
    x = rgb.astype(np.float32)
    gain = rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3)
    x = (x - 128.0) * rng.uniform(0.75, 1.25) + 128.0  # contrast
    x = x * gain + rng.uniform(-20, 20)
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.3)  # saturation
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.2))
    if rng.random() < 0.15:  # motion blur
        k = int(rng.integers(3, 7))
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2] = 1.0 / k
        rot = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), rng.uniform(0, 180), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        x = cv2.filter2D(x, -1, kernel / max(kernel.sum(), 1e-6))
    if rng.random() < 0.6:
        x = x + rng.normal(0, rng.uniform(1, 8), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def _query_up(direction: np.ndarray, rng: np.random.Generator, cfg: SyntheticConfig) -> np.ndarray:
    """The image-up direction of a query camera looking along -direction: near object +z
    (rolled by up to roll_jitter_deg) with upright_prob, like an object standing on a table
    seen by an upright camera, else random."""
    if rng.random() < cfg.upright_prob and abs(direction[2]) < 0.95:
        z = np.array([0.0, 0.0, 1.0])
        up = z - direction * (z @ direction)
        up /= np.linalg.norm(up)
        side = np.cross(direction, up)
        a = np.radians(rng.uniform(-cfg.roll_jitter_deg, cfg.roll_jitter_deg))
        return np.cos(a) * up + np.sin(a) * side
    up = rng.normal(size=3)
    up -= direction * (up @ direction)
    return up / max(np.linalg.norm(up), 1e-9)


def render_object_samples(
    asset: ObjectAsset,
    cfg: SyntheticConfig,
    rng: np.random.Generator,
    occluders: OccluderPool | None = None,
    augment: bool = True,
) -> ObjectSamples | None:
    """Render the reference database and the queries of one object (None if the object
    never showed up in a query). `augment` False: no box rotation (validation)."""
    S, R = cfg.image_size, cfg.render_size
    points = asset.model_points
    center = 0.5 * (points.min(0) + points.max(0))
    radius = float(np.linalg.norm(points - center, axis=1).max())
    tan_half = np.tan(np.radians(cfg.fovy_deg) / 2)
    light = tuple(rng.normal(size=3) * [0.5, 0.5, 0.3] + [0, 0, -1.0])
    rgb_views, masks, Ks, Ts, depths = [], [], [], [], []
    with ObjectViewRenderer(asset, R, R, cfg.fovy_deg, light_dir=light) as renderer:
        # The reference database exactly as registration renders it (perception.references).
        half_diag = 0.5 * float(np.linalg.norm(points.max(0) - points.min(0)))
        poses = reference_poses(
            cfg.n_database, rng, radius_m=half_diag, fovy_deg=cfg.fovy_deg, fill=cfg.ref_fill
        )
        poses[:, :3, 3] -= poses[:, :3, :3] @ center
        dirs = np.stack([-T[:3, :3].T @ T[:3, 3] - center for T in poses])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        for T_ref in poses:
            view = renderer.render(T_ref, random_background(rng, R, R, "random"))
            box = mask_box(view.mask)
            if box is None:
                return None
            crop = square_crop(box, R, CROP_SCALE)  # the registration crop (record)
            rgb_views.append(crop_image(view.rgb, crop))
            masks.append(crop_image(view.mask, crop, cv2.INTER_NEAREST))
            depths.append(crop_image(view.depth, crop, cv2.INTER_NEAREST))
            Ks.append(crop_intrinsics(view.K, crop))
            Ts.append(view.T_cam_obj)
            if occluders is not None and rng.random() < 0.3:
                occluders.add(view.rgb, view.mask, rng)
        # ... zoomed out to the network's crop, as the estimator does (network_references)
        factor = CROP_SCALE / cfg.crop_scale
        Ks_rec = np.stack(Ks)
        rgb_views, ref_K = zoom_crops(np.stack(rgb_views), Ks_rec, S, factor, cv2.INTER_AREA)
        masks, _ = zoom_crops(np.stack(masks), Ks_rec, S, factor, cv2.INTER_NEAREST)
        depths, _ = zoom_crops(np.stack(depths), Ks_rec, S, factor, cv2.INTER_NEAREST)
        ref_rgb, ref_mask, ref_depth, ref_T = rgb_views, masks, depths, np.stack(Ts)
        q_out: dict[str, list] = {k: [] for k in ("rgb", "mask", "K", "T", "idx", "vis", "d")}
        for _ in range(cfg.queries_per_object):
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            fill = rng.uniform(0.35, 0.85)
            dist = radius / (fill * tan_half)
            offset_scale = 0.25 if rng.random() > cfg.truncation_prob else 1.1
            lateral = rng.uniform(-offset_scale, offset_scale, 3) * dist * tan_half
            lateral -= d * (lateral @ d)
            T = _camera(center + dist * d, center + lateral, _query_up(d, rng, cfg))
            kind = "random" if rng.random() < cfg.background_prob else "black"
            bg = random_background(rng, R, R, kind)
            view = renderer.render(T, background=bg)
            full_area = int(view.mask.sum())
            if full_area < 30:
                continue
            rgb, visible = view.rgb.copy(), view.mask.copy()
            if occluders is not None and rng.random() < cfg.occlusion_prob:
                rgb, occ = occluders.occlude(rgb, view.mask, rng.uniform(*cfg.occlusion_range), rng)
                visible &= ~occ
            if rng.random() < cfg.masking_prob:
                box = mask_box(visible)
                if box is not None:
                    w, h = box[2] - box[0], box[3] - box[1]
                    mw, mh = int(rng.uniform(0.2, 0.5) * w) + 1, int(rng.uniform(0.2, 0.5) * h) + 1
                    x0 = int(rng.uniform(box[0], box[2] - mw + 1))
                    y0 = int(rng.uniform(box[1], box[3] - mh + 1))
                    rgb[max(y0, 0) : y0 + mh, max(x0, 0) : x0 + mw] = rng.integers(0, 256, 3)
                    visible[max(y0, 0) : y0 + mh, max(x0, 0) : x0 + mw] = False
            # The visible fraction counts the object inside the image only; the whole object
            # would be the scene denominator, so truncation also counts as hidden.
            vis_frac = visible.sum() / full_area
            box = mask_box(visible)
            if box is None or visible.sum() < 20:
                continue
            w, h = box[2] - box[0], box[3] - box[1]
            jitter = rng.normal(0, cfg.box_jitter, 4) * [w, h, w, h]
            box = box + jitter
            if box[2] - box[0] < 4 or box[3] - box[1] < 4:
                continue
            crop = square_crop(box, S, cfg.crop_scale)
            cK = crop_intrinsics(view.K, crop)
            q_rgb = crop_image(rgb, crop)
            q_out["rgb"].append(_photometric(q_rgb, rng))
            q_out["mask"].append(crop_image(visible, crop, cv2.INTER_NEAREST))
            q_out["d"].append(crop_image(view.depth, crop, cv2.INTER_NEAREST))
            q_out["K"].append(cK)
            q_out["T"].append(T)
            q_out["vis"].append(vis_frac)
            order = np.argsort(-(dirs @ d))
            if rng.random() < cfg.nearest_ref_prob or not augment:
                idx = order[: cfg.n_refs]
            else:
                idx = rng.choice(cfg.n_database, cfg.n_refs, replace=False)
            q_out["idx"].append(np.asarray(idx))
    if not q_out["rgb"]:
        return None
    Q = len(q_out["rgb"])
    corners, q_uv, r_uv, corr = [], [], [], []
    for i in range(Q):
        rot = random_rotation(rng) if augment and rng.random() < cfg.box_rotation_prob else None
        c = rotated_box_corners(points, rot)
        idx = q_out["idx"][i]
        corners.append(c)
        q_uv.append(project(q_out["K"][i], q_out["T"][i], c))
        r_uv.append(np.stack([project(ref_K[j], ref_T[j], c) for j in idx]))
        corr.append(
            patch_correspondences(
                q_out["d"][i],
                q_out["mask"][i],
                q_out["K"][i],
                q_out["T"][i],
                ref_depth[idx],
                ref_K[idx],
                ref_T[idx],
                cfg.patch_size,
            )
        )
    return ObjectSamples(
        ref_rgb=ref_rgb,
        ref_mask=ref_mask,
        ref_K=ref_K,
        ref_T=ref_T,
        query_rgb=np.stack(q_out["rgb"]),
        query_mask=np.stack(q_out["mask"]),
        query_K=np.stack(q_out["K"]),
        query_T=np.stack(q_out["T"]),
        ref_idx=np.stack(q_out["idx"]).astype(np.int16),
        corners_obj=np.stack(corners),
        query_uv=np.stack(q_uv).astype(np.float32),
        ref_uv=np.stack(r_uv).astype(np.float32),
        corr=np.stack(corr),
        visible=np.asarray(q_out["vis"], dtype=np.float32),
        points=points,
        diameter=diameter(points),
        symmetric=bool(asset.symmetric),
    )


def sample_training_object(rng: np.random.Generator, split: str) -> ObjectAsset:
    """A random procedural object of `split` ("train" or "test")."""
    return sample_object(rng, split)
