"""The query of a simulated camera: one function builds what an estimator gets from a scene.

`query_from_camera(sim, renderer, camera, target, rng)` renders `camera` as the simulation
stands now (RGB, instance segmentation and depth), takes the target's pixels from the
segmentation, makes its detection from them with box jitter standing for a real detector
(`perception.detection.detection_from_mask`), and returns a `perception.types.Query` with the
camera's intrinsics K, or None when no pixel of the target is visible. The evaluation
episode (and its closed-loop re-estimates), the env wrapper `PoseEstimateObservation`
(through `SceneEnv.perception_view`) and the scene benchmarks all build their queries here.
Like `perception.references`, this thin layer imports `sim`; the estimators do not, and take
a Query from any camera.

Randomness: every draw that degrades the query (box jitter, then mask noise, then depth
noise) comes from `rng`, in that order, and nothing is drawn for a target that is not
visible; so the same rng state gives the same query. With no noise asked for, `rng` may be
None.

Several targets seen in one frame: render it once with `render_frame` and pass it as
`frame=` to each target's `query_from_camera`; the queries share its arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.detection import detection_from_mask
from perception.exceptions import InvalidInputError
from perception.types import Query
from sim.depth_noise import DepthNoise, degrade_depth
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation

__all__ = ["CameraFrame", "render_frame", "query_from_camera"]


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera's images of the simulation at one instant (`render_frame`).

    rgb [H, W, 3] uint8; segmentation [H, W] uint16 object ids (`SceneRenderer.segmentation`);
    depth [H, W] float32 metres (0 where nothing is hit) or None; K [3, 3] intrinsics.
    """

    rgb: np.ndarray
    segmentation: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray


def render_frame(
    renderer: SceneRenderer, camera: str | int, *, with_depth: bool = True
) -> CameraFrame:
    """RGB, segmentation, depth (unless with_depth=False) and K of `camera` now."""
    return CameraFrame(
        rgb=renderer.rgb(camera),
        segmentation=renderer.segmentation(camera),
        depth=renderer.depth(camera) if with_depth else None,
        K=renderer.K(camera),
    )


def query_from_camera(
    sim: Simulation,
    renderer: SceneRenderer,
    camera: str | int,
    target: str,
    rng: np.random.Generator | None,
    *,
    detection_noise: float = 0.0,
    with_depth: bool = True,
    frame: CameraFrame | None = None,
    depth_noise: DepthNoise | None = None,
    mask_noise_px: float = 0.0,
) -> Query | None:
    """The query of object `target` seen by `camera` of `sim` now; None when no pixel of it
    is visible.

    renderer: a SceneRenderer of `sim` (its image size is the query's). rng: the stream the
    query's noise is drawn from (None only without noise). detection_noise: standard
    deviation of each detection box edge, a fraction of the box's width or height (the
    mask's own error is `mask_noise_px`). with_depth: give the query the rendered depth
    (metres), else None, as an RGB-only camera would. frame: `render_frame(renderer,
    camera)` of this instant, to reuse for several targets (default: render now).
    depth_noise: degrade the query's depth as a real sensor would
    (`sim.depth_noise.degrade_depth`; None: the exact render). mask_noise_px: the detection
    mask's boundary errs by this many pixels on average (`perception.detection.noisy_mask`).
    Draws from `rng`: the box jitter, then the mask's noise, then the depth's; no noise asked
    for draws nothing. A shared `frame` is never changed: a degraded depth is a new array.
    The query's `truth` is the target's true pose in the camera, for the oracle.
    """
    if renderer.sim is not sim:
        raise InvalidInputError("renderer must be a SceneRenderer of this sim (renderer.sim)")
    if frame is None:
        frame = render_frame(renderer, camera, with_depth=with_depth)
    mask = frame.segmentation == sim.object_id(target)
    detection = detection_from_mask(
        mask, rng, box_jitter=detection_noise, mask_noise_px=mask_noise_px
    )
    if detection is None:
        return None
    depth = frame.depth if with_depth else None
    if depth is not None and depth_noise is not None and not depth_noise.is_off:
        if rng is None:
            raise InvalidInputError("depth_noise needs an rng (np.random.Generator)")
        depth = degrade_depth(depth, frame.K, rng, depth_noise)
    return Query(frame.rgb, frame.K, detection, depth, truth=sim.T_cam_obj(camera, target))
