"""Object import: MuJoCo object folders (`model.xml`) and bare mesh files become `ObjectAsset`s.

(a) A folder with a `model.xml`, laid out as the MuJoCo conversions of Google Scanned Objects,
YCB and robosuite are: the model is compiled by MuJoCo itself, so defaults, geom classes, mesh
scale, .msh files and MuJoCo's mesh re-centring are all handled the way MuJoCo handles them.
The object body is the one with a free joint (else the first child of the world); every geom
in its subtree is visual if it is drawn (group 0-2, not fully transparent) and collision if it
has contacts (contype or conaffinity set); a geom can be both. Geometry comes from the compiled
model, expressed in the object body's frame, which stays the object frame. Primitive geoms
(box, sphere, capsule, cylinder, ellipsoid) are turned into meshes or point sets. The mass is
the compiled subtree mass. `SOURCE.json` beside `model.xml`, when present, gives the name and
the category (only "can", "bowl", "cup" and "ball" are taken as symmetric).

(b) A bare mesh file (OBJ, GLB/GLTF, PLY, STL) read with trimesh, with its texture or colour
where it has one. It keeps the file's frame. Collision is one convex hull of all vertices
(concave objects then collide as their hull); the mass comes from `DEFAULT_DENSITY` times the
mesh volume (the hull's volume when the mesh is not closed).

Units are checked, not guessed silently: an object whose largest extent is over 1 m or under
1 cm is refused with a message suggesting the `scale` that fixes it.

Loaded objects are kept in-process (`load_object` gives the same `ObjectAsset` again), at most
`CACHE_SIZE` of them, least recently used dropped first, keyed by the path, the scale, the name
and the path, modification time and size of every file the object is read from (an object
folder's files, or a mesh file and the files beside it): a changed file is loaded anew.
"""

from __future__ import annotations

import json
import os
import stat
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import trimesh

from geometry import check_number
from scenes.asset import ObjectAsset, VisualMesh, hull_volume
from scenes.exceptions import AssetError

__all__ = ["MESH_SUFFIXES", "DEFAULT_DENSITY", "CACHE_SIZE", "load_object", "load_objects"]

MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl")
DEFAULT_DENSITY = 500.0  # kg/m^3, for bare meshes
MAX_EXTENT = 1.0  # metres
MIN_EXTENT = 0.01
SYMMETRIC_CATEGORIES = frozenset({"can", "bowl", "cup", "ball"})
_VISUAL_GROUPS = (0, 1, 2)  # drawn by MuJoCo's default visualisation options
# Objects kept loaded per process. A scanned object with a 1024^2 texture holds about 3.5 MB
# (the 18 objects of a dev folder 25 MB), so the cache stays near 220 MB at most; an eval over
# one folder keeps all of its objects.
CACHE_SIZE = 64
_CACHE: OrderedDict[tuple, ObjectAsset] = OrderedDict()


def load_object(
    path: str | Path, *, scale: float | None = None, name: str | None = None
) -> ObjectAsset:
    """Load one object from a MuJoCo object folder (or its `model.xml`) or a mesh file.

    scale multiplies every length (mass by scale^3); use it for files in mm (0.001) or cm
    (0.01). name overrides the object's name. Raises AssetError for a missing, corrupt, empty
    or wrongly sized object.
    """
    path = Path(path)
    if scale is not None:
        check_number(scale, "scale", 0, low_open=True, what="a length factor", error=AssetError)
    if not path.exists():
        raise AssetError(f"no such file or folder: {path}")
    key = (str(path.resolve()), scale, name, _fingerprint(path))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    asset = _load_uncached(path, scale, name)
    _CACHE[key] = asset
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return asset


