"""Poses computed elsewhere, replayed: a BOP results file as a lookup of (scene_id, im_id,
obj_id) -> the best-scored pose, checked against the dataset it claims to be for.

A results file for another dataset is refused with one line before anything is graded:
a row naming a scene, image or object the dataset has no target for (`BopFormatError`
naming the first such row), or a file that covers none of the dataset's targets. A target
without a row is a failed estimate (`ResultsReplay.pose` gives its reason), as bop_toolkit
counts it.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from perception.bop.formats import BopFormatError, PoseRow, read_results

__all__ = ["ResultsReplay"]


class ResultsReplay:
    """The rows of a BOP results file (`perception.bop.formats.read_results`), the highest
    score kept per (scene_id, im_id, obj_id) (BOP's 6D localisation: one instance each)."""

    def __init__(self, path: str | os.PathLike, targets: Iterable[tuple[int, int, int]]) -> None:
        self.path = Path(path)
        rows = read_results(self.path)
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
