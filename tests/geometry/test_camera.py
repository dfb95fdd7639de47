"""The one MuJoCo-to-OpenCV camera-axis conversion, checked against MuJoCo's own render."""

import mujoco
import numpy as np

from geometry import (
    T_world_cam_from_mujoco,
    invert,
    look_at,
    mujoco_to_opencv,
    opencv_to_mujoco,
    project,
    quat_from_matrix,
)


def test_the_conversion_is_its_own_inverse_and_keeps_a_rotation() -> None:
    R = look_at([0.5, 0.3, 0.4], [0.0, 0.0, 0.0])[:3, :3]
    np.testing.assert_allclose(opencv_to_mujoco(mujoco_to_opencv(R)), R, atol=0)
    M = opencv_to_mujoco(R)
    assert np.linalg.det(M) > 0
    np.testing.assert_allclose(M[:, 2], -R[:, 2])  # MuJoCo looks down its -z


def test_a_point_projects_where_mujoco_renders_its_camera_pose() -> None:
    """A MuJoCo camera placed from an OpenCV look-at pose has that pose again in the compiled
    model, and the point it looks at projects to the principal point."""
    eye, target = np.array([0.6, -0.4, 0.5]), np.array([0.05, 0.02, 0.0])
    T_world_cam = look_at(eye, target)
    spec = mujoco.MjSpec()
    spec.worldbody.add_camera(
        name="c", pos=eye.tolist(), quat=quat_from_matrix(opencv_to_mujoco(T_world_cam[:3, :3]))
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    T = T_world_cam_from_mujoco(data.cam_xpos[0], data.cam_xmat[0])
    np.testing.assert_allclose(T, T_world_cam, atol=1e-9)
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    uv = project(K, invert(T), target[None])
    np.testing.assert_allclose(uv, [[319.5, 239.5]], atol=1e-6)
