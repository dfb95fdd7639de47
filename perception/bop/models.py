"""An object's entry in BOP's models_info.json, and the symmetry transformations BOP scores
with (bop_toolkit's misc.get_symmetry_transformations, written here from its definition).

Which symmetries an object has (`model_symmetries`): those of its shape
(`perception.symmetry.object_symmetries` on the model's vertices, a complete surface), kept
where appearance does not break them: for textureless objects, and for objects flagged
symmetric (the families and categories whose ADD-S the evaluation already uses). A textured
box is not scored up to its half turns, as a BOP annotator would not list them. A shape of
revolution (quarter turns and 30-degree steps about one box axis) is written as a continuous
symmetry about that axis through the box centre, with the one half turn that flips that axis
(if any) as its discrete symmetry; otherwise every symmetry found is discrete.
"""

from __future__ import annotations

import math

import numpy as np

from perception.box import Box3D
from perception.exceptions import InvalidInputError
from perception.metrics import diameter
from perception.symmetry import object_symmetries

__all__ = ["model_symmetries", "model_info", "symmetry_transforms", "MAX_SYM_DISC_STEP"]

# BOP's max_sym_disc_step: the farthest vertex from a continuous axis moves at most this
# share of the diameter between two sampled turns (bop_toolkit's eval scripts use 0.01).
MAX_SYM_DISC_STEP = 0.01


def model_symmetries(
    vertices_m: np.ndarray, *, symmetric: bool, textured: bool
) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """(discrete [4, 4] transforms in metres without the identity, continuous (axis [3],
    offset [3] metres)) of an object (module docstring)."""
    pts = np.asarray(vertices_m, np.float64)
    if textured and not symmetric:
        return [], []
    box = Box3D(pts.min(axis=0), pts.max(axis=0))
    S = object_symmetries(pts, box, max_test_points=1500)[1:]
    for a in range(3):
        axis = np.eye(3)[a]
        step = _about(axis, math.radians(30.0))
        if any(np.abs(s[:3, :3] - step).max() < 1e-6 for s in S):
            flips = [s for s in S if s[:3, :3] @ axis @ axis < -0.5]
            return flips[:1], [(axis, box.center)]
    return list(S), []


def _about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation [3, 3] by `angle` radians about the unit `axis` (Rodrigues)."""
    x, y, z = axis
    Kx = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], np.float64)
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _mm(T: np.ndarray) -> np.ndarray:
    """T [4, 4] with its translation in millimetres."""
    T = np.array(T, np.float64)
    T[:3, 3] *= 1e3
    return T


def model_info(vertices_m: np.ndarray, *, symmetric: bool, textured: bool) -> dict:
    """The models_info.json entry of a model (millimetres): diameter, min_x/y/z, size_x/y/z,
    symmetries_discrete (4x4 row-major, t in mm), symmetries_continuous ({axis, offset mm})."""
    pts = np.asarray(vertices_m, np.float64)
    lo, size = pts.min(axis=0) * 1e3, (pts.max(axis=0) - pts.min(axis=0)) * 1e3
    disc, cont = model_symmetries(pts, symmetric=symmetric, textured=textured)
    info = {
        "diameter": diameter(pts) * 1e3,
        "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
        "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2]),
    }  # fmt: skip
    if disc:
        info["symmetries_discrete"] = [_mm(s).reshape(-1).tolist() for s in disc]
    if cont:
        info["symmetries_continuous"] = [
            {"axis": [float(v) for v in a], "offset": [float(v) * 1e3 for v in o]} for a, o in cont
        ]
    return info


def symmetry_transforms(info: dict, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> np.ndarray:
    """The symmetry transformations S = T_obj_obj' [S, 4, 4] (metres, identity first) BOP
    scores an object with: its discrete symmetries, each combined with the continuous ones
    sampled in ceil(pi / max_sym_disc_step) steps (BOP's definition)."""
    disc = [np.eye(4)]
    for s in info.get("symmetries_discrete", []):
        T = np.asarray(s, np.float64).reshape(4, 4).copy()
        if not np.isfinite(T).all():
            raise InvalidInputError("symmetries_discrete holds NaN or inf")
        T[:3, 3] *= 1e-3
        disc.append(T)
    cont = []
    for c in info.get("symmetries_continuous", []):
        axis = np.asarray(c["axis"], np.float64)
        axis = axis / np.linalg.norm(axis)
        offset = np.asarray(c["offset"], np.float64) * 1e-3
        n = int(math.ceil(math.pi / max_sym_disc_step))
        for i in range(n):
            T = np.eye(4)
            T[:3, :3] = _about(axis, i * 2.0 * math.pi / n)
            T[:3, 3] = offset - T[:3, :3] @ offset
            cont.append(T)
    if not cont:
        return np.stack(disc)
    return np.stack([c @ d for d in disc for c in cont])
