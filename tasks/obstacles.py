"""What the grasp planner's clearance check tests the open hand against, in one place.

- "depth": the obstacles as the cameras saw them (`tasks.grasp_planner.occupancy`: voxels
  from the depth images, the target's estimated box and the arm's own geometry removed,
  unseen space by its stated rule); no simulator state is read.
- "truth": the scene's true geometry (every neighbour's mesh at its true pose, and the
  table), MuJoCo's collision detection on a copy of the simulation: the labelled ablation.

`DEFAULT_OBSTACLES` is the default of every command, env policy and benchmark that plans.
"""

from __future__ import annotations

__all__ = ["OBSTACLES", "DEFAULT_OBSTACLES"]

OBSTACLES = ("depth", "truth")
# Measured before the flip (benchmarks/results/grasp_quality.json, 100 + 100 scenes, `rgbd`
# poses): depth 99 % single and 94 % clutter, truth 99 % and 94 %, the oracle 100 % and 95 %.
DEFAULT_OBSTACLES = "depth"
