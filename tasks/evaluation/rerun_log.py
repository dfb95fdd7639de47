"""Logging evaluation episodes to a Rerun recording (`--rerun FILE.rrd`), to scrub in the viewer.

An episode run with `EvalConfig.rerun` set returns an `EpisodeTrace` beside its records: the
scene camera image, intrinsics and pose, each target's true and estimated box and pose, and,
with grasping on, the sampled motion of each grasp attempt (`GraspTracer`, about 20 Hz of
simulated time). The parent process logs the traces with `RerunLog` as episodes come back, so
`--workers K` and `--backend ray` log the same recording as a serial run.

Entity paths (all in the world frame, z up, metres):
- `world/camera`: `Transform3D` (T_world_cam) and `Pinhole` (K, OpenCV axes: RDF);
  `world/camera/image`: the scene RGB; `world/camera/image/boxes/{target}/true` and
  `.../{estimator}`: the projected boxes as `LineStrips2D` (true green, estimate blue).
- `world/targets/{target}/true` and `.../{estimator}`: `Boxes3D` (true green, estimate blue).
- `world/grasps/{target}/{estimator}/hand` and `.../object`: `Points3D` per sampled tick on the
  `sim_time` timeline; `.../hand_path`: the whole path as `LineStrips3D`.
- `metrics/{estimator}/rot_err_deg`, `.../trans_err_cm`: `Scalars` per episode.
Timelines: `episode` (the episode index) and `sim_time` (seconds of simulated time, from the
settled scene; every grasp attempt starts again at 0). Each episode first clears every entity
an episode before it logged under `world` and it does not (a flat `Clear` of each at its time,
in whatever order the episodes arrive).
"""

from __future__ import annotations

import bisect
import os
from dataclasses import dataclass, field

import numpy as np

from geometry import project, quat_from_matrix
from perception.box import CORNER_SIGNS, Box3D
from tasks.exceptions import ConfigError

__all__ = [
    "GraspTrace",
    "GraspTracer",
    "EstimateTrace",
    "TargetTrace",
    "EpisodeTrace",
    "RerunLog",
    "require_rerun",
    "TRACE_PERIOD_S",
]

TRACE_PERIOD_S = 0.05  # grasp motion is sampled every 50 ms of simulated time (20 Hz)
TRUE_RGB = (40, 200, 60)  # green: ground truth, as in the overlays
ESTIMATE_RGB = (50, 110, 255)  # blue: the estimate
_INSTALL_HINT = "--rerun needs the Rerun SDK: pip install 'boxgrasp[rerun]'"
# The 12 box edges: corner pairs that differ in exactly one bound (perception.box order).
_EDGES = tuple(
    (a, b)
    for a in range(8)
    for b in range(a + 1, 8)
    if int(np.abs(CORNER_SIGNS[a] - CORNER_SIGNS[b]).sum()) == 1
)


@dataclass(frozen=True, eq=False)
class GraspTrace:
    """Motion of one grasp attempt, sampled in simulated time.

    time_s [T] seconds since the attempt began; hand_xyz [T, 3] the grasp site's position
    (world, metres); hand_wxyz [T, 4] its orientation (MuJoCo quaternion order); object_xyz
    [T, 3] the target's position (world, metres).
    """

    time_s: np.ndarray
    hand_xyz: np.ndarray
    hand_wxyz: np.ndarray
    object_xyz: np.ndarray


class GraspTracer:
    """An `ArmController.on_tick` callback that samples the grasp site and the target every
    `period_s` seconds of simulated time; `trace()` gives what it sampled."""

    def __init__(
        self, sim, target: str, *, site: str = "panda/grasp", period_s: float = TRACE_PERIOD_S
    ):
        self._site = sim.site_id(site)
        self._body = sim.body_id(target)
        self._period_s = float(period_s)
        self._t0: float | None = None
        self._next = 0.0
        self._rows: list[np.ndarray] = []

    def __call__(self, model, data) -> None:
        if self._t0 is None:
            self._t0 = float(data.time)
        t = float(data.time) - self._t0
        if t + 1e-9 < self._next:
            return
        self._next = t + self._period_s
        quat = quat_from_matrix(data.site_xmat[self._site])
        self._rows.append(
            np.concatenate([[t], data.site_xpos[self._site], quat, data.xpos[self._body]])
        )

    def trace(self) -> GraspTrace:
        """What was sampled so far (T may be 0)."""
        rows = np.array(self._rows, dtype=np.float64).reshape(-1, 11)
        return GraspTrace(rows[:, 0], rows[:, 1:4], rows[:, 4:8], rows[:, 8:11])


