"""Occluders: distractors placed between the camera and a target until it is partly hidden.

Visible fraction = pixels of the target seen in the scene / pixels of the target rendered
alone from the same camera (same model, every other geom hidden), so truncation by the image
border does not count as occlusion and the ratio is exact: the target's own pixels in the
scene are a subset of its pixels alone.

`segment_geoms` is the one segmentation pass, shared with `sim.scene_render` and
`sim.visibility`; it lives here because the scene builder needs it and `scenes` must not
import `sim`.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from scenes.asset import ObjectAsset
from scenes.config import SceneConfig, check_fits_table
from scenes.exceptions import PlacementError, SceneError
from scenes.layout import Layout, Placement, object_name
from scenes.pool import POOL_PER_OCCLUDER
from scenes.render_context import Renderer

__all__ = [
    "ALONE_GROUP",
    "segment_geoms",
    "screen_box",
    "drawn_in_box",
    "OcclusionResult",
    "reach_visible_fraction",
]

# Geom group a geom is moved to while it is rendered alone (no model geom uses it).
ALONE_GROUP = 5

_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
_ASSETS_PER_TRY = 3  # pool assets (the tallest unused) tried for each occluder
_CANDIDATES = 30  # candidate poses scored per occluder (kinematically), the best one settled
_ASSET_TRIES = 4  # settled tries per allowed occluder
_TARGET_TRIES = 3  # targets tried before giving up
_SCORE_WIDTH = 240  # image width at which candidates are scored (the final check is full size)
# A target whose low-resolution fraction is this far above the range is not measured at full
# size before occluders are placed (its fraction is measured after each one).
_ROUGH_MARGIN = 0.1
# A candidate scored within this share of the range's width from its middle is taken at once
# (0.375: within 0.15 of 0.3 for the range 0.1-0.5), the rest of the try's candidates not drawn.
_GOOD_ENOUGH = 0.375


def segment_geoms(
    renderer: mujoco.Renderer,
    data: mujoco.MjData,
    camera: int | str,
    only: np.ndarray | None = None,
    box: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """Geom id seen at each pixel [H, W] int32 (-1: nothing, or something not a geom).

    only: geom ids to render alone (every other geom hidden); None renders the whole scene.
    box: (u0, v0, u1, v1), only the pixels u0 <= u < u1, v0 <= v < v1 (top row 0), as that
    crop of the whole image [v1 - v0, u1 - u0]. The renderer is left in segmentation mode.
    """
    model = renderer.model
    renderer.enable_segmentation_rendering()
    if only is None:
        renderer.update_scene(data, camera)
    else:
        only = np.asarray(only, dtype=np.int64)
        saved = model.geom_group[only].copy()
        option = mujoco.MjvOption()
        option.geomgroup[:] = 0
        option.geomgroup[ALONE_GROUP] = 1
        try:
            model.geom_group[only] = ALONE_GROUP
            renderer.update_scene(data, camera, scene_option=option)
        finally:
            model.geom_group[only] = saved
    if isinstance(renderer, Renderer):
        return renderer.render_geom_ids(box)
    seg = renderer.render()
    ids = seg[..., 0]
    ids[seg[..., 1] != _GEOM] = -1
    if box is not None:
        u0, v0, u1, v1 = box
        ids = ids[v0:v1, u0:u1]
    return ids


_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


def _projected_corners(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: int,
    geoms: np.ndarray,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, behind), each [G, 8]: the pixel coordinates in a width x height image of
    `camera` of the corners of the geoms' bounding boxes (`geom_aabb`, posed by `data`), and
    whether a corner lies not in front of the camera (its u, v then meaningless)."""
    aabb = model.geom_aabb[geoms]
    local = aabb[:, None, :3] + aabb[:, None, 3:] * _CORNERS  # [G, 8, 3] geom frames
    R = data.geom_xmat[geoms].reshape(-1, 3, 3)
    xyz = np.einsum("gij,gkj->gki", R, local) + data.geom_xpos[geoms][:, None]
    c = (xyz.reshape(-1, 3) - data.cam_xpos[camera]) @ data.cam_xmat[camera].reshape(3, 3)
    depth = -c[:, 2]  # MuJoCo cameras look down their -z, y up
    behind = depth <= 1e-6
    depth = np.where(behind, 1.0, depth)
    f = 0.5 * height / math.tan(math.radians(model.cam_fovy[camera]) / 2)
    u = 0.5 * width + f * c[:, 0] / depth
    v = 0.5 * height - f * c[:, 1] / depth
    shape = (len(geoms), 8)
    return u.reshape(shape), v.reshape(shape), behind.reshape(shape)


