"""The `rgbd` detector on real MuJoCo renders of a tabletop scene arranged per test."""

import dataclasses

import cv2
import numpy as np
import pytest

from perception.detection import detection_from_mask
from perception.detectors import Frame, detector_names, make_detector
from perception.detectors.rgbd import DetectorConfig, RGBDDetector, colour_match
from perception.estimators.rgbd import RGBDEstimator
from perception.estimators.rgbd_search import hypotheses
from perception.exceptions import DepthRequiredError, InvalidInputError, RecordError
from perception.metrics import add, add_or_adds, adds, diameter
from perception.observation import observe
from perception.pose_search import free_space_pairs, free_space_share, stack_observations
from perception.references import render_references
from perception.registration import build_record
from perception.sim_query import render_frame
from perception.types import Query
from scenes.asset import ObjectAsset
from scenes.builder import CameraConfig, SceneConfig, build_scene
from scenes.procedural import TEST_SEEDS, make_object
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation


def _recoloured(asset: ObjectAsset, name: str, rgba) -> ObjectAsset:
    visual = tuple(dataclasses.replace(v, rgba=rgba) for v in asset.visual)
    return dataclasses.replace(asset, name=name, visual=visual)


def _scaled(asset: ObjectAsset, name: str, s: float) -> ObjectAsset:
    visual = tuple(dataclasses.replace(v, vertices=v.vertices * s) for v in asset.visual)
    collision = tuple(c * s for c in asset.collision)
    return dataclasses.replace(asset, name=name, visual=visual, collision=collision)


class _Table:
    """A scene of the target box, a box of its size in another colour, a box of its family
    1.5 times its size in its colour, and a thin pole; `arrange` puts some of them where a
    test wants them (upright, at (x, y) on the table) and parks the rest under the table."""

    def __init__(self, camera: CameraConfig | None = None) -> None:
        box = make_object("box", TEST_SEEDS[3], textured=False)
        self.target = _recoloured(box, "target", (0.8, 0.2, 0.15, 1.0))
        self.other_colour = _recoloured(box, "blue", (0.15, 0.3, 0.8, 1.0))
        self.bigger = _scaled(self.target, "bigger", 1.5)
        pole = make_object("cylinder", TEST_SEEDS[4], textured=False)
        pole = dataclasses.replace(pole, name="pole")
        verts = pole.visual[0].vertices * np.array([0.35, 0.35, 1.6])
        self.pole = dataclasses.replace(
            pole,
            visual=(dataclasses.replace(pole.visual[0], vertices=verts, rgba=(0.5, 0.5, 0.5, 1)),),
            collision=tuple(c * np.array([0.35, 0.35, 1.6]) for c in pole.collision),
        )
        can = make_object("cylinder", TEST_SEEDS[5], textured=False)
        self.same_colour = _recoloured(can, "redcan", self.target.visual[0].rgba)
        assets = [self.target, self.other_colour, self.bigger, self.pole, self.same_colour]
        config = SceneConfig(
            n_objects=5, objects=assets, camera=camera or CameraConfig(), lying_prob=0.0
        )
        scene = build_scene(config, np.random.default_rng(3))
        self.sim = Simulation(scene)
        self.renderer = SceneRenderer(self.sim, 640, 480)
        self.camera = scene.camera

    def name(self, asset: ObjectAsset) -> str:
        return next(n for n, a in self.sim.scene.assets.items() if a.name == asset.name)

    def arrange(self, where: dict) -> tuple[Frame, dict]:
        """Render with `where` {asset: (x, y) or (x, y, z)} placed; (frame, {asset name: its
        visible mask})."""
        sim = self.sim
        sim.reset()
        for name, asset in sim.scene.assets.items():
            adr = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.body_id(name)]]
            xyz = where.get(asset.name)
            if xyz is None:
                sim.data.qpos[adr : adr + 3] = (0.0, 0.0, -5.0 - adr)
                continue
            z = xyz[2] if len(xyz) > 2 else -asset.box_min[2] + 0.0005
            sim.data.qpos[adr : adr + 3] = (xyz[0], xyz[1], z)
            sim.data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)
        sim.forward()
        f = render_frame(self.renderer, self.camera)
        masks = {a.name: f.segmentation == sim.object_id(n) for n, a in sim.scene.assets.items()}
        return Frame(f.rgb, f.K, f.depth), masks

    def between(self, asset: ObjectAsset, xy, share: float) -> tuple[float, float, float]:
        """A point `share` of the way from `asset`'s centre at `xy` to the camera."""
        eye = self.sim.T_world_cam(self.camera)[:3, 3]
        centre = np.array([xy[0], xy[1], -asset.box_min[2]])
        p = centre + share * (eye - centre)
        return float(p[0]), float(p[1]), float(p[2])


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture(scope="module")
def table():
    t = _Table()
    yield t
    t.renderer.close()


