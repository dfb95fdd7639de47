"""Obstacles from the depth: the occupancy of a rendered scene, and the clearance check on it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception.estimators import make_estimator
from perception.references import register
from perception.sim_query import query_from_camera
from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from sim.arm import ArmController
from sim.scene_render import SceneRenderer
from sim.simulation import Simulation
from tasks.cli import main
from tasks.evaluation.config import EvalConfig
from tasks.evaluation.grasping import attempt_grasp
from tasks.exceptions import ConfigError, PlanningError
from tasks.grasp_planner import GraspPlanner, record_points, record_symmetries
from tasks.grasp_planner.occupancy import DepthView, OccupancyConfig, _in_box
from tasks.obstacles import DEFAULT_OBSTACLES

TOP_DOWN = np.diag([1.0, -1.0, -1.0])  # grasp-site z (approach) pointing down


@pytest.fixture(scope="module")
def seen():
    """A settled clutter scene, its scene-camera view, the target's record and rgbd estimate,
    and the occupancy built from that view."""
    scene = build_scene(
        SceneConfig(n_objects=6, objects=ProceduralObjects(split="test")),
        np.random.default_rng(5),
    )
    sim = Simulation(scene)
    arm = ArmController(sim.model, sim.data)
    renderer = SceneRenderer(sim, 640, 480)
    camera, target = scene.camera, scene.target
    query = query_from_camera(sim, renderer, camera, target, np.random.default_rng(0))
    record = register(sim.asset(target), 5, np.random.default_rng(1), features=("rgbd",))
    estimate = make_estimator("rgbd").estimate(query, record)
    assert estimate.ok
    T_world_cam = sim.T_world_cam(camera)
    T_world_obj = T_world_cam @ estimate.T_cam_obj
    view = DepthView(query.depth, query.K, T_world_cam, T_world_obj, arm.arm_qpos(), arm.opening())
    planner = GraspPlanner(sim, arm)
    occupancy = planner.occupancy([view], record.box)
    seg = renderer.segmentation(camera)
    renderer.close()
    return sim, arm, planner, view, record, occupancy, seg


def _pixels_to_world(view: DepthView, mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask & (view.depth > 0))
    z = view.depth[v, u].astype(np.float64)
    K = view.K
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return cam @ view.T_world_cam[:3, :3].T + view.T_world_cam[:3, 3]


def _visible_neighbour_points(sim, view, seg, record, occupancy, name) -> np.ndarray:
    """World points of the neighbour's visible pixels that the rule keeps as obstacles."""
    cfg = OccupancyConfig()
    xyz = _pixels_to_world(view, seg == sim.object_id(name))
    xyz = xyz[xyz[:, 2] > occupancy.table_z + cfg.table_tol_m + 0.001]
    xyz = xyz[~_in_box(xyz, view.T_world_obj, record.box, cfg.target_margin_m + 0.001)]
    near = np.linalg.norm(xyz[:, :2] - view.T_world_obj[:2, 3], axis=1) < cfg.workspace_m - 0.01
    return xyz[near]


def test_occupancy_holds_every_visible_neighbour_surface_within_5_mm(seen):
    sim, _, _, view, record, occupancy, seg = seen
    target = sim.scene.target
    checked = 0
    for name in sim.objects:
        if name == target:
            continue
        xyz = _visible_neighbour_points(sim, view, seg, record, occupancy, name)
        if len(xyz) == 0:
            continue
        d, _ = cKDTree(occupancy.points).query(xyz)
        assert d.max() <= 0.005, f"{name}: a visible surface point {d.max() * 1e3:.1f} mm off"
        checked += len(xyz)
    assert checked > 1000  # the scene shows its neighbours


def test_nothing_is_occupied_inside_the_target_s_estimated_box(seen):
    _, _, _, view, record, occupancy, _ = seen
    assert not _in_box(occupancy.points, view.T_world_obj, record.box, 0.0).any()
    # ... while the target's own surface, seen by the camera, lies there.
    assert occupancy.n_surface > 0


def test_a_hand_inside_a_visible_neighbour_is_refused(seen):
    sim, arm, planner, view, record, occupancy, seg = seen
    counts = {n: int((seg == sim.object_id(n)).sum()) for n in sim.objects if n != sim.scene.target}
    name = max(counts, key=counts.get)
    T = np.eye(4)
    T[:3, :3] = TOP_DOWN
    T[:3, 3] = sim.T_world_obj(name)[:3, 3]
    ik = arm.solve_ik(T)
    assert ik.ok
    hit = planner.arm_shape.first_hit(occupancy, ik.q, 0.0)
    assert hit is not None and hit.startswith("seen obstacle")
    # The same hand well above everything is clear.
    T[2, 3] += 0.3
    above = arm.solve_ik(T)
    assert above.ok
    assert planner.arm_shape.first_hit(occupancy, above.q, 0.0) is None


