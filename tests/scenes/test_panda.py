"""The Panda written by scenes.panda: names, real limits, gripper, frames, collision classes."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import trimesh

from scenes.exceptions import AssetError
from scenes.panda import (
    ARM_CONAFFINITY,
    ARM_CONTYPE,
    ARM_JOINT_LIMITS,
    GRIPPER_MAX_OPENING,
    HOME_QPOS,
    add_panda,
    configure_physics,
    panda_geom_ids,
    set_panda_state,
)
from scenes.panda_meshes import franka_mesh_dir, reduced_visual_mesh

DATASHEET_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)


def _scene(prefix: str = "panda/") -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec()
    configure_physics(spec)
    spec.worldbody.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.8, 0.8, 0.02], pos=[0.3, 0, -0.02]
    )
    add_panda(spec, prefix=prefix)
    model = spec.compile()
    data = mujoco.MjData(model)
    set_panda_state(model, data)
    return model, data


@pytest.fixture(scope="module")
def scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    return _scene()


def _fresh(scene) -> mujoco.MjData:
    model, _ = scene
    data = mujoco.MjData(model)
    set_panda_state(model, data)
    return data


def test_panda_has_the_names_other_modules_use(scene):
    model, _ = scene
    for i in range(1, 8):
        assert model.joint(f"panda/joint{i}").type == mujoco.mjtJoint.mjJNT_HINGE
        assert model.actuator(f"panda/actuator{i}").trnid[0] == model.joint(f"panda/joint{i}").id
    for side in ("left", "right"):
        assert model.joint(f"panda/finger_{side}").type == mujoco.mjtJoint.mjJNT_SLIDE
        assert model.geom(f"panda/pad_{side}").type == mujoco.mjtGeom.mjGEOM_BOX
    model.actuator("panda/gripper")
    model.site("panda/grasp")
    model.camera("panda/wrist")
    model.body("panda/hand")
    assert model.nu == 8  # seven arm servos and one gripper actuator


def test_joint_limits_are_the_datasheet_ones(scene):
    model, _ = scene
    assert ARM_JOINT_LIMITS == DATASHEET_LIMITS
    for i, (lo, hi) in enumerate(DATASHEET_LIMITS, start=1):
        np.testing.assert_allclose(model.joint(f"panda/joint{i}").range, (lo, hi), atol=1e-9)
        np.testing.assert_allclose(model.actuator(f"panda/actuator{i}").ctrlrange, (lo, hi))
    np.testing.assert_allclose(model.actuator("panda/gripper").ctrlrange, (0.0, 0.08))


def test_joint_limits_hold_under_a_degree_compiler_and_a_radian_one():
    for degree in (True, False):
        spec = mujoco.MjSpec()
        spec.compiler.degree = degree
        add_panda(spec)
        model = spec.compile()
        np.testing.assert_allclose(model.joint("panda/joint4").range, DATASHEET_LIMITS[3])


def test_kinematics_are_the_real_robots(scene):
    """At q = 0 (modified DH) the flange is at z = 0.333 + 0.316 + 0.384 - 0.107 and
    x = 0.088, and the grasp site lies 0.1029 m further along the flange's z."""
    model, _ = scene
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    flange = data.body("panda/hand").xpos
    np.testing.assert_allclose(flange, [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107], atol=1e-9)
    hand_rot = data.body("panda/hand").xmat.reshape(3, 3)
    link7_rot = data.body("panda/link7").xmat.reshape(3, 3)
    yaw = math.atan2((link7_rot.T @ hand_rot)[1, 0], (link7_rot.T @ hand_rot)[0, 0])
    assert yaw == pytest.approx(-math.pi / 4)
    np.testing.assert_allclose(data.body("panda/link4").xpos, [0.0825, 0.0, 0.649], atol=1e-9)


