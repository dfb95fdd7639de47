"""A BOP dataset on disk, read (no sim): its test images with their ground truth, its models
and models_info, its onboarding views and test targets (bop_toolkit's
docs/bop_datasets_format.md; LM-O, YCB-V, T-LESS and boxgrasp's own exports alike).

`BopDataset(root)` reads lazily, one scene at a time; everything it returns is in
boxgrasp's units (metres, OpenCV camera axes). Each reader checks what can be checked and
says in one line which mistake is likely (`check_depth`, `check_intrinsics`,
`check_pose_in_view`, `check_model_units`): depth in millimetres read as metres (or a wrong
depth_scale), a model in metres where BOP's millimetres belong, OpenGL camera axes where
OpenCV's are meant, intrinsics for another image size. Every failure is a `BopFormatError`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from perception.bop.formats import (
    BopFormatError,
    gt_pose,
    read_depth,
    read_json,
    read_mask,
    read_ply,
    read_rgb,
)
from perception.types import ReferenceView

__all__ = [
    "BopDataset",
    "BopImage",
    "BopInstance",
    "check_depth",
    "check_intrinsics",
    "check_pose_in_view",
    "check_model_units",
]

# A tabletop or bin seen by a depth camera: the valid depth's median lies in this range (m).
DEPTH_RANGE_M = (0.1, 5.0)


def check_depth(depth_m: np.ndarray, where: str) -> None:
    """BopFormatError unless the median valid depth [H, W] (metres) is within DEPTH_RANGE_M,
    naming the likely unit mistake."""
    valid = depth_m[np.isfinite(depth_m) & (depth_m > 0)]
    if len(valid) == 0:
        return  # an RGB-only image or a view of nothing: nothing to check
    med = float(np.median(valid))
    lo, hi = DEPTH_RANGE_M
    if med > hi:
        raise BopFormatError(
            f"{where}: median depth {med:.3g} m is beyond {hi} m: millimetres read as metres? "
            f"depth PNGs hold depth_mm / depth_scale; check depth_scale in scene_camera.json"
        )
    if med < lo:
        raise BopFormatError(
            f"{where}: median depth {med:.3g} m is under {lo} m: metres written where "
            "millimetres belong, or depth_scale too small (BOP's is mm per PNG unit)"
        )


def check_intrinsics(K: np.ndarray, width: int, height: int, where: str) -> np.ndarray:
    """K [3, 3] as float64 after checking its focal lengths and that its principal point
    lies inside the width x height image (else: intrinsics of another image size)."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise BopFormatError(f"{where}: cam_K must be 9 finite numbers with fx, fy > 0")
    if not np.allclose(K[2], [0, 0, 1]) or abs(K[1, 0]) > 1e-9:
        raise BopFormatError(f"{where}: cam_K's last row must be [0, 0, 1] (row-major K)")
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx < width and 0 <= cy < height):
        raise BopFormatError(
            f"{where}: principal point ({cx:.1f}, {cy:.1f}) is outside the {width} x {height} "
            "image: intrinsics of another image size? scale K with the image"
        )
    return K


def check_pose_in_view(
    T_cam_obj: np.ndarray, K: np.ndarray, width: int, height: int, where: str
) -> None:
    """BopFormatError unless the object origin lies in front of the camera and projects
    within the image (a margin of one image size: objects may be truncated)."""
    t = np.asarray(T_cam_obj, np.float64)[:3, 3]
    if t[2] <= 0:
        hint = (
            "OpenGL camera axes (z backward) where OpenCV's (z forward) are meant? flip "
            "the camera's y and z axes"
            if t[2] < 0
            else "a pose at the camera centre"
        )
        raise BopFormatError(f"{where}: the object is behind the camera (t_z {t[2]:.3g} m): {hint}")
    u, v = (K @ t)[:2] / t[2]
    if not (-width <= u < 2 * width and -height <= v < 2 * height):
        raise BopFormatError(
            f"{where}: the object projects to ({u:.0f}, {v:.0f}), far outside the {width} x "
            f"{height} image: t in metres where mm belong, or another camera's pose?"
        )


def check_model_units(vertices_mm: np.ndarray, where: str) -> None:
    """BopFormatError when a model's extent (read in mm) is under 1 mm (a model in metres)
    or over 10 m (one in micrometres)."""
    ext = float(np.ptp(vertices_mm, axis=0).max())
    if ext < 1.0:
        raise BopFormatError(
            f"{where}: the model spans {ext:.3g} units; BOP models are in millimetres, this "
            "looks like metres: scale its vertices by 1000"
        )
    if ext > 1e4:
        raise BopFormatError(f"{where}: the model spans {ext:.3g} mm (over 10 m): wrong units?")


@dataclass(frozen=True, eq=False)
class BopInstance:
    """One annotated object in an image: gt_id (its index in scene_gt), obj_id, T_cam_obj
    [4, 4] metres, mask [H, W] bool (amodal) or None, mask_visib [H, W] bool or None,
    visib_fract (from scene_gt_info, or None where the dataset has none)."""

    gt_id: int
    obj_id: int
    T_cam_obj: np.ndarray
    mask: np.ndarray | None
    mask_visib: np.ndarray | None
    visib_fract: float | None