def _shadow_cover(surface: np.ndarray, origin: np.ndarray, p: np.ndarray, shadow_m: float):
    """Slow reference of the rule: for each point p [N, 3], the smallest distance from it to
    the segment of shadow behind any surface point [M, 3] (its ray from `origin`, from the
    point to shadow_m behind it)."""
    ray = (surface - origin) / np.linalg.norm(surface - origin, axis=1, keepdims=True)
    tree = cKDTree(surface)
    out = np.full(len(p), np.inf)
    for i, idx in enumerate(tree.query_ball_point(p, shadow_m + 0.02)):
        if idx:
            rel = p[i] - surface[idx]
            along = np.clip(np.sum(rel * ray[idx], axis=1), 0.0, shadow_m)
            out[i] = np.linalg.norm(rel - along[:, None] * ray[idx], axis=1).min()
    return out


def test_unseen_space_is_occupied_for_shadow_m_behind_a_seen_surface_and_free_beyond(seen):
    """Points along the neighbours' camera rays, 1 to 10 cm behind what the camera saw: those
    the rule covers (within a third of a voxel of a shadow segment) are occupied, those more
    than two voxels from every segment are free."""
    sim, arm, planner, view, record, occupancy, seg = seen
    cfg = OccupancyConfig()
    origin = view.T_world_cam[:3, 3]
    valid = view.depth > 0
    every = _pixels_to_world(view, valid)
    seen_surface = every[every[:, 2] > occupancy.table_z + cfg.table_tol_m]
    seen_surface = seen_surface[
        ~_in_box(seen_surface, view.T_world_obj, record.box, cfg.target_margin_m)
    ]
    rng = np.random.default_rng(0)
    probes = []
    for name in sim.objects:
        if name == sim.scene.target:
            continue
        xyz = _visible_neighbour_points(sim, view, seg, record, occupancy, name)
        xyz = xyz[rng.choice(len(xyz), min(len(xyz), 1000), replace=False)]
        ray = (xyz - origin) / np.linalg.norm(xyz - origin, axis=1, keepdims=True)
        probes.append(xyz + rng.uniform(0.01, 0.10, (len(xyz), 1)) * ray)
    probes = np.concatenate(probes)
    probes = probes[probes[:, 2] > occupancy.table_z + 2 * cfg.voxel_m]
    probes = probes[~_in_box(probes, view.T_world_obj, record.box, cfg.target_margin_m + 0.01)]
    cover = _shadow_cover(seen_surface, origin, probes, cfg.shadow_m)
    inside, outside = cover < cfg.voxel_m / 3, cover > 2 * cfg.voxel_m
    assert inside.sum() > 300 and outside.sum() > 30
    assert occupancy.occupied(probes[inside]).mean() > 0.98
    assert not occupancy.occupied(probes[outside]).any()


def test_a_hand_in_a_neighbour_s_shadow_is_refused(seen):
    sim, arm, planner, view, record, occupancy, seg = seen
    cfg = OccupancyConfig()
    # Closed pads just behind the most visible neighbour's surface point nearest its centre.
    counts = {n: int((seg == sim.object_id(n)).sum()) for n in sim.objects if n != sim.scene.target}
    name = max(counts, key=counts.get)
    xyz = _visible_neighbour_points(sim, view, seg, record, occupancy, name)
    centre = sim.T_world_obj(name)[:3, 3]
    p = xyz[np.argmin(np.linalg.norm(xyz - centre, axis=1))]
    ray = (p - view.T_world_cam[:3, 3]) / np.linalg.norm(p - view.T_world_cam[:3, 3])
    T = np.eye(4)
    T[:3, :3] = TOP_DOWN
    T[:3, 3] = p + 0.5 * cfg.shadow_m * ray
    ik = arm.solve_ik(T)
    assert ik.ok
    assert planner.arm_shape.first_hit(occupancy, ik.q, 0.0) is not None
    # What refuses it is the shadow: the pads' centres lie in unseen space behind the surface.
    pad_ids = [sim.model.geom(f"panda/pad_{s}").id for s in ("left", "right")]
    pads = planner.arm_shape.geom_poses(ik.q, 0.0, np.array(pad_ids))[0]
    surface_only = planner.occupancy([view], record.box, OccupancyConfig(shadow_m=0.0))
    assert occupancy.occupied(pads).all()
    assert not surface_only.occupied(pads).any()


