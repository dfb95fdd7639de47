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
folder object that is a target in several episodes is onboarded once (BOP onboards an
object once; its views are the same in every episode, `registration_rngs`).

Scenes are written by `workers` spawned processes in parallel (a renderer each, started
before any renderer exists here; `tasks.evaluation.backends.PoolBackend`), or here for one:
each returns what the dataset-wide files need of its scene and this process writes those
in scene order, so the files are the same byte for byte whatever the number of workers.
A folder object's onboarding folder is claimed with mkdir and its model renamed into place,
so two workers meeting it write it once. Amodal masks (`amodal_masks`) share segmentation
passes among objects whose projected boxes are disjoint.

The dataset is written into a temporary folder beside `out` and renamed into place when
complete: an interrupted export leaves no half dataset under `out`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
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
from tasks.exceptions import ConfigError, TaskError

__all__ = [
    "export_bop", "DEPTH_SCALE_MM", "ExportSummary", "ExportError", "amodal_masks", "bbox_xywh",
    "camera_json", "scene_outcome",
]  # fmt: skip

DEPTH_SCALE_MM = 0.1  # BOP's common choice (T-LESS, YCB-V): 0.1 mm steps, up to 6.55 m
FORMAT_VERSION = 1


class ExportSummary(dict):
    """What `export_bop` wrote: path, dataset name, scenes, images, objects, targets,
    seconds, and stage_s: the seconds its scenes spent in each stage, summed over the
    workers (scene: building and settling; render: the renderer's upload and the frame;
    masks: the amodal masks; write: the scene's files; onboarding; models)."""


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
    workers: int | None = None,
) -> ExportSummary:
    """Write `config`'s episodes (scenes, onboarding views, models) as a BOP dataset at
    `out` (module docstring); ConfigError when `out` exists. workers: spawned processes
    writing scenes in parallel (default `config.workers`; the files are the same as one
    process writes). Returns an ExportSummary."""
    out = Path(out)
    if out.exists():
        raise ConfigError(f"{out} exists: give a new folder for the BOP dataset")
    if not (0.0 < depth_scale <= 10.0):
        raise ConfigError(f"depth_scale must be in (0, 10] mm, got {depth_scale}")
    workers = config.workers if workers is None else int(workers)
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    step = on_step or (lambda _m: None)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    t0 = time.perf_counter()
    try:
        (tmp / "models").mkdir()
        job = _Job(config, str(tmp), float(depth_scale), bool(onboarding))
        scenes = _write_scenes(job, min(workers, config.episodes), step)
        summary = _finish(config, tmp, depth_scale, scenes)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.update(path=str(out), seconds=time.perf_counter() - t0)
    return summary


@dataclass(frozen=True)
class _Job:
    """What writing one scene needs (sent to spawned workers): the config, the partial
    dataset's folder, the depth PNGs' scale (mm), whether to write onboarding views."""

    config: EvalConfig
    root: str
    depth_scale: float
    onboarding: bool


def _write_scenes(job: _Job, workers: int, step: Callable[[str], None]) -> list[dict]:
    """Each scene's `_export_scene` facts, in scene order; with workers > 1 from that many
    spawned processes (`tasks.evaluation.backends.PoolBackend`, a renderer each)."""
    n = job.config.episodes
    if workers <= 1:
        done = []
        for i in range(n):
            done.append(_export_scene(job, i))
            step(f"scene {i} written")
        return done
    from tasks.evaluation.backends import PoolBackend

    got: dict[int, dict] = {}
    with PoolBackend(job, workers, run=scene_outcome) as pool:  # type: ignore[arg-type]
        for i in range(n):
            pool.submit(i)
        while pool.pending:
            i, (kind, value) = pool.next_done()
            if kind != "ok":
                raise ExportError(f"scene {i}: {str(value).splitlines()[0]}")
            got[i] = value
            step(f"scene {i} written")
    return [got[i] for i in range(n)]


class ExportError(TaskError):
    """A scene of the export failed in a worker process (its first line of error)."""


def scene_outcome(job: _Job, index: int) -> tuple[str, object]:
    """("ok", `_export_scene` facts) or ("error", text): what a pool worker runs."""
    from tasks.evaluation.episode import format_exception

    try:
        return ("ok", _export_scene(job, index))
    except Exception as exc:  # the parent raises it as the export's error
        return ("error", format_exception(exc))


# What this process wrote already, per dataset folder (a folder object recurs across scenes).
_WRITTEN: dict[str, set] = {}


