"""A boxgrasp eval's scenes exported as a BOP dataset and read back (perception.bop.dataset):
the same images, depths (within the depth step), masks, K and poses as the episodes; the
camera axes checked by projection; nothing half-written; bad files refused with the mistake."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from geometry import project
from perception.bop.dataset import BopDataset
from perception.bop.formats import BopFormatError, read_depth, write_depth
from perception.sim_query import render_frame
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.bop.export import export_bop
from tasks.evaluation.config import EvalConfig, episode_seed
from tasks.evaluation.episode import _build_scene
from tasks.exceptions import ConfigError

CONFIG = EvalConfig(
    estimators=("oracle",), episodes=2, clutter=3, image_size=(320, 240), n_refs=3,
    ref_size=128, grasp=False, seed=5,
)  # fmt: skip


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("bop") / "bgset"
    summary = export_bop(CONFIG, out)
    return out, summary


@pytest.fixture(scope="module")
def episodes():
    """Each episode's scene, rebuilt and rendered as the eval does."""
    out = []
    for i in range(CONFIG.episodes):
        scene = _build_scene(CONFIG, episode_seed(CONFIG.seed, i))
        sim = Simulation(scene)
        with SceneRenderer(sim, *CONFIG.image_size) as r:
            frame = render_frame(r, scene.camera)
            poses = {n: sim.T_cam_obj(scene.camera, n) for n in scene.objects}
            seg = {n: frame.segmentation == sim.object_id(n) for n in scene.objects}
            out.append((scene, frame, poses, seg, sim.T_world_cam(scene.camera)))
    return out


def test_export_writes_bop_s_files(exported):
    out, summary = exported
    assert summary["scenes"] == 2 and summary["dataset"].startswith("bg")
    for name in ("camera.json", "models/models_info.json", "test_targets_bop19.json",
                 "test_targets_bop24.json", "dataset_info.json",
                 "test/000000/scene_gt_info.json", "test/000001/depth/000000.png"):  # fmt: skip
        assert (out / name).is_file(), name
    assert not list(out.parent.glob(".bgset.partial-*"))
    cam = json.loads((out / "camera.json").read_text())
    assert (cam["width"], cam["height"], cam["depth_scale"]) == (320, 240, 0.1)


def test_the_dataset_reads_back_as_the_episodes(exported, episodes):
    ds = BopDataset(exported[0])
    assert ds.scene_ids == (0, 1)
    for i, (scene, frame, poses, seg, T_world_cam) in enumerate(episodes):
        im = ds.image(i, 0)
        assert np.abs(im.K - frame.K).max() < 1e-9
        assert (im.rgb == frame.rgb).all()
        step_m = 0.1e-3
        assert np.abs(im.depth - frame.depth).max() <= 0.5 * step_m + 1e-6
        assert np.abs(im.T_world_cam - T_world_cam).max() < 1e-6
        assert len(im.instances) == len(scene.objects)
        for inst, name in zip(im.instances, scene.objects, strict=True):
            T = poses[name]
            assert np.abs(inst.T_cam_obj[:3, 3] - T[:3, 3]).max() < 1e-6  # metres
            assert np.abs(inst.T_cam_obj[:3, :3] - T[:3, :3]).max() < 1e-6  # rad, small
            assert (inst.mask_visib == seg[name]).all()
            assert (inst.mask >= inst.mask_visib).all()  # amodal holds the visible
            if inst.mask.any():
                assert inst.visib_fract == pytest.approx(seg[name].sum() / inst.mask.sum())


