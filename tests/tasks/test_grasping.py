"""attempt_grasp's failure reasons: a grasp that lifts a neighbour instead of its target."""

from __future__ import annotations

import numpy as np

from perception.references import register
from scenes.builder import ProceduralObjects, SceneConfig, build_scene
from sim.simulation import Simulation
from tasks.evaluation.detection_summary import WRONG_OBJECT
from tasks.evaluation.grasping import attempt_grasp


def test_a_grasp_that_lifts_a_neighbour_is_a_wrong_object_failure():
    """Target a, but the pose and record are its neighbour b's (a detection of b taken for
    a): the Panda lifts b, and the failure says so; from a's own pose it lifts a alone."""
    config = SceneConfig(
        n_objects=2, objects=ProceduralObjects(split="test", families=("capsule",))
    )
    sim = Simulation(build_scene(config, np.random.default_rng(1)))
    a, b = sim.objects[:2]
    record_b = register(sim.asset(b), 5, np.random.default_rng(1), features=())
    wrong = attempt_grasp(sim, a, sim.T_world_obj(b), record_b, np.random.default_rng(0))
    assert not wrong.success and wrong.failure == WRONG_OBJECT == "wrong object"
    assert wrong.info["lifted_others"] == [b]
    sim.reset()
    record_a = register(sim.asset(a), 5, np.random.default_rng(1), features=())
    right = attempt_grasp(sim, a, sim.T_world_obj(a), record_a, np.random.default_rng(0))
    assert right.success, right.failure
    assert "lifted_others" not in right.info
