"""Grasp feasibility: `GraspPlanner` keeps the candidates the arm can reach and the open hand
can take without hitting anything; `OracleGraspPlanner` plans on the true pose and mesh.

`GraspPlanner.plan` lays candidates out on the box (`tasks.grasp_planner.candidates`), fits
them to the registration's surface points when it has them (`tasks.grasp_planner.points`),
scores them by alignment with gravity, alignment with the box axes (rolls and tilts come
last), centring, width margin and joint-limit margin, and keeps only those that are reachable
(inverse kinematics of the pre-grasp and grasp poses within the joint limits,
`ArmController.solve_ik`, which never touches the simulation) and clear: the arm's collision
geoms at the pre-grasp, half-way and grasp poses, the hand open, hold none of the obstacles
the cameras saw (`tasks.grasp_planner.occupancy`: voxels from the depth, the target's and the
arm's own points removed, unseen space by its stated rule) when `plan` is given an
`occupancy`; without one, the `truth` ablation: they touch neither the table nor any other
object in MuJoCo's collision detection on a scratch copy of the scene's `MjData` with the arm
set to the IK solution. The estimated object's own geometry is unknown to the planner, so
contacts with the target body are ignored there; the opening clears its *box* by
construction.

`OracleGraspPlanner` is the upper bound: the true pose and the true mesh points. It centres
the pads on the mesh slice they would close on, sizes the opening from it, drops grasps whose
pads would close on nothing, and checks clearance against the target's own collision geometry.
"""

from __future__ import annotations

import time
from collections import Counter

import mujoco
import numpy as np

from perception.box import Box3D
from scenes.panda import HOME_QPOS
from sim.arm import ArmController
from sim.simulation import Simulation
from tasks.exceptions import PlanningError
from tasks.grasp_planner.candidates import (
    GraspCandidate,
    PlannerConfig,
    grasp_candidates,
    pooled_candidates,
    symmetric_frames,
)
from tasks.grasp_planner.occupancy import (
    ArmShape,
    DepthView,
    Occupancy,
    OccupancyConfig,
    build_occupancy,
)
from tasks.grasp_planner.points import fit_candidates, surface_points

__all__ = ["GraspPlanner", "OracleGraspPlanner"]


