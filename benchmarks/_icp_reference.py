"""The numpy/scipy point-cloud code that `bench_pointcloud.py` measures libraries against.

The project's +icp code before `rgbd` replaced it (`perception.estimators.rgbd`): voxel
downsampling, PCA normals, the reference cloud as +icp stored it, and point-to-plane ICP.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from geometry import invert

K_NORMALS = 12  # as +icp's reference normals


def voxel_downsample(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """The first point [K, 3] (in input order) of each occupied voxel of side `voxel` (m),
    the grid anchored at the origin."""
    keys = np.floor(xyz / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]  # 1-D: fast unique
    _, idx = np.unique(flat, return_index=True)
    return xyz[np.sort(idx)]


def pca_normals(xyz: np.ndarray, k: int = K_NORMALS) -> np.ndarray:
    """Unit normals [N, 3] by PCA of the k nearest neighbours (sign arbitrary)."""
    _, nn = cKDTree(xyz).query(xyz, k=min(k, len(xyz)))
    nb = xyz[nn] - xyz[nn].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


def reference_cloud(fused: np.ndarray, voxel_m: float) -> dict[str, np.ndarray]:
    """The reference cloud of the fused points [N, 3] (object frame): points [K, 3] and
    normals [K, 3] float32 (as +icp stored them in the record), voxel-downsampled to
    `voxel_m`."""
    xyz = voxel_downsample(fused, voxel_m)
    return {"points": xyz.astype(np.float32), "normals": pca_normals(xyz).astype(np.float32)}


def icp_point_to_plane(
    src_cam: np.ndarray,
    dst_obj: np.ndarray,
    dst_normals: np.ndarray,
    T_cam_obj: np.ndarray,
    *,
    iterations: int = 30,
    max_dist_m: float = 0.02,
    min_dist_m: float = 0.002,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, float, int]:
    """Refine T_cam_obj [4, 4] so that camera-frame points src_cam [M, 3] lie on the object
    surface dst_obj [N, 3] (with normals [N, 3]): point-to-plane ICP (Chen and Medioni 1992).
    Pairs farther than a threshold that shrinks from max_dist_m towards min_dist_m (3 x the
    median distance) are ignored. Returns (T_cam_obj, RMS point-to-plane distance in metres
    of the final pairs, number of pairs)."""
    tree = cKDTree(dst_obj) if tree is None else tree
    T_obj_cam = invert(T_cam_obj)
    thr, rms, n_pairs = max_dist_m, np.inf, 0
    for _ in range(iterations):
        p = src_cam @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3]
        d, j = tree.query(p, k=1, distance_upper_bound=thr)
        ok = np.isfinite(d)
        n_pairs = int(ok.sum())
        if n_pairs < 6:
            return invert(T_obj_cam), np.inf, n_pairs
        p, q, n = p[ok], dst_obj[j[ok]], dst_normals[j[ok]]
        r = ((p - q) * n).sum(axis=1)
        rms = float(np.sqrt(np.mean(r**2)))
        A = np.concatenate([np.cross(p, n), n], axis=1)  # d r / d (omega, t)
        x = np.linalg.lstsq(A, -r, rcond=None)[0]
        dT = np.eye(4)
        dT[:3, :3] = cv2.Rodrigues(x[:3])[0]
        dT[:3, 3] = x[3:]
        T_obj_cam = dT @ T_obj_cam
        thr = float(np.clip(3.0 * np.median(d[ok]), min_dist_m, thr))
        if np.linalg.norm(x) < 1e-6:
            break
    return invert(T_obj_cam), rms, n_pairs
