"""An object model fused from the RGB-D reference views: oriented, coloured surface points.

The masked reference depth (masks eroded, so that no edge pixel mixes object and background)
is back-projected, each pixel's normal taken from the depth image's neighbours and turned
towards the camera that saw it (a camera sees the outside of a surface, so these normals
point outwards), and everything is mapped into the object frame with the registered poses
and averaged into voxels. This is the model-free object model of FoundationPose (Wen et al.,
CVPR 2024) without its neural field: points, normals and colours.

With it goes a nearest-point grid: for every cell of a regular grid around the object, the
index of the model point nearest its centre (where that is within 0.3 of the box diagonal;
farther cells hold some point, as far off). It turns the nearest-neighbour query of a
hypothesis search's ICP into an array lookup (exact up to the cell size; the fine stage uses
a KD-tree). On the same grid, which cells the reference views saw as empty space (`grid_free`:
off their masks, or in front of their depth, as a visual hull is carved), so that a search
can tell an observed point that a pose puts where the object is known not to be from one on
a face no reference saw. All are computed once, at registration, and stored in the
`ObjectRecord` under `FEATURE_KEY` (see `ObjectModel.to_arrays`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from perception.box import Box3D
from perception.exceptions import InvalidInputError, RecordError
from perception.symmetry import in_free_space
from perception.types import ReferenceView

__all__ = ["ObjectModel", "fuse_object_model", "model_voxel_m", "FEATURE_KEY"]

FEATURE_KEY = "rgbd"
# Voxel of the fused model: the box diagonal / 40, clipped to 2-10 mm (the prototype's
# setting: finer adds points without adding accuracy at 5 references of 256 px).
_VOXEL_PER_DIAGONAL = 40.0
_VOXEL_RANGE_M = (0.002, 0.010)
# The nearest-point grid covers the box padded by this share of its diagonal on each side;
# farther points are looked up at the grid's border (their error is large anyway).
_GRID_PAD = 0.35
_MAX_GRID_CELLS = 96**3
# Cells within this share of the diagonal (or of 40 voxels, whichever is more) of the model
# hold their nearest point; farther ones some point (see `_with_grid`).
_GRID_REACH = 0.3


def model_voxel_m(box: Box3D) -> float:
    """The fused model's voxel size (metres) for an object with this box."""
    return float(np.clip(box.diagonal / _VOXEL_PER_DIAGONAL, *_VOXEL_RANGE_M))


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A fused object model, object frame.

    points [N, 3] float32 metres; normals [N, 3] float32 unit, outwards; colors [N, 3] uint8
    (mean RGB of the views that saw each voxel); voxel_m: the fusion voxel; grid_origin [3]
    (metres, the centre of cell (0, 0, 0)), grid_cell_m, grid_nearest [X, Y, Z] int32: the
    index of the point nearest each cell centre; grid_free [X, Y, Z] bool: the cells some
    reference saw as empty space (None for a model saved before it was kept: all count).
    """

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    voxel_m: float
    grid_origin: np.ndarray
    grid_cell_m: float
    grid_nearest: np.ndarray
    grid_free: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.points)
        expected = {
            "points": ((n, 3), np.float32),
            "normals": ((n, 3), np.float32),
            "colors": ((n, 3), np.uint8),
            "grid_origin": ((3,), np.float64),
        }
        for key, (shape, dtype) in expected.items():
            a = getattr(self, key)
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dtype:
                got = (getattr(a, "shape", None), getattr(a, "dtype", type(a).__name__))
                raise RecordError(f"ObjectModel.{key} must be {shape} {dtype}, got {got}")
        g = self.grid_nearest
        if not isinstance(g, np.ndarray) or g.ndim != 3 or g.dtype != np.int32:
            raise RecordError(f"ObjectModel.grid_nearest must be [X, Y, Z] int32, got {g!r:.80}")
        if n < 10 or not np.isfinite(self.points).all() or not np.isfinite(self.normals).all():
            raise RecordError(f"ObjectModel needs >= 10 finite points, got {n}")
        if g.size and (g.min() < 0 or g.max() >= n):
            raise RecordError("ObjectModel.grid_nearest indexes points that do not exist")
        free = self.grid_free
        if free is not None and (
            not isinstance(free, np.ndarray) or free.shape != g.shape or free.dtype != bool
        ):
            raise RecordError(
                f"ObjectModel.grid_free must be {g.shape} bool like grid_nearest, got "
                f"{getattr(free, 'shape', None)} {getattr(free, 'dtype', type(free).__name__)}"
            )
        if not (self.voxel_m > 0 and self.grid_cell_m > 0):
            raise RecordError(
                f"ObjectModel voxel and cell sizes must be > 0, got {self.voxel_m}, "
                f"{self.grid_cell_m}"
            )

    def __len__(self) -> int:
        return len(self.points)

    def nearest_index(self, xyz: np.ndarray) -> np.ndarray:
        """Index [...] of the model point nearest each object-frame point xyz [..., 3], up to
        the grid's cell (points outside the grid take its nearest border cell)."""
        ijk = np.rint((xyz - self.grid_origin) / self.grid_cell_m).astype(np.intp)
        dims = self.grid_nearest.shape
        i = np.clip(ijk[..., 0], 0, dims[0] - 1)
        j = np.clip(ijk[..., 1], 0, dims[1] - 1)
        k = np.clip(ijk[..., 2], 0, dims[2] - 1)
        return self.grid_nearest[i, j, k]

    def nearest_index_planes(self, xyz: np.ndarray) -> np.ndarray:
        """`nearest_index` of points given as planes xyz [3, ...] (x, y, z arrays)."""
        return self.grid_nearest.ravel()[self._flat_cells(xyz)]

    def free_planes(self, xyz: np.ndarray) -> np.ndarray:
        """Whether the reference views saw each object-frame point of planes xyz [3, ...] as
        empty space (its grid cell's `grid_free`; points outside the grid take its nearest
        border cell); all True for a model fused without the views' free space."""
        if self.grid_free is None:
            return np.ones(xyz.shape[1:], dtype=bool)
        return self.grid_free.ravel()[self._flat_cells(xyz)]

    def _flat_cells(self, xyz: np.ndarray) -> np.ndarray:
        dims = self.grid_nearest.shape
        flat = None
        for axis in range(3):
            i = np.rint((xyz[axis] - self.grid_origin[axis]) * (1.0 / self.grid_cell_m))
            np.minimum(np.maximum(i, 0.0, out=i), dims[axis] - 1, out=i)  # np.clip, cheaper
            flat = i.astype(np.intp) if flat is None else flat * dims[axis] + i.astype(np.intp)
        return flat

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The model as named arrays, for `ObjectRecord.features[FEATURE_KEY]`."""
        free = {} if self.grid_free is None else {"grid_free": self.grid_free}
        return free | {
            "points": self.points,
            "normals": self.normals,
            "colors": self.colors,
            "voxel_m": np.array(self.voxel_m),
            "grid_origin": self.grid_origin,
            "grid_cell_m": np.array(self.grid_cell_m),
            "grid_nearest": self.grid_nearest,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ObjectModel:
        """The model from `to_arrays`'s output; RecordError when an array is missing or
        damaged."""
        missing = [k for k in _ARRAY_KEYS if k not in arrays]
        if missing:
            raise RecordError(f"object model is missing {missing}")
        try:
            return cls(
                points=np.asarray(arrays["points"]),
                normals=np.asarray(arrays["normals"]),
                colors=np.asarray(arrays["colors"]),
                voxel_m=float(arrays["voxel_m"]),
                grid_origin=np.asarray(arrays["grid_origin"]),
                grid_cell_m=float(arrays["grid_cell_m"]),
                grid_nearest=np.asarray(arrays["grid_nearest"]),
                grid_free=None if "grid_free" not in arrays else np.asarray(arrays["grid_free"]),
            )
        except (TypeError, ValueError) as exc:
            raise RecordError(f"object model is damaged ({exc})") from exc


_ARRAY_KEYS = (
    "points",
    "normals",
    "colors",
    "voxel_m",
    "grid_origin",
    "grid_cell_m",
    "grid_nearest",
)


def _view_surface(view: ReferenceView, erode_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points [M, 3], unit normals [M, 3] facing the camera and colours [M, 3]
    of a view's masked depth. A pixel's normal is the cross product of its neighbours'
    differences (central, 1 px), kept where all four neighbours are inside the eroded mask."""
    depth = view.depth.astype(np.float64)
    mask = view.mask & (view.depth > 0)
    if erode_px > 0:
        k = 2 * erode_px + 1
        mask = cv2.erode(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    inner = mask.copy()
    inner[1:-1, 1:-1] &= mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    K = view.K
    vi, ui = np.nonzero(inner)

    def xyz(v: np.ndarray, u: np.ndarray) -> np.ndarray:
        # Back-projected pixels (v, u), only those read: the whole image's arithmetic.
        z = depth[v, u]
        return np.stack(
            [(u.astype(np.float64) - K[0, 2]) * z / K[0, 0],
             (v.astype(np.float64) - K[1, 2]) * z / K[1, 1], z],
            axis=-1,
        )  # fmt: skip

    du = xyz(vi, ui + 1) - xyz(vi, ui - 1)
    dv = xyz(vi + 1, ui) - xyz(vi - 1, ui)
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    p, n = xyz(vi[ok], ui[ok]), n[ok] / norm[ok, None]
    n *= -np.sign(np.einsum("ij,ij->i", n, p))[:, None]  # towards the camera
    return p, n, view.rgb[vi[ok], ui[ok]]


def fuse_object_model(
    views: list[ReferenceView], box: Box3D, *, voxel_m: float | None = None, erode_px: int = 2
) -> ObjectModel:
    """Fuse the views' masked depth into an ObjectModel (object frame; see the module
    docstring). voxel_m: the fusion voxel (default `model_voxel_m(box)`). Raises
    InvalidInputError when the views hold too little depth (RGB-only registration)."""
    voxel = model_voxel_m(box) if voxel_m is None else float(voxel_m)
    if not np.isfinite(voxel) or voxel <= 0:
        raise InvalidInputError(f"voxel_m must be a finite length > 0, got {voxel_m!r}")
    pts, nrm, col = [], [], []
    for view in views:
        p, n, c = _view_surface(view, erode_px)
        R, t = view.T_cam_obj[:3, :3], view.T_cam_obj[:3, 3]
        pts.append(np.einsum("ji,nj->ni", R, p - t))  # R^T (p - t), no BLAS threads
        nrm.append(np.einsum("ji,nj->ni", R, n))
        col.append(c)
    xyz = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(xyz) < 10:
        raise InvalidInputError(
            f"the reference views hold {len(xyz)} depth points inside their masks, too few for "
            "an object model: register with depth (box_source='depth' or 'true')"
        )
    normals, colors = np.concatenate(nrm), np.concatenate(col).astype(np.float64)
    keys = np.floor(xyz / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)

    def mean(a: np.ndarray) -> np.ndarray:
        out = np.stack([np.bincount(inverse, a[:, i]) for i in range(a.shape[1])], axis=1)
        return out / counts[:, None]

    points, normals, colors = mean(xyz), mean(normals), mean(colors)
    length = np.linalg.norm(normals, axis=1)
    keep = length > 0.3  # views disagree on the side of a thin wall: drop the voxel
    points, normals, colors = points[keep], normals[keep] / length[keep, None], colors[keep]
    return _with_grid(points, normals, np.rint(colors).astype(np.uint8), voxel, box, views)


def _seen_free(
    views: list[ReferenceView], centres: np.ndarray, tol_m: float, edge_px: int = 2
) -> np.ndarray:
    """[N] bool: the grid cell centres [N, 3] some view saw as empty space, as a visual hull
    carves it: projecting off the view's mask (dilated by edge_px, so the silhouette's own
    edge carves nothing), or more than tol_m in front of its depth. A cell no view saw past
    (inside the object, or behind what every view saw, or behind a hole in its depth on the
    mask) is not free."""
    free = np.zeros(len(centres), dtype=bool)
    k = 2 * edge_px + 1
    rest = np.arange(len(centres))  # the cells no view has carved yet: only these are tested
    for view in views:
        seen = view.mask & (view.depth > 0)
        near = cv2.dilate(view.mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        free_to = np.where(seen, view.depth, np.where(near, 0.0, np.inf))
        cells = centres if len(rest) == len(centres) else centres[rest]
        carved = in_free_space(cells, view.K, view.T_cam_obj, free_to, tol_m)
        free[rest[carved]] = True
        rest = rest[~carved]
    return free


def _with_grid(
    points: np.ndarray,
    normals: np.ndarray,
    colors: np.ndarray,
    voxel: float,
    box: Box3D,
    views: list[ReferenceView],
) -> ObjectModel:
    pad = _GRID_PAD * box.diagonal
    lo = np.minimum(box.min, points.min(axis=0)) - pad
    hi = np.maximum(box.max, points.max(axis=0)) + pad
    cell = max(voxel, float(np.prod(hi - lo) / _MAX_GRID_CELLS) ** (1.0 / 3.0))
    dims = np.maximum(np.ceil((hi - lo) / cell).astype(int) + 1, 1)
    axes = [lo[i] + cell * np.arange(dims[i]) for i in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # A cell farther than the reach from every point holds point 0, not its nearest: the search
    # drops pairs beyond max(0.1 d, 4 voxels) and caps distances at 0.25 d, so no point looked
    # up there is ever used (within a cell's diagonal of its centre, point 0 is as far off as
    # the nearest is). Looking them up exactly took about half the grid's time.
    reach = _GRID_REACH * max(box.diagonal, 40.0 * voxel) + np.sqrt(3.0) * cell
    # A tree of a few thousand points queried ~10^5 times: the unbalanced, uncompacted build
    # answers those queries about a fifth faster (the same nearest points).
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    dist, nearest = tree.query(centres, k=1, distance_upper_bound=reach)
    nearest[~np.isfinite(dist)] = 0
    return ObjectModel(
        points=points.astype(np.float32),
        normals=normals.astype(np.float32),
        colors=colors,
        voxel_m=voxel,
        grid_origin=lo.astype(np.float64),
        grid_cell_m=float(cell),
        grid_nearest=nearest.reshape(tuple(dims)).astype(np.int32),
        grid_free=_seen_free(views, centres, 2.0 * voxel).reshape(tuple(dims)),
    )