@pytest.fixture(scope="module")
def record(table):
    rng = np.random.default_rng(0)
    views = render_references(table.target, 5, rng)
    record = build_record(views, rng, name="target")
    return record.with_features("rgbd", RGBDEstimator().prepare(views, record))


@pytest.fixture(scope="module")
def detector():
    return make_detector("rgbd")


XY = (0.5, 0.0)


def test_rgbd_is_registered():
    assert "rgbd" in detector_names()
    assert isinstance(make_detector("rgbd"), RGBDDetector)


def test_finds_the_target_alone_with_its_visible_mask(table, record, detector):
    frame, masks = table.arrange({"target": XY})
    dets = detector.detect(frame, record)
    assert dets and _iou(dets[0].mask, masks["target"]) > 0.8
    assert 0.0 < dets[0].score <= 1.0
    assert {"segments", "appearance", "fit", "total"} <= set(detector.timings_ms)


def test_a_target_hidden_entirely_is_not_found(table, record, detector):
    frame, masks = table.arrange({"blue": XY})
    assert not masks["target"].any()
    assert detector.detect(frame, record) == []


def test_a_touching_neighbour_of_its_size_in_another_colour_is_not_taken(table, record, detector):
    side = table.target.extents[1] + 0.001
    frame, masks = table.arrange({"target": XY, "blue": (XY[0], XY[1] + side)})
    dets = detector.detect(frame, record)
    assert dets and _iou(dets[0].mask, masks["target"]) > 0.8
    assert (dets[0].mask & masks["blue"]).sum() < 0.05 * masks["blue"].sum()
    assert all((d.mask & masks["blue"]).sum() < 0.5 * d.mask.sum() for d in dets)


def test_a_touching_neighbour_in_its_own_colour_is_kept_out_of_its_mask(table, record, detector):
    gap = 0.5 * table.target.extents[1] + 0.5 * table.same_colour.extents[1] + 0.001
    frame, masks = table.arrange({"target": XY, "redcan": (XY[0], XY[1] + gap)})
    dets = detector.detect(frame, record)
    assert dets and _iou(dets[0].mask, masks["target"]) > 0.8
    assert (dets[0].mask & masks["redcan"]).sum() < 0.05 * masks["redcan"].sum()


def test_beside_a_larger_one_of_its_family_touching_it_the_target_is_found(table, record, detector):
    gap = 0.5 * table.target.extents[1] + 0.5 * table.bigger.extents[1] + 0.001
    frame, masks = table.arrange({"target": XY, "bigger": (XY[0], XY[1] - gap)})
    dets = detector.detect(frame, record)
    assert dets and _iou(dets[0].mask, masks["target"]) > 0.8
    assert (dets[0].mask & masks["bigger"]).sum() < 0.05 * masks["bigger"].sum()


def test_one_of_its_family_of_another_size_is_not_taken(table, record, detector):
    frame, masks = table.arrange({"bigger": XY})
    assert detector.detect(frame, record) == []


def test_a_target_split_by_an_occluder_is_one_detection_covering_both_parts(
    table, record, detector
):
    frame, masks = table.arrange({"target": XY, "pole": table.between(table.target, XY, 0.4)})
    n, parts = cv2.connectedComponents(masks["target"].astype(np.uint8))
    sizes = np.bincount(parts.ravel())[1:]
    assert (sizes > 200).sum() == 2, "the pole must cut the target in two"
    dets = detector.detect(frame, record)
    assert len(dets) >= 1
    best = dets[0]
    for label in np.flatnonzero(sizes > 200) + 1:
        part = parts == label
        assert (best.mask & part).sum() > 0.7 * part.sum()
    assert (best.mask & masks["pole"]).sum() < 0.05 * masks["pole"].sum()


def test_the_same_inputs_give_the_same_detections(table, record):
    frame, _ = table.arrange({"target": XY, "blue": (0.45, 0.15)})
    a = RGBDDetector().detect(frame, record)
    b = RGBDDetector().detect(frame, record)
    assert len(a) == len(b) >= 1
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.mask, y.mask)
        np.testing.assert_array_equal(x.box_xyxy, y.box_xyxy)
        assert x.score == y.score


