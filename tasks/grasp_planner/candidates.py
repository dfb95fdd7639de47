"""Grasp candidates laid out on an object's 3D box, for the Panda's parallel-jaw hand (pure).

`grasp_candidates`: the fingers close along a box axis whose extent fits the 8 cm opening with
a margin, the hand approaches one of the faces across the two other axes (from above and from
the sides; never from below), at a few positions along the remaining axis, and at the face
centre also turned about the approach (rolls) and tilted about the closing axis (pitches) to
dodge neighbours. Each candidate's grasp frame is the `panda/grasp` site's: z is the approach
direction, x the closing direction, and the site sits between the pad centres (see
`scenes.panda`).

For an object with symmetries (T_obj_obj' that map its surface onto itself),
`symmetric_frames` gives the equivalent poses T_world_obj @ S_k that lay out different
candidates and `pooled_candidates` pools theirs (a grasp laid out from two of them counts
once); with the identity alone it is exactly the single-frame layout.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from geometry import check_int, check_number
from perception.box import Box3D
from scenes.panda import GRIPPER_MAX_OPENING
from sim.motions import closer_flip
from tasks.exceptions import ConfigError, PlanningError

__all__ = [
    "PlannerConfig",
    "GraspCandidate",
    "grasp_candidates",
    "pregrasp_pose",
    "symmetric_frames",
    "pooled_candidates",
    "PAD_HALF_WIDTH",
    "PAD_HALF_LENGTH",
    "HAND_BACK_OFFSET",
    "HAND_HALF_X",
    "HAND_HALF_Y",
]

# Hand geometry in the grasp-site frame (scenes.panda; measured from the collision geoms):
# pads span |y| <= 9 mm and |z| <= 9.5 mm around their centres; the hand's body starts
# 3.7 cm behind the site (z = -0.037) and spans |x| <= 10.4 cm, |y| <= 3.2 cm.
PAD_HALF_WIDTH = 0.009
PAD_HALF_LENGTH = 0.0095
HAND_BACK_OFFSET = 0.037
HAND_HALF_X = 0.105
HAND_HALF_Y = 0.032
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
        for key in ("width_margin_m", "depth_m", "pregrasp_m", "position_spread"):
            check_number(
                getattr(self, key), f"PlannerConfig.{key}", 0, low_open=True, error=ConfigError
            )
        for key in ("n_positions", "max_results"):
            check_int(getattr(self, key), f"PlannerConfig.{key}", 1, error=ConfigError)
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
                    p_obj[j] += s * abs(math.sin(pitch)) * HAND_HALF_Y
                    za = math.cos(pitch) * z + math.sin(pitch) * _cross3(z, x)
                    if za[2] > config.max_approach_up:
                        continue
                    p = t + R @ p_obj
                    p[2] = _respect_table(p[2], za, config)
                    T = np.eye(4)
                    T[:3, 0], T[:3, 2] = x, za
                    T[:3, 1] = _cross3(za, x)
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
                            T_world_pregrasp=pregrasp_pose(T, config.pregrasp_m),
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


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors, as np.cross computes it (the same products and differences)
    without its axis handling, which cost most of the candidates' layout."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _respect_table(z_site: float, approach: np.ndarray, config: PlannerConfig) -> float:
    """Raise the site so the lowest part of the hand near the object stays above the table:
    the fingertips (pad end) when the hand points down, the hand's side edge otherwise."""
    down = -approach[2]
    low = PAD_HALF_LENGTH * down + HAND_HALF_Y * math.sqrt(max(0.0, 1.0 - down * down))
    return max(z_site, low + config.min_table_gap_m)


def pregrasp_pose(T: np.ndarray, distance: float) -> np.ndarray:
    P = T.copy()
    P[:3, 3] -= distance * T[:3, 2]
    return P


# The hand at HOME_QPOS points straight down with the fingers closing along world y.
_HOME_GRASP = np.array(
    [[0.0, -1.0, 0.0, 0.27], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.49], [0.0, 0.0, 0.0, 1.0]]
)


def symmetric_frames(
    T_world_obj: np.ndarray, symmetries: np.ndarray | None, box: Box3D
) -> list[np.ndarray]:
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


def pooled_candidates(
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