@dataclass(frozen=True, eq=False)
class EstimateTrace:
    """One estimator's answer for a target: T_world_obj [4, 4] (None when it failed), the box
    it knows (the registered one, object frame) and its grasp attempt's motion (or None)."""

    estimator: str
    T_world_obj: np.ndarray | None
    box: Box3D
    grasp: GraspTrace | None = None


@dataclass(frozen=True, eq=False)
class TargetTrace:
    """A target: its scene name, its asset, true T_world_obj [4, 4], true box (object frame)."""

    name: str
    object: str
    T_world_obj: np.ndarray
    box: Box3D
    estimates: tuple[EstimateTrace, ...] = ()


@dataclass(frozen=True, eq=False)
class EpisodeTrace:
    """What one episode logs: the scene camera's rgb [H, W, 3] uint8, K [3, 3], T_world_cam
    [4, 4] (OpenCV axes) and the targets."""

    rgb: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    targets: tuple[TargetTrace, ...] = field(default_factory=tuple)


def require_rerun():
    """The `rerun` module, or ConfigError telling how to install it."""
    try:
        import rerun
    except ModuleNotFoundError as exc:
        if exc.name != "rerun":
            raise
        raise ConfigError(_INSTALL_HINT) from exc
    return rerun


def check_rerun_path(path: str | os.PathLike) -> None:
    """ConfigError unless `path` names a .rrd file in an existing folder."""
    path = os.fspath(path)
    if not path.endswith(".rrd"):
        raise ConfigError(f"--rerun wants a file name ending in .rrd, got {path!r}")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise ConfigError(f"--rerun {path}: the folder {parent} does not exist")


