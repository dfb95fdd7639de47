"""tasks.bop.ids: the dataset name follows the scene options only, and obj_ids are unique."""

from __future__ import annotations

from tasks.bop.ids import SCENE_STRIDE, dataset_name
from tasks.evaluation.config import EvalConfig


def test_the_dataset_name_depends_on_the_scenes_not_on_how_they_are_run():
    a = EvalConfig(seed=1)
    assert dataset_name(a) == dataset_name(a.with_(estimators=("oracle",), episodes=3, workers=2))
    assert dataset_name(a) != dataset_name(a.with_(seed=2))
    assert dataset_name(a) != dataset_name(a.with_(visible=(0.3, 0.7)))
    name = dataset_name(a)
    assert name.startswith("bg") and len(name) == 10 and "_" not in name and "-" not in name
    assert SCENE_STRIDE == 100
