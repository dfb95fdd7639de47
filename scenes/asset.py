"""The one in-memory form of a graspable object, and how it enters an `MjSpec`.

Procedural objects, imported MuJoCo object folders and bare mesh files all become an
`ObjectAsset`; the scene builder only ever sees this type, so there is one code path that
puts an object into a scene.
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from geometry import check_number
from scenes.exceptions import AssetError

__all__ = [
    "VisualMesh",
    "ObjectAsset",
    "add_object",
    "hull_volume",
    "mesh_cache_dir",
    "mesh_file",
    "read_msh",
]

# Geom groups: visual geoms are drawn, collision geoms are not (MuJoCo convention of the
# Google Scanned Objects / YCB conversions).
VISUAL_GROUP = 2
COLLISION_GROUP = 3


@dataclass(frozen=True, eq=False)
class VisualMesh:
    """A triangle mesh drawn with a texture or a flat colour, in the object frame (metres).

    vertices: [V, 3] float64; faces: [F, 3] int32; uv: [V, 2] float32 in [0, 1], OBJ
    convention as trimesh gives it (v up from the bottom row of the texture), or None;
    texture: [H, W, 3] uint8 RGB or None (then `rgba` is used).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)

    def __post_init__(self) -> None:
        v, f = np.asarray(self.vertices), np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.isfinite(v).all():
            raise AssetError(f"visual mesh vertices must be finite [V>=4, 3], got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v):
            raise AssetError(f"visual mesh faces must be [F, 3] indices < {len(v)}, got {f.shape}")
        if self.uv is not None and np.asarray(self.uv).shape != (len(v), 2):
            raise AssetError(f"uv must be [{len(v)}, 2], got {np.asarray(self.uv).shape}")
        if self.texture is not None:
            t = np.asarray(self.texture)
            if t.ndim != 3 or t.shape[2] != 3 or t.dtype != np.uint8:
                raise AssetError(f"texture must be [H, W, 3] uint8, got {t.shape} {t.dtype}")
            if self.uv is None:
                raise AssetError("a textured visual mesh needs uv coordinates")


@dataclass(frozen=True, eq=False)
class ObjectAsset:
    """A rigid object: visual meshes, convex collision parts, mass, and metadata.

    Everything is in the object frame, which is the frame of the object's MuJoCo body.
    `collision` holds convex parts as vertex arrays [Vi, 3] (MuJoCo takes their hulls).
    `source` says where it came from (`procedural:mug:7`, a folder path, a mesh path).
    """

    name: str
    visual: tuple[VisualMesh, ...]
    collision: tuple[np.ndarray, ...]
    mass: float
    symmetric: bool = False
    textured: bool = True
    source: str = ""
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.visual:
            raise AssetError(f"object {self.name!r} has no visual mesh")
        if not self.collision:
            raise AssetError(f"object {self.name!r} has no collision geometry")
        for part in self.collision:
            p = np.asarray(part)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4 or not np.isfinite(p).all():
                raise AssetError(f"object {self.name!r}: collision part must be [V>=4, 3]")
        check_number(
            self.mass, f"object {self.name!r}: mass (kg)", 0, low_open=True, error=AssetError
        )

    @property
    def uniform_look(self) -> bool:
        """Whether its look is uniform, so that a turn of its shape's symmetry looks the same:
        no texture (flat colours), or only textures its materials lay on uniformly (MuJoCo
        `texuniform`, a pattern repeated over the surface rather than a label placed once;
        `meta["texuniform"]`, set by the importer). Truth about the asset, for scoring."""
        return not self.textured or bool(self.meta.get("texuniform", False))

    # Computed once per asset (an asset is immutable) and returned read-only: scene building
    # asks for them thousands of times per scene.
    @functools.cached_property
    def model_points(self) -> np.ndarray:
        """Vertices of the visual meshes [N, 3] (metres, object frame): the metrics' points."""
        return _read_only(
            np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in self.visual])
        )

    @functools.cached_property
    def box_min(self) -> np.ndarray:
        """Minimum corner [3] of the axis-aligned box of the visual mesh, object frame."""
        return _read_only(self.model_points.min(axis=0))

    @functools.cached_property
    def box_max(self) -> np.ndarray:
        """Maximum corner [3] of the axis-aligned box of the visual mesh, object frame."""
        return _read_only(self.model_points.max(axis=0))

    @functools.cached_property
    def extents(self) -> np.ndarray:
        """Side lengths [3] of the axis-aligned box, metres."""
        return _read_only(self.box_max - self.box_min)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def add_object(
    spec: mujoco.MjSpec,
    asset: ObjectAsset,
    name: str,
    pos: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    quat: np.ndarray | tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    free: bool = True,
    textures: bool = True,
) -> mujoco.MjsBody:
    """Add `asset` to `spec` as a body called `name` (a free body unless `free=False`).

    textures=False leaves the texture images out: the same bodies, geoms, meshes and ids, for
    a model that is only stepped and segmented (its renderer then uploads no images).

    quat is MuJoCo order (w, x, y, z). Visual geoms are in group 2 without contacts; collision
    geoms are in group 3, invisible in renders. Returns the new body. Geom names are
    `{name}/visual{i}` and `{name}/collision{i}`, so segmentation can map geoms to objects.
    """
    body = spec.worldbody.add_body(
        name=name, pos=list(map(float, pos)), quat=list(map(float, quat))
    )
    if free:
        body.add_freejoint(name=f"{name}/free")
    files = _mesh_files(asset)
    for i, vm in enumerate(asset.visual):
        mesh = spec.add_mesh(name=f"{name}/visual{i}")
        if files is not None:
            mesh.file = files[0][i]
        else:
            mesh.uservert = np.asarray(vm.vertices, dtype=np.float64).ravel().tolist()
            mesh.userface = np.asarray(vm.faces, dtype=np.int32).ravel().tolist()
            if vm.texture is not None:
                mesh.usertexcoord = _texcoords(vm).ravel().tolist()
        material = spec.add_material(name=f"{name}/mat{i}")
        material.specular, material.shininess = 0.2, 0.2
        if vm.texture is not None and not textures:
            material.rgba = [1.0, 1.0, 1.0, 1.0]
        elif vm.texture is not None:
            tex = spec.add_texture(
                name=f"{name}/tex{i}",
                type=mujoco.mjtTexture.mjTEXTURE_2D,
                width=vm.texture.shape[1],
                height=vm.texture.shape[0],
                nchannel=3,
            )
            png = None if files is None else _texture_file(vm)
            if png is not None:
                tex.file, tex.content_type = png, "image/png"
            else:
                tex.data = np.ascontiguousarray(vm.texture).tobytes()
            material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
            material.rgba = [1.0, 1.0, 1.0, 1.0]
        else:
            material.rgba = list(map(float, vm.rgba))
        body.add_geom(
            name=f"{name}/visual{i}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh.name,
            material=material.name,
            contype=0,
            conaffinity=0,
            group=VISUAL_GROUP,
            density=0.0,
        )
    for i, part in enumerate(asset.collision):
        mesh = spec.add_mesh(name=f"{name}/collision{i}")
        if files is None:
            mesh.uservert = np.asarray(part, dtype=np.float64).ravel().tolist()
        else:
            mesh.file = files[1][i]
    density = asset.mass / max(_hull_volume_sum(asset), 1e-9)
    for i in range(len(asset.collision)):
        body.add_geom(
            name=f"{name}/collision{i}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{name}/collision{i}",
            group=COLLISION_GROUP,
            density=density,
            friction=list(asset.friction),
            condim=4,
            rgba=[0.5, 0.5, 0.5, 0.0],
        )
    return body


