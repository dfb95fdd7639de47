"""The per-worker object pool (`scenes.pool`): a scene does not depend on what the worker built
before, parked copies neither collide nor show, and a changed object file gives a new pool."""

from __future__ import annotations

import dataclasses
import hashlib
import multiprocessing as mp

import mujoco
import numpy as np
import pytest
import trimesh

from scenes.builder import CameraConfig, SceneConfig, build_scene
from scenes.importer import load_objects
from scenes.layout import Layout, Placement, sample_layout
from scenes.occlusion import _Probe, screen_box, segment_geoms
from scenes.pool import MAX_POOL_BODIES, pool_for
from scenes.render_context import Renderer
from scenes.stage import build_stage

_CAMERA = CameraConfig(width=160, height=120)


def _write_objects(folder, sizes) -> None:
    """Bare mesh objects, one folder each: boxes and cylinders, sizes in metres."""
    for i, size in enumerate(sizes):
        (folder / f"o{i}").mkdir(parents=True, exist_ok=True)
        mesh = trimesh.creation.box(size) if i % 2 == 0 else trimesh.creation.cylinder(*size[:2])
        mesh.export(folder / f"o{i}" / "mesh.obj")


def _config(folder) -> SceneConfig:
    return SceneConfig(
        n_objects=3, objects=tuple(load_objects(folder)), camera=_CAMERA,
        target_visible=(0.3, 0.8), max_occluders=2,
    )  # fmt: skip


def _digest(folder, seed: int) -> str:
    """SHA-256 of a scene's settled state, bodies, target and build meta."""
    scene = build_scene(_config(folder), np.random.default_rng(seed))
    m = scene.model
    h = hashlib.sha256()
    for a in (m.key_qpos, m.body_pos, m.body_quat, m.body_mass, m.geom_size):
        h.update(a.tobytes())
    h.update(repr((scene.objects, scene.target, scene.occluders, sorted(scene.meta))).encode())
    h.update(repr(scene.meta["target_visible_fraction"]).encode())
    return h.hexdigest()


def _fresh(folder, seed: int) -> str:
    return _digest(folder, seed)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("pool")
    _write_objects(root / "a", [(0.05, 0.04, 0.08), (0.03, 0.09), (0.06, 0.05, 0.05)])
    _write_objects(root / "b", [(0.04, 0.04, 0.1), (0.025, 0.06)])
    return str(root / "a"), str(root / "b")


def test_a_scene_does_not_depend_on_the_scenes_the_worker_built_before(folders):
    a, b = folders
    first = _digest(b, 7)
    for seed in (0, 1):
        _digest(a, seed)  # another object set's pool, then back
    _digest(b, 3)
    assert _digest(b, 7) == first
    assert _digest(b, 3) != first
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.starmap(_fresh, [(b, 7)]) == [first]  # as a fresh worker builds it


def test_parked_copies_neither_collide_nor_show(folders):
    config = _config(folders[0])
    pool = pool_for(config)
    assert pool is not None and len(pool.copies_all) > 3  # copies for the occluder search
    rng = np.random.default_rng(2)
    stage = build_stage(config, rng)
    placements = sample_layout(list(config.objects[:2]), config, rng)
    fresh = Layout.create(stage, placements, config)
    pooled = Layout.create(dataclasses.replace(stage, pool=pool), placements, config)
    assert pooled.model is pool.model
    for world in (fresh, pooled):
        world.settle(config.settle_time, config.settle_tol)
        assert world.problem(config.settle_tol) is None
    placed = {pooled.body_id(p.name) for p in placements}
    parked = {c.body for c in pool.copies_all} - placed
    d = pool.contacts(pooled.data)  # the objects sleep: their contacts as if awake
    touching = {int(pooled.model.geom_bodyid[g]) for c in d.contact[: d.ncon] for g in c.geom}
    assert not touching & parked
    # Each placed object covers the same pixels in both models: nothing parked is drawn.
    masks = []
    for world in (fresh, pooled):
        renderer = Renderer(world.model, height=_CAMERA.height, width=_CAMERA.width)
        ids = segment_geoms(renderer, world.data, stage.camera)
        renderer.close()
        drawn = {int(world.model.geom_bodyid[g]) for g in np.unique(ids[ids >= 0])}
        if world is pooled:
            assert not drawn & parked
        masks.append([np.isin(ids, world.object_geoms(p.name)) for p in placements])
    for m_fresh, m_pooled in zip(*masks, strict=True):
        assert m_fresh.sum() > 0
        assert np.mean(m_fresh != m_pooled) < 0.002  # the poses agree to the solver's last bits


