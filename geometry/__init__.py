"""The ground floor: rigid transforms, camera axes, rotations, viewpoints, argument checks.

Every other package (`scenes`, `sim`, `perception`, `tasks`) may import this one, and it
imports none of them. Conventions, each written in exactly one function here:

- transforms are 4x4 arrays `T_a_b` mapping frame-b points into frame a (`geometry.transforms`);
- camera frames are OpenCV (x right, y down, z forward); MuJoCo cameras look down their -z
  with y up, converted by `mujoco_to_opencv` / `opencv_to_mujoco` (`geometry.camera`);
- quaternions are (w, x, y, z), MuJoCo's order (`geometry.rotations`);
- argument checks raise the exception type the caller passes (`geometry.checks`).
"""

from geometry.camera import (
    R_MJCAM_CVCAM,
    T_world_cam_from_mujoco,
    mujoco_to_opencv,
    opencv_to_mujoco,
    project,
)
from geometry.checks import (
    check_int,
    check_intrinsics,
    check_number,
    check_transform,
    check_vector,
    finite_or_none,
    is_int,
    is_number,
)
from geometry.exceptions import GeometryError
from geometry.rotations import (
    matrix_from_quat,
    quat_from_matrix,
    rodrigues,
    rotation_angle,
    rotation_angle_deg,
)
from geometry.sampling import farthest_point_indices, viewing_directions
from geometry.transforms import compose, invert, look_at, make_T, transform

__all__ = [
    "GeometryError",
    "R_MJCAM_CVCAM",
    "T_world_cam_from_mujoco",
    "check_int",
    "check_intrinsics",
    "check_number",
    "check_transform",
    "check_vector",
    "compose",
    "farthest_point_indices",
    "finite_or_none",
    "invert",
    "is_int",
    "is_number",
    "look_at",
    "make_T",
    "matrix_from_quat",
    "mujoco_to_opencv",
    "opencv_to_mujoco",
    "project",
    "quat_from_matrix",
    "rodrigues",
    "rotation_angle",
    "rotation_angle_deg",
    "transform",
    "viewing_directions",
]
