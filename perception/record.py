"""`ObjectRecord`: everything an estimator knows about a registered object, and its file form.

A record holds the object's box (object frame), the reference crops with their intrinsics,
poses, masks and depth, the reference corner heatmaps, the symmetries registration inferred
from them (`perception.symmetry.Symmetry`), and per-estimator cached features. It does not
hold the object's diameter, mesh or the asset's symmetry flag: estimators must not know them.

On disk a record is one `.npz` (no pickle) with a `format_version`; metadata is JSON stored as
a string array. Writes go to a temporary file that is renamed into place, so a crash never
leaves half a record. A file written before records held their symmetries (no
`symmetry_turns`) loads with them inferred from its views then (`infer_symmetry`, source
"inferred on load"); the asset flag such a file carries in its metadata is not read.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.box import Box3D
from perception.exceptions import InvalidInputError, RecordError
from perception.files import new_file_mode
from perception.symmetry import Symmetry, infer_symmetry

__all__ = ["ObjectRecord", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_FEATURE_PREFIX = "feat/"


@dataclass(frozen=True, eq=False)
class ObjectRecord:
    """A registered object. N reference views, crops S x S.

    box: Box3D (object frame, metres); crops [N, S, S, 3] uint8; K_crops [N, 3, 3] (crop
    intrinsics); T_cam_obj [N, 4, 4] (the registered reference poses, noisy if registration
    was); masks [N, S, S] bool; depths [N, S, S] float32 metres (zeros for RGB-only
    registration); heatmaps [N, 8, S, S] float32 in (0, 1] (corners of `box` in each crop);
    features: estimator name -> {array name -> array}; symmetry: the symmetries inferred from
    the references (`perception.registration.build_record` infers them; the default, the
    identity with source "not inferred", is for records built by hand); meta: JSON-able extra
    facts (source, box_source, timings).
    """

    name: str
    box: Box3D
    crops: np.ndarray
    K_crops: np.ndarray
    T_cam_obj: np.ndarray
    masks: np.ndarray
    depths: np.ndarray
    heatmaps: np.ndarray
    features: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    symmetry: Symmetry = field(default_factory=lambda: Symmetry.identity("not inferred"))
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.crops)
        s = self.crops.shape[1] if self.crops.ndim == 4 else -1
        expected = {
            "crops": ((n, s, s, 3), np.uint8),
            "K_crops": ((n, 3, 3), np.float64),
            "T_cam_obj": ((n, 4, 4), np.float64),
            "masks": ((n, s, s), np.bool_),
            "depths": ((n, s, s), np.float32),
            "heatmaps": ((n, 8, s, s), np.float32),
        }
        for key, (shape, dtype) in expected.items():
            a = getattr(self, key)
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dtype:
                got = (getattr(a, "shape", None), getattr(a, "dtype", type(a).__name__))
                raise RecordError(f"ObjectRecord.{key} must be {shape} {dtype}, got {got}")
        if n == 0:
            raise RecordError("ObjectRecord needs at least one reference view")

    @property
    def n_views(self) -> int:
        """Number of reference views N."""
        return len(self.crops)

    @property
    def crop_size(self) -> int:
        """Side S of the reference crops, pixels."""
        return int(self.crops.shape[1])

    def with_features(self, name: str, arrays: dict[str, np.ndarray]) -> ObjectRecord:
        """A copy with estimator `name`'s cached features set to `arrays`."""
        return dataclasses.replace(self, features={**self.features, name: dict(arrays)})

    def save(self, path: str | os.PathLike) -> Path:
        """Write the record to `path` (a `.npz`; the suffix is added if missing), atomically."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        meta = {
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "symmetry_source": self.symmetry.source,
            "meta": self.meta,
        }
        arrays = {
            "format_version": np.array(FORMAT_VERSION),
            "meta_json": np.array(json.dumps(meta)),
            "box_min": self.box.min,
            "box_max": self.box.max,
            "crops": self.crops,
            "K_crops": self.K_crops,
            "T_cam_obj": self.T_cam_obj,
            "masks": self.masks,
            "depths": self.depths,
            "heatmaps": self.heatmaps.astype(np.float16),  # smooth maps: half precision is plenty
            "symmetry_turns": self.symmetry.turns,
            "symmetry_looks_same": self.symmetry.looks_same,
        }
        for est, feats in self.features.items():
            for key, a in feats.items():
                if "/" in est or "/" in key:
                    raise RecordError(f"feature names must not contain '/': {est!r}, {key!r}")
                arrays[f"{_FEATURE_PREFIX}{est}/{key}"] = np.asarray(a)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.chmod(tmp, new_file_mode())  # mkstemp's 0600, made what open() would give
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> ObjectRecord:
        """Read a record written by `save`. Raises RecordError if it is missing, corrupt, or of
        another format version."""
        path = Path(path)
        if not path.is_file():
            raise RecordError(f"no object record at {path} (register the object first)")
        try:
            loaded = np.load(path, allow_pickle=False)
            if not isinstance(loaded, np.lib.npyio.NpzFile):
                raise RecordError(
                    f"{path} holds a single array, not an object record (a .npz written by "
                    "ObjectRecord.save; register the object first)"
                )
            with loaded as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise RecordError(f"{path} is not a readable object record ({exc})") from exc
        if "format_version" not in data or "meta_json" not in data:
            raise RecordError(f"{path} is not an object record (no format_version)")
        if data["format_version"].shape != () or data["format_version"].dtype.kind not in "iu":
            raise RecordError(f"{path} is a damaged object record (format_version is no integer)")
        version = int(data["format_version"])
        if version != FORMAT_VERSION:
            raise RecordError(
                f"{path} has record format version {version}, this boxgrasp reads version "
                f"{FORMAT_VERSION}; register the object again"
            )
        try:
            meta = json.loads(str(data["meta_json"]))
            features: dict[str, dict[str, np.ndarray]] = {}
            for key, a in data.items():
                if key.startswith(_FEATURE_PREFIX):
                    est, name = key[len(_FEATURE_PREFIX) :].split("/", 1)
                    features.setdefault(est, {})[name] = a
            record = cls(
                name=meta["name"],
                box=Box3D(data["box_min"], data["box_max"]),
                crops=data["crops"],
                K_crops=data["K_crops"],
                T_cam_obj=data["T_cam_obj"],
                masks=data["masks"],
                depths=data["depths"],
                heatmaps=data["heatmaps"].astype(np.float32),
                features=features,
                meta=meta.get("meta", {}),
            )
            if "symmetry_turns" in data:
                symmetry = Symmetry(
                    data["symmetry_turns"],
                    data["symmetry_looks_same"],
                    str(meta.get("symmetry_source", "references")),
                )
            else:
                found = infer_symmetry(record)
                symmetry = dataclasses.replace(found, source=f"inferred on load ({found.source})")
        except (KeyError, ValueError, json.JSONDecodeError, InvalidInputError) as exc:
            raise RecordError(f"{path} is a damaged object record ({exc!r})") from exc
        return dataclasses.replace(record, symmetry=symmetry)