def _export_scene(job: _Job, i: int) -> dict:
    """Write scene i (test/00000i/, its targets' onboarding views, its objects' models) and
    return what the dataset-wide files need of it: seed, K, BOP 2019 targets, models_info
    and object entries (the same whichever process writes it)."""
    from tasks.evaluation.episode import _build_scene  # the eval's scene, attempt by attempt

    config, root, depth_scale = job.config, Path(job.root), job.depth_scale
    written = _WRITTEN.setdefault(job.root, set())
    w, h = config.image_size
    noise = sensor_noise(config)["depth_noise"]
    seed = episode_seed(config.seed, i)
    t = {"start": time.perf_counter()}
    scene = _build_scene(config, seed)
    sim = Simulation(scene)
    ids = object_ids(config, i, scene)
    folder = root / "test" / f"{i:06d}"
    t["scene"] = time.perf_counter()
    with SceneRenderer(sim, w, h) as renderer:
        frame = render_frame(renderer, scene.camera)
        K_cam = frame.K
        depth = frame.depth
        if noise is not None and not noise.is_off:
            # the first target's query draws its depth noise first from this stream
            depth = degrade_depth(depth, frame.K, phase_rng(seed, _DETECT, 0), noise)
        T_world_cam = sim.T_world_cam(scene.camera)
        poses = [sim.T_cam_obj(scene.camera, obj) for obj in scene.objects]
        t["render"] = time.perf_counter()
        masks = amodal_masks(sim, renderer, scene.camera, K_cam, poses)
        gts, infos, masks_visib = [], [], []
        for obj, T, alone in zip(scene.objects, poses, masks, strict=True):
            visib = frame.segmentation == sim.object_id(obj)
            masks_visib.append(visib)
            gts.append(bf.gt_entry(T, ids[obj]))
            infos.append(_gt_info(alone, visib, depth))
    t["masks"] = time.perf_counter()
    _write_image_set(folder, 0, frame.rgb, depth, depth_scale, masks, masks_visib)
    bf.write_json(
        folder / "scene_camera.json", {"0": _scene_camera(K_cam, depth_scale, T_world_cam)}
    )
    bf.write_json(folder / "scene_gt.json", {"0": gts})
    bf.write_json(folder / "scene_gt_info.json", {"0": infos})
    t["write"] = time.perf_counter()
    targets = (scene.target,) if config.targets == "target" else tuple(scene.objects)
    targets19 = []
    for obj in targets:
        targets19.append({"scene_id": i, "im_id": 0, "obj_id": ids[obj], "inst_count": 1})
        if job.onboarding and ("onboarding", ids[obj]) not in written:
            written.add(("onboarding", ids[obj]))
            _onboard(config, root, scene.assets[obj], ids[obj], depth_scale)
    t["onboarding"] = time.perf_counter()
    models_info, objects = {}, {}
    for obj in scene.objects:
        oid, asset = ids[obj], scene.assets[obj]
        if ("model", oid) not in written:
            written.add(("model", oid))
            models_info[str(oid)], objects[str(oid)] = _write_model(root, asset, oid)
    t["models"] = time.perf_counter()
    marks = list(t.items())
    return {
        "index": i, "seed": seed, "K": K_cam.tolist(), "targets19": targets19,
        "models_info": models_info, "objects": objects,
        "stage_s": {k: v - marks[n][1] for n, (k, v) in enumerate(marks[1:])},
    }  # fmt: skip


def _write_model(root: Path, asset, oid: int) -> tuple[dict, dict]:  # noqa: ANN001 (ObjectAsset)
    """models/obj_ID.ply (written beside and renamed: another worker may write the same
    folder object) and the object's models_info and dataset_info entries."""
    pts = asset.model_points
    faces, off = [], 0
    for m in asset.visual:
        faces.append(np.asarray(m.faces, np.int64) + off)
        off += len(m.vertices)
    path = root / "models" / f"obj_{oid:06d}.ply"
    part = path.with_name(f".{path.name}.{os.getpid()}")
    bf.write_ply(part, pts, np.concatenate(faces))
    os.replace(part, path)
    info = model_info(pts, symmetric=asset.symmetric, textured=asset.textured)
    obj = {
        "name": asset.name, "source": asset.source, "symmetric": bool(asset.symmetric),
        "textured": bool(asset.textured),
    }  # fmt: skip
    return info, obj