def test_the_depth_plan_is_the_same_from_the_same_inputs_and_never_reads_the_sim_state(seen):
    sim, arm, planner, view, record, occupancy, _ = seen
    points, symmetries = record_points(record), record_symmetries(record)
    target = sim.scene.target
    again = GraspPlanner(sim, arm).occupancy([view], record.box)
    np.testing.assert_array_equal(again.points, occupancy.points)
    a = planner.plan(view.T_world_obj, record.box, target, points, symmetries, occupancy)
    # Move every object away in the simulation: the depth path must not notice.
    saved = sim.data.qpos.copy()
    try:
        for name in sim.objects:
            adr = sim.model.jnt_qposadr[sim.model.body_jntadr[sim.body_id(name)]]
            sim.data.qpos[adr : adr + 3] += [5.0, 5.0, 1.0]
        mujoco.mj_forward(sim.model, sim.data)
        b = GraspPlanner(sim, arm).plan(
            view.T_world_obj, record.box, target, points, symmetries, again
        )
    finally:
        sim.data.qpos[:] = saved
        mujoco.mj_forward(sim.model, sim.data)
    assert len(a) == len(b)
    for ga, gb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ga.T_world_grasp, gb.T_world_grasp)
        assert ga.opening_m == gb.opening_m


def test_occupancy_config_rejects_bad_numbers():
    with pytest.raises(ConfigError, match="voxel_m"):
        OccupancyConfig(voxel_m=0.0)
    with pytest.raises(ConfigError, match="shadow_m"):
        OccupancyConfig(shadow_m=-0.01)
    with pytest.raises(ConfigError, match="pixel_stride"):
        OccupancyConfig(pixel_stride=0)


def test_no_valid_depth_is_a_planning_error(seen):
    _, _, planner, view, record, _, _ = seen
    empty = DepthView(
        np.zeros_like(view.depth), view.K, view.T_world_cam, view.T_world_obj, view.q_arm, 0.0
    )
    with pytest.raises(PlanningError, match="no depth view"):
        planner.occupancy([empty], record.box)


def test_an_unknown_obstacle_source_is_refused_by_config_and_cli(tmp_path, capsys):
    with pytest.raises(ConfigError, match="obstacles"):
        EvalConfig(obstacles="lidar")
    argv = ["eval", "--estimator", "oracle", "--episodes", "1", "--quiet",
            "--out", str(tmp_path / "o"), "--obstacles", "lidar"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "obstacles" in err[-1] and "depth" in err[-1]
    assert EvalConfig().obstacles == DEFAULT_OBSTACLES


def test_a_closed_loop_re_plan_sees_the_frame_it_re_estimated_from():
    scene = build_scene(
        SceneConfig(n_objects=1, objects=ProceduralObjects(split="test", families=("box",))),
        np.random.default_rng(3),
    )
    sim = Simulation(scene)
    name = sim.objects[0]
    record = register(sim.asset(name), 5, np.random.default_rng(1), features=())
    renderer = SceneRenderer(sim, 320, 240)
    camera = scene.camera
    T0 = sim.T_world_obj(name)
    first = (renderer.depth(camera), renderer.K(camera), sim.T_world_cam(camera))
    frames: list = []

    def track() -> np.ndarray:  # a perfect tracker that hands over the frame it looked at
        T = sim.T_world_obj(name)
        frames.append((renderer.depth(camera), renderer.K(camera), sim.T_world_cam(camera), T))
        return T

    try:
        outcome = attempt_grasp(
            sim, name, T0, record, np.random.default_rng(4), reestimate=track, perturb_m=0.04,
            seen=first, reestimate_frames=frames,
        )  # fmt: skip
    finally:
        renderer.close()
    assert outcome.info["replans"] >= 1
    assert frames == []  # every frame handed over was taken into the re-plan's views
    assert outcome.success, outcome.failure


def test_voxel_keys_from_the_dense_grid_are_np_unique_s_keys_in_its_order():
    """`_pack` marks a dense grid where the voxels' bounds allow: the same sorted keys as
    np.unique of the packed indices, for clustered, scattered, negative and no points."""
    from tasks.grasp_planner.occupancy import _KEY_BITS, _pack

    rng = np.random.default_rng(0)
    clouds = [
        np.zeros((0, 3)),
        rng.normal(0.0, 0.01, (5, 3)),
        rng.uniform(-0.4, 0.6, (50000, 3)),
        np.concatenate([rng.normal(0.2, 0.02, (3000, 3)), rng.normal(-0.3, 0.05, (3000, 3))]),
        np.array([[0.0, 0.0, 0.0], [900.0, -900.0, 5.0]]),  # too far apart for a dense grid
    ]
    for xyz in clouds:
        ijk = np.floor(xyz / 0.004).astype(np.int64) + (1 << (_KEY_BITS - 1))
        packed = (ijk[:, 0] << (2 * _KEY_BITS)) | (ijk[:, 1] << _KEY_BITS) | ijk[:, 2]
        keys = _pack(xyz, 0.004)
        assert keys.dtype == np.int64 and np.array_equal(keys, np.unique(packed))