def _texcoords(vm: VisualMesh) -> np.ndarray:
    """MuJoCo texcoords [V, 2] float32 of a textured visual mesh."""
    return _flip_v(np.asarray(vm.uv, dtype=np.float32))


def _flip_v(uv: np.ndarray) -> np.ndarray:
    """OBJ-convention uv (v up) to MuJoCo's texcoords (v down from the first image row)."""
    out = uv.copy()
    out[:, 1] = 1.0 - out[:, 1]
    return out


def hull_volume(points: np.ndarray) -> float:
    """Volume (m^3) of the convex hull of points [N, 3]; AssetError when it is flat."""
    from scipy.spatial import ConvexHull

    try:
        return float(ConvexHull(points).volume)
    except Exception as exc:  # qhull raises its own error type for flat input
        raise AssetError(f"geometry is flat or degenerate (no volume): {exc}") from exc


# Per-asset results of `add_object`'s costly steps, kept while the asset lives (a worker keeps
# its folder's assets for the whole run; procedural assets come and go with their scenes).
_VOLUMES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_FILES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _hull_volume_sum(asset: ObjectAsset) -> float:
    """Sum of the hull volumes (m^3) of the asset's collision parts, once per asset."""
    if asset not in _VOLUMES:
        _VOLUMES[asset] = sum(hull_volume(np.asarray(part)) for part in asset.collision)
    return _VOLUMES[asset]


def mesh_cache_dir() -> Path:
    """Folder of the meshes written for MuJoCo's mesh cache: `$XDG_CACHE_HOME/boxgrasp/meshes`
    (default ~/.cache). Files are named by the SHA-256 of their content, so a stale one cannot
    be read: a changed mesh is a new file. One file per distinct mesh of an imported object."""
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "boxgrasp" / "meshes"