def screen_box(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: int,
    geoms: np.ndarray,
    width: int,
    height: int,
    margin: int = 2,
) -> tuple[int, int, int, int] | None:
    """A pixel box (u0, v0, u1, v1) of a width x height image of `camera` holding every pixel
    the geoms can cover: the corners of their bounding boxes (`geom_aabb`, posed by `data`)
    projected, widened by `margin` pixels, clipped to the image; the whole image when a corner
    is not in front of the camera; None when the box misses the image."""
    geoms = np.asarray(geoms, dtype=np.int64)
    if len(geoms) == 0:
        return None
    u, v, behind = _projected_corners(model, data, camera, geoms, width, height)
    if np.any(behind):
        return 0, 0, width, height
    u0, u1 = max(0, math.floor(u.min()) - margin), min(width, math.ceil(u.max()) + margin + 1)
    v0, v1 = max(0, math.floor(v.min()) - margin), min(height, math.ceil(v.max()) + margin + 1)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


def _meets(a: tuple[int, int, int, int] | None, b: tuple[int, int, int, int]) -> bool:
    return a is not None and a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)


def drawn_in_box(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: int,
    geoms: np.ndarray,
    box: tuple[int, int, int, int],
    width: int,
    height: int,
    margin: int = 2,
) -> np.ndarray:
    """The ids of `geoms` that can cover a pixel of `box` (u0, v0, u1, v1) of a width x height
    image of `camera`: a mesh geom is left out when the projected corners of its bounding box
    (`geom_aabb`, widened by `margin` pixels, as `screen_box`) miss the box; other geoms (the
    table, the floor) and any geom with a corner behind the camera are kept. A geom left out
    draws no pixel of the box, so a segmentation of the box is the same without it."""
    geoms = np.asarray(geoms, dtype=np.int64)
    mesh = geoms[model.geom_type[geoms] == _MESH]
    if len(mesh) == 0:
        return geoms
    u, v, behind = _projected_corners(model, data, camera, mesh, width, height)
    behind = np.any(behind, axis=1)
    u0, v0, u1, v1 = box
    meets = (
        (np.floor(u.min(axis=1)) - margin < u1)
        & (np.ceil(u.max(axis=1)) + margin + 1 > u0)
        & (np.floor(v.min(axis=1)) - margin < v1)
        & (np.ceil(v.max(axis=1)) + margin + 1 > v0)
    )
    out = np.ones(len(geoms), dtype=bool)
    out[model.geom_type[geoms] == _MESH] = meets | behind
    return geoms[out]


@dataclass(frozen=True, eq=False)
class OcclusionResult:
    """What `reach_visible_fraction` reached: the new world, target, occluder names, fraction."""

    world: Layout
    target: str
    occluders: tuple[str, ...]
    visible_fraction: float