def test_gripper_opens_to_8cm_and_closes_to_zero(scene):
    model, _ = scene
    data = _fresh(scene)
    act = model.actuator("panda/gripper").id
    gap = []
    for target in (0.0, GRIPPER_MAX_OPENING, 0.03):
        data.ctrl[act] = target
        for _ in range(400):
            mujoco.mj_step(model, data)
        left, right = data.geom("panda/pad_left"), data.geom("panda/pad_right")
        # Inner faces: the pad centres less one half thickness each, along the closing axis.
        half = model.geom("panda/pad_left").size[1]
        gap.append(np.linalg.norm(left.xpos - right.xpos) - 2 * half)
        q_l, q_r = data.joint("panda/finger_left").qpos[0], data.joint("panda/finger_right").qpos[0]
        assert q_l == pytest.approx(q_r, abs=2e-4), "fingers must move together"
    assert gap[0] == pytest.approx(0.0, abs=1e-3)
    assert gap[1] == pytest.approx(0.08, abs=1e-3)
    assert gap[2] == pytest.approx(0.03, abs=1e-3)


def test_arm_holds_home_pose_without_drifting(scene):
    model, _ = scene
    data = _fresh(scene)
    for _ in range(1000):  # 2 s
        mujoco.mj_step(model, data)
    q = np.array([data.joint(f"panda/joint{i}").qpos[0] for i in range(1, 8)])
    np.testing.assert_allclose(q, HOME_QPOS, atol=1e-3)
    assert np.abs(data.qvel[:7]).max() < 1e-3


def test_grasp_site_frame_is_approach_z_and_closing_x(scene):
    model, data = scene
    set_panda_state(model, data, opening=0.06)
    site = data.site("panda/grasp")
    R = site.xmat.reshape(3, 3)
    left, right = data.geom("panda/pad_left").xpos, data.geom("panda/pad_right").xpos
    np.testing.assert_allclose(site.xpos, (left + right) / 2, atol=1e-9)
    closing = (left - right) / np.linalg.norm(left - right)
    np.testing.assert_allclose(R[:, 0], closing, atol=1e-9)
    hand = data.body("panda/hand")
    approach = hand.xmat.reshape(3, 3)[:, 2]
    np.testing.assert_allclose(R[:, 2], approach, atol=1e-9)
    # The site is beyond the hand along z: "out of the hand".
    assert (site.xpos - hand.xpos) @ approach > 0.1


