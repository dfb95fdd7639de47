"""Issue 2's contact settings: an object pinched and lifted does not slip in the hand in 1 s."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from scenes.asset import add_object
from scenes.panda import add_panda, configure_physics, set_panda_state
from scenes.procedural import make_object
from sim.arm import ArmController

SLIP_LIMIT_M = 0.002
R_TOP_DOWN = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _object_in_grasp_frame(arm: ArmController, data: mujoco.MjData) -> np.ndarray:
    """T_grasp_obj [4, 4]: the object's pose in the hand's grasp frame."""
    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = data.body("target").xmat.reshape(3, 3)
    T_world_obj[:3, 3] = data.body("target").xpos
    return np.linalg.inv(arm.grasp_pose()) @ T_world_obj


# A box, a can, and the hard cases: a bowl's slanted wall (the squeeze itself pushes it along
# the pads) and a light mug's thin wall.
@pytest.mark.parametrize(
    ("family", "seed"), [("box", 1), ("cylinder", 1), ("bowl", 511821), ("mug", 600100)]
)
def test_pinched_object_does_not_slip_while_held_for_1s(family, seed):
    asset = make_object(family, seed, textured=False)
    assert asset.extents[1] < 0.075, "the test grasps across y; it must fit the gripper"
    spec = mujoco.MjSpec()
    configure_physics(spec)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.8, 0.8, 0.02], pos=[0.3, 0, -0.02]
    )
    add_panda(spec)
    add_object(spec, asset, "target", pos=(0.5, 0.0, -asset.box_min[2] + 0.001))
    model = spec.compile()
    data = mujoco.MjData(model)
    set_panda_state(model, data)
    for _ in range(250):
        mujoco.mj_step(model, data)
    arm = ArmController(model, data)

    # Pinch 2 cm below the top (pads 1.5 cm above the table at least), fingers closing
    # across the object's y extent.
    top = data.body("target").xpos[2] + asset.box_max[2]
    T = np.eye(4)
    T[:3, :3] = R_TOP_DOWN
    T[:3, 3] = [*data.body("target").xpos[:2], max(top - 0.02, 0.015)]
    T_pre = T.copy()
    T_pre[2, 3] += 0.1
    assert arm.move_to(T_pre).arrived
    assert arm.approach([0.0, 0.0, -1.0], 0.1, allowed=["target"]).arrived
    assert arm.close_gripper().held == ("target",)
    assert arm.lift(0.15).arrived

    T_start = _object_in_grasp_frame(arm, data)
    held = arm.hold(1.0)
    T_end = _object_in_grasp_frame(arm, data)
    slip_m = float(np.linalg.norm(T_end[:3, 3] - T_start[:3, 3]))
    cos = (np.trace(T_start[:3, :3].T @ T_end[:3, :3]) - 1.0) / 2.0
    slip_deg = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    print(
        f"\nslip of {asset.name} ({asset.mass * 1000:.0f} g) over 1 s held: "
        f"{slip_m * 1000:.3f} mm, {slip_deg:.3f} deg"
    )
    assert held.held == ("target",)
    assert slip_m < SLIP_LIMIT_M