def test_resting_objects_and_parked_copies_sleep_and_their_contacts_are_checked(folders):
    config = _config(folders[0])
    pool = pool_for(config)
    rng = np.random.default_rng(4)
    stage = dataclasses.replace(build_stage(config, rng), pool=pool)
    placements = sample_layout(list(config.objects[:2]), config, rng)
    world = Layout.create(stage, placements, config)
    m, d = world.model, world.data
    trees = {p.name: m.body_treeid[world.body_id(p.name)] for p in placements}
    placed = set(trees.values())
    parked = [m.body_treeid[c.body] for c in pool.copies_all if m.body_treeid[c.body] not in placed]
    assert parked and np.all(d.tree_asleep[parked] >= 0)  # asleep from the reset
    assert np.all(d.tree_asleep[list(placed)] < 0)  # dropped: awake
    world.settle(config.settle_time, config.settle_tol)
    assert np.all(d.tree_asleep[list(placed)] >= 0)  # at rest: asleep
    assert np.all(d.tree_asleep[parked] >= 0)
    # MuJoCo computes no contact of a sleeping tree; the layout's check finds them all.
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    for data, expect in ((d, False), (pool.contacts(d), True)):
        geoms = {int(g) for c in data.contact[: data.ncon] if table in c.geom for g in c.geom}
        bodies = {int(m.geom_bodyid[g]) for g in geoms}
        for p in placements:
            assert (world.body_id(p.name) in bodies) is expect
    assert world.problem(config.settle_tol) is None
    assert np.all(d.tree_asleep[list(placed)] >= 0)  # the check woke nothing


def test_an_interpenetration_among_sleeping_objects_is_found(folders):
    config = _config(folders[0])
    pool = pool_for(config)
    rng = np.random.default_rng(6)
    stage = dataclasses.replace(build_stage(config, rng), pool=pool)
    a, b = sample_layout(list(config.objects[:2]), config, rng)
    pos = np.array([a.pos[0] + 0.01, a.pos[1], b.pos[2]])  # 1 cm from a: deep in it
    b = Placement(b.name, b.asset, pos, b.quat, b.hull)
    m = pool.model
    off = int(mujoco.mjtDisableBit.mjDSBL_GRAVITY) | int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    m.opt.disableflags |= off  # no force moves them: they fall asleep where they overlap
    try:
        world = Layout.create(stage, [a, b], config)
        mujoco.mj_step(m, world.data, nstep=2 * mujoco.mjMINAWAKE)
    finally:
        m.opt.disableflags &= ~off
    trees = [m.body_treeid[world.body_id(p.name)] for p in (a, b)]
    assert np.all(world.data.tree_asleep[trees] >= 0)
    assert "interpenetration" in world.problem(config.settle_tol)


def test_a_changed_object_file_gives_a_new_pool_and_its_scene(tmp_path):
    folder = tmp_path / "objects"
    _write_objects(folder, [(0.05, 0.04, 0.08), (0.03, 0.09)])
    before = _config(str(folder))
    pool = pool_for(before)
    build_scene(before, np.random.default_rng(0))
    _write_objects(folder, [(0.04, 0.06, 0.07), (0.03, 0.09)])  # o0 changes on disk
    after = _config(str(folder))
    assert after.objects[0] is not before.objects[0]
    assert np.allclose(sorted(after.objects[0].extents), [0.04, 0.06, 0.07], atol=1e-6)
    assert pool_for(after) is not pool
    with mp.get_context("spawn").Pool(1) as workers:
        assert workers.starmap(_fresh, [(str(folder), 0)]) == [_digest(str(folder), 0)]


def test_sources_that_are_not_a_fixed_set_or_too_large_are_not_pooled(folders):
    assert pool_for(SceneConfig()) is None  # procedural objects: new ones every scene
    one = _config(folders[0]).objects[0]
    many = SceneConfig(objects=(one,) * (MAX_POOL_BODIES + 1), camera=_CAMERA)
    assert pool_for(many) is None


def test_boxed_visible_fractions_are_those_of_the_whole_image(folders):
    config = _config(folders[0])
    scene = build_scene(config, np.random.default_rng(5))
    assert scene.occluders  # something hides the target
    stage = dataclasses.replace(build_stage(config, np.random.default_rng(5)), pool=None)
    placements = [
        Placement(n, scene.assets[n], scene.model.body(n).pos.copy(),
                  scene.model.body(n).quat.copy(), np.zeros((3, 2)))
        for n in scene.objects
    ]  # fmt: skip
    for world in (
        Layout.create(stage, placements, config),
        Layout.create(dataclasses.replace(stage, pool=pool_for(config)), placements, config),
    ):
        with _Probe(world) as probe:
            cam = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_CAMERA, stage.camera)
            whole = segment_geoms(probe.renderer, world.data, stage.camera)
            for n in scene.objects:
                geoms = world.object_geoms(n)
                alone = segment_geoms(probe.renderer, world.data, stage.camera, only=geoms)
                mask = np.isin(alone, geoms)
                v, u = np.nonzero(mask)
                u0, v0, u1, v1 = screen_box(
                    world.model, world.data, cam, geoms, _CAMERA.width, _CAMERA.height
                )
                assert u0 <= u.min() and u.max() < u1 and v0 <= v.min() and v.max() < v1
                expected = np.isin(whole, geoms).sum() / mask.sum()
                assert probe.fraction(world, n) == expected
                assert probe.alone_pixels(world, n) == mask.sum()
            alone = probe.alone_counts(world, list(scene.objects))
            assert alone == {n: probe.alone_pixels(world, n) for n in scene.objects}


