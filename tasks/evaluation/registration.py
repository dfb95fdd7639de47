"""What an episode builds once per process and reuses: the run's estimators and detector, and
each object's registration (`registration`, kept under every input it depends on), with the
random streams every phase of an episode draws from (`tasks.evaluation.episode`)."""

from __future__ import annotations

import functools
import hashlib
import json
import weakref
from collections import OrderedDict

import numpy as np

from perception.detectors import Detector
from perception.estimators.base import (
    Estimator,
    make_estimator,
    registration_features,
    split_refinements,
)
from perception.record import ObjectRecord
from perception.sim_query import detector_for
from scenes.asset import ObjectAsset
from tasks.evaluation.config import EvalConfig, detector_features, phase_rng

__all__ = ["RECORD_CACHE_SIZE", "episode_detector", "registration", "registration_rngs"]

# Object records kept per process (`registration`): one per object and configuration. A
# record holds its reference crops, heatmaps, features and fused points: a few MB.
RECORD_CACHE_SIZE = 32
# The streams of an episode's seed, one per phase (`tasks.evaluation.config.phase_rng`).
_SCENE, _REGISTER, _DETECT, _BOX_NOISE, _GRASP = range(5)


def episode_detector(config: EvalConfig) -> Detector:
    """The run's detector (`config.detector`, the truth detector with the config's noise),
    one per process."""
    return _detector(config.detector, config.detection_noise, config.mask_noise)


@functools.lru_cache(maxsize=8)
def _detector(name: str, detection_noise: float, mask_noise: float) -> Detector:
    return detector_for(name, detection_noise, mask_noise)


def _estimator_of(config: EvalConfig, name: str) -> Estimator:
    """The estimator `name` of `config`, built with its settings (`config.estimator_args` of
    its base name; `config.checkpoint` for "boxdreamer" and its refinements)."""
    base = split_refinements(name)[0]
    kwargs = dict(config.estimator_args.get(base, {}))
    if base == "boxdreamer" and config.checkpoint is not None:
        kwargs.setdefault("checkpoint", config.checkpoint)
    return _estimator(name, json.dumps(kwargs, sort_keys=True))


@functools.lru_cache(maxsize=16)
def _estimator(name: str, kwargs_json: str = "{}") -> Estimator:
    """One estimator per name and settings (JSON of its keywords) per process: a network
    loads its weights once."""
    return make_estimator(name, **json.loads(kwargs_json))


def registration(asset: ObjectAsset, config: EvalConfig) -> ObjectRecord:
    """The asset's ObjectRecord from `config.n_refs` rendered references (box noise applied),
    registered once per process and kept (`RECORD_CACHE_SIZE` records, least recently used
    dropped first).

    Its references are drawn from the run seed and the object (`registration_rngs`), not from
    the episode, so a record is the same whichever episode or worker makes it, and is kept
    under every input it depends on: the object's content, the run seed, n_refs, box_source,
    box_noise, ref_size, the features the estimators and the detector need, the estimators'
    settings and the checkpoint.
    """
    key = _key(asset, config)
    if key in _RECORDS:
        _RECORDS.move_to_end(key)
        return _RECORDS[key]
    from perception.references import register

    rng, box_rng = registration_rngs(config, asset)
    record = register(
        asset,
        config.n_refs,
        rng,
        box_source=config.box_source,
        render_size=config.ref_size,
        features=tuple(
            _estimator_of(config, n)
            for n in registration_features(
                config.estimators + detector_features(episode_detector(config))
            )
        ),
        box_noise=config.box_noise,
        box_rng=box_rng if config.box_noise else None,
    )
    _RECORDS[key] = record
    while len(_RECORDS) > RECORD_CACHE_SIZE:
        _RECORDS.popitem(last=False)
    return record


def is_registered(asset: ObjectAsset, config: EvalConfig) -> bool:
    """Whether this process keeps `asset`'s record for `config` (`registration` returns it
    without registering anew)."""
    return _key(asset, config) in _RECORDS


def clear_registrations() -> None:
    """Forget every kept record: the next `registration` of each object registers anew (a
    test that times registrations, a process that wants its memory back)."""
    _RECORDS.clear()


def _key(asset: ObjectAsset, config: EvalConfig) -> tuple:
    """Every input an object's record depends on (`registration`)."""
    return (
        _fingerprint(asset), config.seed, config.n_refs, config.box_source, config.box_noise,
        config.ref_size, registration_features(config.estimators), config.checkpoint,
        config.detector, json.dumps(config.estimator_args, sort_keys=True),
    )  # fmt: skip


def registration_rngs(
    config: EvalConfig, asset: ObjectAsset
) -> tuple[np.random.Generator, np.random.Generator]:
    """The streams an object's registration draws from in a run: (reference views, box
    noise), from the run seed and the object's content (never the episode)."""
    stream = int(_fingerprint(asset)[:8], 16)
    return phase_rng(config.seed, _REGISTER, stream), phase_rng(config.seed, _BOX_NOISE, stream)


_RECORDS: OrderedDict[tuple, ObjectRecord] = OrderedDict()
_FINGERPRINTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _fingerprint(asset: ObjectAsset) -> str:
    """SHA-256 (hex) of everything of the asset a registration sees: name, meshes, textures,
    colours, symmetry (once per asset object)."""
    if asset not in _FINGERPRINTS:
        h = hashlib.sha256(f"{asset.name}|{asset.symmetric}|{asset.mass!r}".encode())
        for vm in asset.visual:
            for a in (vm.vertices, vm.faces, vm.uv, vm.texture):
                h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
            h.update(repr(tuple(vm.rgba)).encode())
        _FINGERPRINTS[asset] = h.hexdigest()
    return _FINGERPRINTS[asset]