def _fingerprint(path: Path) -> tuple[tuple[str, int, int], ...]:
    """(path, mtime_ns, size) of every file an object at `path` may be read from: all files
    under an object folder (or beside its model.xml), or a mesh file's folder's files."""
    root = path if path.is_dir() else path.parent
    if path.is_dir() or path.suffix.lower() == ".xml":  # os.walk: several times rglob's speed
        files = (
            os.path.join(top, f) for top, _, names in os.walk(root, followlinks=True) for f in names
        )
    else:
        files = (str(f) for f in root.iterdir())
    out = []
    for f in files:
        try:
            st = os.stat(f)
        except OSError:
            continue
        if not stat.S_ISDIR(st.st_mode):
            out.append((f, st.st_mtime_ns, st.st_size))
    return tuple(sorted(out))


def _load_uncached(path: Path, scale: float | None, name: str | None) -> ObjectAsset:
    if path.is_dir():
        xml = path / "model.xml"
        if not xml.is_file():
            raise AssetError(
                f"{path} has no model.xml; expected a MuJoCo object folder, or pass a mesh file "
                f"({', '.join(MESH_SUFFIXES)})"
            )
        asset = _load_mujoco(xml)
    elif path.suffix.lower() == ".xml":
        asset = _load_mujoco(path)
    elif path.suffix.lower() in MESH_SUFFIXES:
        asset = _load_mesh(path)
    else:
        raise AssetError(
            f"{path}: unsupported file type {path.suffix!r}; expected model.xml or one of "
            f"{', '.join(MESH_SUFFIXES)}"
        )
    if scale is not None and scale != 1.0:
        asset = _scaled(asset, float(scale))
    _check_size(asset, path, scale)
    if name is not None:
        asset = _renamed(asset, name)
    return asset


