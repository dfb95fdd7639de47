"""Poses computed elsewhere, replayed: a BOP results file as a lookup of (scene_id, im_id,
obj_id) -> the best-scored pose, checked against the dataset it claims to be for.

A results file for another dataset is refused with one line before anything is graded:
a row naming a scene, image or object the dataset has no target for (`BopFormatError`
naming the first such row), or a file that covers none of the dataset's targets. A target
without a row is a failed estimate (`ResultsReplay.pose` gives its reason), as bop_toolkit
counts it.

`ResultsEstimator` ("bop:RESULTS.csv", `perception.estimators.base.PREFIXES`) is the same
lookup as an estimator, for `boxgrasp eval`: the episode tells it which target the next
query is of (`select_target(scene_id, im_id, obj_id)`, `tasks.bop.ids` numbers them) and
it answers that target's row, or a failed estimate saying which row is missing. The eval
checks the file against its scenes before any episode runs (`tasks.bop.eval_link`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from perception.bop.formats import BopFormatError, PoseRow, read_results
from perception.estimators.base import Estimator
from perception.record import ObjectRecord
from perception.types import PoseEstimate, Query

__all__ = ["ResultsReplay", "ResultsEstimator", "PREFIX"]

PREFIX = "bop:"  # an estimator named "bop:RESULTS.csv" replays that file


class ResultsReplay:
    """The rows of a BOP results file (`perception.bop.formats.read_results`), the highest
    score kept per (scene_id, im_id, obj_id) (BOP's 6D localisation: one instance each)."""

    def __init__(
        self, path: str | os.PathLike, targets: Iterable[tuple[int, int, int]] | None
    ) -> None:
        """targets: the dataset's (scene_id, im_id, obj_id), every row checked against them;
        None keeps every row unchecked (the caller checks: `tasks.bop.eval_link`)."""
        self.path = Path(path)
        rows = read_results(self.path)
        if targets is None:
            self.rows = {}
            for r in rows:
                key = (r.scene_id, r.im_id, r.obj_id)
                if key not in self.rows or r.score > self.rows[key].score:
                    self.rows[key] = r
            return
        want = set(targets)
        scenes = {s for s, _, _ in want}
        images = {(s, i) for s, i, _ in want}
        objects = {o for _, _, o in want}
        self.rows: dict[tuple[int, int, int], PoseRow] = {}
        for r in rows:
            key = (r.scene_id, r.im_id, r.obj_id)
            if key not in want:
                if r.scene_id not in scenes:
                    what = f"scene {r.scene_id}, which the dataset has no targets in"
                elif (r.scene_id, r.im_id) not in images:
                    what = f"image {r.im_id} of scene {r.scene_id}, which has no targets"
                elif r.obj_id not in objects:
                    what = f"obj_id {r.obj_id}, which no target of the dataset is"
                else:
                    what = f"obj_id {r.obj_id} in scene {r.scene_id} image {r.im_id}, not a target"
                raise BopFormatError(
                    f"{self.path.name} line {r.line}: a pose for {what}: a results file for "
                    "another dataset (or other scenes of it)?"
                )
            if key not in self.rows or r.score > self.rows[key].score:
                self.rows[key] = r
        if want and not self.rows:
            raise BopFormatError(
                f"{self.path}: no row for any of the dataset's {len(want)} targets"
            )

    def pose(
        self, scene_id: int, im_id: int, obj_id: int
    ) -> tuple[np.ndarray | None, float, str | None, float]:
        """(T_cam_obj [4, 4] metres or None, score, failure reason or None, time s or -1)."""
        r = self.rows.get((scene_id, im_id, obj_id))
        if r is None:
            return None, 0.0, f"no row in {self.path.name} for this target", -1.0
        return r.T_cam_obj, r.score, None, r.time_s


class ResultsEstimator(Estimator):
    """The poses of a BOP results file as an estimator (module docstring): name
    "bop:PATH". The file is read once, when it is built (`BopFormatError` for a malformed
    one); `select_target` names the target of the next `estimate`."""

    def __init__(self, name: str) -> None:
        if not name.startswith(PREFIX) or len(name) == len(PREFIX):
            raise BopFormatError(f"a results replay is named {PREFIX}RESULTS.csv, got {name!r}")
        self.name = name
        self.replay = ResultsReplay(name[len(PREFIX) :], None)
        self._target: tuple[int, int, int] | None = None

    def select_target(self, scene_id: int, im_id: int, obj_id: int) -> None:
        """The next query is of object obj_id in image im_id of scene scene_id."""
        self._target = (int(scene_id), int(im_id), int(obj_id))

    def estimate(self, query: Query, record: ObjectRecord) -> PoseEstimate:
        """The selected target's best-scored row (its score clipped to [0, 1] as the
        confidence, its time in timings_ms["file"]), or a failed estimate with the reason."""
        if self._target is None:
            return PoseEstimate.failed(
                f"{self.name}: no target selected (a results file answers for a scene, image "
                "and object: run it in boxgrasp eval or eval-bop)"
            )
        s, i, o = self._target
        T, score, failure, time_s = self.replay.pose(s, i, o)
        if failure is not None:
            return PoseEstimate.failed(f"{failure} (scene {s}, image {i}, obj_id {o})")
        timings = {"total": 0.0, "file": 1e3 * time_s if time_s >= 0 else -1.0}
        return PoseEstimate(T, float(min(max(score, 0.0), 1.0)), None, timings)
