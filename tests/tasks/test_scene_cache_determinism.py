"""With the per-process caches (objects, meshes, GL contexts) an episode's records do not
depend on what the process ran before: the same episodes in two orders, after scenes of
another object set, and in a fresh spawned process give the same records, byte for byte
(timings aside); an object is registered once per configuration."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp

import pytest
import trimesh

from tasks.evaluation.config import EvalConfig
from tasks.evaluation.episode import object_source, registration, run_episode


def _write_objects(folder, sizes) -> None:
    """Bare mesh objects (one folder each), textured by vertex position, sizes in metres."""
    for i, size in enumerate(sizes):
        (folder / f"o{i}").mkdir(parents=True)
        mesh = trimesh.creation.box(size) if i % 2 == 0 else trimesh.creation.cylinder(*size[:2])
        mesh.export(folder / f"o{i}" / "mesh.obj")


@pytest.fixture(scope="module")
def configs(tmp_path_factory):
    root = tmp_path_factory.mktemp("objects")
    _write_objects(root / "a", [(0.05, 0.04, 0.08), (0.03, 0.09), (0.06, 0.05, 0.05)])
    _write_objects(root / "b", [(0.04, 0.04, 0.1), (0.025, 0.06)])
    common = dict(
        estimators=("oracle",), grasp=False, clutter=3, image_size=(160, 120), ref_size=64,
        n_refs=4, seed=3, visible=(0.3, 0.8),
    )  # fmt: skip
    return tuple(EvalConfig(objects=str(root / k), **common) for k in ("a", "b"))


def _bytes(result) -> bytes:
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in result.records]
    return json.dumps(rows, sort_keys=True).encode()


def _fresh(config: EvalConfig, index: int) -> bytes:
    return _bytes(run_episode(config, index))


def test_records_do_not_depend_on_the_order_nor_on_earlier_scenes(configs):
    a, b = configs
    forward = [_bytes(run_episode(a, i)) for i in (0, 1)]
    run_episode(b, 0)  # another object set, cached meshes and contexts in between
    run_episode(a.with_(objects="procedural"), 0)
    backward = [_bytes(run_episode(a, i)) for i in (1, 0)][::-1]
    assert forward == backward
    assert forward[0] != forward[1]
    with mp.get_context("spawn").Pool(1) as pool:
        fresh = pool.starmap(_fresh, [(b, 0), (a, 1)])
    assert fresh[1] == forward[1]  # a fresh worker gives what the warm one gave
    assert fresh[0] == _bytes(run_episode(b, 0))


def test_an_object_is_registered_once_per_configuration(configs):
    a = configs[0]
    asset = object_source(a)[0]
    first = registration(asset, a)
    assert registration(asset, a) is first
    again = dataclasses.replace(asset, meta={"copy": True})  # another object, the same content
    assert registration(again, a) is first
    changes = [
        dict(n_refs=3), dict(ref_size=48), dict(estimators=("oracle", "matching")),
        dict(box_source="true"), dict(seed=4), dict(box_noise=0.1),
    ]  # fmt: skip
    for change in changes:
        assert registration(asset, a.with_(**change)) is not first, change
    shifted = dataclasses.replace(asset, visual=(_moved(asset.visual[0]),))
    assert registration(shifted, a) is not first  # other geometry, registered anew
    assert registration(asset, a) is first


def _moved(vm):
    return dataclasses.replace(vm, vertices=vm.vertices + 0.001)


def test_grasps_on_the_shared_model_leave_nothing_to_the_next_episode(configs):
    # An episode's scene is the worker's pool model (`SceneConfig.shared_model`): the grasps
    # step it, stress it and change its flags; the next episode on it gets what a fresh
    # worker gets, whatever ran on it before.
    a, b = (c.with_(grasp=True, visible=None) for c in configs)
    run_episode(a, 1)
    run_episode(b, 0)  # another set's pool in between
    warm = _bytes(run_episode(a, 0))
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.starmap(_fresh, [(a, 0)]) == [warm]
    records = json.loads(warm)
    assert records and all(r["grasp_success"] is not None for r in records)