def load_objects(folder: str | Path) -> list[ObjectAsset]:
    """All objects in `folder`, sorted by name: each subfolder with a `model.xml`, each
    subfolder holding exactly one mesh file, each mesh file directly in the folder. A folder
    that is itself an object folder gives that one object. Raises AssetError when none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise AssetError(f"not a folder: {folder}")
    if (folder / "model.xml").is_file():
        return [load_object(folder)]
    objects = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            if (entry / "model.xml").is_file():
                objects.append(load_object(entry))
                continue
            meshes = sorted(p for p in entry.rglob("*") if p.suffix.lower() in MESH_SUFFIXES)
            if len(meshes) == 1:
                objects.append(load_object(meshes[0], name=entry.name))
            elif meshes:
                raise AssetError(
                    f"{entry} holds {len(meshes)} mesh files and no model.xml; put one mesh per "
                    "folder or add a model.xml"
                )
        elif entry.suffix.lower() in MESH_SUFFIXES:
            objects.append(load_object(entry))
    if not objects:
        raise AssetError(
            f"{folder} holds no objects: expected subfolders with a model.xml or mesh files "
            f"({', '.join(MESH_SUFFIXES)})"
        )
    return objects


# --- (a) MuJoCo object folders --------------------------------------------------------------


def _load_mujoco(xml: Path) -> ObjectAsset:
    try:
        model = mujoco.MjSpec.from_file(str(xml)).compile()
    except Exception as exc:  # mujoco raises ValueError for parse and compile errors alike
        detail = " ".join(str(exc).split())[:300] or type(exc).__name__
        raise AssetError(f"{xml}: MuJoCo cannot load it: {detail}") from exc
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    body = _object_body(model, xml)
    subtree = _subtree(model, body)
    R_wb, p_wb = data.xmat[body].reshape(3, 3), data.xpos[body]

    visual, collision, notes, uniform = [], [], [], []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] not in subtree:
            continue
        R = R_wb.T @ data.geom_xmat[g].reshape(3, 3)
        t = R_wb.T @ (data.geom_xpos[g] - p_wb)
        rgba = _geom_rgba(model, g)
        if model.geom_group[g] in _VISUAL_GROUPS and rgba[3] > 0:
            visual.append(_visual_from_geom(model, g, R, t, rgba, notes))
            if visual[-1].texture is not None:
                uniform.append(bool(model.mat_texuniform[model.geom_matid[g]]))
        if model.geom_contype[g] or model.geom_conaffinity[g]:
            collision.append(_points_from_geom(model, g) @ R.T + t)
    if not visual:
        raise AssetError(
            f"{xml}: the object body has no drawn geom (group 0-2) to take a mesh from"
        )
    if not collision:
        collision = [np.concatenate([m.vertices for m in visual])]
        notes.append("no contact geoms: collision is the hull of the visual mesh")

    source = _read_source(xml.parent)
    mass = float(model.body_subtreemass[body])
    if mass <= 0:
        mass = DEFAULT_DENSITY * sum(hull_volume(c) for c in collision)
        notes.append(f"model has no mass: {DEFAULT_DENSITY} kg/m^3 times the hull volume")
    textured = any(m.texture is not None for m in visual)
    if "textured" in source and bool(source["textured"]) != textured:
        notes.append(f"SOURCE.json says textured={source['textured']}, found {textured}")
    return ObjectAsset(
        name=str(source.get("name") or xml.parent.name),
        visual=tuple(visual),
        collision=tuple(collision),
        mass=mass,
        symmetric=str(source.get("category", "")).lower() in SYMMETRIC_CATEGORIES,
        textured=textured,
        source=str(xml.parent),
        # Every texture laid on uniformly (MuJoCo's texuniform: a pattern repeated over the
        # surface, not a label): the look of `ObjectAsset.uniform_look`.
        meta={
            "category": source.get("category"),
            "texuniform": bool(uniform) and all(uniform),
            "notes": notes,
        },
    )


def _object_body(model: mujoco.MjModel, xml: Path) -> int:
    free = sorted(
        {int(model.jnt_bodyid[j]) for j in range(model.njnt) if model.jnt_type[j] == 0}
    )  # mjJNT_FREE
    if len(free) > 1:
        raise AssetError(
            f"{xml}: {len(free)} bodies have a free joint; an object file must hold one object"
        )
    if free:
        return free[0]
    children = [b for b in range(1, model.nbody) if model.body_parentid[b] == 0]
    if not children:
        raise AssetError(f"{xml}: the model has no body besides the world")
    return children[0]


def _subtree(model: mujoco.MjModel, root: int) -> set[int]:
    bodies = {root}
    for b in range(root + 1, model.nbody):
        if model.body_parentid[b] in bodies:
            bodies.add(b)
    return bodies


def _geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = model.geom_matid[g]
    return np.array(model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g], dtype=np.float64)


def _visual_from_geom(
    model: mujoco.MjModel, g: int, R: np.ndarray, t: np.ndarray, rgba: np.ndarray, notes: list
) -> VisualMesh:
    colour = tuple(float(c) for c in rgba[:3]) + (1.0,)
    if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
        v, f = _primitive_mesh(model, g)
        return VisualMesh(v @ R.T + t, f, rgba=colour)
    m = model.geom_dataid[g]
    v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
    f0, nf = model.mesh_faceadr[m], model.mesh_facenum[m]
    verts = model.mesh_vert[v0 : v0 + nv].astype(np.float64) @ R.T + t
    faces = model.mesh_face[f0 : f0 + nf].astype(np.int64)
    if nf == 0:
        raise AssetError(f"mesh {model.mesh(m).name!r} has no faces")
    texture = _geom_texture(model, g)
    tc0 = model.mesh_texcoordadr[m]
    if texture is None or tc0 < 0:
        if texture is not None:
            notes.append(f"mesh {model.mesh(m).name!r} is textured without uv: mean colour used")
            colour = tuple(float(c) for c in texture.reshape(-1, 3).mean(0) / 255.0) + (1.0,)
        return VisualMesh(verts, faces.astype(np.int32), rgba=colour)
    tc = model.mesh_texcoord[tc0 : tc0 + model.mesh_texcoordnum[m]].astype(np.float64)
    face_tc = model.mesh_facetexcoord[f0 : f0 + nf].astype(np.int64)
    # One vertex per distinct (position, texcoord) pair, so uv can be per vertex.
    pairs = np.stack([faces.ravel(), face_tc.ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    uv = tc[unique[:, 1]] * _texture_scale(model, g)
    uv[:, 1] = 1.0 - uv[:, 1]  # MuJoCo texcoords run down from the first image row; OBJ's up
    return VisualMesh(
        verts[unique[:, 0]],
        inverse.reshape(-1, 3).astype(np.int32),
        uv=uv.astype(np.float32),
        texture=texture,
    )


def _texture_scale(model: mujoco.MjModel, g: int) -> np.ndarray:
    """How MuJoCo's renderer scales a mesh's texcoords: by the material's texrepeat, and with
    texuniform also by the geom's first two sizes (found by comparing renders, MuJoCo 3-4)."""
    mat = model.geom_matid[g]
    scale = np.array(model.mat_texrepeat[mat], dtype=np.float64)
    if model.mat_texuniform[mat]:
        scale *= model.geom_size[g, :2]
    return scale


