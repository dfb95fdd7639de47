"""Parallel-jaw grasp planning from an object pose and its 3D box, for the Panda's hand.

Three modules, one concept each:

- `candidates`: the hand's geometry, `PlannerConfig`, `GraspCandidate`, the layout of
  candidates on a box (`grasp_candidates`) and over an object's symmetries
  (`symmetric_frames`, `pooled_candidates`); pure.
- `points`: fitting candidates to surface points (`fit_to_points`), the registration's points
  and symmetries (`record_points`, `record_symmetries`), a mesh's (`surface_points`).
- `occupancy`: the obstacles as the cameras saw them (`DepthView`, `build_occupancy`,
  `Occupancy`, `OccupancyConfig`) and the arm's collision geometry tested against them
  (`ArmShape`).
- `planner`: feasibility in a scene (reachability by IK, clearance of the open hand, against
  an `Occupancy` or, as the `truth` ablation, the true scene): `GraspPlanner`,
  `OracleGraspPlanner`.

Given the registration's surface points, `GraspPlanner.plan` fits each candidate to them as the
oracle does to the mesh; given the object's symmetries (`record_symmetries`), it lays the
candidates out at every equivalent pose T_world_obj @ S_k and pools them, so a pose that is
right only up to the symmetry (a capsule turned about its axis) plans as the true one does.
Everything callers use is importable from `tasks.grasp_planner`.
"""

from tasks.grasp_planner.candidates import (
    HAND_BACK_OFFSET,
    PAD_HALF_LENGTH,
    PAD_HALF_WIDTH,
    GraspCandidate,
    PlannerConfig,
    grasp_candidates,
)
from tasks.grasp_planner.occupancy import (
    ArmShape,
    DepthView,
    Occupancy,
    OccupancyConfig,
    build_occupancy,
)
from tasks.grasp_planner.planner import GraspPlanner, OracleGraspPlanner
from tasks.grasp_planner.points import record_points, record_symmetries, surface_points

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
    "ArmShape",
    "DepthView",
    "Occupancy",
    "OccupancyConfig",
    "build_occupancy",
]
