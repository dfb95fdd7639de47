"""A results file's poses graded by grasping on the exported scenes: the oracle's live
records and their replay through a BOP results CSV have the same poses and grasp outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from perception.bop.dataset import BopDataset
from perception.bop.formats import write_results
from tasks.bop.export import export_bop
from tasks.bop.grasp_replay import grasp_replay
from tasks.bop.results_out import records_to_rows
from tasks.evaluation.config import EvalConfig
from tasks.evaluation.episode import run_episode
from tasks.exceptions import ConfigError

CONFIG = EvalConfig(
    estimators=("oracle",), episodes=2, clutter=3, image_size=(320, 240), n_refs=3,
    ref_size=128, grasp=True, seed=2, overlays=0, video=False,
)  # fmt: skip


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("grasp") / "set"
    export_bop(CONFIG.with_(grasp=False), out, onboarding=False)
    return out


def test_oracle_replayed_through_a_results_file_grasps_as_the_live_oracle(exported, tmp_path):
    live = [r for i in range(CONFIG.episodes) for r in run_episode(CONFIG, i).records]
    ds = BopDataset(exported)
    (rows,) = records_to_rows(live, ds).values()
    csv = write_results(tmp_path / f"oracle_{ds.name}-test.csv", rows)
    back = grasp_replay(exported, csv)
    assert len(back) == len(live)
    for a, b in zip(live, back, strict=True):
        assert np.abs(np.subtract(a["T_cam_obj_est"], b["T_cam_obj_est"])).max() < 1e-9
        assert a["grasp_success"] == b["grasp_success"]
        assert a["adds_or_add_01d"] == b["adds_or_add_01d"]
    # a missing row: no pose, the grasp not tried, the reason said
    write_results(csv, rows[1:])
    (first,) = grasp_replay(exported, csv, max_scenes=1)
    assert first["T_cam_obj_est"] is None and "no row" in first["failure"]
    assert first["grasp_success"] is False and first["grasp_failure"] == "no pose estimate"


def test_grasping_needs_a_boxgrasp_export(exported, tmp_path):
    import shutil

    other = tmp_path / "other"
    shutil.copytree(exported, other)
    (other / "dataset_info.json").unlink()
    with pytest.raises(ConfigError, match="only a `boxgrasp export-bop` dataset"):
        grasp_replay(other, tmp_path / "x.csv")
