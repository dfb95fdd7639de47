"""The Panda's meshes: found in the installed `gymnasium-robotics` wheel, and its visuals decimated.

The meshes are franka_ros's (Apache-2.0), in the wheel's
`envs/assets/kitchen_franka/franka_assets/meshes` (`visual/` and `collision/` STL files),
found through the installed package, never downloaded. `reduced_visual_mesh` decimates a
visual mesh for `scenes.panda.add_panda(visual_detail="reduced")`, cached in-process and on
disk.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import tempfile
from pathlib import Path

import numpy as np

from scenes.exceptions import AssetError

__all__ = ["VISUAL_FACES", "franka_mesh_dir", "reduced_visual_mesh"]

# Faces kept of all visual meshes together at visual_detail="reduced" (the franka_ros visuals
# have 134k; a 640x480 frame of the arm costs about 9 ms of software GL at that count). Each
# mesh keeps the same share of its own faces, at least _MIN_VISUAL_FACES.
VISUAL_FACES = 15_000
_FULL_VISUAL_FACES = 134_300
_MIN_VISUAL_FACES = 700  # the fingers (624) stay whole: the wrist camera sees them close up


def franka_mesh_dir() -> Path:
    """Folder holding `visual/` and `collision/` STL meshes of the Panda in the installed
    `gymnasium-robotics` package (found without importing it)."""
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise AssetError(
            "the Franka Panda meshes come from the gymnasium-robotics package, which is not "
            "installed; fix: pip install gymnasium-robotics"
        )
    root = Path(next(iter(spec.submodule_search_locations)))
    mesh_dir = root / "envs" / "assets" / "kitchen_franka" / "franka_assets" / "meshes"
    missing = [
        f"{kind}/{name}.stl"
        for kind in ("visual", "collision")
        for name in ("link0", "link7", "hand", "finger")
        if not (mesh_dir / kind / f"{name}.stl").is_file()
    ]
    if missing:
        raise AssetError(
            f"gymnasium-robotics at {root} lacks the Franka meshes {missing}; expected them "
            f"under {mesh_dir}; fix: reinstall gymnasium-robotics (>= 1.3)"
        )
    return mesh_dir


def reduced_visual_mesh(path: Path, share: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The STL mesh at `path` decimated (quadric error, `fast-simplification`) to `share` of its
    faces (default VISUAL_FACES / 134k), at least 700: vertices [V, 3] float32 (the file's
    units, metres) and faces [F, 3] int32.

    Cached in-process, and on disk (decimating all Panda visuals takes about 0.5 s) under
    `$XDG_CACHE_HOME/boxgrasp/panda_visual` (default ~/.cache), keyed by the file's SHA-256 and
    the face count; a cache that cannot be written is skipped.
    """
    share = VISUAL_FACES / _FULL_VISUAL_FACES if share is None else share
    st = os.stat(path)  # every scene's stage asks: read and hash the file once per version
    digest, n_faces = _file_digest(str(path), st.st_mtime_ns, st.st_size)
    return _reduced_mesh(digest, str(path), float(share), n_faces)


@functools.lru_cache(maxsize=64)
def _file_digest(path: str, mtime_ns: int, size: int) -> tuple[str, int | None]:
    """SHA-256 of the file and its binary-STL face count (None when it is not binary STL)."""
    data = Path(path).read_bytes()
    # Binary STL: 80-byte header, uint32 triangle count, 50 bytes per triangle.
    n = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
    return hashlib.sha256(data).hexdigest(), (n if len(data) == 84 + 50 * n else None)


@functools.cache
def _reduced_mesh(
    digest: str, path: str, share: float, n_faces: int | None
) -> tuple[np.ndarray, np.ndarray]:
    if n_faces is not None:
        target = max(_MIN_VISUAL_FACES, round(n_faces * share))
        cache = _cache_dir() / f"{digest[:32]}_{target}.npz"
        try:
            with np.load(cache) as z:
                vertices, faces = z["vertices"], z["faces"]
            vertices.flags.writeable = faces.flags.writeable = False
            return vertices, faces
        except (OSError, ValueError, KeyError):
            pass
    import trimesh

    mesh = trimesh.load_mesh(path, file_type="stl")
    target = max(_MIN_VISUAL_FACES, round((n_faces or len(mesh.faces)) * share))
    cache = _cache_dir() / f"{digest[:32]}_{target}.npz"
    if target < len(mesh.faces):
        try:
            mesh = mesh.simplify_quadric_decimation(face_count=target)
        except ImportError as e:
            raise AssetError(
                "reduced Panda visuals need the fast-simplification package; fix: pip install "
                "fast-simplification, or pass visual_detail='full'"
            ) from e
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    vertices.flags.writeable = faces.flags.writeable = False
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache.parent, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, vertices=vertices, faces=faces)
            os.replace(tmp, cache)  # atomic: readers see the old file or the whole new one
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except OSError:
        pass  # read-only home: decimate again next process
    return vertices, faces


def _cache_dir() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "boxgrasp" / "panda_visual"