def reach_visible_fraction(
    world: Layout, config: SceneConfig, draw: Callable[[], ObjectAsset], rng: np.random.Generator
) -> OcclusionResult:
    """Place occluders until a target's visible fraction is in `config.target_visible`.

    world: the builder's settled layout; draw: the scene's object source. A pool of occluder
    assets is drawn from the source and compiled into one model, parked out of view, so the
    search needs one compile and one upload (`scenes.render_context`: the low-resolution
    probe is a view of the full-size one); a range up to 1 compiles the pool only when a
    target needs an occluder. On a stage with a worker's pool (`scenes.pool`) nothing is
    compiled or uploaded: the occluder assets are parked copies of the pool's model, its
    renderer kept, and candidates are scored on the copies' decimated meshes. The target is
    drawn among the objects at least as visible as the range's minimum (up to `_TARGET_TRIES`
    of them). For each occluder, the tallest unused pool assets are tried at poses on the
    ground projection of the line of sight (kinematically, scored at low resolution), drawn
    and scored one at a time until one scores near the range's middle (`_GOOD_ENOUGH`); the
    best is stood on the table where it was scored, settled, and the fraction measured at full
    size. An occluder that hides too much is taken away again. Raises PlacementError saying
    what it reached.
    """
    lo, hi = config.target_visible
    pool = [draw() for _ in range(POOL_PER_OCCLUDER * config.max_occluders)]
    for asset in pool:
        check_fits_table(asset, config)
    names = [f"occluder{k}" for k in range(len(pool))]
    stage = world.stage
    resting = world.resting_placements()
    # A range reaching 1 often needs no occluder: measure on the objects alone and compile the
    # pool only when a target needs one (the parked bodies are out of view, so both models
    # give the same pixels). Otherwise the pool comes in the first compile.
    search: Layout | None = None
    if hi < 1.0:
        search = Layout.create(stage, resting, config, pool, names)
    seen_in = search or Layout.create(stage, resting, config)
    with contextlib.ExitStack() as stack:
        full = stack.enter_context(_Probe(seen_in))
        fast = stack.enter_context(_Probe(seen_in, max_width=_SCORE_WIDTH, of=full, proxy=True))
        start = seen_in.snapshot()
        names_now = [p.name for p in seen_in.placements]
        # Which objects may be targets, from low-resolution counts on the decimated meshes
        # (one render of the scene, one per group of objects alone); a target's fraction is
        # then measured at full size (unless surely above the range), and one under the
        # range's minimum is passed over.
        seen = fast.visible_counts(seen_in, names_now)
        alone = fast.alone_counts(seen_in, names_now)
        rough = {n: seen[n] / alone[n] if alone[n] else 0.0 for n in names_now}
        eligible = [n for n, v in rough.items() if v >= lo and v > 0.0]
        if not eligible:
            raise PlacementError(
                f"no object is at least {lo:.2f} visible before occluders (best about "
                f"{max(rough.values()):.2f}); lower the minimum visible fraction"
            )
        failures = []
        for k in rng.permutation(len(eligible))[:_TARGET_TRIES]:
            target = eligible[int(k)]
            seen_in.restore(start)
            if rough[target] > hi + _ROUGH_MARGIN:  # surely above the range: occluders needed
                fraction = rough[target]
            else:
                fraction = full.fraction(seen_in, target)
            if fraction < lo:
                failures.append(f"{target} is {fraction:.2f} visible without occluders")
                continue
            if search is None and not lo <= fraction <= hi:
                search = Layout.create(stage, resting, config, pool, names)
                full = stack.enter_context(_Probe(search))
                fast = stack.enter_context(
                    _Probe(search, max_width=_SCORE_WIDTH, of=full, proxy=True)
                )
                seen_in, start = search, search.snapshot()
            seen_in.restore(start)
            try:
                used, v = _occlude(seen_in, target, fraction, seen_in.parked, full, fast, rng)
            except _Unreached as exc:
                failures.append(f"{target} reached {exc.best:.2f} in {exc.tries} tries")
                continue
            break
        else:
            raise PlacementError(
                f"could not bring a target's visible fraction into [{lo:.2f}, {hi:.2f}] with at "
                f"most {config.max_occluders} occluders ({'; '.join(failures)}); widen the "
                "range or allow more occluders (max_occluders)"
            )
    # Rebuild without the parked bodies; occluders get the scene's object names.
    n_base = len(world.placements)
    final = []
    for p in seen_in.resting_placements():
        if p.name in used:
            p = Placement(
                object_name(n_base + used.index(p.name), p.asset), p.asset, p.pos, p.quat, p.hull
            )
        final.append(p)
    result = Layout.create(stage, final, config)
    occluders = tuple(p.name for p in final[n_base:])
    return OcclusionResult(world=result, target=target, occluders=occluders, visible_fraction=v)


class _Unreached(Exception):
    def __init__(self, best: float, tries: int) -> None:
        self.best, self.tries = best, tries