def test_gt_poses_project_onto_their_masks_pixel_by_pixel(exported):
    """BOP's camera axes are OpenCV's: the model's vertices projected with cam_K and the
    pose land on the object's own (amodal) mask, and its box matches bbox_obj."""
    ds = BopDataset(exported[0])
    info = json.loads((exported[0] / "test/000000/scene_gt_info.json").read_text())["0"]
    im = ds.image(0, 0)
    checked = 0
    for inst in im.instances:
        uv = project(im.K, inst.T_cam_obj, ds.model_points(inst.obj_id))
        h, w = inst.mask.shape
        inside = (uv[:, 0] > 1) & (uv[:, 0] < w - 2) & (uv[:, 1] > 1) & (uv[:, 1] < h - 2)
        if inside.sum() < 10:
            continue
        px = np.round(uv[inside]).astype(int)
        # within one pixel of the mask (a vertex on the silhouette rounds either way)
        hit = [inst.mask[v - 1 : v + 2, u - 1 : u + 2].any() for u, v in px]
        assert np.mean(hit) == 1.0
        if inside.all():
            x, y, bw, bh = info[inst.gt_id]["bbox_obj"]
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            assert abs(lo[0] - x) < 1.5 and abs(lo[1] - y) < 1.5
            assert abs(hi[0] - (x + bw)) < 1.5 and abs(hi[1] - (y + bh)) < 1.5
        checked += 1
    assert checked >= 2


def test_bop19_and_bop24_targets_name_the_same_instances_here(exported):
    ds = BopDataset(exported[0])
    t19, t24 = ds.targets("bop19"), ds.targets("bop24")
    assert len(t19) == CONFIG.episodes  # the eval's one target per scene
    assert set(t19) <= set(t24)  # bop24: every annotated object of each image
    assert len(t24) == CONFIG.episodes * CONFIG.clutter


def test_onboarding_views_are_the_eval_s_references(exported):
    from perception.references import render_references
    from tasks.evaluation.episode import registration_rngs

    out = exported[0]
    ds = BopDataset(out)
    (t,) = [x for x in ds.targets() if x[0] == 0]
    views = ds.onboarding_views(t[2])
    assert views is not None and len(views) == CONFIG.n_refs
    scene = _build_scene(CONFIG, episode_seed(CONFIG.seed, 0))
    asset = scene.assets[scene.target]
    ref = render_references(
        asset, CONFIG.n_refs, registration_rngs(CONFIG, asset)[0], size=CONFIG.ref_size
    )
    for v, r in zip(views, ref, strict=True):
        assert (v.rgb == r.rgb).all() and (v.mask == r.mask).all()
        assert np.abs(v.T_cam_obj - r.T_cam_obj).max() < 1e-6
        assert np.abs(v.depth - r.depth).max() <= 0.5e-4 + 1e-6


def test_export_refuses_an_existing_folder_and_leaves_nothing_when_interrupted(tmp_path):
    (tmp_path / "there").mkdir()
    with pytest.raises(ConfigError, match="exists"):
        export_bop(CONFIG, tmp_path / "there")

    def stop(msg: str) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export_bop(CONFIG.with_(episodes=1), tmp_path / "new", onboarding=False, on_step=stop)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["there"]


