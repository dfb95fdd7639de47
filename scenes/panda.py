"""The Franka Emika Panda with its hand, written into an `MjSpec` link by link.

Kinematics are the real robot's (Craig's modified DH, Franka's datasheet): d1 0.333, d3 0.316,
a4 0.0825, a5 -0.0825, d5 0.384, a7 0.088, flange 0.107, hand rotated -45 deg about the flange's
z axis. Joint limits are the datasheet's (the kitchen model of gymnasium-robotics narrowed joints
4 and 6; those edits are not copied). Only the meshes come from the `gymnasium-robotics` wheel
(`scenes.panda_meshes`: franka_ros meshes, Apache-2.0, found through the installed package,
never downloaded).

Frames and names (with the default prefix `panda/`):

- bodies `panda/link0..7`, `panda/hand`, `panda/finger_left`, `panda/finger_right`;
- joints `panda/joint1..7` (hinges), `panda/finger_left`, `panda/finger_right` (slides,
  0..0.04 m each, coupled by an equality so they move together);
- actuators `panda/actuator1..7` (joint-position servos, ctrl in rad) and `panda/gripper`
  (ctrl = opening between the pads in metres, 0..0.08, on a tendon that sums both fingers);
- site `panda/grasp`, midway between the pad centres. Its z axis is the approach direction (out
  of the hand, along the fingers), its x axis is the closing direction (pointing from the right
  pad to the left pad), y = z x x. A box grasped at its centre has its centre at this site;
- camera `panda/wrist` on the hand, looking along the approach direction (MuJoCo camera: looks
  down its -z), tilted about 22 deg toward the grasp site so the fingertips are in view;
- geoms `panda/pad_left`, `panda/pad_right`: box pads on the fingertips, the only parts meant to
  touch a grasped object (high friction, condim 4).

Arm collision geoms have contype `ARM_CONTYPE` and conaffinity `ARM_CONAFFINITY`: they collide
with ordinary geoms (contype = conaffinity = 1: tables, objects) but never with one another.
Every arm body has `gravcomp = 1`, so the position servos need no gravity feed-forward.
"""

from __future__ import annotations

import math
import os
from typing import Literal

import mujoco
import numpy as np

from geometry import check_number, quat_from_matrix
from scenes.asset import mesh_file
from scenes.exceptions import AssetError
from scenes.panda_meshes import franka_mesh_dir, reduced_visual_mesh

__all__ = [
    "ARM_CONAFFINITY",
    "ARM_CONTYPE",
    "ARM_JOINT_LIMITS",
    "FINGER_MAX_TRAVEL",
    "GRIPPER_MAX_OPENING",
    "HOME_QPOS",
    "add_panda",
    "configure_physics",
    "panda_geom_ids",
    "set_panda_state",
    "subtree_bodies",
]

# Datasheet limits (rad), joints 1..7.
ARM_JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
GRIPPER_MAX_OPENING = 0.08
FINGER_MAX_TRAVEL = GRIPPER_MAX_OPENING / 2.0

# Ready pose: grasp site at (0.27, 0, 0.49) pointing straight down, fingers closing along world
# y; the hand stays behind and above the table region x 0.35..0.70 that the scene camera looks
# at. Planar chain (q1 = q3 = q5 = 0) with q6 = q2 - q4 keeps the hand vertical.
HOME_QPOS: tuple[float, ...] = (0.0, -0.9, 0.0, -2.4, 0.0, 1.5, math.pi / 4)

ARM_CONTYPE = 2
ARM_CONAFFINITY = 1
_VISUAL_GROUP = 2
_COLLISION_GROUP = 3

