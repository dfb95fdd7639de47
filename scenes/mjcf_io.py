"""Save a built scene as MJCF XML that plain MuJoCo loads (`mujoco.MjModel.from_xml_path`).

`MjSpec.to_xml` cannot write in-memory textures ("no support for buffer textures"), so each
one is written as a PNG into an `assets/` folder beside the XML and referenced by file on a
copy of the spec, as are the textures `scenes.asset` keeps as PNG files in its mesh cache.
Meshes built from vertex arrays are written inline, and so are the meshes `scenes.asset`
keeps as files in its mesh cache (a saved scene must not depend on a cache folder). The
settled object poses are in the bodies' pos/quat and in the keyframe `initial` (which also
holds the arm's home pose and servo targets): `mj_resetDataKeyframe(model, data, 0)`
restores the scene.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np

from scenes.asset import mesh_cache_dir, read_msh
from scenes.builder import Scene
from scenes.exceptions import SceneError

__all__ = ["ASSETS_DIR", "save_scene"]

ASSETS_DIR = "assets"


def save_scene(scene: Scene, path: str | Path, copy_files: bool = False) -> Path:
    """Write `scene` to `path` (an .xml file) with its textures in `assets/` beside it.

    copy_files: also copy files the spec references by absolute path (the Panda's meshes,
    from the installed gymnasium-robotics wheel) into `assets/`, making the folder
    self-contained; by default they stay referenced where they are installed.
    Returns the XML path. Same scene, same bytes.
    """
    path = Path(path)
    if path.suffix.lower() != ".xml":
        raise SceneError(f"scene file must end in .xml, got {path.name!r}")
    out_dir = path.parent
    assets = out_dir / ASSETS_DIR
    assets.mkdir(parents=True, exist_ok=True)
    spec = scene.spec.copy()
    cache = mesh_cache_dir().resolve()
    for i, tex in enumerate(spec.textures):
        data = bytes(tex.data)
        if tex.file and Path(tex.file).resolve().parent == cache:  # the cache's PNG
            image = cv2.imread(tex.file, cv2.IMREAD_UNCHANGED)[..., ::-1]
        elif not data:
            continue  # a builtin or file texture writes itself
        else:
            shape = (tex.height, tex.width, tex.nchannel)
            image = np.frombuffer(data, dtype=np.uint8).reshape(shape)
        rel = f"{ASSETS_DIR}/{i:03d}_{_slug(tex.name)}.png"
        if tex.nchannel == 3:
            image = image[..., ::-1]
        elif tex.nchannel == 4:
            image = image[..., [2, 1, 0, 3]]
        if not cv2.imwrite(str(out_dir / rel), np.ascontiguousarray(image)):
            raise SceneError(f"could not write texture {rel} under {out_dir}")
        tex.file, tex.content_type = rel, ""
        tex.data = b""
    for mesh in spec.meshes:
        if mesh.file and Path(mesh.file).resolve().parent == cache:
            v, t, f = read_msh(mesh.file)
            mesh.uservert = v.astype(np.float64).ravel().tolist()
            mesh.usertexcoord = t.ravel().tolist()
            mesh.userface = f.ravel().tolist()
            mesh.file = ""
    if copy_files:
        for i, item in enumerate([*spec.meshes, *spec.textures]):
            src = Path(item.file) if item.file else None
            if src is not None and src.is_absolute():
                rel = f"{ASSETS_DIR}/{i:03d}_{src.name}"
                shutil.copyfile(src, out_dir / rel)
                item.file = rel
    spec.modelfiledir = str(out_dir.resolve()) + "/"
    xml = spec.to_xml()
    path.write_text(xml)
    return path


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "texture"
