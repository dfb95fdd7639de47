"""Digests of the eval's scenes, to compare two source trees: same digests, same scenes.

Run (once per tree, that tree first on PYTHONPATH):
    PYTHONPATH=TREE python benchmarks/scene_digests.py --objects DIR --out digests.json
For 2 scenes each of real objects at visible 0.1-0.5 (clutter 6), at visible 0.9-1.0
(clutter 5) and of procedural objects (clutter 5), seed 0, 640x480: a SHA-256 of every array
and number of the compiled model but the file paths (a mesh read from a file records its
path), of the scene camera's RGB image, the target and the build meta; and the build time.
Prints a line per scene and writes the JSON to --out (compare two with `diff`).
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
from _cli import Parser, user_errors

from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.evaluation import episode as ep
from tasks.evaluation.config import EvalConfig, episode_seed

# Where a mesh or texture file's path is recorded: the only model fields that may differ.
_PATH_FIELDS = {
    "paths", "npaths", "mesh_pathadr", "tex_pathadr", "tex_contenttypeadr", "narena", "nbuffer",
}  # fmt: skip


def model_digest(model) -> str:
    """SHA-256 (16 hex digits) of every array and number of an MjModel but file paths."""
    h = hashlib.sha256()
    for name in sorted(dir(model)):
        if name.startswith("_") or name in _PATH_FIELDS:
            continue
        value = getattr(model, name)
        if isinstance(value, np.ndarray):
            h.update(name.encode() + value.tobytes())
        elif isinstance(value, int | float):
            h.update(f"{name}={value!r}".encode())
    return h.hexdigest()[:16]


def main() -> None:
    parser = Parser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", required=True, help="a folder of real objects")
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--scenes", type=int, default=2, help="scenes per case (2)")
    args = parser.parse_args()
    if not Path(args.objects).is_dir():
        parser.error(f"--objects: not a folder: {args.objects}")
    cases = {
        "occluded": dict(objects=args.objects, visible=(0.1, 0.5), clutter=6),
        "visible": dict(objects=args.objects, visible=(0.9, 1.0), clutter=5),
        "procedural": dict(),
    }
    out = {}
    for kind, fields in cases.items():
        config = EvalConfig(estimators=("oracle",), grasp=False, **fields)
        for i in range(args.scenes):
            t = time.perf_counter()
            scene = ep._build_scene(config, episode_seed(config.seed, i))
            build_s = time.perf_counter() - t
            with SceneRenderer(Simulation(scene), *config.image_size) as renderer:
                rgb = renderer.rgb(scene.camera)
            meta = json.dumps(dict(scene.meta), sort_keys=True, default=str)
            out[f"{kind}{i}"] = {
                "model": model_digest(scene.model),
                "rgb": hashlib.sha256(rgb.tobytes()).hexdigest()[:16],
                "target": scene.target,
                "meta": hashlib.sha256(meta.encode()).hexdigest()[:16],
            }
            print(f"{kind}{i}: {build_s:.2f} s {out[f'{kind}{i}']}", flush=True)
    args.out.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    with user_errors():
        main()