@dataclass(frozen=True, eq=False)
class BopImage:
    """One test image: rgb [H, W, 3] uint8, depth [H, W] float32 metres (0: none) or None,
    K [3, 3], T_world_cam [4, 4] or None, and its annotated instances."""

    scene_id: int
    im_id: int
    rgb: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    T_world_cam: np.ndarray | None
    instances: tuple[BopInstance, ...]


def _image_file(folder: Path, stem: str) -> Path:
    for ext in (".png", ".jpg", ".tif"):
        p = folder / f"{stem}{ext}"
        if p.exists():
            return p
    raise BopFormatError(f"{folder}/{stem}.png (or .jpg): missing image")


class BopDataset:
    """A BOP dataset folder (module docstring). split: the folder of test images ("test";
    some datasets name it "test_primesense" and the like)."""

    def __init__(self, root: str | os.PathLike, split: str = "test") -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise BopFormatError(f"{self.root}: no such dataset folder")
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            found = sorted(p.name for p in self.root.iterdir() if p.is_dir())
            raise BopFormatError(
                f"{self.root}: no {split}/ folder (found {found}); is this a BOP dataset?"
            )
        self._cache: dict[int, tuple[dict, dict, dict]] = {}

    @property
    def name(self) -> str:
        """The dataset's name: dataset_info.json's for a boxgrasp export, else the folder's."""
        info = self.info
        return str(info.get("dataset", self.root.name)) if info else self.root.name

    @cached_property
    def info(self) -> dict:
        """boxgrasp's dataset_info.json ({} for a dataset from elsewhere)."""
        p = self.root / "dataset_info.json"
        return read_json(p) if p.exists() else {}

    @cached_property
    def scene_ids(self) -> tuple[int, ...]:
        """The scene ids of the split (its numbered folders), ascending."""
        ids = sorted(int(p.name) for p in self.split_dir.iterdir() if p.name.isdigit())
        if not ids:
            raise BopFormatError(f"{self.split_dir}: no scene folders (000000, 000001, ...)")
        return tuple(ids)

    @cached_property
    def models_info(self) -> dict[int, dict]:
        """obj_id -> its models_info.json entry (mm, as written)."""
        p = self.root / "models" / "models_info.json"
        info = read_json(p, int_keys=True)
        for oid, e in info.items():
            if not isinstance(e, dict) or not isinstance(e.get("diameter"), int | float):
                raise BopFormatError(f"{p}: object {oid} needs a numeric diameter (mm)")
        return info

    def model_points(self, obj_id: int) -> np.ndarray:
        """The model's vertices [N, 3] in metres (models/obj_ID.ply, read in mm)."""
        p = self.root / "models" / f"obj_{obj_id:06d}.ply"
        if not p.exists():
            raise BopFormatError(f"{p}: no model for obj_id {obj_id}")
        v, _ = read_ply(p)
        check_model_units(v, str(p))
        return v * 1e-3

    def _scene(self, scene_id: int) -> tuple[dict, dict, dict]:
        if scene_id not in self._cache:
            d = self.split_dir / f"{scene_id:06d}"
            cam = read_json(d / "scene_camera.json", int_keys=True)
            gt = read_json(d / "scene_gt.json", int_keys=True)
            p = d / "scene_gt_info.json"
            info = read_json(p, int_keys=True) if p.exists() else {}
            self._cache = {scene_id: (cam, gt, info)}  # one scene at a time
        return self._cache[scene_id]

    def im_ids(self, scene_id: int) -> tuple[int, ...]:
        """The image ids of a scene (scene_camera.json's keys), ascending."""
        return tuple(sorted(self._scene(scene_id)[0]))

    def image(self, scene_id: int, im_id: int, *, masks: bool = True) -> BopImage:
        """Image (scene_id, im_id) with its ground truth, checked (module docstring)."""
        d = self.split_dir / f"{scene_id:06d}"
        cams, gts, infos = self._scene(scene_id)
        where = f"{d.name}/{im_id:06d}"
        if im_id not in cams:
            raise BopFormatError(f"{d}/scene_camera.json: no image {im_id}")
        cam = cams[im_id]
        rgb = read_rgb(_image_file(d / "rgb", f"{im_id:06d}"))
        h, w = rgb.shape[:2]
        if "cam_K" not in cam:
            raise BopFormatError(f"{d}/scene_camera.json image {im_id}: no cam_K")
        K = check_intrinsics(np.reshape(np.asarray(cam["cam_K"], float), (3, 3)), w, h, where)
        depth = None
        depth_dir = d / "depth"
        if depth_dir.is_dir():
            scale = cam.get("depth_scale")
            if not isinstance(scale, int | float) or not scale > 0:
                raise BopFormatError(f"{d}/scene_camera.json image {im_id}: needs depth_scale > 0")
            depth = read_depth(_image_file(depth_dir, f"{im_id:06d}"), float(scale))
            if depth.shape != (h, w):
                raise BopFormatError(f"{where}: depth {depth.shape} but rgb {(h, w)}")
            check_depth(depth, where)
        T_world_cam = None
        if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
            T_world_cam = np.linalg.inv(gt_pose(cam["cam_R_w2c"], cam["cam_t_w2c"], where))
        inst = []
        for gt_id, g in enumerate(gts.get(im_id, [])):
            gw = f"{d.name}/scene_gt.json image {im_id} gt {gt_id}"
            if not isinstance(g, dict) or not {"cam_R_m2c", "cam_t_m2c", "obj_id"} <= set(g):
                raise BopFormatError(f"{gw}: needs cam_R_m2c, cam_t_m2c and obj_id")
            T = gt_pose(g["cam_R_m2c"], g["cam_t_m2c"], gw)
            check_pose_in_view(T, K, w, h, gw)
            m = mv = None
            if masks:
                stem = f"{im_id:06d}_{gt_id:06d}.png"
                m = self._mask(d / "mask" / stem, (h, w))
                mv = self._mask(d / "mask_visib" / stem, (h, w))
            info = infos.get(im_id, [])
            vf = info[gt_id].get("visib_fract") if gt_id < len(info) else None
            inst.append(BopInstance(gt_id, int(g["obj_id"]), T, m, mv, vf))
        return BopImage(scene_id, im_id, rgb, depth, K, T_world_cam, tuple(inst))

    @staticmethod
    def _mask(p: Path, hw: tuple[int, int]) -> np.ndarray | None:
        if not p.exists():
            return None
        m = read_mask(p)
        if m.shape != hw:
            raise BopFormatError(f"{p}: mask {m.shape} but the image is {hw}")
        return m

    def targets(self, version: str = "bop19") -> list[tuple[int, int, int]]:
        """(scene_id, im_id, obj_id) of test_targets_{version}.json: BOP 2019's lists each
        object (repeated inst_count times), BOP 2024's lists images (every annotated instance
        in them); every annotated instance where the dataset has no such file."""
        p = self.root / f"test_targets_{version}.json"
        if not p.exists():
            return [
                (s, i, int(g["obj_id"]))
                for s in self.scene_ids
                for i in self.im_ids(s)
                for g in self._scene(s)[1].get(i, [])
            ]
        data = read_json(p)
        if not isinstance(data, list):
            raise BopFormatError(f"{p}: a list of {{scene_id, im_id, obj_id, inst_count}}")
        out = []
        if data and isinstance(data[0], dict) and "obj_id" not in data[0]:
            # BOP 2024's targets name images only: every annotated instance in them
            for k, t in enumerate(data):
                try:
                    s, i = int(t["scene_id"]), int(t["im_id"])
                except (KeyError, TypeError, ValueError):
                    raise BopFormatError(f"{p} entry {k}: needs integer scene_id, im_id") from None
                out.extend((s, i, int(g["obj_id"])) for g in self._scene(s)[1].get(i, []))
            return out
        for k, t in enumerate(data):
            try:
                ids = int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"])
                n = int(t.get("inst_count", 1))
            except (KeyError, TypeError, ValueError):
                raise BopFormatError(
                    f"{p} entry {k}: needs integer scene_id, im_id, obj_id"
                ) from None
            out.extend([ids] * n)
        return out

    def onboarding_views(self, obj_id: int) -> list[ReferenceView] | None:
        """The object's static onboarding views (onboarding_static/obj_ID_up, and _down where
        present) with their known poses, or None where the dataset has none."""
        views = []
        for side in ("up", "down"):
            d = self.root / "onboarding_static" / f"obj_{obj_id:06d}_{side}"
            if not d.is_dir():
                continue
            cams = read_json(d / "scene_camera.json", int_keys=True)
            gts = read_json(d / "scene_gt.json", int_keys=True)
            for im_id in sorted(cams):
                where = f"{d.name}/{im_id:06d}"
                rgb = read_rgb(_image_file(d / "rgb", f"{im_id:06d}"))
                h, w = rgb.shape[:2]
                K = check_intrinsics(np.reshape(cams[im_id]["cam_K"], (3, 3)), w, h, where)
                depth = read_depth(
                    _image_file(d / "depth", f"{im_id:06d}"), float(cams[im_id]["depth_scale"])
                )
                mask = self._mask(d / "mask_visib" / f"{im_id:06d}_000000.png", (h, w))
                if mask is None:
                    raise BopFormatError(f"{where}: onboarding views need mask_visib")
                (g,) = gts[im_id][:1] or [None]
                if g is None:
                    raise BopFormatError(f"{d}/scene_gt.json image {im_id}: no pose")
                T = gt_pose(g["cam_R_m2c"], g["cam_t_m2c"], where)
                check_pose_in_view(T, K, w, h, where)
                views.append(ReferenceView(rgb, depth, mask, K, T))
        return views or None