def _occlude(
    world: Layout,
    target: str,
    v: float,
    pool: list[Placement],
    full: _Probe,
    fast: _Probe,
    rng: np.random.Generator,
) -> tuple[list[str], float]:
    """Bring parked pool bodies in front of `target` (visible fraction `v` now) until v is in
    range; returns the names of the pool bodies used, in order, and the fraction reached."""
    config = world.config
    lo, hi = config.target_visible
    middle = 0.5 * (lo + hi)
    good = _GOOD_ENOUGH * (hi - lo)
    best = v
    used: list[str] = []
    unused = sorted(pool, key=lambda p: -float(p.asset.extents[2]))  # tallest first
    tries = 0
    while not lo <= v <= hi:
        if len(used) >= config.max_occluders or tries >= config.max_occluders * _ASSET_TRIES:
            raise _Unreached(best, tries)
        if not unused:
            raise _Unreached(best, tries)
        tries += 1
        before = world.snapshot()
        resting = world.resting_placements()
        target_p = next(p for p in resting if p.name == target)
        # Candidates are drawn and scored one by one, and the search stops at the first whose
        # score is within `_GOOD_ENOUGH` of the range's width from its middle.
        candidates: list[Placement] = []
        scores: list[float] = []
        score = None
        for parked in unused[:_ASSETS_PER_TRY]:
            centre = _line_of_sight_sampler(world.eye, target_p, parked.asset)
            for _ in range(_CANDIDATES // _ASSETS_PER_TRY):
                p = world.draw_placement(parked.asset, parked.name, rng, centre, placed=resting)
                if p is None:
                    continue
                if score is None:
                    score = _scorer(world, target, fast)
                candidates.append(p)
                scores.append(score(p))
                if abs(scores[-1] - middle) <= good:
                    break
            else:
                continue
            break
        if not candidates:
            unused = unused[_ASSETS_PER_TRY:]
            continue
        world.restore(before)
        scores = np.array(scores)
        inside = np.flatnonzero((scores >= lo) & (scores <= hi))
        if len(inside):
            pick = int(inside[np.argmin(np.abs(scores[inside] - middle))])
        elif np.all(scores > hi):
            pick = int(np.argmin(scores))
        else:  # the least hiding of those that hide too much
            pick = int(np.argmax(np.where(scores < lo, scores, -1.0)))
        chosen = candidates[pick]
        unused = [p for p in unused if p.name != chosen.name]
        # Stood where it was scored rather than dropped: it settles at once (a dropped one
        # rocks on landing for up to seconds) and hides what its score said.
        world.place(chosen, on_table=True)
        world.settle(config.settle_time, config.settle_tol)
        v_new = full.fraction(world, target) if world.problem(config.settle_tol) is None else -1.0
        if v_new >= 0.0 and abs(v_new - middle) < abs(best - middle):
            best = v_new
        if v_new < lo:  # hides too much, or the layout went wrong: take it away again
            world.restore(before)
            continue
        v = v_new
        used.append(chosen.name)
    return used, v


def _scorer(world: Layout, target: str, fast: _Probe) -> Callable[[Placement], float]:
    """The low-resolution visible fraction of `target` with a candidate placement added, as a
    function of the candidate (posed kinematically, left where it is: each render draws the
    target and one candidate alone, so where an earlier candidate was left does not matter).

    A target pixel is seen among the objects with the candidate iff it is seen among them
    without it (one render, here) and with the candidate alone in front (two objects per
    candidate render): the count of the render of all, in fewer triangles. Only the pixels of
    the target's box are drawn: it has none outside."""
    alone = max(fast.alone_pixels(world, target), 1)
    target_geoms = world.proxy_geoms(target)
    box = fast.box(world, target_geoms)
    if box is None:
        return lambda p: 0.0
    others = fast.target_mask(world, target, _proxies(world, world.placements), box, keep=True)
    seen_now = int(others.sum())

    def score(p: Placement) -> float:
        world.pose_body(p, on_table=True)
        proxy = world.proxy_geoms(p.name)
        if not _meets(fast.box(world, proxy), box):
            return seen_now / alone  # drawing nothing in the target's box, it hides nothing
        mask = fast.target_mask(world, target, np.concatenate([target_geoms, proxy]), box)
        return int((others & mask).sum()) / alone

    return score


def _proxies(world: Layout, placements: list[Placement]) -> np.ndarray:
    """Ids of the geoms standing in for the visual geoms of `placements` (`proxy_geoms`)."""
    return np.concatenate([world.proxy_geoms(p.name) for p in placements])


def _line_of_sight_sampler(
    eye: np.ndarray, target: Placement, asset: ObjectAsset
) -> Callable[[np.random.Generator], np.ndarray]:
    """Centres on the table between the target and the camera's ground projection.

    Along the line: from touching the target to 12 cm beyond; across it: up to about the
    distance at which the occluder stops covering the target.
    """
    t_xy = np.asarray(target.pos[:2], dtype=np.float64)
    u = np.asarray(eye[:2], dtype=np.float64) - t_xy
    dist = float(np.linalg.norm(u))
    if dist < 1e-6:
        raise SceneError("the camera is straight above the target: no line of sight to block")
    u /= dist
    n = np.array([-u[1], u[0]])
    r_t = float(np.max(np.linalg.norm(target.hull - t_xy, axis=1)))
    r_o = float(np.max(np.linalg.norm(asset.model_points[:, :2], axis=1)))
    near = 0.3 * (r_t + r_o)  # closer than the radii allow; footprint checks reject overlaps
    far = min(r_t + r_o + 0.12, dist - 0.05)

    def centre(rng: np.random.Generator) -> np.ndarray:
        s = near + (max(near, far) - near) * rng.random() ** 2  # denser close to the target
        lateral = rng.uniform(-0.9, 0.9) * (r_t + r_o)
        return t_xy + s * u + lateral * n

    return centre


class _Probe:
    """A segmentation renderer on a world's model at the scene camera's resolution, or a
    view of another probe's renderer at a lower one (one upload of the model for both)."""

    def __init__(
        self,
        world: Layout,
        max_width: int | None = None,
        of: _Probe | None = None,
        proxy: bool = False,
    ):
        cam = world.config.camera
        scale = 1.0 if max_width is None else min(1.0, max_width / cam.width)
        width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
        # Which geoms stand for an object: its visual geoms, or (`proxy`, for scoring) the
        # decimated copies a pool has (`Layout.proxy_geoms`).
        self._geoms = Layout.proxy_geoms if proxy else Layout.object_geoms
        self._owner = of is None and world.stage.pool is None
        # Segmentations of geoms drawn alone, by what they depend on: the geoms, the box and
        # the poses of the geoms and the camera, bit for bit (`_segment`).
        self._kept: dict[tuple, np.ndarray] = {}
        if of is not None:
            self.renderer = of.renderer.view(height, width)
            return
        os.environ.setdefault("MUJOCO_GL", "egl")
        pool = world.stage.pool
        # Segmentation draws without multisampling, so the layout's model (never shown) needs
        # no multisampled buffer: same ids, half the upload and render time on a CPU rasteriser.
        world.model.vis.quality.offsamples = 0
        try:
            if pool is not None:  # the pool's kept renderer: one upload per worker
                self.renderer = pool.renderer(width, height)
            else:
                self.renderer = Renderer(world.model, height=height, width=width)
        except Exception as exc:
            raise SceneError(
                f"occluder placement needs offscreen rendering, which failed "
                f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}; install EGL or OSMesa "
                "and set MUJOCO_GL=egl or MUJOCO_GL=osmesa"
            ) from exc

    def __enter__(self) -> _Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._owner:
            self.renderer.close()

    def _segment(
        self, world: Layout, only: np.ndarray, box: tuple[int, int, int, int], keep: bool = False
    ) -> np.ndarray:
        """`segment_geoms` of `only` in `box`; with `keep`, a segmentation already made of the
        same geoms in the same box with them and the camera at the same poses (bit for bit)
        is given again instead of drawn: it would be the same image."""
        cam = world.stage.camera
        if not keep:
            return segment_geoms(self.renderer, world.data, cam, only=only, box=box)
        d, c = world.data, self._camera(world)
        key = (
            only.tobytes(), box, d.geom_xpos[only].tobytes(), d.geom_xmat[only].tobytes(),
            d.cam_xpos[c].tobytes(), d.cam_xmat[c].tobytes(),
        )  # fmt: skip
        ids = self._kept.get(key)
        if ids is None:
            ids = self._kept[key] = segment_geoms(self.renderer, d, cam, only=only, box=box)
        return ids

    def _camera(self, world: Layout) -> int:
        return mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_CAMERA, world.stage.camera)

    def _drawn(self, world: Layout, box: tuple[int, int, int, int]) -> np.ndarray:
        """The geoms a default render draws (groups 0-2) that can cover a pixel of `box`
        (`drawn_in_box`): a segmentation of the box from them alone is the whole scene's."""
        model = world.model
        w, h = self.renderer.width, self.renderer.height
        drawn = np.flatnonzero(model.geom_group <= 2)  # what the default option draws
        return drawn_in_box(model, world.data, self._camera(world), drawn, box, w, h)

    def visible_counts(self, world: Layout, names: list[str]) -> dict[str, int]:
        """Pixels of each of `names` seen in the scene, from one render of the box that
        holds all their boxes (`screen_box`; none of their pixels is outside it), drawing
        only the geoms that can cover a pixel of it (`_drawn`); the objects (`names` among
        them) as this probe draws them (visual or decimated meshes)."""
        geoms = {n: self._geoms(world, n) for n in names}
        box = self.box(world, np.concatenate(list(geoms.values())))
        if box is None:
            return {n: 0 for n in names}
        only = self._drawn(world, box)
        if self._geoms is Layout.proxy_geoms:  # the objects' decimated copies instead
            mine = np.concatenate([world.object_geoms(p.name) for p in world.placements])
            only = np.concatenate([only[~np.isin(only, mine)], *geoms.values()])
        ids = self._segment(world, only, box)
        return {n: int(np.isin(ids, g).sum()) for n, g in geoms.items()}

    def target_mask(
        self,
        world: Layout,
        name: str,
        only: np.ndarray,
        box: tuple[int, int, int, int],
        keep: bool = False,
    ) -> np.ndarray:
        """Pixels [v1 - v0, u1 - u0] bool of `box` where `name` is seen when only the geoms
        `only` are drawn (the table, the floor and the robot left out: an approximation for
        scoring candidates, their many triangles cost time); `keep`: see `_segment`."""
        ids = self._segment(world, only, box, keep=keep)
        return np.isin(ids, self._geoms(world, name))

    def alone_pixels(self, world: Layout, name: str) -> int:
        geoms = self._geoms(world, name)
        box = self.box(world, geoms)
        if box is None:
            return 0
        ids = self._segment(world, geoms, box, keep=True)
        return int(np.isin(ids, geoms).sum())

    def alone_counts(self, world: Layout, names: list[str]) -> dict[str, int]:
        """Pixels of each of `names` rendered alone: several objects in one render where
        their boxes (`screen_box`) are disjoint, each counted inside its own box, where no
        other object of the render can draw; the counts of one render per object."""
        boxes = {n: self.box(world, self._geoms(world, n)) for n in names}
        out = {n: 0 for n in names}
        groups: list[list[str]] = []
        for n in names:
            if boxes[n] is None:
                continue
            for group in groups:
                if not any(_meets(boxes[m], boxes[n]) for m in group):
                    group.append(n)
                    break
            else:
                groups.append([n])
        cam = world.stage.camera
        for group in groups:
            u0, v0 = min(boxes[n][0] for n in group), min(boxes[n][1] for n in group)
            u1, v1 = max(boxes[n][2] for n in group), max(boxes[n][3] for n in group)
            geoms = [self._geoms(world, n) for n in group]
            ids = segment_geoms(
                self.renderer, world.data, cam, only=np.concatenate(geoms), box=(u0, v0, u1, v1)
            )
            for n, g in zip(group, geoms, strict=True):
                b = boxes[n]
                crop = ids[b[1] - v0 : b[3] - v0, b[0] - u0 : b[2] - u0]
                out[n] = int(np.isin(crop, g).sum())
        return out

    def fraction(self, world: Layout, name: str) -> float:
        """Visible fraction of `name`: its pixels seen in the scene / its pixels alone.

        Both counted inside the box its geoms can cover (`screen_box`), and the scene drawn
        without the objects whose boxes miss that one: a geom covers no pixel outside its box
        and depth testing is per pixel, so the counts are those of the whole image."""
        geoms = world.object_geoms(name)
        box = self.box(world, geoms)
        if box is None:
            return 0.0
        ids = self._segment(world, geoms, box, keep=True)
        alone = int(np.isin(ids, geoms).sum())
        if not alone:
            return 0.0
        ids = self._segment(world, self._drawn(world, box), box)
        return int(np.isin(ids, geoms).sum()) / alone

    def box(self, world: Layout, geoms: np.ndarray) -> tuple[int, int, int, int] | None:
        """`screen_box` of `geoms` in this probe's image (None: off the image)."""
        w, h = self.renderer.width, self.renderer.height
        return screen_box(world.model, world.data, self._camera(world), geoms, w, h)
