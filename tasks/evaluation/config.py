"""`EvalConfig`: everything an evaluation run depends on, checked once, and episode seeds.

An episode is a pure function of (config, episode index): its seed is derived from the run
seed and the index alone (`episode_seed`), and every phase of the episode draws from its own
stream of that seed (`phase_rng`), so adding an estimator or changing the number of references
leaves the scene of episode i unchanged.

Fields that only say *how* a run is executed (`workers`, `backend`, `out`, `overlays`) do not
change any record; `result_fields()` is the rest, which a resumed run must match.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from geometry import check_int, check_number
from perception.statistics import VISIBILITY_BINS
from scenes.builder import LightConfig
from sim.depth_noise import as_depth_noise
from tasks.exceptions import ConfigError
from tasks.obstacles import DEFAULT_OBSTACLES, OBSTACLES

__all__ = [
    "EvalConfig",
    "LIGHTING",
    "BACKENDS",
    "TARGETS",
    "CAMERAS",
    "BOX_SOURCES",
    "VISIBILITY_BINS",
    "episode_seed",
    "phase_rng",
    "sensor_noise",
    "check_estimators",
    "DEFAULT_DETECTOR",
    "check_detector",
    "detector_features",
]

BACKENDS = ("local", "ray")
#: The detector every query is made with unless a run names one (`eval --detector`, `stress`,
#: `demo`, the env wrapper): "truth", the simulator's segmentation (the ablation), or "rgbd",
#: found from the target's references alone. The one place to flip it.
DEFAULT_DETECTOR = "truth"
# Fields a run folder written before they existed ran with (not their current default).
_LEGACY = {"detector": "truth", "obstacles": "truth"}
# Cameras closed loop can re-estimate from ("best": of the two, the one that sees more of the
# target, its mask clear of the image border).
CAMERAS = ("wrist", "scene", "best")
TARGETS = ("target", "all")  # the scene's one target, or every object on the table
BOX_SOURCES = ("depth", "rgb", "true")

# Named lighting conditions for the lighting sweep (scene lights, `scenes.builder.LightConfig`).
LIGHTING: MappingProxyType[str, LightConfig] = MappingProxyType(
    {
        "default": LightConfig(),
        "dim": LightConfig(count=(1, 1), intensity=(0.12, 0.22), ambient=0.08),
        "bright": LightConfig(count=(2, 3), intensity=(1.0, 1.3), ambient=0.5),
        "grazing": LightConfig(count=(1, 1), intensity=(0.6, 0.8), elevation_deg=(8.0, 20.0)),
    }
)

# Upper ends of the sensor-noise options: a depth-noise scale past 10 leaves too few valid
# pixels to mean anything, and a mask that errs by 50 px has lost its object.
MAX_DEPTH_NOISE = 10.0
MAX_MASK_NOISE_PX = 50.0

# Fields that change how a run executes, never what it records.
_EXECUTION_FIELDS = (
    "workers", "backend", "out", "overlays", "video", "episodes", "rerun", "bop_results",
)  # fmt: skip


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run.

    objects: "procedural" (the test split of generator seeds) or a folder of objects
    (`scenes.importer.load_objects`). estimators: names for `perception.estimators.make_estimator`.
    n_refs: reference views per registered object. episodes, seed: how many episodes and the run
    seed they derive from. visible: (min, max) visible fraction the scene's target is occluded
    to (None: no occluders, whatever the clutter hides). clutter: objects on the table.
    detection_noise: standard deviation of each detection box edge, as a fraction of the box
    size (0: the exact box of the segmentation). depth_noise: scale s of the depth sensor's
    degradation (`sim.depth_noise.DepthNoise.scaled`: 0 exact rendered depth, 1 a RealSense
    D435-like camera at 640x480, 2 twice its noise and dropout). mask_noise: mean distance in
    pixels by which the detection mask's boundary errs (`perception.detection.noisy_mask`; 0:
    the exact mask of the segmentation). grasp: grasp each target from each estimate.
    closed_loop: re-estimate (track) the pose at the pre-grasp pose and half way along the
    approach, from closed_loop_camera ("wrist", "scene" or "best"), and plan again where it
    moved; perturb: push the object this many metres (random direction) when the hand reaches
    the pre-grasp pose; slide_speed: from then on, slide it along the table at this many m/s
    until the hand touches it (`tasks.evaluation.grasping.attempt_grasp`). targets: "target"
    (the scene's target) or "all" objects.
    image_size: scene camera (width, height) pixels. ref_size: reference render size (pixels).
    box_source: how registration recovers the box ("depth", "rgb", "true"). box_noise: standard
    deviation of each registered box bound, as a fraction of the box's extent on that axis.
    lighting: a name of `LIGHTING`. textured: None (as the source has them), True or False
    (only textured / textureless objects). workers, backend: where episodes run. out: output
    folder. overlays: episodes whose overlay images are kept. video: record one grasp.
    rerun: a .rrd file to log every episode run now to (`tasks.evaluation.rerun_log`), or None.
    checkpoint: the corner-network weights "boxdreamer" loads (None: the shipped file).
    detector: what finds the target in every query and closed-loop re-estimate, a name of
    `perception.detectors.make_detector` ("truth": the segmentation, with detection_noise and
    mask_noise, which no other detector takes; "rgbd"; or "pkg.module:Class", importable in
    every worker); default `DEFAULT_DETECTOR`.
    estimator_args: base estimator name -> {keyword: JSON value} given to its constructor
    (`--estimator-arg NAME.KEY=VALUE`); a setting for "boxdreamer" reaches "boxdreamer+rgbd"
    too. Recorded in config.json: a resumed run must have the same.
    obstacles: what the grasp's clearance check tests against (`tasks.obstacles`: "depth",
    the scene camera's depth and closed loop's re-estimate frames; "truth", the true scene).
    bop_results: where the run's first estimates are written in BOP's results format
    (`tasks.bop.eval_link`: a .csv file for one estimator, else a folder), or None. An
    estimator "bop:RESULTS.csv" replays such a file (poses computed anywhere) on the
    scenes `boxgrasp export-bop` wrote of the same options.
    """

    objects: str = "procedural"
    estimators: tuple[str, ...] = ("matching",)
    n_refs: int = 5
    episodes: int = 20
    seed: int = 0
    visible: tuple[float, float] | None = None
    clutter: int = 5
    detection_noise: float = 0.0
    depth_noise: float = 0.0
    mask_noise: float = 0.0
    grasp: bool = True
    closed_loop: bool = False
    closed_loop_camera: str = "wrist"
    perturb: float = 0.0
    slide_speed: float = 0.0
    targets: str = "target"
    image_size: tuple[int, int] = (640, 480)
    ref_size: int = 256
    box_source: str = "depth"
    box_noise: float = 0.0
    lighting: str = "default"
    textured: bool | None = None
    workers: int = 1
    backend: str = "local"
    out: str = "eval-out"
    overlays: int = 4
    video: bool = True
    rerun: str | None = None
    checkpoint: str | None = None
    detector: str = DEFAULT_DETECTOR
    estimator_args: dict[str, dict[str, object]] = field(default_factory=dict, hash=False)
    obstacles: str = DEFAULT_OBSTACLES
    bop_results: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "estimators", tuple(self.estimators))
        if self.visible is not None:
            object.__setattr__(self, "visible", tuple(float(v) for v in self.visible))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        self.check()

    def check(self) -> None:
        """Raise ConfigError naming the first invalid field, what it must be and what came."""
        if not self.estimators:
            raise ConfigError("estimators: give at least one estimator name")
        if len(set(self.estimators)) != len(self.estimators):
            raise ConfigError(f"estimators: names repeat in {list(self.estimators)}")
        check_int(self.n_refs, "n_refs", 1, error=ConfigError)
        one_episode = "an eval needs at least one episode"
        check_int(self.episodes, "episodes", 1, hint=one_episode, error=ConfigError)
        check_int(self.seed, "seed", 0, error=ConfigError)
        if self.visible is not None:
            if len(self.visible) != 2 or not 0.0 <= self.visible[0] < self.visible[1] <= 1.0:
                raise ConfigError(
                    f"visible must be MIN MAX with 0 <= MIN < MAX <= 1, got {self.visible}"
                )
        check_int(
            self.clutter, "clutter", 1, hint="a scene needs at least one object", error=ConfigError
        )
        check_number(self.detection_noise, "detection_noise", 0.0, 1.0, error=ConfigError)
        check_number(self.depth_noise, "depth_noise", 0.0, MAX_DEPTH_NOISE, error=ConfigError)
        check_number(self.mask_noise, "mask_noise", 0.0, MAX_MASK_NOISE_PX, error=ConfigError)
        check_number(self.perturb, "perturb", 0.0, 0.2, error=ConfigError)
        check_number(self.slide_speed, "slide_speed", 0.0, 0.2, error=ConfigError)
        check_number(self.box_noise, "box_noise", 0.0, 1.0, error=ConfigError)
        if self.perturb > 0 and not self.grasp:
            raise ConfigError("perturb pushes the object during the grasp approach: it needs grasp")
        if self.slide_speed > 0 and not self.grasp:
            raise ConfigError("slide_speed moves the object during the grasp approach: needs grasp")
        if self.closed_loop and not self.grasp:
            raise ConfigError("closed_loop re-estimates during the grasp approach: it needs grasp")
        replays = [e for e in self.estimators if e.startswith("bop:")]
        if self.closed_loop and replays:
            raise ConfigError(
                f"closed_loop re-estimates from new frames, which a results file ({replays[0]}) "
                "has no poses for: grasp from its poses open loop"
            )
        if self.bop_results is not None:
            if not isinstance(self.bop_results, str) or not self.bop_results:
                raise ConfigError(f"bop_results must be a path, got {self.bop_results!r}")
            if self.bop_results.endswith(".csv") and len(self.estimators) != 1:
                raise ConfigError(
                    f"bop_results {self.bop_results}: a results file holds one method; with "
                    f"{len(self.estimators)} estimators give a folder (a METHOD_DATASET-test.csv "
                    "for each)"
                )
        _choice("targets", self.targets, TARGETS)
        _choice("closed_loop_camera", self.closed_loop_camera, CAMERAS)
        _choice("obstacles", self.obstacles, OBSTACLES)
        _choice("box_source", self.box_source, BOX_SOURCES)
        _choice("lighting", self.lighting, tuple(LIGHTING))
        _choice("backend", self.backend, BACKENDS)
        w, h = self.image_size
        if not (16 <= w <= 1920 and 16 <= h <= 1440):
            raise ConfigError(
                f"image_size must be (width, height) in 16..1920 x 16..1440, got {(w, h)}"
            )
        if not 32 <= self.ref_size <= 1024:
            raise ConfigError(f"ref_size must be in 32..1024 pixels, got {self.ref_size}")
        check_int(self.workers, "workers", 1, error=ConfigError)
        check_int(self.overlays, "overlays", 0, error=ConfigError)
        if self.checkpoint is not None and not Path(self.checkpoint).is_file():
            raise ConfigError(
                f"checkpoint: no file at {self.checkpoint}; give a .safetensors file written by "
                "`boxgrasp train`, or leave it out for the shipped weights"
            )
        _check_estimator_args(self.estimator_args, self.estimators)
        if self.textured is not None and not isinstance(self.textured, bool):
            raise ConfigError(f"textured must be None, True or False, got {self.textured!r}")
        check_detector(self.detector, self.detection_noise, self.mask_noise)

    def to_dict(self) -> dict:
        """JSON-able dict of every field (tuples as lists)."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def result_fields(self) -> dict:
        """The fields records depend on (a resumed run must match these)."""
        return {k: v for k, v in self.to_dict().items() if k not in _EXECUTION_FIELDS}

    @classmethod
    def with_defaults(cls, d: dict) -> dict:
        """A stored `to_dict` `d` with every field it lacks at its default: fields added
        after a run folder was written default to what that run did (no depth or mask noise,
        ...), so the folder still resumes. Other keys are kept as they are."""
        defaults = {f.name: _jsonable(_default(f)) for f in dataclasses.fields(cls)}
        return {**defaults, **_LEGACY, **d}

    @classmethod
    def from_dict(cls, d: dict) -> EvalConfig:
        """Inverse of `to_dict` (missing fields at their defaults); unknown keys raise
        ConfigError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(
                f"unknown EvalConfig fields {sorted(unknown)}; valid: {sorted(names)}"
            )
        kw = {**{k: v for k, v in _LEGACY.items() if k not in d}, **d}
        for key in ("estimators", "image_size"):
            if key in kw:
                kw[key] = tuple(kw[key])
        if kw.get("visible") is not None:
            kw["visible"] = tuple(kw["visible"])
        return cls(**kw)

    @property
    def out_dir(self) -> Path:
        """`out` as a Path."""
        return Path(self.out)

    def with_(self, **changes: object) -> EvalConfig:
        """A copy with `changes` applied (checked again)."""
        return dataclasses.replace(self, **changes)