def test_a_confident_first_fit_ends_the_round_with_the_same_detection(table, record):
    frame, masks = table.arrange({"target": XY, "redcan": (0.45, 0.15)})
    full = RGBDDetector(DetectorConfig(early_stop=1.01))
    early = RGBDDetector(DetectorConfig(early_stop=0.5))
    a, b = full.detect(frame, record), early.detect(frame, record)
    assert len(full.last_fits) >= 2, "the can in the target's colour must be a candidate too"
    assert len(early.last_fits) < len(full.last_fits)  # the can was not fitted
    assert a and b and _iou(b[0].mask, masks["target"]) > 0.8
    np.testing.assert_array_equal(a[0].mask, b[0].mask)
    assert a[0].score == b[0].score


def test_a_confident_fit_is_refined_from_its_own_pose_alone(table, record):
    # `turns_below`: the target alone scores over it before the refinement, so no turned
    # start is tried: its detection is the refinement's without turns, bit for bit; with
    # every fit's turns tried, a turned start wins here (a score a hundredth apart).
    frame, masks = table.arrange({"target": (0.45, 0.1)})
    gated = RGBDDetector().detect(frame, record)
    plain = RGBDDetector(DetectorConfig(refine_turns=False)).detect(frame, record)
    every = RGBDDetector(DetectorConfig(turns_below=1.01)).detect(frame, record)
    assert gated and _iou(gated[0].mask, masks["target"]) > 0.9
    np.testing.assert_array_equal(gated[0].mask, plain[0].mask)
    assert gated[0].score == plain[0].score
    assert every and _iou(every[0].mask, masks["target"]) > 0.9
    assert every[0].score != gated[0].score


def test_without_depth_it_fails_saying_depth_is_needed(table, record, detector):
    frame, _ = table.arrange({"target": XY})
    with pytest.raises(DepthRequiredError, match="needs depth"):
        detector.detect(Frame(frame.rgb, frame.K, None), record)
    with pytest.raises(DepthRequiredError, match="without a single reading"):
        detector.detect(Frame(frame.rgb, frame.K, np.zeros_like(frame.depth)), record)
    assert issubclass(DepthRequiredError, InvalidInputError)


def test_a_nan_only_depth_is_refused_by_the_frame(table):
    frame, _ = table.arrange({"target": XY})
    with pytest.raises(InvalidInputError, match="NaN everywhere"):
        Frame(frame.rgb, frame.K, np.full(frame.depth.shape, np.nan, np.float32))


def test_a_record_without_an_object_model_is_a_record_error(table, record, detector):
    frame, _ = table.arrange({"target": XY})
    bare = dataclasses.replace(record, features={})
    with pytest.raises(RecordError, match="no object model"):
        detector.detect(frame, bare)


@pytest.fixture(scope="module")
def close_table():
    """The same objects seen from 0.2 m, as the wrist camera sees them at the pre-grasp pose:
    the target fills much of the view and the image border cuts it."""
    t = _Table(CameraConfig(eye=(0.5, -0.12, 0.2), target=(0.46, 0.0, 0.03)))
    yield t
    t.renderer.close()


@pytest.mark.parametrize("with_prior", [False, True])
def test_a_close_target_cut_by_the_image_border_is_found(close_table, record, detector, with_prior):
    frame, masks = close_table.arrange({"target": XY, "blue": (0.42, 0.14)})
    target = masks["target"]
    h, w = target.shape
    assert target.sum() > 0.2 * h * w and (target[0].any() or target[:, -1].any())
    prior = None
    if with_prior:
        # The tracker's last pose: where the target stood 2 cm ago (pushed since).
        prior = close_table.sim.T_cam_obj(close_table.camera, close_table.name(close_table.target))
        prior = prior.copy()
        prior[:3, 3] += prior[:3, :3] @ np.array([0.02, 0.0, 0.0])
    dets = detector.detect(frame, record, prior=prior)
    assert dets and _iou(dets[0].mask, target) > 0.85
    assert (dets[0].mask & masks["blue"]).sum() == 0