def _geom_texture(model: mujoco.MjModel, g: int) -> np.ndarray | None:
    """The 2D RGB texture [H, W, 3] uint8 of a geom's material (tinted by its rgba), or None."""
    mat = model.geom_matid[g]
    if mat < 0:
        return None
    tex = int(model.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB])
    if tex < 0:
        tex = int(model.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_USER])
    if tex < 0 or model.tex_type[tex] != mujoco.mjtTexture.mjTEXTURE_2D:
        return None
    h, w, c = model.tex_height[tex], model.tex_width[tex], model.tex_nchannel[tex]
    a = model.tex_adr[tex]
    img = model.tex_data[a : a + h * w * c].reshape(h, w, c)[..., :3]
    tint = model.mat_rgba[mat, :3]
    if not np.allclose(tint, 1.0):
        img = np.clip(np.round(img * tint), 0, 255)
    return np.ascontiguousarray(img, dtype=np.uint8)


def _primitive_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray]:
    size = model.geom_size[g]
    kind = model.geom_type[g]
    G = mujoco.mjtGeom
    if kind == G.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * size)
    elif kind == G.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=size[0])
    elif kind == G.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
        mesh.apply_scale(size)
    elif kind == G.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[24, 12])
    elif kind == G.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=32)
    else:
        raise AssetError(
            f"geom {model.geom(g).name or g} of type {G(kind).name} cannot be part of an object; "
            "use mesh, box, sphere, ellipsoid, capsule or cylinder geoms"
        )
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)


def _points_from_geom(model: mujoco.MjModel, g: int) -> np.ndarray:
    """Points [N, 3] in the geom frame whose convex hull is the geom's collision shape."""
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
        return model.mesh_vert[v0 : v0 + nv].astype(np.float64)
    return _primitive_mesh(model, g)[0]


def _read_source(folder: Path) -> dict:
    path = folder / "SOURCE.json"
    if not path.is_file():
        return {}
    try:
        source = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AssetError(f"{path} is not valid JSON: {exc}") from exc
    return source if isinstance(source, dict) else {}


# --- (b) bare mesh files --------------------------------------------------------------------


