"""A `boxgrasp eval` run's estimates as BOP results files, for the dataset `export-bop` wrote
of the same scenes.

Each record of the run's episodes.jsonl (episode i, a target, an estimator) is tied to its
BOP instance by its true pose: the instance of test/i whose scene_gt pose equals the record's
T_cam_obj_gt (within 1e-6 m, the export's precision) gives the obj_id, so no scene is
rebuilt. A run of other scenes than the dataset's is refused: its config's scene options
must name the same dataset (`tasks.bop.ids.dataset_name`), and every record must find its
instance. Each estimator's first estimates go to DIR/METHOD_DATASET-test.csv (the method
name without "_" or "-", `tasks.bop.eval_bop.method_name`); failed estimates have no row.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from perception.bop import formats as bf
from perception.bop.dataset import BopDataset
from tasks.bop.eval_bop import method_name
from tasks.bop.ids import dataset_name
from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["run_to_bop_results", "records_to_rows"]

_POSE_TOL = 1e-6


def run_to_bop_results(
    run_dir: str | os.PathLike, dataset_dir: str | os.PathLike, out_dir: str | os.PathLike
) -> list[Path]:
    """Write the run's estimates (module docstring); returns the files written."""
    from tasks.evaluation.episode_log import EPISODES_FILE, read_records

    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise ConfigError(f"{run_dir}: no config.json (is this a `boxgrasp eval` --out folder?)")
    config = EvalConfig.from_dict(EvalConfig.with_defaults(bf.read_json(cfg_path)))
    ds = BopDataset(dataset_dir)
    if dataset_name(config) != ds.name:
        raise ConfigError(
            f"{run_dir} evaluated scenes {dataset_name(config)!r}, but {ds.root} is dataset "
            f"{ds.name!r}: export the run's scene options with `boxgrasp export-bop`"
        )
    records = read_records(run_dir / EPISODES_FILE)
    per_method = records_to_rows(records, ds, where=str(run_dir))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        bf.write_results(out_dir / f"{method_name(m)}_{ds.name}-test.csv", rows)
        for m, rows in per_method.items()
    ]


def records_to_rows(
    records: list[dict], ds: BopDataset, where: str = "the run"
) -> dict[str, list[dict]]:
    """{estimator: rows for `perception.bop.formats.write_results`} of an eval's records on
    the scenes of `ds` (module docstring; failed estimates give no row)."""
    per_method: dict[str, list[dict]] = {}
    for r in records:
        if r.get("target") is None:
            continue
        s = int(r["episode"])
        T_gt = np.asarray(r["T_cam_obj_gt"], np.float64)
        im = ds.image(s, 0, masks=False)
        hits = [x for x in im.instances if np.abs(x.T_cam_obj - T_gt).max() < _POSE_TOL]
        if len(hits) != 1:
            raise ConfigError(
                f"{where}: episode {s} target {r['target']} matches {len(hits)} instances of "
                f"{ds.root}/test/{s:06d}: the run and the dataset are of other scenes"
            )
        rows = per_method.setdefault(r["estimator"], [])
        if r["T_cam_obj_est"] is None:
            continue
        ms = (r.get("timings") or {}).get("estimate_ms")
        rows.append({
            "scene_id": s, "im_id": 0, "obj_id": hits[0].obj_id, "score": r["confidence"],
            "T_cam_obj": r["T_cam_obj_est"], "time": -1.0 if ms is None else 1e-3 * ms,
        })  # fmt: skip
    return per_method