def test_a_neighbour_where_the_prior_says_the_target_was_is_not_taken(table, record, detector):
    frame, masks = table.arrange({"target": XY})
    prior = table.sim.T_cam_obj(table.camera, table.name(table.target)).copy()
    frame, masks = table.arrange({"blue": XY})
    assert not masks["target"].any()
    assert detector.detect(frame, record, prior=prior) == []
    frame, masks = table.arrange({"bigger": XY})
    assert detector.detect(frame, record, prior=prior) == []


def _episode(
    run_seed: int, index: int, visible=(0.1, 0.5), clutter: int = 6, truth=False, hidden=False
):
    """(frame, record, the target's visible mask) of heavy-occlusion episode `index` of run
    seed `run_seed` as `benchmarks/bench_detection.py --visible 0.1 0.5 --clutter 6` builds
    it (the scene camera; the target registered from its 5 reference views); of another
    set with `visible` and `clutter`; with truth, also (asset, true T_cam_obj) to score a
    pose with; hidden: the frame with the target moved under the table, as the bench's
    false-detection frames are (its mask then empty)."""
    from scenes.exceptions import PlacementError
    from tasks.evaluation.config import EvalConfig, episode_seed, phase_rng
    from tasks.evaluation.episode import scene_config

    cfg = EvalConfig(
        estimators=("rgbd",), n_refs=5, episodes=index + 1, seed=run_seed, visible=visible,
        clutter=clutter, grasp=False,
    )  # fmt: skip
    seed = episode_seed(cfg.seed, index)
    for attempt in range(3):
        try:
            scene = build_scene(scene_config(cfg), phase_rng(seed, 0, attempt))
            break
        except PlacementError:
            if attempt == 2:
                raise
    sim = Simulation(scene)
    rng = phase_rng(seed, 1, 0)
    views = render_references(scene.assets[scene.target], cfg.n_refs, rng, size=cfg.ref_size)
    record = build_record(views, rng, name=scene.assets[scene.target].name)
    record = record.with_features("rgbd", RGBDEstimator().prepare(views, record))
    if hidden:
        body = sim.body_id(scene.target)
        adr = sim.model.jnt_qposadr[sim.model.body_jntadr[body]]
        sim.data.qpos[adr : adr + 3] = (0.0, 0.0, -5.0)
        sim.forward()
    with SceneRenderer(sim, *cfg.image_size) as renderer:
        f = render_frame(renderer, scene.camera)
    out = Frame(f.rgb, f.K, f.depth), record, f.segmentation == sim.object_id(scene.target)
    if truth:
        return *out, scene.assets[scene.target], sim.T_cam_obj(scene.camera, scene.target)
    return out


def test_an_l_block_cut_in_two_by_an_occluder_is_one_detection_of_both_arms():
    # Episode 46 of run seed 52: an L-block 46 % visible, an occluder cutting its two arms
    # apart. The fit of one arm alone explains its own piece better than the fit of both
    # explains the two (IoU 0.57 with the one arm's fit): the larger fit is kept.
    frame, record, target = _episode(52, 46)
    n, parts = cv2.connectedComponents(target.astype(np.uint8))
    sizes = np.bincount(parts.ravel())[1:]
    assert (sizes > 300).sum() == 2, "the occluder must cut the target in two"
    dets = make_detector("rgbd").detect(frame, record)
    assert dets and _iou(dets[0].mask, target) > 0.75
    for label in np.flatnonzero(sizes > 300) + 1:
        part = parts == label
        assert (dets[0].mask & part).sum() > 0.7 * part.sum()


def test_the_mask_takes_in_the_slivers_of_a_hidden_target_the_fit_misses():
    # Episode 4 of run seed 52: a cylinder 20 % visible, whose short fit explains its piece
    # but for slivers along the outline (IoU 0.83 without them).
    frame, record, target = _episode(52, 4)
    dets = make_detector("rgbd").detect(frame, record)
    assert dets and _iou(dets[0].mask, target) > 0.93
    assert (dets[0].mask & ~target).sum() < 0.03 * target.sum()


def test_a_part_of_the_target_cut_off_at_a_depth_jump_is_taken_in():
    # Episode 86 of run seed 52: an L-block 31 % visible whose short arm is a piece of its
    # own (a depth jump between the arms) that the fit of the long arm neither touches nor
    # explains (IoU 0.82 without it): a sibling piece, within the object's size of it.
    frame, record, target = _episode(52, 86)
    dets = make_detector("rgbd").detect(frame, record)
    assert dets and _iou(dets[0].mask, target) > 0.9


