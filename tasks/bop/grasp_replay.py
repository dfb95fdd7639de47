"""Poses from a BOP results file graded by grasping, on the scenes a boxgrasp export holds.

`grasp_replay(dataset, results)` rebuilds each exported episode from the export's
dataset_info.json (its eval config and episode seeds: every exported image is the first frame
of its episode), registers each target as the eval does, takes the target's pose from the
results file (`perception.bop.replay`: the best-scored row of its scene, image and obj_id;
a missing row is a failed estimate with its reason) and grasps from it, open loop, exactly as
`boxgrasp eval` grasps from an estimator's pose (`tasks.evaluation.episode`). The records are
the eval's (`tasks.evaluation.episode.RECORD_KEYS`), so they summarize, compare and report
the same way. Closed loop needs an estimator to re-estimate with, which a file is not.

`grasp_stream` picks the grasp's random stream: the eval draws it per (target, estimator
index), so replaying with the index an estimator had in a live run grasps with the same
draws (the same outcome for the same pose).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

from perception.bop.dataset import BopDataset
from perception.bop.replay import ResultsReplay
from tasks.bop.ids import dataset_name, object_ids
from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["grasp_replay", "export_config"]


def export_config(ds: BopDataset) -> EvalConfig:
    """The eval config a boxgrasp export was made with (ConfigError for other datasets)."""
    info = ds.info
    if not info or "config" not in info or "episode_seeds" not in info:
        raise ConfigError(
            f"{ds.root}: grasping needs the scenes, which only a `boxgrasp export-bop` dataset "
            "can rebuild (its dataset_info.json); use eval-bop without --grasp for others"
        )
    config = EvalConfig.from_dict(EvalConfig.with_defaults(info["config"]))
    if dataset_name(config) != ds.name:
        raise ConfigError(f"{ds.root}/dataset_info.json: its config is not of dataset {ds.name}")
    return config


def grasp_replay(
    dataset: str | os.PathLike,
    results: str | os.PathLike,
    *,
    grasp_stream: int = 0,
    label: str | None = None,
    max_scenes: int | None = None,
    on_step: Callable[[str], None] | None = None,
) -> list[dict]:
    """The eval's records of grasps from the results file's poses (module docstring).
    label: the records' estimator name (default "bop:" + the file's name). max_scenes: the
    first so many scenes only."""
    from sim.scene_render import SceneRenderer
    from sim.simulation import Simulation
    from tasks.evaluation import episode as ep
    from tasks.evaluation.config import episode_seed
    from tasks.evaluation.estimation import Estimate

    step = on_step or (lambda _m: None)
    ds = BopDataset(dataset)
    # The export's estimators decide what registration caches (the RGB-D search's fused model,
    # which the grasp planner reads too), so the records are those of the exported run.
    config = export_config(ds).with_(grasp=True, closed_loop=False)
    replay = ResultsReplay(results, ds.targets())
    label = label or f"bop:{Path(results).name}"
    records: list[dict] = []
    for i, seed in enumerate(ds.info["episode_seeds"][:max_scenes]):
        if seed != episode_seed(config.seed, i):
            raise ConfigError(f"{ds.root}/dataset_info.json: episode {i}'s seed is not the run's")
        t0 = time.perf_counter()
        scene = ep._build_scene(config, seed)
        sim = Simulation(scene)
        ids = object_ids(config, i, scene)
        answers: list[ep.Answer] = []
        with SceneRenderer(sim, *config.image_size) as renderer:
            view = ep._see(config, sim, renderer, time.perf_counter() - t0)
            registered: dict = {}
            for ti, name in enumerate(view.targets):
                target = ep._query(config, view, renderer, seed, ti, name, registered)
                T_est, score, failure, time_s = replay.pose(i, 0, ids[name])
                est = Estimate(label, T_est, score, failure, 1e3 * time_s if time_s >= 0 else 0.0)
                outcome = ep._grasp(
                    config, sim, renderer, name, view.T_world_cam, T_est, target.record, None,
                    (seed, ti, grasp_stream), False, ep._depth_of(view, target),
                )  # fmt: skip
                answers.append(ep.Answer(target, est, ep._score_of(view, target, est), outcome))
        episode_s = time.perf_counter() - t0
        rows = [ep._record(config, i, seed, view, a, len(answers), episode_s) for a in answers]
        records.extend(rows)
        step(f"scene {i}: {sum(r['grasp_success'] for r in rows)}/{len(rows)} grasped")
    return records
