"""`boxgrasp render`: build a scene from a seed and write its images and ground truth.

Writes into DIR: rgb.png, depth.npy (float32, metres, 0 where nothing is hit),
segmentation.png (16-bit object ids, 0 = background, table and robot), scene.xml (with its
textures in assets/), and gt.json:
{"width", "height", "K": 3x3, "T_world_cam": 4x4, "target", "objects": [{"name",
"segmentation_id", "T_cam_obj": 4x4, "box3d_min", "box3d_max", "visible_fraction",
"symmetric"}]} with box3d in the object frame, T_world_cam in OpenCV axes, and "target" the
scene's target object (the one a visible-fraction request is made for). Same seed, same
bytes.

Everything is written into a temporary sibling folder that is renamed to DIR at the end, so a
failed run never leaves a complete-looking DIR behind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from geometry import check_int
from scenes.builder import Scene, SceneConfig, build_scene
from scenes.config import IMAGE_SIDE_RANGE
from scenes.mjcf_io import save_scene
from scenes.presets import get_preset
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from sim.visibility import visible_fractions
from tasks.exceptions import ConfigError

__all__ = ["NAME", "HELP", "add_arguments", "run", "render_scene"]

NAME = "render"
HELP = "build a scene from a seed; write RGB, depth, segmentation, scene.xml and gt.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `boxgrasp render`."""
    parser.add_argument("--seed", type=int, default=0, help="scene seed (>= 0), default 0")
    parser.add_argument(
        "--objects",
        type=int,
        default=None,
        help="number of objects (default: the preset's; occluders the preset places come on top)",
    )
    parser.add_argument(
        "--objects-from",
        type=Path,
        default=None,
        metavar="PATH",
        help="object folder (one object per subfolder), object folder or mesh file; "
        "default: procedural objects",
    )
    parser.add_argument(
        "--scale", type=float, default=None, help="length scale for --objects-from files"
    )
    parser.add_argument(
        "--preset", default=None, help="single, clutter or heavy_occlusion (default: clutter)"
    )
    parser.add_argument(
        "--visible",
        type=float,
        nargs=2,
        default=None,
        metavar=("MIN", "MAX"),
        help="visible-fraction range for the target, reached with occluders",
    )
    parser.add_argument("--width", type=int, default=None, help="image width (default 640)")
    parser.add_argument("--height", type=int, default=None, help="image height (default 480)")
    parser.add_argument("--shadows", action="store_true", help="render with shadow maps")
    parser.add_argument("--no-robot", action="store_true", help="leave the Panda out")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")


def run(args: argparse.Namespace) -> int:
    """Validate the options, build, render, and write DIR atomically."""
    config = _config_from_args(args)
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--out {out} exists and is not an empty folder; choose another")
    scene, scene_files = render_scene(config, args.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp makes it private; the result is an ordinary folder
        scene_files(tmp)
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    reached = scene.meta.get("target_visible_fraction")
    note = f", visible fraction {reached:.3f}" if reached is not None else ""
    print(f"wrote {out} (target {scene.target}{note})")
    return 0


def _config_from_args(args: argparse.Namespace) -> SceneConfig:
    check_int(args.seed, "--seed", 0, error=ConfigError)
    if args.objects is not None:
        check_int(args.objects, "--objects", 0, error=ConfigError)
    for opt in ("width", "height"):
        value = getattr(args, opt)
        if value is not None:
            check_int(value, f"--{opt}", *IMAGE_SIDE_RANGE, hint="pixels", error=ConfigError)
    config = get_preset(args.preset or "clutter")
    changes: dict = {}
    if args.objects is not None:
        changes["n_objects"] = args.objects
    if args.visible is not None:
        lo, hi = args.visible
        if not 0.0 <= lo <= hi <= 1.0:
            raise ConfigError(f"--visible needs 0 <= MIN <= MAX <= 1, got {lo} {hi}")
        changes["target_visible"] = (lo, hi)
    if args.objects_from is not None:
        changes["objects"] = _load_source(args.objects_from, args.scale)
    elif args.scale is not None:
        raise ConfigError("--scale applies to --objects-from files; give --objects-from too")
    camera = config.camera
    if args.width is not None or args.height is not None:
        camera = dataclasses.replace(
            camera,
            width=args.width or camera.width,
            height=args.height or camera.height,
        )
        changes["camera"] = camera
    if args.shadows:
        changes["shadows"] = True
    if args.no_robot:
        changes["with_robot"] = False
    return dataclasses.replace(config, **changes)


def _load_source(path: Path, scale: float | None) -> tuple:
    from scenes.importer import load_object, load_objects

    if path.is_dir() and not (path / "model.xml").is_file():
        if scale is not None:
            raise ConfigError("--scale applies to a single object (a mesh file or object folder)")
        return tuple(load_objects(path))
    return (load_object(path, scale=scale),)


def render_scene(config: SceneConfig, seed: int) -> tuple[Scene, Callable[[Path], None]]:
    """Build the scene of (config, seed); return it and `write(folder)`, which renders into it.

    Building comes first so that bad input fails before any file exists.
    """
    scene = build_scene(config, np.random.default_rng(seed))

    def write(folder: Path) -> None:
        sim = Simulation(scene)
        cam = scene.camera
        with SceneRenderer(sim) as renderer:
            rgb = renderer.rgb(cam)
            depth = renderer.depth(cam)
            seg = renderer.segmentation(cam)
            fractions = visible_fractions(sim, renderer, cam)
            K = renderer.K(cam)
        if not cv2.imwrite(str(folder / "rgb.png"), rgb[..., ::-1]):
            raise ConfigError(f"could not write images into {folder}")
        np.save(folder / "depth.npy", depth.astype(np.float32))
        cv2.imwrite(str(folder / "segmentation.png"), seg.astype(np.uint16))
        save_scene(scene, folder / "scene.xml")
        gt = {
            "width": renderer.width,
            "height": renderer.height,
            "K": K.tolist(),
            "T_world_cam": sim.T_world_cam(cam).tolist(),
            "target": sim.target,
            "objects": [
                {
                    "name": name,
                    "segmentation_id": sim.object_id(name),
                    "T_cam_obj": sim.T_cam_obj(cam, name).tolist(),
                    "box3d_min": sim.asset(name).box_min.tolist(),
                    "box3d_max": sim.asset(name).box_max.tolist(),
                    "visible_fraction": fractions[name],
                    "symmetric": bool(sim.asset(name).symmetric),
                }
                for name in sim.objects
            ],
        }
        (folder / "gt.json").write_text(_to_json(gt) + "\n")

    return scene, write


def _to_json(value: object, indent: str = "") -> str:
    """JSON with objects one key a line and number arrays (vectors, matrices) on one line."""
    if isinstance(value, dict):
        inner = indent + "  "
        items = [f"{inner}{json.dumps(k)}: {_to_json(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}" if items else "{}"
    if isinstance(value, list) and value and not _numeric(value):
        inner = indent + "  "
        return "[\n" + ",\n".join(inner + _to_json(v, inner) for v in value) + "\n" + indent + "]"
    return json.dumps(value)


def _numeric(value: object) -> bool:
    if isinstance(value, list):
        return all(_numeric(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)