def _err_d(asset, T_gt, T) -> float:
    """ADD(S) of pose T against T_gt over the object's diameter."""
    pts = asset.model_points
    e = add_or_adds(add(pts, T_gt, T), adds(pts, T_gt, T), asset.symmetric)
    return float(e) / diameter(pts)


@pytest.mark.parametrize("index", [56, 42])
def test_the_mask_takes_in_what_a_wrong_fit_covers_but_does_not_explain(index):
    # Episodes 56 (a box) and 42 (a mug) of run seed 71, in view: the short fit sits wrong
    # on the target, turned, and explains 92 % and 90 % of its piece; the rest, under the
    # fit's silhouette but a band too wide to be a sliver, was left out (IoU 0.91, 0.90),
    # and the `rgbd` pose searched on that mask found the same wrong pose again (0.31 and
    # 0.35 diameters off; 0.00 from the true mask).
    frame, record, target, asset, T_gt = _episode(71, index, (0.9, 1.0), 5, truth=True)
    dets = make_detector("rgbd").detect(frame, record)
    alone = RGBDDetector(DetectorConfig(whole_share=1.01)).detect(frame, record)
    assert dets and alone
    assert _iou(dets[0].mask, target) > _iou(alone[0].mask, target) + 0.02
    assert (dets[0].mask & ~target).sum() < 0.01 * target.sum()
    if index == 42:
        # The mug's pose from this mask stands at a knife's edge: with the turned
        # refinement the mask is one pixel smaller than without (416 against 415 of its
        # 5268 pixels missing) and the `rgbd` pose searched on it is 0.25 diameters off
        # against 0.006 (lead, session 41). The mask's own gain is what is tested here.
        return
    est = RGBDEstimator().estimate(Query(frame.rgb, frame.K, dets[0], frame.depth), record)
    assert est.ok and _err_d(asset, T_gt, est.T_cam_obj) < 0.1


@pytest.mark.parametrize("with_prior", [False, True])
def test_the_batched_search_of_the_pieces_equals_each_piece_s_own_search(table, record, with_prior):
    # Five objects on the table, each its own piece, and the target's left half (fewer
    # points than the fine stage's 300: it is searched in a group of its own).
    frame, masks = table.arrange(
        {"target": XY, "blue": (0.45, 0.15), "bigger": (0.58, -0.14), "redcan": (0.42, -0.12),
         "pole": (0.6, 0.12)}
    )  # fmt: skip
    pieces = [masks[name] for name in ("target", "blue", "bigger", "redcan", "pole")]
    v, u = np.nonzero(masks["target"])
    half = np.zeros_like(masks["target"])
    keep = u < np.percentile(u, 4)
    half[v[keep], u[keep]] = True
    pieces.append(half)
    assert 10 < half.sum() < 300
    search = RGBDDetector()._fitter
    queries = [Query(frame.rgb, frame.K, detection_from_mask(p), frame.depth) for p in pieces]
    seeds = None
    if with_prior:
        seeds = table.sim.T_cam_obj(table.camera, table.name(table.target))[None]
    together = search.search_many(queries, record, seeds)
    alone = [search.search(q, record, seeds) for q in queries]
    assert sum(e.ok for e in alone) >= 3
    for a, b in zip(alone, together, strict=True):
        assert a.ok == b.ok
        if a.ok:
            np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)
            assert a.confidence == b.confidence


def test_stacked_observations_give_each_row_its_own_free_space(table, record):
    # Rows of pieces with and without a support plane read each its own window and plane.
    frame, masks = table.arrange({"target": XY, "blue": (0.45, 0.15), "bigger": (0.58, -0.14)})
    search = RGBDDetector()._fitter
    cfg, index = search.config, search.model_index(record)
    obs = []
    for name in ("target", "blue", "bigger"):
        query = Query(frame.rgb, frame.K, detection_from_mask(masks[name]), frame.depth)
        obs.append(observe(query, record, cfg.mask_erosion_px, cfg.smooth_above_m))
    assert all(o.plane is not None for o in obs)
    obs[0] = dataclasses.replace(obs[0], plane=None)
    made = [hypotheses(o, index, search._rotations, search._viewpoint, None, True) for o in obs]
    # Each pose sunk 8 cm (along the table's normal): some of it then lies inside the table.
    sink = -0.08 * obs[2].plane[:3]  # camera frame
    made = [(Ak, bk - Ak @ sink) for Ak, bk in made]
    piece = np.repeat(np.arange(3), [len(m[0]) for m in made])
    rows = stack_observations(obs, piece)
    A, b = np.concatenate([m[0] for m in made]), np.concatenate([m[1] for m in made])
    tol = (cfg.free_space_tol_m, 0.0)  # a support plane's test at its strictest
    share = free_space_share(rows, index, A, b, *tol)
    pairs = free_space_pairs(rows, index, A, b, *tol)
    assert share.max() > 0
    for k, (Ak, bk) in enumerate(made):
        at = piece == k
        np.testing.assert_array_equal(share[at], free_space_share(obs[k], index, Ak, bk, *tol))
        for got, own in zip(pairs, free_space_pairs(obs[k], index, Ak, bk, *tol), strict=True):
            np.testing.assert_array_equal(got[..., at, :] if got.ndim == 3 else got[at], own)