def _shared_digest(folder, seed: int) -> str:
    """SHA-256 of a shared scene's images (RGB, depth, segmentation), keyframe, lights,
    names and meta: what its consumers see."""
    from sim.scene_render import SceneRenderer
    from sim.simulation import Simulation

    config = dataclasses.replace(_config(folder), shared_model=True)
    scene = build_scene(config, np.random.default_rng(seed))
    sim = Simulation(scene)
    h = hashlib.sha256()
    with SceneRenderer(sim) as r:
        for image in (r.rgb(scene.camera), r.depth(scene.camera), r.segmentation(scene.camera)):
            h.update(image.tobytes())
    m = scene.model
    for a in (m.key_qpos[scene.initial_key], m.light_active, m.light_dir, m.light_diffuse):
        h.update(a.tobytes())
    h.update(repr((scene.objects, scene.target, scene.occluders, sorted(scene.meta))).encode())
    h.update(repr(scene.meta["target_visible_fraction"]).encode())
    return h.hexdigest()


def test_a_shared_scene_is_seen_as_its_own_compiled_model(folders):
    from sim.scene_render import SceneRenderer
    from sim.simulation import Simulation

    config = dataclasses.replace(_config(folders[0]), shared_model=True)
    scene = build_scene(config, np.random.default_rng(5))
    pool = pool_for(config)
    assert scene.pool is pool and scene.model is pool.model  # no compile
    own = build_scene(config, np.random.default_rng(5))  # the same seed, built again
    assert own.objects == scene.objects and own.target == scene.target
    model = scene.spec.compile()  # the scene alone, as main compiled it
    ids = {n: model.body(n).id for n in scene.objects}
    compiled = dataclasses.replace(scene, model=model, pool=None, body_ids=ids)
    sims = [Simulation(s) for s in (own, compiled)]
    images = []
    for sim in sims:
        with SceneRenderer(sim) as r:
            images.append(
                (r.rgb(scene.camera), r.depth(scene.camera), r.segmentation(scene.camera))
            )
            assert r.mj_renderer is not None
        for name in scene.objects:
            assert sim.asset(name) is scene.assets[name]
    for a, b in zip(*images, strict=True):
        assert np.array_equal(a, b)  # the same pixels: lights, table, textures, objects
    m, c = own.model, compiled.model  # and the compiler's very numbers for what was set
    on = np.flatnonzero(m.light_active)
    assert len(on) == c.nlight
    for f in ("pos", "dir", "diffuse", "specular", "castshadow"):
        assert np.array_equal(getattr(m, f"light_{f}")[on], getattr(c, f"light_{f}")), f
    for f in ("cam_pos", "cam_quat", "cam_fovy"):
        assert np.array_equal(getattr(m, f)[m.camera(scene.camera).id], getattr(c, f)[0]), f
    assert np.array_equal(m.material("table").rgba, c.material("table").rgba)
    assert set(np.unique(images[0][2])) == set(range(len(scene.objects) + 1))
    for name in scene.objects:
        assert np.allclose(sims[0].T_world_obj(name), sims[1].T_world_obj(name), atol=1e-12)
    # The pool's renderer is kept: closing a SceneRenderer leaves it to the next scene.
    with SceneRenderer(sims[0]) as r:
        kept = r.mj_renderer
    assert own.renderer(_CAMERA.width, _CAMERA.height) is kept
    # Parked copies collide with nothing, sleep from the reset and stay where they are.
    sim = sims[0]
    m = sim.model
    mine = {sim.body_id(n) for n in scene.objects}
    parked = [c for c in pool.copies_all if c.body not in mine]
    assert parked
    trees = [m.body_treeid[c.body] for c in parked]
    assert np.all(sim.data.tree_asleep[trees] >= 0)
    before = sim.data.qpos.copy()
    sim.step(200)
    for c in parked:
        q = slice(c.qposadr, c.qposadr + 7)
        assert np.array_equal(sim.data.qpos[q], before[q])
        assert not np.any(m.geom_contype[c.collision] | m.geom_conaffinity[c.collision])


def test_a_shared_scene_does_not_depend_on_the_scenes_the_worker_built_before(folders):
    a, b = folders
    first = _shared_digest(b, 7)
    for seed in (0, 1):
        _shared_digest(a, seed)  # another object set's pool, then back
    _shared_digest(b, 3)
    _digest(b, 2)  # a scene of its own model on the same pool
    assert _shared_digest(b, 7) == first
    assert _shared_digest(b, 3) != first
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.starmap(_shared_fresh, [(b, 7)]) == [first]  # as a fresh worker builds it


def _shared_fresh(folder, seed: int) -> str:
    return _shared_digest(folder, seed)
