"""How a BOP file's ids name an evaluation's episodes and objects, one rule for the export,
the replay of results and the written results.

- scene_id: the episode index (`boxgrasp eval`'s episode i is test/00000i), im_id 0: every
  exported image is the first frame of its episode, which `episode_seed(seed, i)` rebuilds.
- obj_id: for a folder of objects, 1 + the object's index in that folder (as
  `scenes.importer.load_objects` lists it, before --textured / --textureless keep some),
  the same in every scene; for procedural objects
  (new ones each episode) 1 + SCENE_STRIDE x episode + the object's slot in the scene.
- the dataset's name: "bg" and 8 hex digits of the scene options (objects, seed, visible,
  clutter, image size, lighting, textured, depth noise), so a results file named for another
  set of scenes is refused before it is graded on these (`tasks.bop.eval_bop`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["SCENE_STRIDE", "dataset_name", "object_ids", "folder_objects"]

SCENE_STRIDE = 100  # procedural obj_ids per scene: scene s holds 100 s + 1 .. 100 s + 100

_SCENE_FIELDS = ("objects", "seed", "visible", "clutter", "image_size", "lighting", "textured",
                 "depth_noise")  # fmt: skip


def dataset_name(config: EvalConfig) -> str:
    """The BOP dataset name of `config`'s scenes: "bg" + 8 hex digits (no "_" or "-", which
    bop_toolkit's file names split on)."""
    d = config.to_dict()
    fields = {k: d[k] for k in _SCENE_FIELDS}
    if fields["objects"] != "procedural":
        fields["objects"] = Path(fields["objects"]).resolve().name
    digest = hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()
    return "bg" + digest[:8]


def object_ids(config: EvalConfig, index: int, scene) -> dict[str, int]:  # noqa: ANN001 (Scene)
    """Object body name -> obj_id for the scene of episode `index` (module docstring)."""
    if config.objects == "procedural":
        if len(scene.objects) > SCENE_STRIDE:
            raise ConfigError(f"a scene of more than {SCENE_STRIDE} objects has no BOP ids here")
        return {n: 1 + SCENE_STRIDE * index + k for k, n in enumerate(scene.objects)}
    order = {a.name: k for k, a in enumerate(folder_objects(config))}
    return {n: 1 + order[scene.assets[n].name] for n in scene.objects}


def folder_objects(config: EvalConfig) -> tuple:
    """The objects of `config.objects` (a folder) in the order that numbers them: the
    folder's own (`scenes.importer.load_objects`), whatever `config.textured` keeps."""
    from scenes.importer import load_objects

    return tuple(load_objects(str(Path(config.objects).resolve())))