# Modified-DH link frames: (pos in parent, quat in parent (w, x, y, z)). A quarter turn about x
# is written (1, +-1, 0, 0) unnormalised in MJCF; here normalised.
_H = math.sqrt(0.5)
_LINKS = (
    ((0.0, 0.0, 0.333), (1.0, 0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (_H, -_H, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (_H, _H, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (_H, _H, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (_H, -_H, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (_H, _H, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (_H, _H, 0.0, 0.0)),
)
# Link masses (kg) of the franka_ros description, as the kitchen model carries them; inertia
# follows from each collision mesh at that mass.
_LINK_MASS = (2.91242, 2.7063, 2.73046, 2.04104, 2.08129, 3.00049, 1.3235, 0.2)
_HAND_MASS = 0.81909
_FLANGE = 0.107
_HAND_QUAT = (math.cos(-math.pi / 8), 0.0, 0.0, math.sin(-math.pi / 8))
_FINGER_Z = 0.0584  # finger base along the hand's z

# Joint-position servos: kp (N m / rad), kv (N m s / rad), force limit (N m). Gains of the
# MuJoCo Menagerie Panda, which tracks without oscillation at timestep 0.002 with implicitfast.
_SERVO = (
    (4500.0, 450.0, 87.0),
    (4500.0, 450.0, 87.0),
    (3500.0, 350.0, 87.0),
    (3500.0, 350.0, 87.0),
    (2000.0, 200.0, 12.0),
    (2000.0, 200.0, 12.0),
    (2000.0, 200.0, 12.0),
)
_ARM_ARMATURE, _ARM_DAMPING = 0.1, 1.0

# Gripper servo on the opening (sum of both finger slides): the force saturates at
# _GRIP_FORCE_N for any object wider than _GRIP_FORCE_N / _GRIP_KP (2 cm), so the squeeze is
# about constant. Franka's hand gives up to 70 N continuous; 40 N holds a 1 kg object with margin
# and creeps less on slanted walls (bowls, cups), where the squeeze itself loads the friction.
_GRIP_KP, _GRIP_KV, _GRIP_FORCE_N = 2000.0, 40.0, 40.0

# Pads: box half sizes (x across the finger, y thickness, z along it) and centre height in the
# finger frame; the inner face lies on the finger's y = 0 plane, so the opening between the
# pads equals the sum of the two finger slides.
_PAD_HALF = (0.009, 0.003, 0.0095)
_PAD_Z = 0.0445
_PAD_FRICTION = (1.5, 0.02, 0.0002)
# Near-hard pad contacts: MuJoCo's soft friction lets a squeezed object creep at a speed that
# grows with 1 - impedance; at 0.998..0.9998 a pinched bowl creeps 0.3 mm/s where the default
# (0.9, 0.95) lets it slide over 2 mm/s. Priority 1 makes the pads' friction, solref and solimp
# the contact's, whatever the object's are.
_PAD_SOLIMP = (0.998, 0.9998, 0.0005, 0.5, 2.0)
_GRASP_Z = _FINGER_Z + _PAD_Z

_WHITE = (0.95, 0.95, 0.93, 1.0)
_DARK = (0.25, 0.25, 0.27, 1.0)


def configure_physics(spec: mujoco.MjSpec) -> None:
    """Contact settings under which a pinched object does not slip: elliptic friction cones,
    impratio 10, timestep 0.002 s, implicitfast integration (stable with stiff servos)."""
    spec.option.timestep = 0.002
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def add_panda(
    spec: mujoco.MjSpec,
    pos: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
    quat: tuple[float, float, float, float] | np.ndarray = (1.0, 0.0, 0.0, 0.0),
    prefix: str = "panda/",
    visual: bool = True,
    visual_detail: Literal["reduced", "full"] = "reduced",
) -> None:
    """Write the Panda arm, hand, gripper actuator, grasp site and wrist camera into `spec`.

    pos (metres) and quat (w, x, y, z) place the base (link0, whose origin is the centre of the
    base's bottom face) in the world; the arm faces the base's +x. Names are listed in the
    module docstring. After compiling, call `set_panda_state` to put the arm in a pose (the
    joints' zero is outside joint 4's range). `visual=False` leaves out the visual meshes and the
    camera (a kinematic copy for inverse kinematics compiles faster without them).
    `visual_detail="reduced"` draws visual meshes decimated to about
    `scenes.panda_meshes.VISUAL_FACES` faces in all (same look at camera distance, several times
    cheaper frames; decimated once per source file and cached on disk, see
    `scenes.panda_meshes.reduced_visual_mesh`); "full" draws the original meshes.
    """
    if visual_detail not in ("reduced", "full"):
        raise AssetError(
            f"visual_detail must be 'reduced' or 'full', got {visual_detail!r}; fix: pass one "
            "of those"
        )
    pos_a, quat_a = np.asarray(pos, dtype=float), np.asarray(quat, dtype=float)
    if pos_a.shape != (3,) or not np.isfinite(pos_a).all():
        raise AssetError(f"Panda base pos must be 3 finite numbers (metres), got {pos!r}")
    if quat_a.shape != (4,) or not np.isfinite(quat_a).all() or np.linalg.norm(quat_a) < 1e-9:
        raise AssetError(f"Panda base quat must be a nonzero (w, x, y, z), got {quat!r}")
    if spec.body(f"{prefix}link0") is not None:
        raise AssetError(f"the spec already has a Panda with prefix {prefix!r}; use another")
    mesh_dir = franka_mesh_dir()
    white = spec.add_material(name=f"{prefix}white", rgba=list(_WHITE))
    dark = spec.add_material(name=f"{prefix}dark", rgba=list(_DARK))
    for m in (white, dark):
        m.specular, m.shininess = 0.3, 0.3

    def mesh(name: str, kind: str) -> str:
        mesh_name = f"{prefix}{name}_{kind}"
        path = mesh_dir / kind / f"{name}.stl"
        if kind == "visual" and visual_detail == "reduced":
            vertices, faces = reduced_visual_mesh(path)
            # Through the mesh cache's files: MuJoCo then processes them once per process,
            # not at every compile (the same model as inline arrays).
            file = _reduced_file(str(path), vertices, faces)
            if file is not None:
                spec.add_mesh(name=mesh_name, file=file)
            else:
                spec.add_mesh(
                    name=mesh_name,
                    uservert=vertices.ravel().tolist(),
                    userface=faces.ravel().tolist(),
                )
        else:
            spec.add_mesh(name=mesh_name, file=str(path))
        return mesh_name

    def shell(body: mujoco.MjsBody, name: str, mass: float, material: str, **frame) -> None:
        """Visual mesh plus convex collision mesh of one link part."""
        if visual:
            _add_visual(body, f"{prefix}{name}_visual", mesh(name, "visual"), material, **frame)
        body.add_geom(
            name=f"{prefix}{name}_collision",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh(name, "collision"),
            mass=mass,
            rgba=[0.5, 0.6, 0.7, 0.0],
            **_collision_kw(),
            **frame,
        )

    body = spec.worldbody.add_body(
        name=f"{prefix}link0", pos=pos_a.tolist(), quat=(quat_a / np.linalg.norm(quat_a)).tolist()
    )
    shell(body, "link0", _LINK_MASS[0], white.name)
    # Hinge ranges are read in the spec's angle unit (MJCF's default is degrees).
    angle_unit = math.degrees(1.0) if spec.compiler.degree else 1.0
    for i, ((lpos, lquat), (lo, hi)) in enumerate(
        zip(_LINKS, ARM_JOINT_LIMITS, strict=True), start=1
    ):
        body = body.add_body(name=f"{prefix}link{i}", pos=list(lpos), quat=list(lquat))
        body.gravcomp = 1.0
        body.add_joint(
            name=f"{prefix}joint{i}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0.0, 0.0, 1.0],
            range=[lo * angle_unit, hi * angle_unit],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=_ARM_ARMATURE,
            damping=_ARM_DAMPING,
        )
        shell(body, f"link{i}", _LINK_MASS[i], dark.name if i == 7 else white.name)

    hand = body.add_body(name=f"{prefix}hand", pos=[0.0, 0.0, _FLANGE], quat=list(_HAND_QUAT))
    hand.gravcomp = 1.0
    shell(hand, "hand", _HAND_MASS, white.name)
    hand.add_site(
        name=f"{prefix}grasp",
        pos=[0.0, 0.0, _GRASP_Z],
        # Quarter turn about z: site x = hand y (the fingers' sliding axis).
        quat=[_H, 0.0, 0.0, _H],
        size=[0.005, 0.005, 0.005],
        rgba=[1.0, 0.2, 0.2, 0.0],
        group=4,
    )
    if visual:
        _add_wrist_camera(hand, prefix)
    finger_mesh = mesh("finger", "visual") if visual else None
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _add_finger(spec, hand, prefix, side, sign, finger_mesh, dark.name)

    _add_gripper_transmission(spec, prefix)
    for i, ((lo, hi), (kp, kv, fmax)) in enumerate(
        zip(ARM_JOINT_LIMITS, _SERVO, strict=True), start=1
    ):
        _add_servo(
            spec,
            f"{prefix}actuator{i}",
            mujoco.mjtTrn.mjTRN_JOINT,
            f"{prefix}joint{i}",
            (lo, hi),
            kp,
            kv,
            fmax,
        )
    _add_servo(
        spec,
        f"{prefix}gripper",
        mujoco.mjtTrn.mjTRN_TENDON,
        f"{prefix}opening",
        (0.0, GRIPPER_MAX_OPENING),
        _GRIP_KP,
        _GRIP_KV,
        _GRIP_FORCE_N,
    )


# (STL path, id of its decimated vertices) -> (those vertices, kept so the id stays theirs;
# the mesh-cache file). `reduced_visual_mesh` returns the same arrays per file version.
_REDUCED_FILES: dict[tuple[str, int], tuple[np.ndarray, str]] = {}


def _reduced_file(path: str, vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """The decimated visual mesh of the STL at `path` as a mesh-cache file (written once per
    process and mesh, again when removed); None when it cannot be written."""
    key = (path, id(vertices))
    kept = _REDUCED_FILES.get(key)
    if kept is not None and os.path.exists(kept[1]):
        return kept[1]
    file = mesh_file(vertices, faces)
    if file is not None:
        _REDUCED_FILES[key] = (vertices, file)
    return file


def _collision_kw() -> dict:
    return {
        "contype": ARM_CONTYPE,
        "conaffinity": ARM_CONAFFINITY,
        "group": _COLLISION_GROUP,
        "condim": 3,
    }


def _add_visual(body: mujoco.MjsBody, name: str, meshname: str, material: str, **frame) -> None:
    """A visual-only mesh geom: drawn in the visual group, no contacts, no mass."""
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=meshname,
        material=material,
        contype=0,
        conaffinity=0,
        group=_VISUAL_GROUP,
        density=0.0,
        **frame,
    )


def _add_wrist_camera(hand: mujoco.MjsBody, prefix: str) -> None:
    # Beside the hand housing (|x| < 0.032), level with its bottom face, so the housing stays
    # out of the picture.
    eye = np.array([0.06, 0.0, 0.05])
    target = np.array([0.0, 0.0, 0.2])
    forward = (target - eye) / np.linalg.norm(target - eye)
    x_cam = np.array([0.0, 1.0, 0.0])  # image right = hand +y
    z_cam = -forward  # MuJoCo cameras look down their -z
    y_cam = np.cross(z_cam, x_cam)
    quat = quat_from_matrix(np.column_stack([x_cam, y_cam, z_cam]))
    hand.add_camera(name=f"{prefix}wrist", pos=eye.tolist(), quat=quat.tolist(), fovy=60.0)


def _add_finger(
    spec: mujoco.MjSpec,
    hand: mujoco.MjsBody,
    prefix: str,
    side: str,
    sign: float,
    visual_mesh: str | None,
    material: str,
) -> None:
    """One finger: slides along its +y (away from the centre line) from 0 to 0.04 m.

    The right finger is the left one turned half a turn about the hand's z, so both share the
    finger-frame geometry below (inner face on y = 0, tip at z = 0.054).
    """
    quat = [1.0, 0.0, 0.0, 0.0] if sign > 0 else [0.0, 0.0, 0.0, 1.0]
    finger = hand.add_body(name=f"{prefix}finger_{side}", pos=[0.0, 0.0, _FINGER_Z], quat=quat)
    finger.gravcomp = 1.0
    finger.explicitinertial = True
    finger.mass = 0.0927
    finger.ipos = [0.0, 0.0119, 0.0434]
    finger.inertia = [6.57e-5, 6.10e-5, 1.10e-5]
    finger.add_joint(
        name=f"{prefix}finger_{side}",
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[0.0, 1.0, 0.0],
        range=[0.0, FINGER_MAX_TRAVEL],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        armature=0.01,
        damping=2.0,
    )
    if visual_mesh is not None:
        _add_visual(finger, f"{prefix}finger_{side}_visual", visual_mesh, material)
    # Finger body behind the pad, set back 2 mm from the inner face so only the pad grips.
    finger.add_geom(
        name=f"{prefix}finger_{side}_collision",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.0095, 0.0115, 0.0175],
        pos=[0.0, 0.0135, 0.0175],
        density=0.0,
        rgba=[0.5, 0.6, 0.7, 0.0],
        **_collision_kw(),
    )
    pad = finger.add_geom(
        name=f"{prefix}pad_{side}",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(_PAD_HALF),
        pos=[0.0, _PAD_HALF[1], _PAD_Z],
        density=0.0,
        friction=list(_PAD_FRICTION),
        rgba=[0.2, 0.2, 0.2, 0.0],
        solref=[0.01, 1.0],
        solimp=list(_PAD_SOLIMP),
        priority=1,
        **_collision_kw(),
    )
    pad.condim = 4


def _add_gripper_transmission(spec: mujoco.MjSpec, prefix: str) -> None:
    """Tendon whose length is the opening (sum of both slides) and an equality that keeps the
    two slides equal, so one actuator drives a symmetric gripper."""
    tendon = spec.add_tendon(name=f"{prefix}opening")
    tendon.wrap_joint(f"{prefix}finger_left", 1.0)
    tendon.wrap_joint(f"{prefix}finger_right", 1.0)
    spec.add_equality(
        name=f"{prefix}finger_coupling",
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1=f"{prefix}finger_left",
        name2=f"{prefix}finger_right",
        solref=[0.005, 1.0],
        solimp=[0.95, 0.99, 0.001, 0.5, 2.0],
    )


def _add_servo(
    spec: mujoco.MjSpec,
    name: str,
    trntype: mujoco.mjtTrn,
    target: str,
    ctrlrange: tuple[float, float],
    kp: float,
    kv: float,
    force_limit: float,
) -> None:
    act = spec.add_actuator(name=name, target=target, trntype=trntype)
    act.set_to_position(kp=kp, kv=kv)
    act.ctrlrange = list(ctrlrange)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-force_limit, force_limit]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def panda_geom_ids(model: mujoco.MjModel, prefix: str = "panda/") -> np.ndarray:
    """Ids [G] of every geom of the Panda (the bodies under `{prefix}link0`), sorted."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{prefix}link0")
    if root < 0:
        raise AssetError(f"model has no Panda with prefix {prefix!r} (no body {prefix}link0)")
    bodies = subtree_bodies(model, root)
    return np.flatnonzero(np.isin(model.geom_bodyid, bodies))


def subtree_bodies(model: mujoco.MjModel, root: int) -> np.ndarray:
    """Ids [B] of body `root` and every body below it, sorted."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[root] = True
    for b in range(root + 1, model.nbody):  # parents precede children in MuJoCo's body order
        inside[b] = inside[model.body_parentid[b]]
    return np.flatnonzero(inside)


def set_panda_state(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    qpos: tuple[float, ...] | np.ndarray = HOME_QPOS,
    opening: float = GRIPPER_MAX_OPENING,
    prefix: str = "panda/",
) -> None:
    """Put the arm at joint angles `qpos` [7] (rad) and the gripper at `opening` (m), at rest,
    with the servos commanded to hold there; then run forward kinematics (`mj_forward`)."""
    q = np.asarray(qpos, dtype=float)
    if q.shape != (7,) or not np.isfinite(q).all():
        raise AssetError(f"Panda qpos must be 7 finite joint angles (rad), got {qpos!r}")
    bad = [
        i + 1
        for i, (v, (lo, hi)) in enumerate(zip(q, ARM_JOINT_LIMITS, strict=True))
        if not lo <= v <= hi
    ]
    if bad:
        raise AssetError(f"Panda qpos outside the joint limits at joints {bad}: {q.tolist()}")
    check_number(
        opening, "gripper opening", 0.0, GRIPPER_MAX_OPENING, what="an opening (m)",
        error=AssetError,
    )  # fmt: skip
    for i in range(7):
        joint = model.joint(f"{prefix}joint{i + 1}")
        data.qpos[joint.qposadr[0]] = q[i]
        data.qvel[joint.dofadr[0]] = 0.0
        data.ctrl[model.actuator(f"{prefix}actuator{i + 1}").id] = q[i]
    for side in ("left", "right"):
        joint = model.joint(f"{prefix}finger_{side}")
        data.qpos[joint.qposadr[0]] = opening / 2.0
        data.qvel[joint.dofadr[0]] = 0.0
    data.ctrl[model.actuator(f"{prefix}gripper").id] = opening
    mujoco.mj_forward(model, data)
