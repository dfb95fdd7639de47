"""The corner network: shapes, output range, learning, caching paths, checkpoints."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import torch

from perception.corner_net import (
    CONFIGS,
    CornerNet,
    load_weights,
    save_weights,
)
from perception.exceptions import CheckpointError, InvalidInputError, RecordError
from perception.heatmap_torch import heatmap_target
from perception.training.losses import corner_losses

TINY = CONFIGS["tiny"]
S = TINY.image_size


def _random_inputs(b: int, n: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    query = torch.randint(0, 256, (b, S, S, 3), dtype=torch.uint8, generator=g)
    refs = torch.randint(0, 256, (b, n, S, S, 3), dtype=torch.uint8, generator=g)
    ref_uv = torch.rand(b, n, 8, 2, generator=g) * S
    query_uv = torch.rand(b, 8, 2, generator=g) * S
    corr = torch.randint(-1, TINY.tokens_per_view, (b, TINY.tokens_per_view, n), generator=g)
    return query, refs, heatmap_target(ref_uv, S), query_uv, corr


@pytest.fixture(scope="module")
def model() -> CornerNet:
    torch.manual_seed(0)
    m = CornerNet(TINY)
    with torch.no_grad():  # a non-zero head, so outputs are not trivially constant
        m.head.weight.normal_(std=0.5)
    return m.eval()


@pytest.mark.parametrize("n_refs", [1, 2, 5, 16])
@pytest.mark.parametrize("attention", ["full", "cross"])
def test_shapes_for_1_to_16_references(model: CornerNet, n_refs: int, attention: str) -> None:
    query, refs, heat, _, _ = _random_inputs(2, n_refs)
    with torch.no_grad():
        out = model(query, refs, heat, attention=attention)
    assert out.heatmaps.shape == (2, 8, S, S)
    assert out.corners.shape == (2, 8, 2)
    assert out.query_desc.shape == (2, TINY.tokens_per_view, TINY.desc_dim)
    assert out.ref_desc.shape == (2, n_refs, TINY.tokens_per_view, TINY.desc_dim)


def test_heatmap_head_output_lies_in_minus_one_to_one(model: CornerNet) -> None:
    query, refs, heat, _, _ = _random_inputs(2, 3)
    with torch.no_grad():
        out = model(query, refs, heat)
    assert out.heatmaps.min() >= -1.0 and out.heatmaps.max() <= 1.0
    assert out.heatmaps.std() > 0.01
    assert (out.corners >= 0).all() and (out.corners <= S - 1).all()


def test_one_optimisation_step_lowers_the_loss_on_a_fixed_batch() -> None:
    torch.manual_seed(1)
    m = CornerNet(TINY)
    query, refs, heat, query_uv, corr = _random_inputs(4, 3, seed=1)
    opt = torch.optim.SGD(m.parameters(), lr=0.05)
    before = corner_losses(m(query, refs, heat), query_uv, corr)["total"]
    opt.zero_grad()
    before.backward()
    opt.step()
    after = corner_losses(m(query, refs, heat), query_uv, corr)["total"]
    assert after.item() < before.item()


def test_tiny_model_overfits_one_rendered_sample_to_subpixel_corners() -> None:
    from perception.training.synthetic import SyntheticConfig, render_object_samples
    from scenes.procedural import make_object

    syn = SyntheticConfig(
        image_size=S,
        patch_size=TINY.patch_size,
        crop_scale=TINY.crop_scale,
        render_size=96,
        n_database=5,
        queries_per_object=1,
        occlusion_prob=0.0,
        box_rotation_prob=0.0,
    )
    s = render_object_samples(make_object("box", 3), syn, np.random.default_rng(0), augment=False)
    assert s is not None
    query = torch.from_numpy(s.query_rgb[:1])
    refs = torch.from_numpy(s.ref_rgb[s.ref_idx[:1]])
    heat = heatmap_target(torch.from_numpy(s.ref_uv[:1]), S)
    query_uv = torch.from_numpy(s.query_uv[:1])
    corr = torch.from_numpy(s.corr[:1]).long()
    torch.manual_seed(0)
    m = CornerNet(TINY)
    opt = torch.optim.Adam(m.parameters(), lr=2e-3)
    for _ in range(60):
        out = m(query, refs, heat)
        loss = corner_losses(out, query_uv, corr)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = m(query, refs, heat)
    err = (out.corners - query_uv.clamp(0, S - 1)).norm(dim=-1).mean().item()
    assert err < 1.0, f"mean corner error {err:.2f} px after 60 steps"


@pytest.mark.parametrize("attention", ["full", "cross"])
def test_cached_reference_path_matches_the_training_forward(attention: str) -> None:
    torch.manual_seed(2)
    m = CornerNet(dataclasses.replace(TINY, attention=attention)).eval()
    with torch.no_grad():
        m.head.weight.normal_(std=0.5)
        query, refs, heat, _, _ = _random_inputs(1, 4, seed=2)
        full = m(query, refs, heat)
        cache = m.reference_cache(refs[0], heat[0])
        assert (cache.layers is not None) == (attention == "cross")
        feats, desc = m.encode(query)
        heat_q, uv = m.decode(feats, desc, cache)
    torch.testing.assert_close(heat_q, full.heatmaps, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(uv, full.corners, atol=1e-3, rtol=1e-4)


def test_reference_subset_of_cache_matches_a_cache_of_that_subset(model: CornerNet) -> None:
    _, refs, heat, _, _ = _random_inputs(1, 6, seed=3)
    idx = [4, 1, 2]
    with torch.no_grad():
        sub = model.reference_cache(refs[0], heat[0]).select(idx)
        direct = model.reference_cache(refs[0, idx], heat[0, idx])
    torch.testing.assert_close(sub.tokens, direct.tokens)
    torch.testing.assert_close(sub.pooled, direct.pooled)


def test_saved_weights_get_the_mode_a_new_file_gets(model: CornerNet, tmp_path) -> None:
    old = os.umask(0o027)
    try:
        save_weights(model, tmp_path / "m.safetensors")
    finally:
        os.umask(old)
    assert os.stat(tmp_path / "m.safetensors").st_mode & 0o777 == 0o640  # not safetensors' 0600


def test_checkpoint_round_trip_gives_identical_outputs(model: CornerNet, tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    save_weights(model, path)
    loaded = load_weights(path).eval()
    assert loaded.cfg == model.cfg
    query, refs, heat, _, _ = _random_inputs(1, 3, seed=4)
    with torch.no_grad():
        a, b = model(query, refs, heat), loaded(query, refs, heat)
    assert torch.equal(a.heatmaps, b.heatmaps)


def test_loading_weights_of_another_config_names_the_mismatch(model: CornerNet, tmp_path) -> None:
    path = tmp_path / "m.safetensors"
    save_weights(model, path)
    with pytest.raises(CheckpointError, match="dim"):
        load_weights(path, CONFIGS["small"])


def test_encoder_blocks_added_to_trained_weights_start_as_the_identity_and_learn(
    model: CornerNet, tmp_path
) -> None:
    from perception.training.trainer import _init_from

    path = tmp_path / "m.safetensors"
    save_weights(model, path)
    grown_cfg = dataclasses.replace(TINY, name="tiny_mix", mix_blocks=(1, 1, 2))
    grown = CornerNet(grown_cfg)
    _init_from(grown, path)  # what `boxgrasp train --init` does
    query, refs, heat, query_uv, corr = _random_inputs(2, 3, seed=5)
    with torch.no_grad():
        a, b = model(query, refs, heat), grown.eval()(query, refs, heat)
    assert torch.allclose(a.heatmaps, b.heatmaps, atol=1e-6)

    grown.train()
    opt = torch.optim.SGD(grown.parameters(), lr=0.05)
    corner_losses(grown(query, refs, heat), query_uv, corr)["total"].backward()
    opt.step()
    down = [blk.down.weight for stage in grown.encoder.mix for blk in stage]
    assert len(down) == 4 and all(w.abs().sum() > 0 for w in down)

    save_weights(grown, tmp_path / "grown.safetensors")  # the counts survive the metadata
    assert load_weights(tmp_path / "grown.safetensors").cfg == grown_cfg


def test_encoder_block_counts_must_name_every_resolution() -> None:
    with pytest.raises(InvalidInputError, match="mix_blocks"):
        dataclasses.replace(TINY, mix_blocks=(1, 1))
    with pytest.raises(InvalidInputError, match="mix_blocks"):
        dataclasses.replace(TINY, mix_blocks=(0, -1, 0))


def test_missing_or_damaged_checkpoint_gives_checkpoint_error(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        load_weights(tmp_path / "none.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="damaged"):
        load_weights(bad)


def test_wrong_image_size_is_rejected(model: CornerNet) -> None:
    with pytest.raises(InvalidInputError, match=f"{S}, {S}, 3"):
        model.encode(torch.zeros(1, S + 8, S + 8, 3, dtype=torch.uint8))


# -- the estimator ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def registered():
    from perception.references import register, render_query
    from scenes.procedural import make_object
    from sim.object_view import ObjectViewRenderer

    rng = np.random.default_rng(7)
    asset = make_object("box", 1_000_001)
    record = register(asset, 6, rng, render_size=128, crop_size=96, features=())
    with ObjectViewRenderer(asset, 160, 120, 45.0) as r:
        query = render_query(r, asset, rng, background="plain")
    return asset, record, query


def test_estimator_without_its_checkpoint_gives_one_clear_error(tmp_path) -> None:
    from perception.estimators.boxdreamer import BoxDreamerEstimator

    with pytest.raises(CheckpointError, match="missing"):
        BoxDreamerEstimator(checkpoint=tmp_path / "small.safetensors")


@pytest.mark.parametrize("attention", ["full", "cross"])
def test_estimator_runs_end_to_end_and_reports_its_stages(registered, attention: str) -> None:
    from perception.detection import mask_box
    from perception.estimators.boxdreamer import BoxDreamerEstimator
    from perception.types import Detection, Query

    _, record, query = registered
    torch.manual_seed(0)
    est = BoxDreamerEstimator(model=CornerNet(TINY), attention=attention, n_refs=3)
    out = est.estimate(
        Query(query.rgb, query.K, Detection(mask_box(query.mask), query.mask)), record
    )
    assert out.corners_uv.shape == (8, 2)
    assert {"crop", "references", "encoder", "decoder", "pnp", "total"} <= set(out.timings_ms)
    assert out.ok or out.failure


def test_second_pass_reports_its_stages_and_keeps_a_pose_the_first_found(registered) -> None:
    from perception.detection import mask_box
    from perception.estimators.boxdreamer import BoxDreamerEstimator
    from perception.types import Detection, Query

    _, record, query = registered
    q = Query(query.rgb, query.K, Detection(mask_box(query.mask), query.mask))
    one = BoxDreamerEstimator(passes=1, n_refs=3).estimate(q, record)
    two = BoxDreamerEstimator(passes=2, n_refs=3).estimate(q, record)
    assert "decoder_2" not in one.timings_ms
    if one.ok:  # the second pass ran around the first pose, and a pose is kept
        assert two.ok and {"decoder_2", "pnp_2"} <= set(two.timings_ms)
    else:  # no first pose (which depends on the weights): no second pass, the same failure
        assert "decoder_2" not in two.timings_ms and two.failure == one.failure
    # the angle limit decides which views the second pass feeds: one view, or the 3 nearest
    narrow = BoxDreamerEstimator(n_refs=3, near_deg=1e-3).estimate(q, record)
    wide = BoxDreamerEstimator(n_refs=3, near_deg=180.0).estimate(q, record)
    assert np.abs(narrow.corners_uv - wide.corners_uv).max() > 1.0
    with pytest.raises(InvalidInputError, match="passes"):
        BoxDreamerEstimator(passes=3)
    with pytest.raises(InvalidInputError, match="near_deg"):
        BoxDreamerEstimator(near_deg=float("nan"))


def test_reference_features_cached_in_the_record_give_the_same_estimate(registered) -> None:
    from perception.detection import mask_box
    from perception.estimators.boxdreamer import BoxDreamerEstimator
    from perception.types import Detection, Query

    _, record, query = registered
    torch.manual_seed(0)
    model = CornerNet(TINY)
    q = Query(query.rgb, query.K, Detection(mask_box(query.mask), query.mask))
    fresh = BoxDreamerEstimator(model=model).estimate(q, record)
    est = BoxDreamerEstimator(model=model)
    cached = record.with_features(est.name, est.prepare([], record))
    again = BoxDreamerEstimator(model=model).estimate(q, cached)
    np.testing.assert_allclose(again.corners_uv, fresh.corners_uv, atol=1e-3)


@pytest.mark.parametrize("damage", ["drop", "truncate"])
def test_damaged_cached_reference_features_say_register_again(registered, damage: str) -> None:
    from perception.estimators.boxdreamer import BoxDreamerEstimator

    _, record, _ = registered
    est = BoxDreamerEstimator(model=CornerNet(TINY))
    feats = est.prepare([], record)
    if damage == "drop":
        del feats["desc"]
    else:
        feats["desc"] = feats["desc"][:1]  # one view's row for six views
    with pytest.raises(RecordError, match=r"damaged boxdreamer features \['desc'\]"):
        est.reference_cache(record.with_features(est.name, feats))


def test_zooming_reference_crops_keeps_the_projection_of_the_box(registered) -> None:
    from geometry import project
    from perception.estimators.boxdreamer import network_references

    _, record, _ = registered
    crops, masks, Ks, uv = network_references(
        record.crops, record.masks, record.K_crops, record.T_cam_obj, record.box.corners(), TINY
    )
    assert crops.shape == (record.n_views, S, S, 3) and masks.shape == (record.n_views, S, S)
    f = S / record.crop_size * (1.1 / TINY.crop_scale)
    c_old, c_new = 0.5 * (record.crop_size - 1), 0.5 * (S - 1)
    for i in range(record.n_views):
        old = project(record.K_crops[i], record.T_cam_obj[i], record.box.corners())
        np.testing.assert_allclose(uv[i], f * (old - c_old) + c_new, atol=1e-6)
        # the mask moved with the pixels: its centre of mass follows the same map
        ys, xs = np.nonzero(record.masks[i])
        ys2, xs2 = np.nonzero(masks[i])
        np.testing.assert_allclose(
            [xs2.mean(), ys2.mean()],
            f * (np.array([xs.mean(), ys.mean()]) - c_old) + c_new,
            atol=1.0,
        )


@pytest.mark.parametrize("attention", ["full", "cross"])
def test_fp32_and_bf16_estimates_agree(registered, attention: str) -> None:
    """The estimator's default precision (fp32) and the training precision (bf16) give the
    same answer to within bf16 rounding (8 mantissa bits; through the soft-argmax of flat
    heatmaps that moves a corner by up to a pixel or two): shipped weights."""
    from perception.detection import mask_box
    from perception.estimators.boxdreamer import BoxDreamerEstimator
    from perception.types import Detection, Query

    _, record, query = registered
    q = Query(query.rgb, query.K, Detection(mask_box(query.mask), query.mask))
    a, b = (
        BoxDreamerEstimator(n_refs=3, attention=attention, precision=p).estimate(q, record)
        for p in ("fp32", "bf16")
    )
    assert np.abs(a.corners_uv - b.corners_uv).max() < 3.0


def test_checkpoint_with_non_finite_weights_is_refused_by_every_loader(tmp_path) -> None:
    from perception.training.trainer import _init_from

    broken = CornerNet(TINY)
    with torch.no_grad():
        broken.head.weight.fill_(float("nan"))
    path = tmp_path / "nan.safetensors"
    save_weights(broken, path)
    with pytest.raises(CheckpointError, match="NaN or infinite.*head.weight"):
        load_weights(path)
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        _init_from(CornerNet(TINY), path)


def test_damaged_checkpoint_given_to_init_names_the_file_not_a_flag(tmp_path) -> None:
    from perception.training.trainer import _init_from

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\xff" * 64)
    with pytest.raises(CheckpointError, match="bad.safetensors is damaged") as info:
        _init_from(CornerNet(TINY), bad)
    assert "--init" not in str(info.value)


@pytest.mark.parametrize(
    ("field", "raw", "says"),
    [
        ("dim", "abc", "field dim is 'abc'"),
        ("transfer", "maybe", "field transfer"),
        ("crop_scale", "nan", "field crop_scale"),
        ("mix_blocks", "(0, x, 0)", "field mix_blocks"),
        ("heads", "3", "impossible config"),  # dim 64 is not divisible by 3 heads
    ],
)
def test_checkpoint_with_unreadable_config_metadata_is_damaged(
    model: CornerNet, tmp_path, field: str, raw: str, says: str
) -> None:
    from safetensors.torch import save_file

    meta = {k: str(v) for k, v in dataclasses.asdict(TINY).items()} | {field: raw}
    path = tmp_path / "meta.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path), meta)
    with pytest.raises(CheckpointError, match=says):
        load_weights(path)


def _cpu_has_native_bf16() -> bool | None:
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return None
    flags = [line for line in text.splitlines() if line.startswith("flags")]
    if not flags:
        return None
    return bool({"avx512_bf16", "amx_bf16"} & set(flags[0].partition(":")[2].split()))


def test_the_default_precision_is_stable_and_follows_the_cpu_flags() -> None:
    """bf16 autocast only where the CPU has native bf16 (ten times slower without it)."""
    from perception.precision import (
        PRECISIONS,
        default_precision,
        default_precision_reason,
        resolve_precision,
    )

    first = default_precision()
    assert first in PRECISIONS
    assert all(default_precision(d) == first for d in ("cpu", torch.device("cpu")))
    assert default_precision_reason() == default_precision_reason("cpu")
    native = _cpu_has_native_bf16()
    if native is None:
        pytest.skip("no x86 flags in /proc/cpuinfo: the probe decides")
    assert (first == "bf16") == native, default_precision_reason()
    assert resolve_precision("auto") == first
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    with pytest.raises(InvalidInputError, match="auto, bf16, fp32.*fp16"):
        resolve_precision("fp16")


def test_the_estimator_runs_in_the_default_precision_unless_told() -> None:
    from perception.estimators.boxdreamer import BoxDreamerEstimator
    from perception.precision import default_precision

    assert BoxDreamerEstimator().precision == default_precision()
    assert BoxDreamerEstimator(precision="bf16").precision == "bf16"
    with pytest.raises(InvalidInputError, match="fp16"):
        BoxDreamerEstimator(precision="fp16")