class RerunLog:
    """One Rerun recording streamed to `path` (.rrd); `log_episode` adds an episode.

    Use as a context manager, or call `close()`: the file is complete once closed.
    """

    def __init__(self, path: str | os.PathLike, application_id: str = "boxgrasp") -> None:
        rr = require_rerun()
        self._rr = rr
        self.path = os.fspath(path)
        check_rerun_path(self.path)
        self._rec = rr.RecordingStream(application_id)
        try:
            self._rec.save(self.path)
        except Exception as exc:  # rerun raises its own error types for an unwritable file
            raise ConfigError(f"--rerun {self.path}: cannot write it ({exc})") from exc
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._episodes: list[int] = []  # the episodes logged, sorted
        # entity under world/ -> episode -> True where that episode logged it, False: cleared it
        self._events: dict[str, dict[int, bool]] = {}
        self._now: set[str] = set()  # the entities the episode being logged logged

    def _log(self, path: str, *archetypes: object) -> None:
        """Log `archetypes` to `path`, an entity of the episode being logged."""
        self._now.add(path)
        self._rec.log(path, *archetypes)

    def log_episode(self, index: int, trace: EpisodeTrace, records: tuple[dict, ...] = ()) -> None:
        """Log episode `index`: its trace, and the errors of its `records` as scalars."""
        rr, rec = self._rr, self._rec
        rec.set_time("episode", sequence=int(index))
        rec.set_time("sim_time", duration=0.0)
        self._now = set()
        self._camera(trace)
        for target in trace.targets:
            self._target(trace, target)
        for row in records:
            for key in ("rot_err_deg", "trans_err_cm"):
                if row.get(key) is not None:
                    rec.log(f"metrics/{row['estimator']}/{key}", rr.Scalars(row[key]))
        for target in trace.targets:
            for est in target.estimates:
                if est.grasp is not None and len(est.grasp.time_s):
                    self._grasp(target.name, est.estimator, est.grasp)
        rec.set_time("sim_time", duration=0.0)
        self._clear_others(int(index))

    def _clear_others(self, k: int) -> None:
        """Flat clears in place of one recursive clear of `world` at each episode (rerun
        deprecates those): at episode k's time every entity still shown there that k did not
        log, and at the next episode's time (episodes may arrive out of order) each one k
        logged that the next did not."""
        rr, rec = self._rr, self._rec
        if k not in self._episodes:
            bisect.insort(self._episodes, k)
        i = self._episodes.index(k)
        later = self._episodes[i + 1] if i + 1 < len(self._episodes) else None
        for path in self._now:
            self._events.setdefault(path, {})[k] = True
        for path, events in sorted(self._events.items()):
            earlier = [e for e in events if e < k]
            due = []
            if k not in events and earlier and events[max(earlier)]:
                due.append(k)  # shown since an earlier episode, not logged by k
            if later is not None and events.get(k) and later not in events:
                due.append(later)  # logged by k, not by the next episode
            for when in due:
                rec.set_time("episode", sequence=when)
                rec.log(path, rr.Clear(recursive=False))
                events[when] = False
        rec.set_time("episode", sequence=k)

    def close(self) -> None:
        """Flush everything to the file and end the recording."""
        self._rec.flush()
        self._rec.disconnect()

    def __enter__(self) -> RerunLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _camera(self, trace: EpisodeTrace) -> None:
        rr = self._rr
        h, w = trace.rgb.shape[:2]
        T = trace.T_world_cam
        self._log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self._log(
            "world/camera",
            rr.Pinhole(
                image_from_camera=trace.K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF
            ),
        )
        self._log("world/camera/image", rr.Image(trace.rgb))

    def _target(self, trace: EpisodeTrace, target: TargetTrace) -> None:
        rr = self._rr
        T_cam_world = np.linalg.inv(trace.T_world_cam)
        shown = [("true", target.T_world_obj, target.box, TRUE_RGB)]
        shown += [
            (e.estimator, e.T_world_obj, e.box, ESTIMATE_RGB)
            for e in target.estimates
            if e.T_world_obj is not None
        ]
        for label, T_world_obj, box, rgb in shown:
            centre, half, xyzw = _world_box(T_world_obj, box)
            self._log(
                f"world/targets/{target.name}/{label}",
                rr.Boxes3D(
                    centers=[centre],
                    half_sizes=[half],
                    quaternions=[rr.Quaternion(xyzw=xyzw)],
                    colors=[rgb],
                    labels=[f"{target.name} ({label})"],
                ),
            )
            T_cam_obj = T_cam_world @ T_world_obj
            if (T_cam_obj[:3, :3] @ box.corners().T + T_cam_obj[:3, 3:])[2].min() <= 1e-6:
                continue  # a corner behind the camera: its projection means nothing
            uv = project(trace.K, T_cam_obj, box.corners())
            self._log(
                f"world/camera/image/boxes/{target.name}/{label}",
                rr.LineStrips2D([uv[[a, b]] for a, b in _EDGES], colors=[rgb]),
            )

    def _grasp(self, target: str, estimator: str, g: GraspTrace) -> None:
        rr, rec = self._rr, self._rec
        base = f"world/grasps/{target}/{estimator}"
        self._log(f"{base}/hand_path", rr.LineStrips3D([g.hand_xyz], colors=[ESTIMATE_RGB]))
        for t, hand, obj in zip(g.time_s, g.hand_xyz, g.object_xyz, strict=True):
            rec.set_time("sim_time", duration=float(t))
            self._log(f"{base}/hand", rr.Points3D([hand], colors=[ESTIMATE_RGB], radii=[0.012]))
            self._log(f"{base}/object", rr.Points3D([obj], colors=[TRUE_RGB], radii=[0.01]))


def _world_box(T_world_obj: np.ndarray, box: Box3D) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre [3] in the world, half sizes [3], orientation as an xyzw quaternion [4]) of the
    object-frame `box` posed by T_world_obj [4, 4]."""
    R = np.asarray(T_world_obj[:3, :3], dtype=np.float64)
    centre = R @ (0.5 * (box.min + box.max)) + T_world_obj[:3, 3]
    wxyz = quat_from_matrix(R)
    return centre, 0.5 * (box.max - box.min), wxyz[[1, 2, 3, 0]]
