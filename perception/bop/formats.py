"""BOP files, read and written: JSON, RGB / depth / mask PNGs, PLY models, pose results
(CSV) and 2D detections (JSON, RLE masks).

Units at the boundary: BOP files hold millimetres (models, translations, depth times
`depth_scale`), boxgrasp metres; `gt_pose` / `gt_entry` and the results and depth functions
convert, nothing else does. Rotations are row-major 3x3 in OpenCV camera axes, which are
boxgrasp's camera axes too (`geometry.camera`).

Every reader raises `BopFormatError` (a `PerceptionError`) saying which file, which line or
entry, what was expected and how to fix it; it never returns half of a file.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.exceptions import PerceptionError

__all__ = [
    "BopFormatError",
    "PoseRow",
    "DetectionRow",
    "RESULTS_HEADER",
    "read_json",
    "write_json",
    "write_rgb",
    "read_rgb",
    "write_depth",
    "read_depth",
    "write_mask",
    "read_mask",
    "write_ply",
    "read_ply",
    "gt_entry",
    "gt_pose",
    "read_results",
    "write_results",
    "encode_rle",
    "decode_rle",
    "read_detections",
    "write_detections",
    "parse_result_name",
]

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
# A rotation read from a file is accepted within this of orthonormal (|R^T R - I|, max):
# files written with 6 decimals (as many tools do) are 1e-6 off; 1e-3 is a wrong matrix.
ROTATION_TOL = 1e-3


class BopFormatError(PerceptionError, ValueError):
    """A BOP file is missing, malformed, or holds values in the wrong units or frame."""


# ---------------------------------------------------------------------------------------------
# JSON and images


def read_json(path: str | os.PathLike, *, int_keys: bool = False) -> object:
    """The JSON in `path` (BOP's per-scene dicts have string keys; int_keys=True turns the
    top-level keys into ints)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BopFormatError(f"{path}: no such file (is this a BOP dataset folder?)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BopFormatError(f"{path}: not valid JSON ({exc})") from None
    if int_keys:
        if not isinstance(data, dict):
            raise BopFormatError(f"{path}: expected a JSON object keyed by image id")
        try:
            return {int(k): v for k, v in data.items()}
        except ValueError:
            raise BopFormatError(f"{path}: keys must be integer image ids") from None
    return data


def write_json(path: str | os.PathLike, data: object) -> Path:
    """Write `data` as JSON to `path` (atomically: a temporary file renamed into place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)
    return path


# PNGs are written with OpenCV's default settings, the fastest of those tried on an exported
# scene (`cv2.imencode`, one core): a 640x480 frame 4.6 ms, its depth 4.9 ms, a mask 1.8 ms;
# IMWRITE_PNG_COMPRESSION 1 (which also changes the zlib strategy) 16.6, 11.6 and 7.2 ms,
# level 0 15.2, 10.2 and 5.9 ms, for files no smaller.


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def _imread(path: str | os.PathLike, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise BopFormatError(f"{path}: missing or not an image")
    return img


def write_rgb(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """rgb [H, W, 3] uint8 as a PNG (lossless) or JPEG, by the suffix."""
    _imwrite(Path(path), cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An RGB image [H, W, 3] uint8 (a grey image is repeated on three channels)."""
    img = _imread(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_depth(path: str | os.PathLike, depth_m: np.ndarray, depth_scale: float) -> None:
    """depth_m [H, W] metres (0: no reading) as a uint16 PNG of depth_mm / depth_scale."""
    d = np.round(np.asarray(depth_m, np.float64) * 1e3 / depth_scale)
    if (d > 65535).any():
        raise BopFormatError(
            f"depth up to {float(np.max(depth_m)):.3g} m does not fit a uint16 PNG at depth_scale "
            f"{depth_scale} mm: use a larger depth_scale"
        )
    _imwrite(Path(path), np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.uint16))


def read_depth(path: str | os.PathLike, depth_scale: float) -> np.ndarray:
    """A depth PNG as metres [H, W] float32 (0: no reading), given its depth_scale (mm)."""
    d = _imread(path, cv2.IMREAD_ANYDEPTH)
    if d.ndim != 2:
        raise BopFormatError(f"{path}: a depth image has one channel, this has {d.shape[2]}")
    return (d.astype(np.float64) * (depth_scale * 1e-3)).astype(np.float32)


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> None:
    """A bool mask [H, W] as a 0/255 PNG."""
    _imwrite(Path(path), np.asarray(mask, bool).astype(np.uint8) * 255)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """A mask PNG as bool [H, W] (any non-zero pixel is in)."""
    m = _imread(path, cv2.IMREAD_GRAYSCALE)
    return m > 0


# ---------------------------------------------------------------------------------------------
# Models


def write_ply(
    path: str | os.PathLike,
    vertices_m: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
) -> None:
    """An ASCII PLY model in millimetres, as BOP ships them: vertices_m [V, 3] metres, faces
    [F, 3] vertex indices, colors [V, 3] uint8 or None; vertex normals (area-weighted face
    normals) are written too."""
    v = np.asarray(vertices_m, np.float64) * 1e3
    f = np.asarray(faces, np.int64)
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    col = None if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
    head = [
        "ply",
        "format ascii 1.0",
        "comment boxgrasp export (units: mm)",
        f"element vertex {len(v)}",
    ]
    head += [f"property float {c}" for c in ("x", "y", "z", "nx", "ny", "nz")]
    if col is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
    head += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    # One %-format over every row (C speed): repr of each coordinate (the shortest string
    # that reads back to the same float64), normals to 6 decimals.
    row = "%r %r %r %.6f %.6f %.6f" + (" %d %d %d" if col is not None else "") + "\n"
    cols = [v.tolist(), n.tolist()] + ([col.astype(int).tolist()] if col is not None else [])
    values = [x for parts in zip(*cols, strict=True) for part in parts for x in part]
    body = (row * len(v)) % tuple(values) + ("3 %d %d %d\n" * len(f)) % tuple(f.ravel().tolist())
    Path(path).write_text("\n".join(head) + "\n" + body)


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] in the file's units, BOP's millimetres; faces [F, 3]) of a PLY model
    (ASCII or binary)."""
    import trimesh

    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as exc:  # trimesh raises many kinds for a bad file
        raise BopFormatError(f"{path}: not a readable PLY model ({exc})") from None
    v = np.asarray(mesh.vertices, np.float64)
    if v.ndim != 2 or len(v) == 0:
        raise BopFormatError(f"{path}: the model has no vertices")
    return v, np.asarray(mesh.faces, np.int64)


# ---------------------------------------------------------------------------------------------
# Poses


def gt_entry(T_cam_obj: np.ndarray, obj_id: int) -> dict:
    """A scene_gt.json entry of pose T_cam_obj [4, 4] (metres, OpenCV axes)."""
    T = np.asarray(T_cam_obj, np.float64)
    return {
        "cam_R_m2c": T[:3, :3].reshape(-1).tolist(),
        "cam_t_m2c": (T[:3, 3] * 1e3).tolist(),
        "obj_id": int(obj_id),
    }


def gt_pose(R: Sequence[float], t_mm: Sequence[float], where: str = "pose") -> np.ndarray:
    """T_cam_obj [4, 4] (metres) of a BOP rotation (9 numbers, row-major) and translation
    (3 numbers, mm); BopFormatError for NaN, wrong lengths or a matrix that is no rotation."""
    R = np.asarray(R, np.float64).reshape(-1)
    t = np.asarray(t_mm, np.float64).reshape(-1)
    if R.shape != (9,) or t.shape != (3,):
        raise BopFormatError(
            f"{where}: R needs 9 numbers (row-major) and t 3 (mm), got {R.size} and {t.size}"
        )
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise BopFormatError(f"{where}: R or t holds NaN or inf")
    R = R.reshape(3, 3)
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ROTATION_TOL or det <= 0:
        hint = (
            "a reflection (det -1): axes flipped, e.g. OpenGL's y and z without the x"
            if det < 0 and err <= ROTATION_TOL
            else "write R row-major as 9 numbers of an orthonormal matrix"
        )
        raise BopFormatError(
            f"{where}: R is not a rotation (max |R^T R - I| = {err:.3g}, det {det:.3g}): {hint}"
        )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t * 1e-3
    return T


@dataclass(frozen=True, eq=False)
class PoseRow:
    """One row of a BOP results file: T_cam_obj [4, 4] in metres (the file's t in mm),
    score, time in seconds (-1: not given) and the line it came from."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray
    time_s: float
    line: int


def read_results(path: str | os.PathLike) -> list[PoseRow]:
    """The rows of a BOP 2019 results CSV (`scene_id,im_id,obj_id,score,R,t,time`).

    The header must be exactly RESULTS_HEADER; every row needs 7 fields, integer ids, a finite
    score, R a rotation (row-major, within ROTATION_TOL), t finite in mm. BopFormatError names
    the first bad line. Translations whose median depth is under 10 (mm, so 1 cm) are taken
    for metres written where millimetres belong, and refused saying so."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise BopFormatError(f"{path}: no such results file") from None
    except UnicodeDecodeError:
        raise BopFormatError(f"{path}: not a text file (BOP results are CSV)") from None
    lines = text.splitlines()
    if not lines or lines[0].strip() != RESULTS_HEADER:
        got = lines[0].strip() if lines else "an empty file"
        raise BopFormatError(
            f"{path}: line 1 must be the header {RESULTS_HEADER!r}, got {got[:80]!r}"
        )
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        where = f"{path.name} line {i}"
        f = line.split(",")
        if len(f) != 7:
            raise BopFormatError(f"{where}: needs 7 comma-separated fields, got {len(f)}")
        try:
            ids = [int(x) for x in f[:3]]
            score, time_s = float(f[3]), float(f[6])
            R = [float(x) for x in f[4].split()]
            t = [float(x) for x in f[5].split()]
        except ValueError as exc:
            raise BopFormatError(f"{where}: {exc}") from None
        if not math.isfinite(score):
            raise BopFormatError(f"{where}: score is {score}, not a finite number")
        T = gt_pose(R, t, where)
        rows.append(PoseRow(*ids, score, T, time_s if math.isfinite(time_s) else -1.0, i))
    if rows:
        z_mm = np.median([r.T_cam_obj[2, 3] * 1e3 for r in rows])
        if abs(z_mm) < 10.0:
            raise BopFormatError(
                f"{path}: the median t_z is {z_mm:.3g} mm; BOP results hold t in millimetres, "
                "these look like metres: multiply t by 1000"
            )
    return rows


def write_results(path: str | os.PathLike, rows: Iterable[dict]) -> Path:
    """Write BOP results: rows of {scene_id, im_id, obj_id, score, T_cam_obj [4, 4] metres,
    time (s)}; numbers at full precision (repr), so a pose reads back to the last bit
    of its millimetres."""
    out = [RESULTS_HEADER]
    for r in rows:
        T = np.asarray(r["T_cam_obj"], np.float64)
        R = " ".join(repr(float(x)) for x in T[:3, :3].reshape(-1))
        t = " ".join(repr(float(x)) for x in T[:3, 3] * 1e3)
        out.append(
            f"{int(r['scene_id'])},{int(r['im_id'])},{int(r['obj_id'])},"
            f"{float(r['score'])!r},{R},{t},{float(r.get('time', -1.0))!r}"
        )
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(out) + "\n")
    os.replace(tmp, path)
    return path


def parse_result_name(path: str | os.PathLike) -> tuple[str, str, str] | None:
    """(method, dataset, split) of a results file named as bop_toolkit expects
    (`METHOD_DATASET-SPLIT[...].csv`), or None when it is not so named."""
    name = Path(path).name.split(".")[0]
    parts = name.split("_")
    if len(parts) < 2 or "-" not in parts[1]:
        return None
    dataset, split = parts[1].split("-")[:2]
    if not parts[0] or not dataset or not split:
        return None
    return parts[0], dataset, split


# ---------------------------------------------------------------------------------------------
# Detections (COCO-style RLE, as BOP 2023+ detection results and CNOS write them)


def encode_rle(mask: np.ndarray) -> dict:
    """A bool mask [H, W] as COCO's uncompressed RLE {"counts": [...], "size": [H, W]}
    (column-major runs, starting with a run of zeros), as bop_toolkit's binary_mask_to_rle."""
    m = np.asarray(mask, bool)
    flat = m.reshape(-1, order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(edges).tolist()
    if flat.size and flat[0]:
        counts = [0, *counts]
    return {"counts": counts, "size": [int(m.shape[0]), int(m.shape[1])]}


def _counts_from_string(s: str) -> list[int]:
    """COCO's compressed RLE string (pycocotools' rleFrString) as run lengths."""
    counts: list[int] = []
    p = 0
    while p < len(s):
        x, k, more = 0, 0, True
        while more:
            if p >= len(s):
                raise ValueError("the string ends inside a number")
            c = ord(s[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"character {s[p]!r} is not of COCO's RLE alphabet")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def decode_rle(rle: object, where: str = "segmentation") -> np.ndarray:
    """The bool mask [H, W] of a COCO RLE (uncompressed counts list or compressed string);
    BopFormatError where it is malformed (no size, negative runs, runs not summing to H W)."""
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise BopFormatError(
            f"{where}: RLE must be {{'counts': ..., 'size': [H, W]}}, got {str(rle)[:80]}"
        )
    size = rle["size"]
    if (not isinstance(size, list | tuple) or len(size) != 2
            or not all(isinstance(x, int) and x > 0 for x in size)):  # fmt: skip
        raise BopFormatError(f"{where}: RLE size must be [H, W] positive ints, got {size!r}")
    h, w = size
    counts = rle["counts"]
    try:
        if isinstance(counts, str):
            counts = _counts_from_string(counts)
        elif isinstance(counts, bytes):
            counts = _counts_from_string(counts.decode("ascii"))
        elif not (isinstance(counts, list) and all(isinstance(c, int) for c in counts)):
            raise ValueError("counts must be a list of ints or a COCO RLE string")
    except (ValueError, UnicodeDecodeError) as exc:
        raise BopFormatError(f"{where}: malformed RLE counts ({exc})") from None
    c = np.asarray(counts, np.int64)
    if (c < 0).any():
        raise BopFormatError(f"{where}: malformed RLE: a negative run length")
    if int(c.sum()) != h * w:
        raise BopFormatError(
            f"{where}: malformed RLE: runs sum to {int(c.sum())} pixels, the size {h} x {w} "
            f"has {h * w} (counts are column-major runs of a mask of that size)"
        )
    values = np.zeros(len(c), bool)
    values[1::2] = True
    flat = np.repeat(values, c)
    return flat.reshape((h, w), order="F")


@dataclass(frozen=True, eq=False)
class DetectionRow:
    """One 2D detection of a BOP detections file: box_xyxy [4] (boxgrasp's continuous pixel
    extent, from BOP's [x, y, w, h]), mask [H, W] bool or None, score, time (s)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    box_xyxy: np.ndarray
    mask: np.ndarray | None
    time_s: float


def _xyxy(bbox: Sequence[float]) -> np.ndarray:
    """BOP's [x, y, w, h] (x, y the top-left pixel, w, h in pixels) as boxgrasp's continuous
    (u_min, v_min, u_max, v_max): pixel-centre convention, so a box of columns x..x+w-1
    spans x - 0.5 .. x + w - 0.5."""
    x, y, w, h = (float(v) for v in bbox)
    return np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5])


def xywh(box_xyxy: Sequence[float]) -> list[float]:
    """Inverse of `_xyxy`: boxgrasp's continuous box as BOP's [x, y, w, h]."""
    u0, v0, u1, v1 = (float(v) for v in box_xyxy)
    return [u0 + 0.5, v0 + 0.5, u1 - u0, v1 - v0]


def read_detections(path: str | os.PathLike) -> list[DetectionRow]:
    """The detections of a BOP 2D detection JSON (a list of {scene_id, image_id,
    category_id, score, bbox [x, y, w, h], segmentation (RLE, optional), time}).
    BopFormatError names the first bad entry."""
    data = read_json(path)
    if not isinstance(data, list):
        raise BopFormatError(f"{path}: a detections file is a JSON list of detections")
    out = []
    for i, d in enumerate(data):
        where = f"{Path(path).name} entry {i}"
        if not isinstance(d, dict):
            raise BopFormatError(f"{where}: a detection is a JSON object")
        missing = [k for k in ("scene_id", "image_id", "category_id", "bbox") if k not in d]
        if missing:
            raise BopFormatError(f"{where}: missing {missing}")
        bbox = d["bbox"]
        if (not isinstance(bbox, list) or len(bbox) != 4
                or not all(isinstance(v, int | float) and math.isfinite(v) for v in bbox)
                or bbox[2] <= 0 or bbox[3] <= 0):  # fmt: skip
            raise BopFormatError(f"{where}: bbox must be [x, y, w, h] with w, h > 0, got {bbox}")
        seg = d.get("segmentation")
        mask = None if seg is None else decode_rle(seg, f"{where} segmentation")
        try:
            ids = int(d["scene_id"]), int(d["image_id"]), int(d["category_id"])
            score = float(d.get("score", 1.0))
            time_s = float(d.get("time", -1.0))
        except (TypeError, ValueError) as exc:
            raise BopFormatError(f"{where}: {exc}") from None
        out.append(DetectionRow(*ids, score, _xyxy(bbox), mask, time_s))
    return out


def write_detections(path: str | os.PathLike, rows: Iterable[dict]) -> Path:
    """Write BOP 2D detections: rows of {scene_id, im_id, obj_id, score, box_xyxy [4],
    mask [H, W] bool or None, time (s)}."""
    out = []
    for r in rows:
        d = {
            "scene_id": int(r["scene_id"]),
            "image_id": int(r["im_id"]),
            "category_id": int(r["obj_id"]),
            "score": float(r["score"]),
            "bbox": xywh(r["box_xyxy"]),
            "time": float(r.get("time", -1.0)),
        }
        if r.get("mask") is not None:
            d["segmentation"] = encode_rle(r["mask"])
        out.append(d)
    return write_json(path, out)