def amodal_masks(
    sim: Simulation, renderer: SceneRenderer, camera: str, K: np.ndarray, poses: list[np.ndarray]
) -> list[np.ndarray]:
    """Each object's pixels alone [H, W] bool (BOP's `mask/`), as one segmentation pass per
    object with every other geom hidden draws them (`sim.visibility`), in fewer passes:
    objects whose projected boxes (of their visual vertices, 2 px margin) are disjoint are
    drawn in the same pass, where no fragment of one can land on the other's pixels.
    poses: T_cam_obj [4, 4] of `sim.objects`, in order; K [3, 3] the renderer's."""
    h, w = renderer.height, renderer.width
    boxes = [_pixel_box(sim.scene.assets[n].model_points, K, T, w, h) for n, T in
             zip(sim.objects, poses, strict=True)]  # fmt: skip
    groups: list[list[int]] = []
    for k, b in enumerate(boxes):
        if b is None:  # off screen: nothing to draw; behind the near plane: drawn alone
            continue
        g = next((g for g in groups if b != "alone" and all(
            boxes[j] != "alone" and _disjoint(b, boxes[j]) for j in g)), None)  # fmt: skip
        if g is None:
            groups.append([k])
        else:
            g.append(k)
    masks = [np.zeros((h, w), bool) for _ in sim.objects]
    for g in groups:
        geoms = [sim.object_geoms(sim.objects[k]) for k in g]
        ids = renderer.geom_ids(camera, only=np.concatenate(geoms))
        for k, gk in zip(g, geoms, strict=True):
            masks[k] = np.isin(ids, gk)
    return masks


def _pixel_box(pts: np.ndarray, K: np.ndarray, T: np.ndarray, w: int, h: int):  # noqa: ANN202
    """(u0, v0, u1, v1) pixel box holding the projection of object points [N, 3] at T
    (2 px margin); None when it misses the image; "alone" when a point is within 1 cm of
    the camera plane or behind it (no box to trust)."""
    p = pts @ T[:3, :3].T + T[:3, 3]
    if (p[:, 2] < 0.01).any():
        return "alone"
    uv = (p @ K.T)[:, :2] / p[:, 2:3]
    u0, v0 = np.floor(uv.min(axis=0)) - 2
    u1, v1 = np.ceil(uv.max(axis=0)) + 2
    if u1 < 0 or v1 < 0 or u0 > w - 1 or v0 > h - 1:
        return None
    return (float(u0), float(v0), float(u1), float(v1))


def _disjoint(a: tuple, b: tuple) -> bool:
    return a[2] < b[0] or b[2] < a[0] or a[3] < b[1] or b[3] < a[1]


def _finish(
    config: EvalConfig, root: Path, depth_scale: float, scenes: list[dict]
) -> ExportSummary:
    """The dataset-wide files of the scenes' facts (in scene order): camera.json,
    models_info.json, the test targets and dataset_info.json."""
    w, h = config.image_size
    models_info: dict[str, dict] = {}
    objects: dict[str, dict] = {}
    targets19 = []
    for s in scenes:
        targets19.extend(s["targets19"])
        for k, v in s["models_info"].items():
            models_info.setdefault(k, v)
        for k, v in s["objects"].items():
            objects.setdefault(k, v)
    order = sorted(models_info, key=int)
    bf.write_json(root / "models" / "models_info.json", {k: models_info[k] for k in order})
    K_cam = np.asarray(scenes[-1]["K"])
    bf.write_json(root / "camera.json", camera_json(K_cam, w, h, depth_scale))
    bf.write_json(root / "test_targets_bop19.json", targets19)
    bf.write_json(root / "test_targets_bop24.json",
                  [{"scene_id": s["index"], "im_id": 0} for s in scenes])  # fmt: skip
    bf.write_json(
        root / "dataset_info.json",
        {
            "format": "bop", "boxgrasp_export": FORMAT_VERSION, "dataset": dataset_name(config),
            "split": "test", "config": config.to_dict(),
            "episode_seeds": [s["seed"] for s in scenes],
            "objects": {k: objects[k] for k in sorted(objects, key=int)},
            "depth_scale": depth_scale,
        },
    )  # fmt: skip
    stages = {k: sum(s["stage_s"][k] for s in scenes) for k in scenes[0]["stage_s"]}
    return ExportSummary(
        dataset=dataset_name(config), scenes=config.episodes, images=config.episodes,
        objects=len(models_info), targets=len(targets19), stage_s=stages,
    )  # fmt: skip


def _onboard(config, root: Path, asset, obj_id: int, depth_scale: float) -> None:  # noqa: ANN001
    """The target's reference views, as the eval's registration renders them, into
    onboarding_static/obj_ID_up/ (the same in every episode: `registration_rngs`). The
    folder is claimed with mkdir: another worker that meets the same folder object skips."""
    folder = root / "onboarding_static" / f"obj_{obj_id:06d}_up"
    folder.parent.mkdir(exist_ok=True)
    try:
        folder.mkdir()
    except FileExistsError:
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