def episode_seed(run_seed: int, index: int) -> int:
    """Seed (63-bit int) of episode `index`: child `index` of SeedSequence(run_seed).

    Equal to `np.random.SeedSequence(run_seed).spawn(index + 1)[index]`, made directly so
    one episode can be re-run alone.
    """
    ss = np.random.SeedSequence(int(run_seed), spawn_key=(int(index),))
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def phase_rng(seed: int, *stream: int) -> np.random.Generator:
    """A generator for one phase of an episode: stream (phase, target index, ...) of `seed`."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=tuple(stream)))


def sensor_noise(config: EvalConfig) -> dict:
    """The query's sensor-noise keywords of `config`: the depth's (drawn after the truth
    detector's box jitter and mask noise, from the same stream: off, it draws nothing and
    leaves every record as it was). The mask's noise is the truth detector's
    (`tasks.evaluation.registration.episode_detector`)."""
    return {"depth_noise": as_depth_noise(config.depth_noise)}


def check_estimators(names: tuple[str, ...], args: dict | None = None) -> None:
    """Raise UnknownEstimatorError (listing the valid names) for a name no estimator has; a
    plug-in ("pkg.module:Class", a registered or installed name, "ws://...") is also built
    once here with its `args` (EvalConfig.estimator_args), so that one that cannot be
    imported, is no Estimator or whose constructor raises is one PluginError line before any
    episode runs. The built-ins are not built (that would load their weights here)."""
    from perception.estimators.base import (
        _BUILTINS,
        make_estimator,
        resolve_estimator,
        split_refinements,
    )

    for name in names:
        base = split_refinements(name)[0]
        resolve_estimator(base)
        if base not in _BUILTINS:
            make_estimator(base, **(args or {}).get(base, {}))


def _check_estimator_args(args: object, estimators: tuple[str, ...]) -> None:
    """ConfigError unless `args` is {base name of one of `estimators`: {keyword: value}}."""
    from perception.estimators.base import split_refinements

    if not isinstance(args, dict):
        raise ConfigError(f"estimator_args must be a dict, got {type(args).__name__}")
    bases = {split_refinements(e)[0] for e in estimators}
    for name, kw in args.items():
        if name not in bases:
            raise ConfigError(
                f"estimator_args: {name!r} is none of the estimators' base names "
                f"{sorted(bases)} (settings go to the base estimator: NAME.KEY=VALUE)"
            )
        if not isinstance(kw, dict) or not all(k.isidentifier() for k in kw):
            raise ConfigError(f"estimator_args[{name!r}] must map keywords to values, got {kw!r}")


def _default(f: dataclasses.Field) -> object:
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def check_detector(name: str, detection_noise: float = 0.0, mask_noise: float = 0.0) -> None:
    """Raise ConfigError unless `name` makes a detector here (a registered name or an
    importable "pkg.module:Class") that takes the noise asked for (only "truth" takes any)."""
    from perception.exceptions import PerceptionError
    from perception.sim_query import detector_for

    if not isinstance(name, str) or not name:
        raise ConfigError(f"detector must be a name, got {name!r}")
    try:
        detector_for(name, detection_noise, mask_noise)
    except PerceptionError as exc:
        raise ConfigError(f"detector: {exc}") from exc


def detector_features(detector) -> tuple[str, ...]:  # noqa: ANN001 (a Detector)
    """The estimators whose registration features `detector` reads from the record: its own
    `features` where it says, else none for a detector that reads the simulator's truth and
    the fused object model (`"rgbd"`) for any other (a model-free detector searches with
    the target's references and model)."""
    default = () if getattr(detector, "reads_truth", False) else ("rgbd",)
    return tuple(getattr(detector, "features", default))


def _choice(name: str, value: str, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ConfigError(f"{name} must be one of {list(valid)}, got {value!r}")


def _jsonable(v: object) -> object:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.integer):
        return int(v)
    return v