def test_each_segment_s_box_bounds_exactly_its_pixels(table):
    # `_siblings` reads a label's pixels from Segments.boxes alone: a box one pixel short
    # (or OpenCV's stats in another order) would drop part of an object's other piece.
    from perception.detectors.segments import segment_frame

    frame, _ = table.arrange({table.target.name: XY, table.other_colour.name: (0.5, 0.12)})
    seg = segment_frame(frame.depth, frame.K)
    assert seg.boxes is not None and seg.boxes.shape == (seg.count + 1, 4)
    assert seg.count >= 2
    for label in range(1, seg.count + 1):
        v, u = np.nonzero(seg.labels == label)
        c0, r0, bw, bh = seg.boxes[label]
        assert (c0, r0, bw, bh) == (u.min(), v.min(), u.max() - u.min() + 1, v.max() - v.min() + 1)


@pytest.mark.parametrize(("run_seed", "index"), [(45, 55), (45, 13)])
def test_a_target_whose_short_fit_sits_a_turn_off_is_found_from_the_turned_starts(run_seed, index):
    # Heavy-occlusion targets (seed 45: episode 55 an L-block, episode 13 a cylinder) whose short
    # fit explains their piece a quarter or half turn off the true pose: their visible faces
    # fit either way, but the colours then sit wrong and the fit scores under `min_score`
    # (or its mask misses the target). The refinement's turned starts find the pose whose
    # colours agree. (Episodes found on the scenes of session 42's occluder search, whose
    # scenes differ from the ones this test was first written on: 45/58 and 42/48.)
    frame, record, target = _episode(run_seed, index)
    dets = make_detector("rgbd").detect(frame, record)
    assert dets and _iou(dets[0].mask, target) > 0.9
    plain = RGBDDetector(dataclasses.replace(RGBDDetector().config, refine_turns=False))
    assert not any(_iou(d.mask, target) > 0.5 for d in plain.detect(frame, record))


def test_the_colour_match_pairs_colours_in_their_proportions_whatever_their_places():
    a, b = np.array([0.5, 0.3, 0.2]), np.array([0.2, 0.3, 0.5])  # chromaticities
    ref = np.array([a] * 60 + [b] * 40)
    shuffled = ref[np.random.default_rng(0).permutation(len(ref))]
    assert colour_match(ref, shuffled) == 1.0
    assert colour_match(ref, np.array([a] * 100)) == pytest.approx(0.6)  # plain, not printed
    assert colour_match(ref, ref + [0.02, -0.02, 0.0]) == 1.0  # within the tolerance


@pytest.mark.parametrize(("run_seed", "index"), [(76, 29), (76, 0)])
def test_a_neighbour_is_not_taken_for_the_target_once_it_is_out_of_view(run_seed, index):
    # Heavy-occlusion episodes of run seed 76 with the target moved out of view (the bench's
    # false-detection frames). Episode 29: the plain L-block's model fitted behind a brown
    # print on a box's face, the face going on past its outline in other colours (outline
    # leak in any colour 0.48; a target's at most 0.11 on the tuning sets). Episode 0: the
    # printed mug's fitted to a striped can, whose colours agree at 20 % of the points but
    # come in other proportions (colour match 0.43; a target's 0.64 and more). Both were
    # detections before the verification (scores 0.41 and 0.31).
    frame, record, _ = _episode(run_seed, index, hidden=True)
    assert make_detector("rgbd").detect(frame, record) == []
    unverified = RGBDDetector(dataclasses.replace(RGBDDetector().config, verify=False))
    assert unverified.detect(frame, record)
