"""boxgrasp's episodes as a BOP dataset (bop_toolkit's docs/bop_datasets_format.md).

`export_bop(config, out)` writes, for episode i of `config` (scene_id i, im_id 0: the first
frame of the episode, which `episode_seed(config.seed, i)` rebuilds):

    out/camera.json                       the scene camera (fx, fy, cx, cy, width, height,
                                          depth_scale)
    out/dataset_info.json                 boxgrasp's own: the config, the episode seeds, each
                                          obj_id's object name and symmetric flag
    out/models/obj_ID.ply                 each object's visual mesh in mm (its vertices are
                                          the metrics' model points)
    out/models/models_info.json           diameter, extents, symmetries (perception.bop.models)
    out/test/SCENE/rgb/000000.png         the scene camera's image (lossless)
    out/test/SCENE/depth/000000.png       uint16, depth_mm / depth_scale (with the eval's
                                          sensor noise when --depth-noise asks)
    out/test/SCENE/mask/000000_GT.png     each object alone (amodal); mask_visib: its
                                          visible pixels in the scene
    out/test/SCENE/scene_camera.json      cam_K, depth_scale, cam_R_w2c, cam_t_w2c (mm)
    out/test/SCENE/scene_gt.json          cam_R_m2c (row-major), cam_t_m2c (mm), obj_id
    out/test/SCENE/scene_gt_info.json     bbox_obj, bbox_visib, px_count_*, visib_fract
    out/onboarding_static/obj_ID_up/      the target's reference views as the eval renders
                                          them (rgb, depth, mask, mask_visib, scene_camera,
                                          scene_gt), the model-free onboarding of BOP 2024
    out/test_targets_bop19.json, out/test_targets_bop24.json

Frames: BOP's and boxgrasp's camera frames are both OpenCV's (x right, y down, z forward);
the sim's MuJoCo camera is converted once, in `geometry.camera`, before anything is written.
Which targets: the eval's (`config.targets`); every object in the scene is annotated.
The onboarding views are the eval's reference views of that object (the same rng stream),
so a registration from them is the eval's registration (up to the depth PNG's step). A
folder object that is a target in several episodes keeps the views of its first one (BOP
onboards an object once; the eval registers it afresh each episode).

The dataset is written into a temporary folder beside `out` and renamed into place when
complete: an interrupted export leaves no half dataset under `out`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from geometry import invert
from perception.bop import formats as bf
from perception.bop.models import model_info
from perception.references import render_references
from perception.sim_query import render_frame
from sim.depth_noise import degrade_depth
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.bop.ids import dataset_name, object_ids
from tasks.evaluation.config import EvalConfig, episode_seed, phase_rng, sensor_noise
from tasks.evaluation.episode import _DETECT, registration_rngs  # the eval's phase streams
from tasks.exceptions import ConfigError

__all__ = ["export_bop", "DEPTH_SCALE_MM", "ExportSummary", "bbox_xywh", "camera_json"]

DEPTH_SCALE_MM = 0.1  # BOP's common choice (T-LESS, YCB-V): 0.1 mm steps, up to 6.55 m
FORMAT_VERSION = 1


class ExportSummary(dict):
    """What `export_bop` wrote: path, dataset name, scenes, images, objects, seconds."""


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """BOP's box [x, y, w, h] of a mask's pixels, as bop_toolkit's calc_2d_bbox makes it
    (w = x_max - x_min, h = y_max - y_min); [-1, -1, -1, -1] for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


def camera_json(K: np.ndarray, width: int, height: int, depth_scale: float) -> dict:
    """camera.json of intrinsics K [3, 3] at width x height pixels."""
    return {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "fx": float(K[0, 0]), "fy": float(K[1, 1]),
        "width": int(width), "height": int(height), "depth_scale": float(depth_scale),
    }  # fmt: skip