def _mesh_files(asset: ObjectAsset) -> tuple[tuple[str, ...], tuple[str, ...]] | None:
    """The asset's (visual, collision) meshes as MuJoCo .msh files, or None to pass them inline.

    Why files: MuJoCo caches a mesh loaded from a file after processing it (normals, bounding
    volumes, the convex hull of a collision part), keyed by the path and the file's
    modification time, within a bounded cache (500 MB by default,
    `mujoco.mj_setCacheCapacity`), so the next compile of an imported object skips that work,
    most of a scene compile. The compiled model is the same as from inline arrays (MuJoCo
    holds both as float32: tests/scenes/test_asset_cache.py). Procedural assets stay inline
    (cheap, and a new asset per scene would fill the folder). Checked for existence at every
    call: a removed file is written again; an unwritable folder means inline arrays.
    """
    if asset.source.startswith("procedural:"):
        return None
    files = _FILES.get(asset)
    if files is not None and all(os.path.exists(f) for group in files for f in group):
        return files
    try:
        visual = tuple(
            _write_msh(vm.vertices, None if vm.texture is None else _texcoords(vm), vm.faces)
            for vm in asset.visual
        )
        collision = tuple(_write_msh(part) for part in asset.collision)
    except OSError:
        return None
    _FILES[asset] = files = (visual, collision)
    return files


_TEXTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _texture_file(vm: VisualMesh) -> str | None:
    """The visual mesh's texture as a PNG file in the mesh cache (`mesh_cache_dir`, named by
    the SHA-256 of its pixels), or None when the folder cannot be written.

    Why a file: MuJoCo keeps a texture read from a file in the same cache as meshes, so a
    compile copies it from there, where an in-memory texture is copied into the spec (about
    2 ms for a 1024 x 1024 one) and again by the compiler at every scene. Same pixels in the
    model (PNG is lossless: tests/scenes/test_asset_cache.py). Checked for existence at
    every call, as the meshes."""
    path = _TEXTURES.get(vm)
    if path is not None and os.path.exists(path):
        return path
    rgb = np.ascontiguousarray(vm.texture, dtype=np.uint8)
    digest = hashlib.sha256(repr(rgb.shape).encode() + rgb.tobytes()).hexdigest()[:32]
    folder = mesh_cache_dir()
    path = str(folder / f"{digest}.png")
    try:
        if not os.path.exists(path):
            import cv2

            ok, png = cv2.imencode(".png", rgb[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if not ok:
                return None
            _write_atomic(folder, Path(path), png.tobytes())
    except OSError:
        return None
    _TEXTURES[vm] = path
    return path


def _write_atomic(folder: Path, path: Path, data: bytes) -> None:
    """Write `data` to `path` in `folder` so that a concurrent reader sees no half file."""
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def mesh_file(vertices: np.ndarray, faces: np.ndarray | None = None) -> str | None:
    """A mesh (vertices [V, 3], faces [F, 3] or None for a convex hull's points) as a .msh file
    in the mesh cache (`mesh_cache_dir`, content-addressed), for MuJoCo's in-process mesh
    cache to serve every later compile; None when the folder cannot be written (then pass
    the arrays inline)."""
    try:
        return _write_msh(vertices, None, faces)
    except OSError:
        return None


def _write_msh(
    vertices: np.ndarray, texcoords: np.ndarray | None = None, faces: np.ndarray | None = None
) -> str:
    """Write a MuJoCo .msh file (int32 counts of vertices, normals, texcoords and faces, then
    float32 vertices [V, 3], texcoords [V, 2], int32 faces [F, 3]), content-addressed."""
    v = np.ascontiguousarray(vertices, dtype="<f4")
    t = np.zeros((0, 2), "<f4") if texcoords is None else np.ascontiguousarray(texcoords, "<f4")
    f = np.zeros((0, 3), "<i4") if faces is None else np.ascontiguousarray(faces, dtype="<i4")
    data = np.array([len(v), 0, len(t), len(f)], dtype="<i4").tobytes()
    data += v.tobytes() + t.tobytes() + f.tobytes()
    folder = mesh_cache_dir()
    path = folder / f"{hashlib.sha256(data).hexdigest()[:32]}.msh"
    if not path.exists():
        _write_atomic(folder, path, data)
    return str(path)


def read_msh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices [V, 3] float32, texcoords [T, 2] float32 and faces [F, 3] int32 of a .msh file
    without normals (as `add_object` writes them)."""
    raw = Path(path).read_bytes()
    nv, nn, nt, nf = np.frombuffer(raw[:16], dtype="<i4")
    if nn:
        raise AssetError(f"{path}: a .msh file with normals is not one add_object wrote")
    at = 16
    v = np.frombuffer(raw, "<f4", 3 * nv, at).reshape(-1, 3)
    at += 12 * nv
    t = np.frombuffer(raw, "<f4", 2 * nt, at).reshape(-1, 2)
    at += 8 * nt
    f = np.frombuffer(raw, "<i4", 3 * nf, at).reshape(-1, 3)
    return v, t, f