def _load_mesh(path: Path) -> ObjectAsset:
    try:
        # Unprocessed first: processing silently drops NaN/inf vertices with their faces.
        _check_finite_vertices(trimesh.load(str(path), force="scene", process=False), path)
        scene = trimesh.load(str(path), force="scene")
        geometries = scene.dump(concatenate=False)
    except AssetError:
        raise
    except Exception as exc:  # trimesh's loaders raise many unrelated types on bad bytes
        raise AssetError(f"{path}: cannot read it as a mesh ({type(exc).__name__}: {exc})") from exc
    meshes = [
        g
        for g in geometries
        if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0 and len(g.vertices) >= 4
    ]
    if not meshes:
        raise AssetError(
            f"{path}: no triangles found (the file is empty, corrupt, not a mesh or a lone flat "
            "triangle)"
        )
    visual = [_visual_from_trimesh(m) for m in meshes]
    points = np.concatenate([m.vertices for m in visual])
    whole = trimesh.util.concatenate(meshes)
    closed = whole.copy()
    closed.merge_vertices(merge_tex=True, merge_norm=True)
    if closed.is_watertight and closed.volume > 0:
        volume, how = float(closed.volume), "mesh volume"
    else:
        volume, how = hull_volume(points), "convex hull volume (mesh not closed)"
    return ObjectAsset(
        name=path.stem,
        visual=tuple(visual),
        collision=(points,),
        mass=DEFAULT_DENSITY * volume,
        symmetric=False,
        textured=any(m.texture is not None for m in visual),
        source=str(path),
        meta={"notes": [f"collision: one convex hull; mass: {DEFAULT_DENSITY} kg/m^3 x {how}"]},
    )


def _check_finite_vertices(scene: trimesh.Scene, path: Path) -> None:
    """AssetError naming the first NaN or infinite vertex of any mesh in `scene` (as read)."""
    for name, geometry in scene.geometry.items():
        vertices = np.asarray(getattr(geometry, "vertices", np.zeros((0, 3))), dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
        if len(bad):
            i = int(bad[0])
            raise AssetError(
                f"{path}: vertex {i} of mesh {name!r} is NaN/inf: {vertices[i].tolist()} "
                f"({len(bad)} of its {len(vertices)} vertices are); fix or remove them in the file"
            )


def _visual_from_trimesh(mesh: trimesh.Trimesh) -> VisualMesh:
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    vis = mesh.visual
    rgba = (0.7, 0.7, 0.7, 1.0)
    if vis.kind == "texture":
        material = getattr(vis, "material", None)
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)
        uv = getattr(vis, "uv", None)
        if image is not None and uv is not None and len(uv) == len(vertices):
            texture = np.asarray(image.convert("RGB"), dtype=np.uint8)
            return VisualMesh(vertices, faces, uv=np.asarray(uv, np.float32), texture=texture)
        if material is not None:
            rgba = tuple(float(c) / 255.0 for c in material.main_color[:3]) + (1.0,)
    elif vis.kind in ("vertex", "face"):
        rgba = tuple(float(c) / 255.0 for c in vis.main_color[:3]) + (1.0,)
    return VisualMesh(vertices, faces, rgba=rgba)


# --- shared ---------------------------------------------------------------------------------


def _check_size(asset: ObjectAsset, path: Path, scale: float | None) -> None:
    size = float(asset.extents.max())
    given = f" after scale={scale}" if scale is not None else ""
    if size > MAX_EXTENT:
        raise AssetError(
            f"{path}: object is {size:.3g} m across{given}, larger than {MAX_EXTENT} m; if the "
            "file is in millimetres pass scale=0.001, in centimetres scale=0.01"
        )
    if size < MIN_EXTENT:
        raise AssetError(
            f"{path}: object is {size:.3g} m across{given}, smaller than {MIN_EXTENT} m; pass a "
            "scale that converts the file's units to metres"
        )


def _scaled(asset: ObjectAsset, s: float) -> ObjectAsset:
    visual = tuple(
        VisualMesh(m.vertices * s, m.faces, uv=m.uv, texture=m.texture, rgba=m.rgba)
        for m in asset.visual
    )
    return ObjectAsset(
        name=asset.name,
        visual=visual,
        collision=tuple(c * s for c in asset.collision),
        mass=asset.mass * s**3,
        symmetric=asset.symmetric,
        textured=asset.textured,
        source=asset.source,
        friction=asset.friction,
        meta={**asset.meta, "scale": s},
    )


def _renamed(asset: ObjectAsset, name: str) -> ObjectAsset:
    return replace(asset, name=name)