def test_bad_dataset_files_are_refused_naming_the_mistake(exported, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(exported[0], bad)
    scene = bad / "test/000000"
    # depth written in metres-as-mm units: a depth_scale 1000 x too large
    cams = json.loads((scene / "scene_camera.json").read_text())
    cams["0"]["depth_scale"] = 100.0
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    with pytest.raises(BopFormatError, match="millimetres read as metres"):
        BopDataset(bad).image(0, 0)
    cams["0"]["depth_scale"] = 0.1
    cams["0"]["cam_K"][2] = 1000.0  # cx of a larger image
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    with pytest.raises(BopFormatError, match="another image size"):
        BopDataset(bad).image(0, 0)
    cams["0"]["cam_K"][2] = 159.5
    (scene / "scene_camera.json").write_text(json.dumps(cams))
    gt = json.loads((scene / "scene_gt.json").read_text())
    g = gt["0"][0]
    R = np.reshape(g["cam_R_m2c"], (3, 3))
    g["cam_R_m2c"] = (np.diag([1.0, -1, -1]) @ R).reshape(-1).tolist()  # OpenGL axes
    g["cam_t_m2c"] = (np.diag([1.0, -1, -1]) @ g["cam_t_m2c"]).tolist()
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    with pytest.raises(BopFormatError, match="OpenGL"):
        BopDataset(bad).image(0, 0)
    (scene / "scene_gt.json").write_text('{"0": [')
    with pytest.raises(BopFormatError, match="not valid JSON"):
        BopDataset(bad).image(0, 0)
    with pytest.raises(BopFormatError, match="no test/ folder"):
        BopDataset(bad / "models")


def test_depth_png_steps_are_the_depth_scale(tmp_path):
    d = np.array([[0.5, 1.23456]], np.float32)
    write_depth(tmp_path / "d.png", d, 0.1)
    assert np.allclose(read_depth(tmp_path / "d.png", 0.1), [[0.5, 1.2346]], atol=1e-7)


def test_a_folder_s_objects_keep_one_obj_id_across_scenes(tmp_path):
    import trimesh

    from scenes.importer import load_objects

    folder = tmp_path / "objs"
    folder.mkdir()
    trimesh.creation.box((0.05, 0.04, 0.03)).export(folder / "a_box.obj")
    trimesh.creation.cylinder(radius=0.025, height=0.08, sections=32).export(folder / "b_can.obj")
    trimesh.creation.box((0.07, 0.03, 0.02)).export(folder / "c_bar.obj")
    names = [a.name for a in load_objects(folder)]
    cfg = CONFIG.with_(objects=str(folder), clutter=2, episodes=3, n_refs=2)
    out = tmp_path / "set"
    export_bop(cfg, out, onboarding=False)
    ds = BopDataset(out)
    assert set(ds.models_info) <= {1, 2, 3}
    for oid, obj in ds.info["objects"].items():
        assert obj["name"] == names[int(oid) - 1]
    for s in ds.scene_ids:
        ids = [x.obj_id for x in ds.image(s, 0, masks=False).instances]
        assert len(ids) == 2 and all(1 <= i <= 3 for i in ids)


class _CountingRenderer:
    """A SceneRenderer that counts its segmentation passes."""

    def __init__(self, renderer: SceneRenderer) -> None:
        self.renderer, self.passes = renderer, 0
        self.width, self.height = renderer.width, renderer.height

    def geom_ids(self, *args, **kwargs):
        self.passes += 1
        return self.renderer.geom_ids(*args, **kwargs)


def test_amodal_masks_drawn_together_are_each_object_drawn_alone():
    """Objects whose projected boxes are disjoint share one segmentation pass: every mask is
    still the one pass per object (sim.visibility's way) gives, pixel for pixel."""
    from tasks.bop.export import amodal_masks

    cfg = CONFIG.with_(clutter=6)
    passes = 0
    for i in range(3):
        scene = _build_scene(cfg, episode_seed(11, i))
        sim = Simulation(scene)
        with SceneRenderer(sim, *cfg.image_size) as r:
            K = r.K(scene.camera)
            poses = [sim.T_cam_obj(scene.camera, n) for n in scene.objects]
            counting = _CountingRenderer(r)
            got = amodal_masks(sim, counting, scene.camera, K, poses)
            passes += counting.passes
            for n, m in zip(scene.objects, got, strict=True):
                geoms = sim.object_geoms(n)
                one = np.isin(r.geom_ids(scene.camera, only=geoms), geoms)
                assert (m == one).all(), n
                assert m.any()
    assert passes < 3 * cfg.clutter  # some passes were shared


def test_two_workers_write_the_files_one_writes(exported, tmp_path):
    """Scenes written by two spawned workers: every file the same, byte for byte."""
    one = exported[0]
    two = tmp_path / "two"
    export_bop(CONFIG, two, workers=2)
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file())
    for f in files:
        assert (one / f).read_bytes() == (two / f).read_bytes(), f
