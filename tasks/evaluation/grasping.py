"""The one place evaluation meets grasping: `attempt_grasp` plans and executes a grasp of one
object from an estimated pose, open or closed loop, under the stressors that act during it (a
push, a slide). The grasping modules are imported here, lazily, so `--no-grasp` runs never
import them.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from perception.record import ObjectRecord
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.evaluation.closed_loop import TargetWatch
from tasks.evaluation.detection_summary import WRONG_OBJECT

if TYPE_CHECKING:  # the grasping modules themselves are imported where they are used
    from sim.arm import ArmController
    from tasks.grasp_execution import GraspOutcome as ExecutionOutcome
    from tasks.grasp_planner import GraspCandidate, GraspPlanner
    from tasks.grasp_planner.occupancy import DepthView

__all__ = [
    "GraspAttempt",
    "GraspOutcome",
    "TargetSlide",
    "attempt_grasp",
    "push_object",
]

VIDEO_WIDTH = 320  # width of recorded grasp frames (pixels)
# A failed grasp that raised another object this high (m) lifted it instead of its target: a
# detection of the neighbour grasped as the target.
LIFTED_OTHER_M = 0.05
# The objects at rest sleep while a grasp executes (`tasks.grasp_execution.ExecutionConfig`
# sleep: MuJoCo's sleeping islands; the arm and what touches it stay awake): about a third of
# the physics' time per grasp (docs/experiments/scene_cache.md, "Grasp throughput").
EXECUTION_SLEEP = True
# The move to the pre-grasp pose (free space, above the clutter) at twice the controller's
# speeds (`ExecutionConfig.pregrasp_speed_scale`): ~0.7 s less of a grasp's ~4.4 simulated s.
PREGRASP_SPEED_SCALE = 2.0
# No IK solves once a motion's reference and command are at the goal
# (`ExecutionConfig.ik_when_settled`): the servos settle on the command.
IK_WHEN_SETTLED = False


@dataclass(frozen=True, eq=False)
class GraspOutcome:
    """One grasp attempt.

    success: lifted at least 10 cm and still held between both fingers after 1 s (the rule of
    docs/architecture.md).
    failure: why it failed (None on success; `WRONG_OBJECT`, "wrong object", where it
    lifted another object instead, named in info["lifted_others"]); timings_s: "plan",
    "execute" (and closed loop's "reestimate") seconds; info: JSON-able details (lift
    height, touched others, the push and slide distances, closed loop's re-estimates,
    re-plans and corrections); frames: RGB frames of the attempt when asked for.
    """

    success: bool
    failure: str | None
    timings_s: dict[str, float] = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    frames: tuple[np.ndarray, ...] = ()
    trace: object | None = None  # a rerun_log.GraspTrace when asked for (attempt_grasp trace=)


def attempt_grasp(
    sim: Simulation,
    target: str,
    T_world_obj_est: np.ndarray,
    record: ObjectRecord,
    rng: np.random.Generator,
    *,
    reestimate: Callable[[], np.ndarray | None] | None = None,
    perturb_m: float = 0.0,
    slide_speed: float = 0.0,
    renderer: SceneRenderer | None = None,
    record_frames: bool = False,
    frame_every: int = 5,
    trace: bool = False,
    seen: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    reestimate_frames: list | None = None,
) -> GraspOutcome:
    """Plan a grasp of `target` from T_world_obj_est [4, 4] and what registration knows of it
    (`record`: its box, and its surface points and symmetries from the reference depth where
    there is depth, so a pose right up to the object's symmetry plans as the true one;
    `tasks.grasp_planner.GraspPlanner`, best candidate), and execute it
    (`tasks.grasp_execution.execute_grasp`) from the scene's settled state (`sim` is reset).

    Stressors, both starting when the hand first reaches the pre-grasp pose: `perturb_m` > 0
    pushes the object that far in the table plane (direction from `rng`, then settled);
    `slide_speed` > 0 (m/s) slides it along the table (direction from `rng`) until the arm first
    touches it. Closed loop (`reestimate`, which gives a new T_world_obj estimate or None when
    it has none): the pose is re-estimated at the pre-grasp pose and half way along the
    approach, and where it moved (`tasks.evaluation.closed_loop.TargetWatch`: more than
    `MOVED_M`, or turned other than about a symmetry axis) the grasp is planned again, for
    where a target seen moving will be when the fingers close, and the hand backs out to the
    new pre-grasp pose (`ExecutionConfig.max_corrections` at most). renderer: renders a
    scene-camera frame every `frame_every` control ticks when record_frames. trace: sample the
    grasp site and the target at about 20 Hz of simulated time into `GraspOutcome.trace` (a
    `tasks.evaluation.rerun_log.GraspTrace`, for --rerun).

    Obstacles: `seen` = (depth [H, W] metres, K [3, 3], T_world_cam [4, 4]), the frame
    T_world_obj_est was estimated from, makes the clearance check test the hand against what
    that depth showed (`tasks.grasp_planner.occupancy`; the arm's joint angles then are the
    settled scene's); None: against the true scene (the `truth` ablation). Closed loop's
    re-plans add the frame each re-estimate came from: `reestimate` appends (depth, K,
    T_world_cam, T_world_obj) of it to `reestimate_frames` (`closed_loop.reestimator`'s
    `frames`), and the re-plan's occupancy unites the first frame with the latest.
    """
    from sim.arm import ArmController
    from tasks.grasp_planner import GraspPlanner

    sim.reset()
    arm = ArmController(sim.model, sim.data)
    planner = GraspPlanner(sim, arm)
    frames: list[np.ndarray] = []
    frame_renderer = None
    if record_frames:
        # Its own small renderer: video frames need not be full size, and cost 4x less so.
        w, h = (renderer.width, renderer.height) if renderer is not None else (640, 480)
        scale = min(1.0, VIDEO_WIDTH / w)
        frame_renderer = SceneRenderer(sim, max(16, round(w * scale)), max(16, round(h * scale)))
        camera = sim.scene.camera
        ticks = [0]

        def record_frame(model, data) -> None:
            if ticks[0] % frame_every == 0:
                frames.append(frame_renderer.rgb(camera))
            ticks[0] += 1

        _add_tick(arm, record_frame)
        frames.append(frame_renderer.rgb(camera))
    tracer = None
    if trace:
        from tasks.evaluation.rerun_log import GraspTracer

        tracer = GraspTracer(sim, target)
        _add_tick(arm, tracer)
    slide = None
    if slide_speed > 0:
        slide = TargetSlide(sim, target, slide_speed, rng.uniform(-np.pi, np.pi), arm.arm_geoms)
        _add_tick(arm, slide)
    try:
        views = None
        if seen is not None:
            from tasks.grasp_planner.occupancy import DepthView

            depth, K, T_world_cam = seen
            q, opening = arm.arm_qpos(), arm.opening()
            views = [DepthView(depth, K, T_world_cam, T_world_obj_est, q, opening)]
        outcome = GraspAttempt(
            sim, arm, planner, target, T_world_obj_est, record, rng, reestimate, perturb_m, slide,
            views, reestimate_frames,
        ).run()  # fmt: skip
        if frame_renderer is not None:
            frames.append(frame_renderer.rgb(sim.scene.camera))
    finally:
        if frame_renderer is not None:
            frame_renderer.close()
    return dataclasses.replace(
        outcome, frames=tuple(frames), trace=None if tracer is None else tracer.trace()
    )


def _add_tick(arm, tick: Callable) -> None:
    """Chain `tick` after the arm's on_tick callback (if any)."""
    from tasks.grasp_execution import chain_ticks

    arm.on_tick = tick if arm.on_tick is None else chain_ticks(arm.on_tick, tick)


class TargetSlide:
    """An on_tick callback that, once started, slides `target` along the table at `speed`
    (m/s) in the direction `angle` (radians in the table plane, world frame), as on a moving
    belt, until any arm geom (arm_geoms: their mask [ngeom], `ArmController.arm_geoms`) first
    touches it; `distance_m` is how far it went."""

    def __init__(
        self, sim: Simulation, target: str, speed: float, angle: float, arm_geoms: np.ndarray
    ) -> None:
        model = sim.model
        body = sim.body_id(target)
        joint = model.body_jntadr[body]
        self._qadr, self._dof = model.jnt_qposadr[joint], model.jnt_dofadr[joint]
        self._own = model.geom_bodyid == body
        self._arm = arm_geoms
        self._velocity = speed * np.array([np.cos(angle), np.sin(angle)])
        self._dt = sim.model.opt.timestep
        self._start: np.ndarray | None = None
        self._data = sim.data
        self.running = False
        self.distance_m = 0.0

    def start(self) -> None:
        self._start = self._data.qpos[self._qadr : self._qadr + 2].copy()
        self._time = self._data.time
        self.running = True

    def __call__(self, model, data) -> None:
        if not self.running:
            return
        g = data.contact.geom[: data.ncon]
        if (
            (self._own[g[:, 0]] & self._arm[g[:, 1]]) | (self._own[g[:, 1]] & self._arm[g[:, 0]])
        ).any():
            self.running = False  # the hand has it: the belt stops
        else:
            # Where the belt has carried it by now, whatever friction did within the tick.
            xy = self._start + (data.time - self._time) * self._velocity
            data.qpos[self._qadr : self._qadr + 2] = xy
            data.qvel[self._dof : self._dof + 2] = self._velocity
        self.distance_m = float(
            np.linalg.norm(data.qpos[self._qadr : self._qadr + 2] - self._start)
        )


class GraspAttempt:
    """One grasp attempt from an estimate, planned, executed and judged (`attempt_grasp`).

    The steps are methods: `plan` (a grasp from a T_world_obj), `waypoint` (what the hand
    does at the pre-grasp pose and half way along the approach: start the stressors,
    re-estimate, re-plan), `run` (plan, execute, judge) and `_outcome` (the verdict). What
    they share is the attempt's state below; `attempt_grasp` builds the simulation, the arm,
    the planner and the stressors it is given.

    Attributes:
        timings: wall seconds by step: "plan" (every plan, the first and the re-plans),
            "execute" (the motion, without the re-estimates), "reestimate" (closed loop's),
            "ik" and "physics" (within the execution).
        info: the attempt's JSON-able facts (`GraspOutcome.info`), filled in as it goes.
        points: the record's surface points [N, 3], object frame, metres (None: RGB-only, the
            box stands for the object).
        symmetries: the record's symmetries T_obj_obj' [S, 4, 4] (None without points).
        watch: closed loop's memory of where the grasp was planned for (set by `run`).
        started: whether the hand has reached the first pre-grasp pose (the stressors began).
    """

    def __init__(
        self,
        sim: Simulation,
        arm: ArmController,
        planner: GraspPlanner,
        target: str,
        T_world_obj_est: np.ndarray,
        record: ObjectRecord,
        rng: np.random.Generator,
        reestimate: Callable[[], np.ndarray | None] | None,
        perturb_m: float,
        slide: TargetSlide | None,
        views: list[DepthView] | None = None,
        reestimate_frames: list | None = None,
    ) -> None:
        """The attempt on `target` from T_world_obj_est [4, 4] (see `attempt_grasp` for each
        argument); views: the `DepthView`s the obstacles are seen in (None: the true scene),
        grown by the re-estimates' frames from `reestimate_frames`."""
        from tasks.grasp_planner import record_points, record_symmetries

        self._sim, self._arm, self._planner = sim, arm, planner
        self._target, self._record, self._rng = target, record, rng
        self._T_world_obj_est = T_world_obj_est
        self._reestimate, self._perturb_m, self._slide = reestimate, perturb_m, slide
        self._views, self._reestimate_frames = views, reestimate_frames
        self.timings: dict[str, float] = {"plan": 0.0, "execute": 0.0}
        self.info: dict = {}
        t = time.perf_counter()
        # The registration's surface points shape the grasp where it has depth (RGB-only: the box).
        points = record_points(record)
        self.points: np.ndarray | None = points if len(points) else None
        # Planned over every pose the object's symmetry makes equivalent (once per record).
        self.symmetries: np.ndarray | None = (
            None if self.points is None else record_symmetries(record)
        )
        self.timings["plan"] += time.perf_counter() - t
        self.watch: TargetWatch | None = None
        self.started = False

    def run(self) -> GraspOutcome:
        """Plan from the estimate, execute (closed loop through `waypoint` when there is a
        re-estimator or a stressor), and judge the result."""
        from tasks.grasp_execution import ExecutionConfig, execute_grasp

        grasp, why = self.plan(self._T_world_obj_est)
        if grasp is None:
            return GraspOutcome(False, f"planning: {why}", self.timings, self.info)
        self.info["grasp"] = {
            "approach": grasp.approach, "face": grasp.face, "opening_m": grasp.opening_m,
        }  # fmt: skip
        self.watch = TargetWatch(self._T_world_obj_est, self.points)
        if self._reestimate is not None:
            self.info.update(reestimates=0, replans=0)
        sim, target = self._sim, self._target
        closed = self._reestimate is not None or self._perturb_m > 0 or self._slide is not None
        rest_z = {n: float(sim.T_world_obj(n)[2, 3]) for n in sim.objects if n != target}
        t = time.perf_counter()
        outcome = execute_grasp(
            sim, self._arm, grasp.T_world_grasp, grasp.opening_m, target,
            ExecutionConfig(
                sleep=EXECUTION_SLEEP, pregrasp_speed_scale=PREGRASP_SPEED_SCALE,
                ik_when_settled=IK_WHEN_SETTLED,
            ),
            waypoint=self.waypoint if closed else None,
        )  # fmt: skip
        # Executing, not estimating: the re-estimates' wall time is their own.
        self.timings["execute"] += time.perf_counter() - t - self.timings.get("reestimate", 0.0)
        self.timings["ik"] = float(outcome.timings_s.get("ik", 0.0))
        self.timings["physics"] = float(outcome.timings_s.get("physics", 0.0))
        return self._outcome(outcome, rest_z)

    def plan(self, T_world_obj: np.ndarray) -> tuple[GraspCandidate | None, str | None]:
        """(the best grasp, None) of the object at T_world_obj [4, 4], or (None, why not);
        its clearance checked against the first frame's obstacles and the latest
        re-estimate's (each with its own estimate), or the true scene without views."""
        from tasks.exceptions import PlanningError

        t = time.perf_counter()
        try:
            occupancy = None
            if self._views is not None:
                latest = self._views[1:][-1:]
                occupancy = self._planner.occupancy(self._views[:1] + latest, self._record.box)
            best = self._planner.plan(
                T_world_obj, self._record.box, self._target, points_obj=self.points,
                symmetries=self.symmetries, occupancy=occupancy,
            )[0]  # fmt: skip
            return best, None
        except PlanningError as exc:
            return None, str(exc)
        finally:
            self.timings["plan"] += time.perf_counter() - t

    def waypoint(self, stage: str, approached_m: float) -> tuple[np.ndarray, float] | None:
        """`execute_grasp`'s waypoint callback at `stage` ("pregrasp" or on the approach,
        `approached_m` metres along it): stressors start at the first pre-grasp; closed loop
        re-estimates and, where the target moved, returns the re-planned (T_world_grasp
        [4, 4], opening_m), else None (the grasp goes on as planned)."""
        if not self.started:
            self._start_stressors()
        if self._reestimate is None:
            return None
        T_new = self._reestimated_pose()
        if T_new is None:
            return None
        T_plan = self.watch.replan_pose(stage, float(self._sim.data.time), T_new)
        if T_plan is None:
            return None
        replanned, why = self.plan(T_plan)
        if replanned is None:
            self.info["replan_failed"] = why
            return None
        self.watch.planned_from = T_plan
        self.info["replans"] += 1
        return replanned.T_world_grasp, replanned.opening_m

    def _start_stressors(self) -> None:
        """The push (`perturb_m` metres, direction from the rng) and the slide, once."""
        self.started = True
        if self._perturb_m > 0:
            self.info["perturbation_m"] = push_object(
                self._sim, self._target, self._perturb_m, self._rng
            )
            self._arm.sync()
        if self._slide is not None:
            self._slide.start()

    def _reestimated_pose(self) -> np.ndarray | None:
        """Closed loop's new T_world_obj [4, 4] (None: none this time), timed; the frame it
        came from joins the obstacle views, with the arm's joint angles at this instant."""
        t = time.perf_counter()
        T_new = self._reestimate()
        self.timings["reestimate"] = self.timings.get("reestimate", 0.0) + time.perf_counter() - t
        self.info["reestimates"] += 1
        if T_new is None:
            return None
        if self._views is not None and self._reestimate_frames:
            from tasks.grasp_planner.occupancy import DepthView

            depth, K, T_world_cam, T_seen = self._reestimate_frames[-1]
            arm = self._arm
            # The arm's joint angles now: the frame was taken at this instant.
            self._views.append(
                DepthView(depth, K, T_world_cam, T_seen, arm.arm_qpos(), arm.opening())
            )
            self._reestimate_frames.clear()
        return T_new

    def _outcome(self, outcome: ExecutionOutcome, rest_z: dict[str, float]) -> GraspOutcome:
        """The verdict of execution `outcome` (`tasks.grasp_execution.GraspOutcome`), with
        the other objects' resting heights `rest_z` (name -> world z, metres) to tell a
        neighbour lifted instead of the target."""
        sim, info = self._sim, self.info
        if self._slide is not None:
            info["slide_m"] = self._slide.distance_m
        info.update(
            lift_m=float(outcome.lift_m),
            held=bool(outcome.held),
            touched_others=list(outcome.touched),
            failed_phase=outcome.failed_phase,
            corrections=outcome.corrections,
        )
        lifted = [n for n, z in rest_z.items() if sim.T_world_obj(n)[2, 3] - z >= LIFTED_OTHER_M]
        if lifted:
            info["lifted_others"] = lifted
        failure = None
        if not outcome.success:
            if lifted:
                failure = WRONG_OBJECT
            elif outcome.failed_phase is not None:
                status = outcome.motions[outcome.failed_phase].status
                failure = f"{outcome.failed_phase}: {status}"
            elif not outcome.held:
                failure = "not held after lifting"
            else:
                failure = f"lifted only {100 * outcome.lift_m:.1f} cm"
        return GraspOutcome(bool(outcome.success), failure, self.timings, info)


def push_object(
    sim: Simulation, target: str, distance_m: float, rng: np.random.Generator, tries: int = 16
) -> float:
    """Push `target` `distance_m` metres in the table plane, in a random direction where it
    lands without penetrating anything (up to `tries` directions from `rng`), settle the scene
    for up to 0.5 s, and return the distance its centre actually moved. A push that finds no
    free spot is 0."""
    import mujoco

    model, data = sim.model, sim.data
    body = sim.body_id(target)
    adr = model.jnt_qposadr[model.body_jntadr[body]]
    start = data.qpos[adr : adr + 3].copy()
    dof = model.jnt_dofadr[model.body_jntadr[body]]
    own = model.geom_bodyid == body
    for _ in range(tries):
        angle = rng.uniform(-np.pi, np.pi)
        data.qpos[adr : adr + 2] = start[:2] + distance_m * np.array([np.cos(angle), np.sin(angle)])
        mujoco.mj_forward(model, data)
        g = data.contact.geom[: data.ncon]
        mine = own[g[:, 0]] | own[g[:, 1]]
        other = np.where(own[g[:, 0]], g[:, 1], g[:, 0])
        # The table is a world geom: resting on it is no clash.
        clash = mine & (model.geom_bodyid[other] != 0) & (data.contact.dist[: data.ncon] < -1e-3)
        if not clash.any():
            break
    else:
        data.qpos[adr : adr + 3] = start
        mujoco.mj_forward(model, data)
        return 0.0
    data.qvel[dof : dof + 6] = 0.0
    sim.settle(max_time=0.5)
    return float(np.linalg.norm(data.qpos[adr : adr + 2] - start[:2]))
