"""execute_grasp with the objects at rest asleep (ExecutionConfig.sleep)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from sim.arm import ArmController
from sim.simulation import Simulation
from tasks.exceptions import ConfigError
from tasks.grasp_execution import ExecutionConfig, execute_grasp
from tasks.grasp_planner import OracleGraspPlanner

SLEEP = int(mujoco.mjtEnableBit.mjENBL_SLEEP)


@pytest.fixture(scope="module")
def clutter():
    """Four procedural objects, the scene builder's target, its best oracle grasp."""
    config = SceneConfig(n_objects=4, objects=ProceduralObjects(split="test"))
    sim = Simulation(build_scene(config, np.random.default_rng(3)))
    best = OracleGraspPlanner(sim, ArmController(sim.model, sim.data)).plan_object(
        sim.scene.target
    )[0]
    return sim, sim.scene.target, best


def _grasp(sim, target, best, sleep: bool):
    """The grasp from the settled scene, and the fewest trees awake at any tick."""
    sim.reset()
    awake = []
    arm = ArmController(sim.model, sim.data, on_tick=lambda m, d: awake.append(d.ntree_awake))
    outcome = execute_grasp(
        sim, arm, best.T_world_grasp, best.opening_m, target, ExecutionConfig(sleep=sleep)
    )
    return outcome, min(awake)


def test_resting_objects_sleep_and_the_grasp_ends_as_awake(clutter):
    """With sleep the clutter drops out while the arm works (fewer trees awake than the
    scene has), the model's flags are as before afterwards, and the grasp lifts and holds its
    target as with every object awake, to the millimetre."""
    sim, target, best = clutter
    flags = sim.model.opt.enableflags
    awake_run, awake_min = _grasp(sim, target, best, sleep=False)
    asleep_run, asleep_min = _grasp(sim, target, best, sleep=True)
    assert sim.model.opt.enableflags == flags and not flags & SLEEP
    assert awake_min == sim.model.ntree
    assert asleep_min < sim.model.ntree
    assert awake_run.success and asleep_run.success
    assert abs(asleep_run.lift_m - awake_run.lift_m) < 1e-3
    assert asleep_run.touched == awake_run.touched


def test_after_a_sleeping_grasp_a_reset_starts_every_tree_awake(clutter):
    """The next attempt from the settled scene is the same as from a fresh reset: reset
    wakes every tree (the sleep state lives in MjData)."""
    sim, target, best = clutter
    first, _ = _grasp(sim, target, best, sleep=True)
    sim.reset()
    assert (sim.data.tree_asleep < 0).all()
    again, _ = _grasp(sim, target, best, sleep=True)
    assert again.lift_m == first.lift_m and again.success == first.success


def test_sleep_must_be_a_bool():
    with pytest.raises(ConfigError, match="sleep"):
        ExecutionConfig(sleep="yes")


def test_pregrasp_speed_scale_must_be_a_positive_number():
    with pytest.raises(ConfigError, match="pregrasp_speed_scale"):
        ExecutionConfig(pregrasp_speed_scale=0.0)


def test_ik_when_settled_must_be_a_bool():
    with pytest.raises(ConfigError, match="ik_when_settled"):
        ExecutionConfig(ik_when_settled=1)
