"""`boxgrasp eval` and BOP results files, both ways, on the scenes `export-bop` writes.

- In: an estimator named "bop:RESULTS.csv" (`perception.bop.replay.ResultsEstimator`)
  replays the file's poses into the eval: each episode tells it which target its next query
  is of (`select_targets`, ids as `tasks.bop.ids` numbers them: scene_id the episode, im_id
  0, the object's obj_id), so the poses are scored and grasped from as any estimator's. A
  target without a row is a failed estimate with its reason. `check_results` refuses a file
  for other scenes before any episode runs, in one line: one named for another dataset
  (bop_toolkit's METHOD_DATASET-SPLIT.csv), or with a row for a scene the run does not have,
  an image other than 0, or an obj_id no object of that scene can have.
- Out: `write_results(config, records)` writes each estimator's first estimates (the
  records' T_cam_obj_est, before any closed-loop re-estimate) in BOP's results format to
  `config.bop_results`: that file for one estimator when it ends in ".csv", else
  DIR/METHOD_DATASET-test.csv per estimator (the method name without "_" or "-":
  `tasks.bop.eval_bop.method_name`). Failed estimates have no row, as bop_toolkit expects.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from perception.bop import formats as bf
from perception.bop.replay import PREFIX, ResultsReplay
from perception.estimators.base import split_refinements
from tasks.bop.ids import SCENE_STRIDE, dataset_name, folder_objects, object_ids
from tasks.evaluation.config import EvalConfig
from tasks.exceptions import ConfigError

__all__ = ["replay_paths", "check_results", "select_targets", "write_results", "results_paths"]


def replay_paths(config: EvalConfig) -> dict[str, Path]:
    """{estimator name: results file} of the config's "bop:FILE" estimators."""
    out = {}
    for name in config.estimators:
        base = split_refinements(name)[0]
        if base.startswith(PREFIX):
            out[name] = Path(base[len(PREFIX) :])
    return out


def check_results(config: EvalConfig) -> None:
    """ConfigError (one line) for a "bop:FILE" estimator whose file is not of the config's
    scenes (module docstring); BopFormatError for a malformed file."""
    name = dataset_name(config)
    n_folder = None
    if config.objects != "procedural":
        n_folder = len(folder_objects(config))
    for path in replay_paths(config).values():
        if not path.is_file():
            raise ConfigError(f"bop:{path}: no such results file")
        parsed = bf.parse_result_name(path)
        if parsed is not None and parsed[1] != name:
            raise ConfigError(
                f"{path.name}: results for dataset {parsed[1]!r}, but this eval's scenes are "
                f"{name!r}: give the scene options (--objects, --seed, --visible, --clutter, "
                "...) the dataset was exported with"
            )
        rows = ResultsReplay(path, None).rows
        if not rows:
            raise ConfigError(f"{path}: no rows: nothing to replay")
        for (s, i, o), r in sorted(rows.items()):
            what = None
            if not 0 <= s < config.episodes:
                what = f"scene {s}, but the eval has episodes 0..{config.episodes - 1}"
            elif i != 0:
                what = f"image {i} of scene {s}; an exported scene has image 0 only"
            elif n_folder is not None and not 1 <= o <= n_folder:
                what = f"obj_id {o}, but {config.objects} holds objects 1..{n_folder}"
            elif n_folder is None and (o - 1) // SCENE_STRIDE != s:
                what = (
                    f"obj_id {o} in scene {s}, whose objects are {SCENE_STRIDE * s + 1}.."
                    f"{SCENE_STRIDE * (s + 1)}"
                )
            if what is not None:
                raise ConfigError(
                    f"{path.name} line {r.line}: a pose for {what}: a results file for another "
                    "dataset (or other scenes of it)?"
                )


def select_targets(
    estimators: Iterable[object], config: EvalConfig, index: int, scene, name: str
) -> None:  # noqa: ANN001 (scenes.builder.Scene)
    """Tell each estimator that replays poses (`select_target`) that the next query is of
    object `name` in episode `index`'s image."""
    replays = [e for e in estimators if hasattr(e, "select_target")]
    if replays:
        obj_id = object_ids(config, index, scene)[name]
        for e in replays:
            e.select_target(index, 0, obj_id)


def results_paths(config: EvalConfig) -> dict[str, Path]:
    """{estimator: the results file it is written to} for `config.bop_results`."""
    from tasks.bop.eval_bop import method_name

    out = Path(config.bop_results)
    if out.suffix == ".csv":
        if len(config.estimators) != 1:
            raise ConfigError(
                f"--bop-results {out}: a results file holds one method; with "
                f"{len(config.estimators)} estimators give a folder (one METHOD_DATASET-test.csv "
                "each)"
            )
        return {config.estimators[0]: out}
    ds = dataset_name(config)
    return {e: out / f"{method_name(e)}_{ds}-test.csv" for e in config.estimators}


def write_results(config: EvalConfig, records: Iterable[dict]) -> list[Path]:
    """Write the records' first estimates as `config.bop_results` asks (module docstring);
    returns the files written."""
    paths = results_paths(config)
    rows: dict[str, list[dict]] = {e: [] for e in paths}
    for r in records:
        if r.get("target") is None or r["estimator"] not in rows or r["T_cam_obj_est"] is None:
            continue
        if r.get("obj_id") is None:
            raise ConfigError(
                f"episode {r['episode']}'s records have no obj_id (a run folder written before "
                "boxgrasp eval numbered BOP's objects): run the eval into a new --out"
            )
        ms = (r.get("timings") or {}).get("estimate_ms")
        rows[r["estimator"]].append({
            "scene_id": r["episode"], "im_id": 0, "obj_id": r["obj_id"],
            "score": r["confidence"], "T_cam_obj": r["T_cam_obj_est"],
            "time": -1.0 if ms is None else 1e-3 * ms,
        })  # fmt: skip
    written = []
    for e, p in paths.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        mine = sorted(rows[e], key=lambda x: (x["scene_id"], x["obj_id"]))
        written.append(bf.write_results(p, mine))
    return written