class GraspPlanner:
    """Plans grasps on an estimated pose and box in a simulated scene (see module docstring).

    sim: the scene (its collision geometry stands for the world the hand must not hit);
    arm: an `ArmController` of that scene (only its pure `solve_ik` is used). The planner keeps
    a scratch `MjData` for the collision checks; the simulation is never changed.
    """

    def __init__(
        self, sim: Simulation, arm: ArmController, config: PlannerConfig | None = None
    ) -> None:
        self.sim, self.arm = sim, arm
        self.config = PlannerConfig() if config is None else config
        model = sim.model
        self._scratch = mujoco.MjData(model)
        self._arm_geom = arm.arm_geoms
        self._arm_qadr = np.array(
            [model.jnt_qposadr[sim.joint_id(f"panda/joint{i}")] for i in range(1, 8)]
        )
        self._finger_qadr = np.array(
            [model.jnt_qposadr[sim.joint_id(f"panda/finger_{s}")] for s in ("left", "right")]
        )
        lo, hi = (np.array(v) for v in zip(*_arm_limits(model, self._arm_qadr), strict=True))
        self._q_lo, self._q_hi = lo, hi
        self.last_timings: dict[str, float] = {}
        self._arm_shape: ArmShape | None = None

    def plan(
        self,
        T_world_obj: np.ndarray,
        box: Box3D,
        target: str | None = None,
        points_obj: np.ndarray | None = None,
        symmetries: np.ndarray | None = None,
        occupancy: Occupancy | None = None,
    ) -> list[GraspCandidate]:
        """Feasible grasps on `box` at T_world_obj [4, 4], best first (at most max_results).

        target: the scene object the estimate is of; the clearance check ignores its geometry
        (the planner knows only its box). points_obj [M, 3]: object-frame surface points known
        from registration (`record_points`); with them every candidate is fitted as the
        oracle's are to the mesh (pads centred on the slice between them, opening sized to it,
        grasps that would close on nothing dropped); without, the box stands for the object.
        symmetries [S, 4, 4]: the object's symmetries T_obj_obj', identity first
        (`record_symmetries`); the candidates of every T_world_obj @ S_k are pooled, those
        laid out twice kept once (the first), and scored together; None: the identity alone.
        occupancy: the obstacles as the cameras saw them (`build_occupancy`, or
        `self.occupancy(views, box)`); the open hand is tested against it alone and the
        simulation's state is not read. None: against the scene's true geometry (the `truth`
        ablation), `target` ignored there.
        Raises PlanningError, saying why, when none is feasible. `last_timings` holds the wall
        seconds of the call ("total", "ik", "collision") and "n_checked", the candidates whose
        clearance was tested.
        """
        ignore = () if target is None else (target,)
        frames = symmetric_frames(T_world_obj, symmetries, box)
        if points_obj is None:
            candidates, rejected = pooled_candidates(frames, box, self.config)
            return self._feasible(candidates, rejected, ignore, occupancy)
        pts = np.asarray(points_obj, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
            raise PlanningError(f"points_obj must be finite [M>0, 3] points, got {pts.shape}")
        T = np.asarray(T_world_obj, dtype=np.float64)
        candidates, rejected = pooled_candidates(frames, box, self.config, max_width_m=np.inf)
        return self._feasible(
            fit_candidates(candidates, pts @ T[:3, :3].T + T[:3, 3], self.config, rejected),
            rejected,
            ignore,
            occupancy,
        )

    @property
    def arm_shape(self) -> ArmShape:
        """The arm's collision geometry and kinematics (from the model, built once)."""
        if self._arm_shape is None:
            self._arm_shape = ArmShape(self.sim.model)
        return self._arm_shape

    def occupancy(
        self,
        views: list[DepthView] | tuple[DepthView, ...],
        box: Box3D,
        config: OccupancyConfig | None = None,
    ) -> Occupancy:
        """The obstacles seen in `views` (`build_occupancy` with this arm's geometry)."""
        return build_occupancy(views, box, self.arm_shape, config)

    def _feasible(
        self,
        candidates: list[GraspCandidate],
        rejected: Counter,
        ignore: tuple[str, ...],
        occupancy: Occupancy | None = None,
    ) -> list[GraspCandidate]:
        t0 = time.perf_counter()
        timings = {"ik": 0.0, "collision": 0.0, "n_checked": 0}
        ignore_geom = np.zeros(self.sim.model.ngeom, dtype=bool)
        if occupancy is None:
            for name in ignore:
                ignore_geom[self.sim.model.geom_bodyid == self.sim.body_id(name)] = True
        weights = dict(self.config.weights)
        # Best-first on the geometric terms, so the IK and collision checks stop early.
        prior = [sum(weights.get(k, 0.0) * v for k, v in c.terms.items()) for c in candidates]
        order = np.argsort(-np.asarray(prior), kind="stable")
        feasible: list[GraspCandidate] = []
        for idx in order:
            c = candidates[int(idx)]
            t = time.perf_counter()
            pre = self.arm.solve_ik(c.T_world_pregrasp, q_init=np.asarray(HOME_QPOS))
            grasp = self.arm.solve_ik(c.T_world_grasp, q_init=pre.q) if pre.ok else None
            timings["ik"] += time.perf_counter() - t
            if not pre.ok or grasp is None or not grasp.ok:
                rejected["unreachable (IK)"] += 1
                continue
            if self.config.check_clearance:
                t = time.perf_counter()
                if occupancy is None:
                    hit = self._collision(c, pre.q, grasp.q, ignore_geom)
                else:
                    hit = self._seen_collision(c, pre.q, grasp.q, occupancy)
                timings["collision"] += time.perf_counter() - t
                timings["n_checked"] += 1
                if hit is not None:
                    rejected[f"open hand hits {hit}"] += 1
                    continue
            terms = dict(c.terms)
            terms["joint_margin"] = self._joint_margin(grasp.q)
            score = sum(weights.get(k, 0.0) * v for k, v in terms.items())
            feasible.append(
                GraspCandidate(
                    T_world_grasp=c.T_world_grasp,
                    T_world_pregrasp=c.T_world_pregrasp,
                    opening_m=c.opening_m,
                    width_m=c.width_m,
                    approach=c.approach,
                    face=c.face,
                    closing_axis=c.closing_axis,
                    roll_rad=c.roll_rad,
                    pitch_rad=c.pitch_rad,
                    score=float(score / max(sum(weights.values()), 1e-9)),
                    terms=terms,
                    q_pregrasp=pre.q,
                    q_grasp=grasp.q,
                )
            )
            if len(feasible) >= self.config.max_results:
                break
        timings["total"] = time.perf_counter() - t0
        self.last_timings = timings
        if not feasible:
            reasons = ", ".join(f"{n} {why}" for why, n in rejected.most_common()) or "none"
            raise PlanningError(
                f"no feasible grasp: of {sum(rejected.values())} poses tried, {len(candidates)} "
                f"passed the geometric checks and none the arm's (rejected: {reasons}); "
                "the object may be too wide for the 8 cm opening, out of reach or boxed in"
            )
        feasible.sort(key=lambda g: -g.score)
        return feasible

    def _collision(
        self, c: GraspCandidate, q_pre: np.ndarray, q_grasp: np.ndarray, ignore: np.ndarray
    ) -> str | None:
        """Name of the first geom the open hand penetrates at the pre-grasp, half-way or grasp
        configuration (joint-space midpoint), or None."""
        model, d = self.sim.model, self._scratch
        for q in (q_pre, 0.5 * (q_pre + q_grasp), q_grasp):
            d.qpos[:] = self.sim.data.qpos
            d.qpos[self._arm_qadr] = q
            d.qpos[self._finger_qadr] = c.opening_m / 2
            mujoco.mj_forward(model, d)
            n = d.ncon
            if n == 0:
                continue
            geoms = d.contact.geom[:n]
            dist = d.contact.dist[:n]
            a, b = geoms[:, 0], geoms[:, 1]
            arm_a, arm_b = self._arm_geom[a], self._arm_geom[b]
            other = np.where(arm_a, b, a)
            hits = (arm_a != arm_b) & ~ignore[other] & (dist < 0)
            if hits.any():
                g = int(other[np.flatnonzero(hits)[0]])
                body = model.body(int(model.body_rootid[model.geom_bodyid[g]])).name
                return body if body and body != "world" else (model.geom(g).name or f"geom {g}")
        return None

    def _seen_collision(
        self, c: GraspCandidate, q_pre: np.ndarray, q_grasp: np.ndarray, occupancy: Occupancy
    ) -> str | None:
        """What the open hand's collision geometry hits in `occupancy` at the pre-grasp,
        half-way or grasp configuration (as `_collision`), or None."""
        # The grasp first: where a candidate hits anything, it is mostly there.
        qs = np.stack([q_grasp, 0.5 * (q_pre + q_grasp), q_pre])
        return self.arm_shape.first_hit(occupancy, qs, c.opening_m)

    def _joint_margin(self, q: np.ndarray) -> float:
        """Smallest distance to a joint limit relative to the half range, in [0, 1]."""
        half = (self._q_hi - self._q_lo) / 2
        centre = (self._q_hi + self._q_lo) / 2
        return float(np.clip(1.0 - np.max(np.abs(q - centre) / half), 0.0, 1.0))


class OracleGraspPlanner(GraspPlanner):
    """The upper bound: plans on the true pose and the true mesh of a scene object."""

    def plan_object(self, name: str) -> list[GraspCandidate]:
        """Feasible grasps on scene object `name` from its true pose and mesh, best first."""
        asset = self.sim.asset(name)
        T = self.sim.T_world_obj(name)
        box = Box3D(asset.box_min, asset.box_max)
        # Every box axis is a candidate: the mesh slice between the pads decides the width.
        candidates, rejected = grasp_candidates(T, box, self.config, max_width_m=np.inf)
        points = surface_points(asset) @ T[:3, :3].T + T[:3, 3]
        return self._feasible(
            fit_candidates(candidates, points, self.config, rejected), rejected, ()
        )


def _arm_limits(model: mujoco.MjModel, qadr: np.ndarray) -> list[tuple[float, float]]:
    jnt = [int(np.flatnonzero(model.jnt_qposadr == a)[0]) for a in qadr]
    return [(float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1])) for j in jnt]