def _scene_camera(K: np.ndarray, depth_scale: float, T_world_cam: np.ndarray | None) -> dict:
    d = {"cam_K": np.asarray(K, np.float64).reshape(-1).tolist(), "depth_scale": depth_scale}
    if T_world_cam is not None:
        T_cam_world = invert(T_world_cam)
        d["cam_R_w2c"] = T_cam_world[:3, :3].reshape(-1).tolist()
        d["cam_t_w2c"] = (T_cam_world[:3, 3] * 1e3).tolist()
    return d


def _write_image_set(
    folder: Path,
    im_id: int,
    rgb: np.ndarray,
    depth: np.ndarray,
    depth_scale: float,
    masks: list[np.ndarray],
    masks_visib: list[np.ndarray],
) -> None:
    """rgb/, depth/, mask/, mask_visib/ of one image of a BOP scene folder."""
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    bf.write_rgb(folder / "rgb" / f"{im_id:06d}.png", rgb)
    bf.write_depth(folder / "depth" / f"{im_id:06d}.png", depth, depth_scale)
    for gt_id, (m, mv) in enumerate(zip(masks, masks_visib, strict=True)):
        bf.write_mask(folder / "mask" / f"{im_id:06d}_{gt_id:06d}.png", m)
        bf.write_mask(folder / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", mv)


def _gt_info(mask: np.ndarray, mask_visib: np.ndarray, depth: np.ndarray) -> dict:
    """A scene_gt_info.json entry (bop_toolkit's calc_gt_info, from rendered masks)."""
    n_all, n_visib = int(mask.sum()), int(mask_visib.sum())
    return {
        "bbox_obj": bbox_xywh(mask) if n_visib else [-1, -1, -1, -1],
        "bbox_visib": bbox_xywh(mask_visib),
        "px_count_all": n_all,
        "px_count_valid": int((mask & (depth > 0)).sum()),
        "px_count_visib": n_visib,
        "visib_fract": n_visib / n_all if n_all else 0.0,
    }


def export_bop(
    config: EvalConfig,
    out: str | os.PathLike,
    *,
    depth_scale: float = DEPTH_SCALE_MM,
    onboarding: bool = True,
    on_step: Callable[[str], None] | None = None,
) -> ExportSummary:
    """Write `config`'s episodes (scenes, onboarding views, models) as a BOP dataset at
    `out` (module docstring); ConfigError when `out` exists. Returns an ExportSummary."""
    from tasks.evaluation.episode import _build_scene  # the eval's scene, attempt by attempt

    out = Path(out)
    if out.exists():
        raise ConfigError(f"{out} exists: give a new folder for the BOP dataset")
    if not (0.0 < depth_scale <= 10.0):
        raise ConfigError(f"depth_scale must be in (0, 10] mm, got {depth_scale}")
    step = on_step or (lambda _m: None)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    t0 = time.perf_counter()
    try:
        summary = _export(config, tmp, depth_scale, onboarding, step, _build_scene)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.update(path=str(out), seconds=time.perf_counter() - t0)
    return summary


def _export(config, root: Path, depth_scale, onboarding, step, build_scene) -> ExportSummary:  # noqa: ANN001
    name = dataset_name(config)
    w, h = config.image_size
    noise = sensor_noise(config)["depth_noise"]
    models_info: dict[str, dict] = {}
    objects: dict[str, dict] = {}
    targets19, targets24, seeds = [], [], []
    models_dir = root / "models"
    models_dir.mkdir()
    K_cam = None
    for i in range(config.episodes):
        seed = episode_seed(config.seed, i)
        seeds.append(seed)
        scene = build_scene(config, seed)
        sim = Simulation(scene)
        ids = object_ids(config, i, scene)
        folder = root / "test" / f"{i:06d}"
        with SceneRenderer(sim, w, h) as renderer:
            frame = render_frame(renderer, scene.camera)
            K_cam = frame.K
            depth = frame.depth
            if noise is not None and not noise.is_off:
                # the first target's query draws its depth noise first from this stream
                depth = degrade_depth(depth, frame.K, phase_rng(seed, _DETECT, 0), noise)
            T_world_cam = sim.T_world_cam(scene.camera)
            gts, infos, masks, masks_visib = [], [], [], []
            for obj in scene.objects:
                geoms = sim.object_geoms(obj)
                alone = np.isin(renderer.geom_ids(scene.camera, only=geoms), geoms)
                visib = frame.segmentation == sim.object_id(obj)
                masks.append(alone)
                masks_visib.append(visib)
                gts.append(bf.gt_entry(sim.T_cam_obj(scene.camera, obj), ids[obj]))
                infos.append(_gt_info(alone, visib, depth))
        _write_image_set(folder, 0, frame.rgb, depth, depth_scale, masks, masks_visib)
        bf.write_json(
            folder / "scene_camera.json", {"0": _scene_camera(K_cam, depth_scale, T_world_cam)}
        )
        bf.write_json(folder / "scene_gt.json", {"0": gts})
        bf.write_json(folder / "scene_gt_info.json", {"0": infos})
        targets = (scene.target,) if config.targets == "target" else tuple(scene.objects)
        for ti, obj in enumerate(targets):
            targets19.append({"scene_id": i, "im_id": 0, "obj_id": ids[obj], "inst_count": 1})
            if onboarding:
                _onboard(config, root, scene.assets[obj], ids[obj], seed, ti, depth_scale)
        targets24.append({"scene_id": i, "im_id": 0})
        for obj in scene.objects:
            oid, asset = ids[obj], scene.assets[obj]
            if str(oid) in models_info:
                continue
            pts = asset.model_points
            faces, off = [], 0
            for m in asset.visual:
                faces.append(np.asarray(m.faces, np.int64) + off)
                off += len(m.vertices)
            bf.write_ply(models_dir / f"obj_{oid:06d}.ply", pts, np.concatenate(faces))
            models_info[str(oid)] = model_info(
                pts, symmetric=asset.symmetric, textured=asset.textured
            )
            objects[str(oid)] = {
                "name": asset.name, "source": asset.source, "symmetric": bool(asset.symmetric),
                "textured": bool(asset.textured),
            }  # fmt: skip
        step(f"scene {i} written")
    bf.write_json(
        models_dir / "models_info.json",
        dict(sorted(models_info.items(), key=lambda kv: int(kv[0]))),
    )
    bf.write_json(root / "camera.json", camera_json(K_cam, w, h, depth_scale))
    bf.write_json(root / "test_targets_bop19.json", targets19)
    bf.write_json(root / "test_targets_bop24.json", targets24)
    bf.write_json(
        root / "dataset_info.json",
        {
            "format": "bop", "boxgrasp_export": FORMAT_VERSION, "dataset": name,
            "split": "test", "config": config.to_dict(), "episode_seeds": seeds,
            "objects": objects, "depth_scale": depth_scale,
        },
    )  # fmt: skip
    return ExportSummary(
        dataset=name, scenes=config.episodes, images=config.episodes,
        objects=len(models_info), targets=len(targets19),
    )  # fmt: skip


def _onboard(
    config, root: Path, asset, obj_id: int, seed: int, ti: int, depth_scale: float
) -> None:  # noqa: ANN001
    """The target's reference views, as the eval's registration renders them, into
    onboarding_static/obj_ID_up/ (the same in every episode: `registration_rngs`)."""
    folder = root / "onboarding_static" / f"obj_{obj_id:06d}_up"
    if folder.exists():
        return
    views = render_references(
        asset, config.n_refs, registration_rngs(config, asset)[0], size=config.ref_size
    )
    cams, gts = {}, {}
    for k, v in enumerate(views):
        _write_image_set(folder, k, v.rgb, v.depth, depth_scale, [v.mask], [v.mask])
        cams[str(k)] = _scene_camera(v.K, depth_scale, None)
        gts[str(k)] = [bf.gt_entry(v.T_cam_obj, obj_id)]
    bf.write_json(folder / "scene_camera.json", cams)
    bf.write_json(folder / "scene_gt.json", gts)
