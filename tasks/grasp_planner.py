"""Parallel-jaw grasp planning from an object pose and its 3D box, for the Panda's hand.

Candidates are laid out on the box (`grasp_candidates`, pure): the fingers close along a box
axis whose extent fits the 8 cm opening with a margin, the hand approaches one of the faces
across the two other axes (from above and from the sides; never from below), at a few
positions along the remaining axis, and at the face centre also turned about the approach
(rolls) and tilted about the closing axis (pitches) to dodge neighbours. Each candidate's
grasp frame is the `panda/grasp` site's: z is the approach direction, x the closing
direction, and the site sits between the pad centres (see `scenes.panda`).

`GraspPlanner.plan` scores them by alignment with gravity, alignment with the box axes (rolls
and tilts come last), centring, width margin and joint-limit margin, and keeps only those
that are reachable (inverse kinematics of the pre-grasp and grasp poses within the joint
limits, `ArmController.solve_ik`, which never touches the simulation) and clear (the open
hand at the pre-grasp, half-way and grasp poses touches neither the table nor any other
object: MuJoCo's collision detection on a scratch copy of the scene's `MjData` with the arm
set to the IK solution). The estimated object's own geometry is unknown to the planner, so
contacts with the target body are ignored there; the opening clears its *box* by construction.

Given the registration's surface points as well (`record_points`: the masked reference depth
back-projected with the registered poses), `plan` fits each candidate to them as the oracle
does to the mesh; this rescues concave shapes whose box centre is empty (an L-block).

Given the object's symmetries as well (`record_symmetries`: the transforms T_obj_obj' that map
its registered surface onto itself, `perception.symmetry.object_symmetries`), `plan` lays the
candidates out on the box at every equivalent pose T_world_obj @ S_k and pools them (a grasp
laid out from two of them counts once), so a pose that is right only up to the symmetry (a
capsule turned about its axis: its box's axes then point elsewhere) plans as the true one
does. With the identity alone the plan is exactly the single-frame one.

`OracleGraspPlanner` is the upper bound: the true pose and the true mesh points. It centres
the pads on the mesh slice they would close on, sizes the opening from it, drops grasps whose
pads would close on nothing, and checks clearance against the target's own collision geometry.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import mujoco
import numpy as np

from perception.box import Box3D
from perception.record import ObjectRecord
from perception.registration import ReferenceView, backproject
from perception.symmetry import object_symmetries
from scenes.asset import ObjectAsset
from scenes.panda import GRIPPER_MAX_OPENING, HOME_QPOS, panda_geom_ids
from sim.arm import ArmController
from sim.motions import closer_flip
from sim.simulation import Simulation
from tasks.exceptions import ConfigError, PlanningError

__all__ = [
    "PlannerConfig",
    "GraspCandidate",
    "GraspPlanner",
    "OracleGraspPlanner",
    "grasp_candidates",
    "surface_points",
    "record_points",
    "record_symmetries",
    "PAD_HALF_WIDTH",
    "PAD_HALF_LENGTH",
    "HAND_BACK_OFFSET",
]

# Hand geometry in the grasp-site frame (scenes.panda; measured from the collision geoms):
# pads span |y| <= 9 mm and |z| <= 9.5 mm around their centres; the hand's body starts
# 3.7 cm behind the site (z = -0.037) and spans |x| <= 10.4 cm, |y| <= 3.2 cm.
PAD_HALF_WIDTH = 0.009
PAD_HALF_LENGTH = 0.0095
HAND_BACK_OFFSET = 0.037
_HAND_HALF_X = 0.105
_HAND_HALF_Y = 0.032
_AXES = "xyz"
_QUARTER = math.pi / 4


@dataclass(frozen=True)
class PlannerConfig:
    """Settings of grasp planning (metres, radians).

    width_margin_m: a closing axis qualifies when its extent is at most the 8 cm opening minus
    this; finger_clearance_m: the open pads clear the box by this on each side (the opening is
    capped at 8 cm). depth_m: how far the pad centres go past the face they approach (capped at
    the box's half extent, and by the hand's body 3.7 cm behind the site). n_positions: grasp
    positions along the free axis (spread over `position_spread` of its usable length).
    pregrasp_m: distance of the pre-grasp pose back along the approach. min_table_gap_m: lowest
    fingertip (top grasps) or hand edge (side grasps) height over the table top. max_approach_up:
    largest upward component of the approach direction (0.2: about 12 degrees above horizontal).
    max_closing_tilt: largest |z| component of the closing axis (fingers stay side by side).
    rolls_rad: turns of the hand about the approach axis away from the box axis (at the
    face centre), for grasps that dodge neighbours; their width is bounded by the box section.
    pitches_rad: tilts of the approach about the closing axis (at the face centre), which swing
    the wrist away from tall neighbours.
    max_results: feasible candidates returned at most (evaluated best-first).
    check_clearance: run the collision check. weights: score weights of the terms.
    oracle_width_margin_m: the oracle's width margin, applied to the true mesh slice between
    the pads instead of the box (the true pose needs less slack).
    """

    width_margin_m: float = 0.01
    finger_clearance_m: float = 0.01
    depth_m: float = 0.022
    n_positions: int = 3
    position_spread: float = 0.6
    pregrasp_m: float = 0.10
    min_table_gap_m: float = 0.004
    max_approach_up: float = 0.2
    max_closing_tilt: float = 0.5
    rolls_rad: tuple[float, ...] = (0.0, math.pi / 8, -math.pi / 8, math.pi / 4, -math.pi / 4)
    pitches_rad: tuple[float, ...] = (0.0, math.radians(20), -math.radians(20))
    max_results: int = 5
    check_clearance: bool = True
    oracle_width_margin_m: float = 0.005
    weights: tuple[tuple[str, float], ...] = (
        ("gravity", 0.35),
        ("aligned", 0.3),
        ("centred", 0.15),
        ("width", 0.1),
        ("joint_margin", 0.1),
    )

    def __post_init__(self) -> None:
        positive = {
            "width_margin_m": self.width_margin_m,
            "depth_m": self.depth_m,
            "pregrasp_m": self.pregrasp_m,
            "position_spread": self.position_spread,
        }
        bad = {k: v for k, v in positive.items() if not (math.isfinite(v) and v > 0)}
        if bad:
            raise ConfigError(f"PlannerConfig values must be finite and positive, got {bad}")
        if self.n_positions < 1 or self.max_results < 1:
            raise ConfigError(
                f"n_positions and max_results must be >= 1, got {self.n_positions}, "
                f"{self.max_results}"
            )
        if self.width_margin_m >= GRIPPER_MAX_OPENING:
            raise ConfigError(
                f"width_margin_m {self.width_margin_m} leaves no width under the "
                f"{GRIPPER_MAX_OPENING} m opening"
            )

    @property
    def max_width_m(self) -> float:
        """Largest object width across the pads that a candidate may have."""
        return GRIPPER_MAX_OPENING - self.width_margin_m


@dataclass(frozen=True, eq=False)
class GraspCandidate:
    """One parallel-jaw grasp, world frame.

    T_world_grasp [4, 4]: the grasp site's pose at the grasp (z approach, x closing);
    T_world_pregrasp [4, 4]: the same, `pregrasp_m` back along the approach.
    opening_m: gripper opening to approach with (0..0.08); width_m: object width across the
    pads (from the box, or the mesh for the oracle). approach: "top" or "side"; face: the box
    face approached ("+z": the face on the object's +z side); closing_axis: the box axis the
    pads close along ("x", "y" or "z"), turned by roll_rad about the approach and tilted by
    pitch_rad about the closing axis. q_pregrasp, q_grasp [7]: IK solutions (rad), None before
    the reachability check. score in [0, 1]: weighted sum of `terms` (each in [0, 1]).
    """

    T_world_grasp: np.ndarray
    T_world_pregrasp: np.ndarray
    opening_m: float
    width_m: float
    approach: str
    face: str
    closing_axis: str
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    score: float = 0.0
    terms: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    q_pregrasp: np.ndarray | None = None
    q_grasp: np.ndarray | None = None

    def __post_init__(self) -> None:
        for key in ("T_world_grasp", "T_world_pregrasp", "q_pregrasp", "q_grasp"):
            a = getattr(self, key)
            if a is not None:
                a = np.array(a, dtype=np.float64)
                a.setflags(write=False)
                object.__setattr__(self, key, a)
        object.__setattr__(self, "terms", MappingProxyType(dict(self.terms)))

    def __repr__(self) -> str:
        p = np.round(self.T_world_grasp[:3, 3], 3).tolist()
        return (
            f"GraspCandidate({self.approach} on {self.face}, closing {self.closing_axis}, "
            f"at {p}, width {self.width_m:.3f} m, score {self.score:.3f})"
        )


def grasp_candidates(
    T_world_obj: np.ndarray,
    box: Box3D,
    config: PlannerConfig = PlannerConfig(),
    T_ref: np.ndarray | None = None,
    max_width_m: float | None = None,
) -> tuple[list[GraspCandidate], Counter]:
    """Geometric grasp candidates on `box` (object frame) at pose T_world_obj [4, 4].

    max_width_m: widest box extent to close on (default `config.max_width_m`).
    Returns (candidates with their geometric terms, counts of the layouts rejected and why).
    Each grasp frame is the one of its two half-turn twins closer in rotation to T_ref [4, 4]
    (default: the hand at the home pose, pointing down); the gripper is symmetric under it.
    """
    T_world_obj = np.asarray(T_world_obj, dtype=np.float64)
    if T_world_obj.shape != (4, 4) or not np.isfinite(T_world_obj).all():
        raise PlanningError(
            f"T_world_obj must be a finite [4, 4] pose, got shape {T_world_obj.shape}"
        )
    T_ref = _HOME_GRASP if T_ref is None else T_ref
    R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
    c, e = box.center, box.extents
    max_width = config.max_width_m if max_width_m is None else max_width_m
    rejected: Counter = Counter()
    out: list[GraspCandidate] = []
    for i in range(3):
        if e[i] > max_width:
            rejected[f"box {_AXES[i]} extent {e[i]:.3f} m over {max_width:.3f} m"] += 1
            continue
        for j in range(3):
            if j == i:
                continue
            k = 3 - i - j
            for s in (1.0, -1.0):
                z = -s * R[:, j]
                if z[2] > config.max_approach_up:
                    rejected["approach from below"] += 1
                    continue
                depth = min(config.depth_m, e[j] / 2, HAND_BACK_OFFSET - 0.005)
                face = c.copy()
                face[j] += s * (e[j] / 2 - depth)
                usable = max(0.0, e[k] / 2 - PAD_HALF_WIDTH - 0.003) * config.position_spread
                n = config.n_positions
                offsets = np.linspace(-usable, usable, n) if n > 1 else np.zeros(1)
                layouts = (
                    [(0.0, 0.0, float(o)) for o in offsets]
                    + [(float(r), 0.0, 0.0) for r in config.rolls_rad if r != 0.0]
                    + [(0.0, float(p), 0.0) for p in config.pitches_rad if p != 0.0]
                )
                for roll, pitch, o in layouts:
                    # Rolled about the approach axis, the pads span the box's section
                    # e_i |cos| + e_k |sin| (a bound: exact for a box, loose for round shapes).
                    width = e[i] * abs(math.cos(roll)) + e[k] * abs(math.sin(roll))
                    if width > max_width:
                        rejected["rolled grasp too wide"] += 1
                        continue
                    x = math.cos(roll) * R[:, i] + math.sin(roll) * R[:, k]
                    if abs(x[2]) > config.max_closing_tilt:
                        rejected["closing axis too steep"] += 1
                        continue
                    p_obj = face.copy()
                    p_obj[k] += o
                    # Tilted about the closing axis, the hand's back edge dips toward the face:
                    # the pads go less deep.
                    p_obj[j] += s * abs(math.sin(pitch)) * _HAND_HALF_Y
                    za = math.cos(pitch) * z + math.sin(pitch) * np.cross(z, x)
                    if za[2] > config.max_approach_up:
                        continue
                    p = t + R @ p_obj
                    p[2] = _respect_table(p[2], za, config)
                    T = np.eye(4)
                    T[:3, 0], T[:3, 2] = x, za
                    T[:3, 1] = np.cross(za, x)
                    T[:3, 3] = p
                    T = closer_flip(T_ref, T)
                    opening = min(GRIPPER_MAX_OPENING, width + 2 * config.finger_clearance_m)
                    terms = {
                        "gravity": float(max(0.0, -za[2])),
                        "centred": float(1.0 - abs(o) / max(e[k] / 2, 1e-6)),
                        "width": float(max(0.0, 1.0 - width / GRIPPER_MAX_OPENING)),
                        # Turned pads meet a flat face at its edges, which can slip: last resort.
                        "aligned": float(max(0.0, 1.0 - (abs(roll) + abs(pitch) / 2) / _QUARTER)),
                    }
                    out.append(
                        GraspCandidate(
                            T_world_grasp=T,
                            T_world_pregrasp=_pregrasp(T, config.pregrasp_m),
                            opening_m=float(opening),
                            width_m=float(width),
                            approach="top" if za[2] < -0.7 else "side",
                            face=("+" if s > 0 else "-") + _AXES[j],
                            closing_axis=_AXES[i],
                            roll_rad=roll,
                            pitch_rad=pitch,
                            terms=terms,
                        )
                    )
    return out, rejected


def _respect_table(z_site: float, approach: np.ndarray, config: PlannerConfig) -> float:
    """Raise the site so the lowest part of the hand near the object stays above the table:
    the fingertips (pad end) when the hand points down, the hand's side edge otherwise."""
    down = -approach[2]
    low = PAD_HALF_LENGTH * down + _HAND_HALF_Y * math.sqrt(max(0.0, 1.0 - down * down))
    return max(z_site, low + config.min_table_gap_m)


def _pregrasp(T: np.ndarray, distance: float) -> np.ndarray:
    P = T.copy()
    P[:3, 3] -= distance * T[:3, 2]
    return P


# The hand at HOME_QPOS points straight down with the fingers closing along world y.
_HOME_GRASP = np.array(
    [[0.0, -1.0, 0.0, 0.27], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.49], [0.0, 0.0, 0.0, 1.0]]
)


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
        self._arm_geom = np.zeros(model.ngeom, dtype=bool)
        self._arm_geom[panda_geom_ids(model)] = True
        self._arm_qadr = np.array(
            [model.jnt_qposadr[sim.joint_id(f"panda/joint{i}")] for i in range(1, 8)]
        )
        self._finger_qadr = np.array(
            [model.jnt_qposadr[sim.joint_id(f"panda/finger_{s}")] for s in ("left", "right")]
        )
        lo, hi = (np.array(v) for v in zip(*_arm_limits(model, self._arm_qadr), strict=True))
        self._q_lo, self._q_hi = lo, hi
        self.last_timings: dict[str, float] = {}

    def plan(
        self,
        T_world_obj: np.ndarray,
        box: Box3D,
        target: str | None = None,
        points_obj: np.ndarray | None = None,
        symmetries: np.ndarray | None = None,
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
        Raises PlanningError, saying why, when none is feasible. `last_timings` holds the wall
        seconds of the call ("total", "ik", "collision").
        """
        ignore = () if target is None else (target,)
        frames = _frames(T_world_obj, symmetries, box)
        if points_obj is None:
            candidates, rejected = _pooled_candidates(frames, box, self.config)
            return self._feasible(candidates, rejected, ignore)
        pts = np.asarray(points_obj, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
            raise PlanningError(f"points_obj must be finite [M>0, 3] points, got {pts.shape}")
        T = np.asarray(T_world_obj, dtype=np.float64)
        candidates, rejected = _pooled_candidates(frames, box, self.config, max_width_m=np.inf)
        return self._feasible(
            _fitted(candidates, pts @ T[:3, :3].T + T[:3, 3], self.config, rejected),
            rejected,
            ignore,
        )

    def _feasible(
        self, candidates: list[GraspCandidate], rejected: Counter, ignore: tuple[str, ...]
    ) -> list[GraspCandidate]:
        t0 = time.perf_counter()
        timings = {"ik": 0.0, "collision": 0.0}
        ignore_geom = np.zeros(self.sim.model.ngeom, dtype=bool)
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
                hit = self._collision(c, pre.q, grasp.q, ignore_geom)
                timings["collision"] += time.perf_counter() - t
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
        return self._feasible(_fitted(candidates, points, self.config, rejected), rejected, ())


def _frames(T_world_obj: np.ndarray, symmetries: np.ndarray | None, box: Box3D) -> list[np.ndarray]:
    """The poses [4, 4] equivalent to T_world_obj under `symmetries` (None: it alone) that lay
    out different candidates: S_k is skipped when an earlier kept S_a differs from it by a half
    turn of the box about one of its axes, which maps the candidate layout onto itself."""
    if symmetries is None:
        return [T_world_obj]
    S = np.asarray(symmetries, dtype=np.float64)
    if S.ndim != 3 or S.shape[1:] != (4, 4) or len(S) == 0 or not np.isfinite(S).all():
        raise PlanningError(f"symmetries must be finite [S>=1, 4, 4], got shape {S.shape}")
    if np.abs(S[0] - np.eye(4)).max() > 1e-9:
        raise PlanningError("symmetries must start with the identity (object_symmetries does)")
    R = S[:, :3, :3]
    if (
        np.abs(np.einsum("sji,sjk->sik", R, R) - np.eye(3)).max() > 1e-6
        or (np.linalg.det(R) < 0).any()
    ):
        raise PlanningError("symmetries must be rigid transforms (rotations, no reflections)")
    T = np.asarray(T_world_obj, dtype=np.float64)
    if T.shape != (4, 4):
        raise PlanningError(f"T_world_obj must be a finite [4, 4] pose, got shape {T.shape}")
    box_turns = np.stack([np.eye(4)] + [_half_turn(a, box.center) for a in range(3)])
    kept: list[np.ndarray] = []
    for s in S:
        if not any(
            (np.abs(np.linalg.inv(k) @ s - box_turns).max(axis=(1, 2)) < 1e-6).any() for k in kept
        ):
            kept.append(s)
    return [T @ s for s in kept]


def _half_turn(axis: int, centre: np.ndarray) -> np.ndarray:
    """The half turn [4, 4] about box axis `axis` (0, 1, 2) through centre [3]."""
    H = np.diag([-1.0, -1.0, -1.0, 1.0])
    H[axis, axis] = 1.0
    H[:3, 3] = centre - H[:3, :3] @ centre
    return H


def _pooled_candidates(
    frames: list[np.ndarray], box: Box3D, config: PlannerConfig, max_width_m: float | None = None
) -> tuple[list[GraspCandidate], Counter]:
    """`grasp_candidates` of every frame, pooled in frame order; a candidate of a later frame
    that one of an earlier frame already lays out (same grasp pose and opening) is dropped.
    One frame: exactly its candidates (duplicates within a frame are kept, as they always
    were)."""
    candidates, rejected = grasp_candidates(frames[0], box, config, max_width_m=max_width_m)
    if len(frames) == 1:
        return candidates, rejected
    seen = {_grasp_key(c) for c in candidates}
    for T in frames[1:]:
        more, why = grasp_candidates(T, box, config, max_width_m=max_width_m)
        rejected.update(why)
        fresh = [c for c in more if _grasp_key(c) not in seen]
        seen.update(_grasp_key(c) for c in fresh)
        candidates += fresh
    return candidates, rejected


def _grasp_key(c: GraspCandidate) -> bytes:
    """Identifies a grasp laid out twice: its pose to 0.1 mm and 1e-4 of a rotation entry,
    and its opening to 0.1 mm."""
    T = c.T_world_grasp
    return (
        np.round(np.concatenate([T[:3, 3] * 1e4, T[:3, :3].ravel() * 1e4, [c.opening_m * 1e4]]))
        .astype(np.int64)
        .tobytes()
    )


def _fitted(
    candidates: list[GraspCandidate], points_world: np.ndarray, config: PlannerConfig, rejected
) -> list[GraspCandidate]:
    """The candidates fitted to the points (`_fit_to_points`); failures counted in rejected."""
    out = []
    for c in candidates:
        r = _fit_to_points(c, points_world, config)
        if isinstance(r, str):
            rejected[r] += 1
        else:
            out.append(r)
    return out


def record_points(record: ObjectRecord, max_points: int = 6000) -> np.ndarray:
    """Object-frame surface points [M, 3] of a registered object: the masked reference depth
    back-projected with the registered poses (empty for an RGB-only registration), evenly
    thinned to at most `max_points`."""
    clouds = []
    for depth, mask, K, T in zip(
        record.depths, record.masks, record.K_crops, record.T_cam_obj, strict=True
    ):
        xyz = backproject(depth, K, mask)
        if len(xyz):
            T_obj_cam = np.linalg.inv(T)
            clouds.append(xyz @ T_obj_cam[:3, :3].T + T_obj_cam[:3, 3])
    if not clouds:
        return np.zeros((0, 3))
    pts = np.concatenate(clouds)
    step = max(1, int(np.ceil(len(pts) / max_points)))
    return pts[::step]


def record_symmetries(record: ObjectRecord, **kwargs) -> np.ndarray:
    """The symmetries T_obj_obj' [S, 4, 4] of a registered object, identity first: those of
    `perception.symmetry.object_symmetries` on its back-projected reference depth
    (`record_points`, all of it) tested against its reference views (free space); the
    identity alone for an RGB-only registration. kwargs go to `object_symmetries`.
    Computed once per record object (kept while it lives, like `surface_points`)."""
    key = (id(record), tuple(sorted(kwargs.items())))
    cached = _SYMMETRY_CACHE.get(key)
    if cached is not None and cached[0] is record:
        return cached[1]
    points = record_points(record, max_points=_SYMMETRY_POINTS)
    if len(points) == 0:
        out = np.eye(4)[None]
    else:
        views = [
            ReferenceView(rgb, depth, mask, K, T)
            for rgb, depth, mask, K, T in zip(
                record.crops,
                record.depths,
                record.masks,
                record.K_crops,
                record.T_cam_obj,
                strict=True,
            )
        ]
        out = object_symmetries(points, record.box, views=views, **kwargs)
    out.setflags(write=False)
    if len(_SYMMETRY_CACHE) > 64:
        _SYMMETRY_CACHE.clear()
    _SYMMETRY_CACHE[key] = (record, out)
    return out


_SYMMETRY_POINTS = 100_000  # all of 5 to 10 views of 128 x 128 crops
_SYMMETRY_CACHE: dict[tuple, tuple[ObjectRecord, np.ndarray]] = {}


def _fit_to_points(
    c: GraspCandidate, points_world: np.ndarray, config: PlannerConfig
) -> GraspCandidate | str:
    """The candidate with its pads centred on the mesh slice between them and its opening
    sized to it, or the reason it fails (nothing to close on, too wide, hand body hits)."""
    T = c.T_world_grasp
    local = (points_world - T[:3, 3]) @ T[:3, :3]  # [N, 3] in the grasp frame
    in_slab = np.abs(local[:, 1]) <= PAD_HALF_WIDTH + 0.002
    swept = in_slab & (local[:, 2] <= PAD_HALF_LENGTH)  # what the fingers pass on the way in
    pinched = in_slab & (np.abs(local[:, 2]) <= PAD_HALF_LENGTH)
    if not pinched.any():
        return "pads close on nothing (mesh)"
    x = local[swept, 0]
    lo, hi = float(x.min()), float(x.max())
    width = hi - lo
    max_width = GRIPPER_MAX_OPENING - config.oracle_width_margin_m
    if width > max_width:
        return f"mesh slice over {max_width:.3f} m"
    shift = 0.5 * (lo + hi)
    body = (
        (local[:, 2] < -HAND_BACK_OFFSET + 0.004)
        & (np.abs(local[:, 0] - shift) <= _HAND_HALF_X)
        & (np.abs(local[:, 1]) <= _HAND_HALF_Y)
    )
    if body.any():
        return "hand body would hit the object (mesh)"
    T_new = T.copy()
    T_new[:3, 3] += shift * T[:3, 0]
    return GraspCandidate(
        T_world_grasp=T_new,
        T_world_pregrasp=_pregrasp(T_new, config.pregrasp_m),
        opening_m=float(min(GRIPPER_MAX_OPENING, width + 2 * config.finger_clearance_m)),
        width_m=width,
        approach=c.approach,
        face=c.face,
        closing_axis=c.closing_axis,
        roll_rad=c.roll_rad,
        pitch_rad=c.pitch_rad,
        terms={**c.terms, "width": float(1.0 - width / GRIPPER_MAX_OPENING)},
    )


def surface_points(asset: ObjectAsset, n: int = 6000) -> np.ndarray:
    """Points [n + V, 3] spread evenly (by area) over the visual meshes of `asset`, plus its
    vertices, object frame. Deterministic: the same asset gives the same points."""
    key = id(asset)
    cached = _SURFACE_CACHE.get(key)
    if cached is not None and cached[0] is asset:
        return cached[1]
    tris = np.concatenate([m.vertices[m.faces] for m in asset.visual])  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    rng = np.random.default_rng(0)
    face = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tris[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    out = np.concatenate([pts, asset.model_points]).astype(np.float64)
    out.setflags(write=False)
    if len(_SURFACE_CACHE) > 64:
        _SURFACE_CACHE.clear()
    _SURFACE_CACHE[key] = (asset, out)
    return out


_SURFACE_CACHE: dict[int, tuple[ObjectAsset, np.ndarray]] = {}


def _arm_limits(model: mujoco.MjModel, qadr: np.ndarray) -> list[tuple[float, float]]:
    jnt = [int(np.flatnonzero(model.jnt_qposadr == a)[0]) for a in qadr]
    return [(float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1])) for j in jnt]