def test_home_pose_points_down_behind_the_workspace(scene):
    model, data = scene
    set_panda_state(model, data)
    R = data.site("panda/grasp").xmat.reshape(3, 3)
    assert R[:, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999
    x, _, z = data.site("panda/grasp").xpos
    assert x < 0.35 and z > 0.4


def test_wrist_camera_looks_along_the_approach(scene):
    model, data = scene
    set_panda_state(model, data)
    cam_forward = -data.cam("panda/wrist").xmat.reshape(3, 3)[:, 2]  # MuJoCo cameras look -z
    approach = data.site("panda/grasp").xmat.reshape(3, 3)[:, 2]
    assert cam_forward @ approach > math.cos(math.radians(30))


def test_arm_geoms_skip_each_other_but_touch_ordinary_geoms(scene):
    model, _ = scene
    arm = panda_geom_ids(model)
    colliding = [g for g in arm if model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0]
    assert len(colliding) >= 12  # 8 links + hand + 2 finger bodies + 2 pads
    for a in colliding:
        assert model.geom_contype[a] == ARM_CONTYPE
        assert model.geom_conaffinity[a] == ARM_CONAFFINITY
        for b in colliding:
            assert not (model.geom_contype[a] & model.geom_conaffinity[b])
        # An ordinary geom (contype = conaffinity = 1, objects and tables) does collide.
        assert model.geom_contype[a] & 1 or model.geom_conaffinity[a] & 1


def test_pads_grip_with_high_friction_and_torsional_friction(scene):
    model, _ = scene
    for side in ("left", "right"):
        pad = model.geom(f"panda/pad_{side}")
        assert pad.friction[0] >= 1.0
        assert pad.condim[0] in (4, 6)


def _geom_names(model: mujoco.MjModel, prefix: str = "panda/") -> tuple[str, ...]:
    return tuple(model.geom(int(g)).name for g in panda_geom_ids(model, prefix))


def test_panda_geoms_cover_the_arm_only(scene):
    model, _ = scene
    names = _geom_names(model)
    assert "table" not in names
    assert {"panda/pad_left", "panda/pad_right", "panda/hand_collision"} <= set(names)
    assert all(n.startswith("panda/") for n in names)


def test_two_pandas_with_their_own_prefixes_coexist():
    spec = mujoco.MjSpec()
    add_panda(spec, prefix="a/")
    add_panda(spec, pos=(0.0, 1.0, 0.0), prefix="b/")
    model = spec.compile()
    assert set(_geom_names(model, "a/")).isdisjoint(_geom_names(model, "b/"))
    with pytest.raises(AssetError, match="already has a Panda"):
        add_panda(spec, prefix="a/")


def test_configure_physics_sets_the_no_slip_contact_options():
    spec = mujoco.MjSpec()
    configure_physics(spec)
    add_panda(spec)
    model = spec.compile()
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert model.opt.impratio == pytest.approx(10.0)
    assert model.opt.timestep == pytest.approx(0.002)


def test_meshes_come_from_the_installed_gymnasium_robotics():
    mesh_dir = franka_mesh_dir()
    assert "gymnasium_robotics" in str(mesh_dir)
    assert (mesh_dir / "collision" / "hand.stl").is_file()


def test_bad_base_pose_and_bad_state_are_refused(scene):
    model, _ = scene
    data = mujoco.MjData(model)
    with pytest.raises(AssetError, match="pos"):
        add_panda(mujoco.MjSpec(), pos=(0.0, float("nan"), 0.0))
    with pytest.raises(AssetError, match="quat"):
        add_panda(mujoco.MjSpec(), quat=(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(AssetError, match="joint limits at joints \\[4\\]"):
        set_panda_state(model, data, qpos=(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0))
    with pytest.raises(AssetError, match="opening"):
        set_panda_state(model, data, opening=0.1)


def _visual_meshes(model: mujoco.MjModel) -> dict[str, int]:
    """Name -> face count of the visual meshes."""
    out = {}
    for m in range(model.nmesh):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MESH, m)
        if name.endswith("_visual"):
            out[name] = int(model.mesh_facenum[m])
    return out


def test_reduced_visuals_keep_about_15k_faces_and_the_shape(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # keep the test's disk cache aside
    meshes = {}
    for detail in ("reduced", "full"):
        spec = mujoco.MjSpec()
        add_panda(spec, visual_detail=detail)
        meshes[detail] = _visual_meshes(spec.compile())
    reduced, full = meshes["reduced"], meshes["full"]
    assert 10_000 <= sum(reduced.values()) <= 20_000
    assert sum(full.values()) > 100_000
    assert reduced.keys() == full.keys()
    for path in sorted((franka_mesh_dir() / "visual").glob("*.stl")):
        # Decimation keeps the shape: each mesh spans its original's box to within 3 mm
        # (compared in the file's frame; MuJoCo recentres mesh_vert on each mesh's centroid).
        vertices, _ = reduced_visual_mesh(path)
        bounds = trimesh.load_mesh(path).bounds
        np.testing.assert_allclose(vertices.min(axis=0), bounds[0], atol=0.003, err_msg=path.name)
        np.testing.assert_allclose(vertices.max(axis=0), bounds[1], atol=0.003, err_msg=path.name)
    with pytest.raises(AssetError, match="visual_detail"):
        add_panda(mujoco.MjSpec(), visual_detail="medium")


def test_reduced_visuals_through_mesh_files_compile_to_the_inline_model(monkeypatch):
    import scenes.panda as panda

    def compiled() -> mujoco.MjModel:
        spec = mujoco.MjSpec()
        add_panda(spec)
        return spec.compile()

    from_files = compiled()
    monkeypatch.setattr(panda, "mesh_file", lambda *a, **k: None)  # an unwritable cache
    monkeypatch.setattr(panda, "_REDUCED_FILES", {})
    inline = compiled()
    assert from_files.npaths > inline.npaths  # the visuals did come from files
    path_fields = {"paths", "npaths", "mesh_pathadr", "narena", "nbuffer"}
    for name in sorted(dir(inline)):
        value = getattr(inline, name)
        if name.startswith("_") or name in path_fields:
            continue
        if isinstance(value, np.ndarray):
            assert np.array_equal(getattr(from_files, name), value), name
        elif isinstance(value, int | float):
            assert getattr(from_files, name) == value, name
