"""Training: seed splits, synthetic samples, losses, schedule, resume."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch

from geometry import project
from perception.corner_net import CONFIGS, load_weights
from perception.training.data import ObjectPool, generate_objects
from perception.training.losses import correspondence_nce
from perception.training.synthetic import (
    SyntheticConfig,
    render_object_samples,
    rotated_box_corners,
    sample_training_object,
)
from perception.training.trainer import TrainConfig, lr_at, train
from scenes.procedural import TEST_SEEDS, TRAIN_SEEDS, make_object

TINY = CONFIGS["tiny"]
SYN = dict(
    image_size=TINY.image_size,
    patch_size=TINY.patch_size,
    crop_scale=TINY.crop_scale,
    render_size=96,
    n_database=6,
    queries_per_object=3,
)


def test_train_and_test_seed_splits_are_disjoint() -> None:
    assert set(TRAIN_SEEDS).isdisjoint(TEST_SEEDS)
    rng = np.random.default_rng(0)
    for split, seeds in (("train", TRAIN_SEEDS), ("test", TEST_SEEDS)):
        for _ in range(10):
            seed = int(sample_training_object(rng, split).source.rsplit(":", 1)[1])
            assert seed in seeds


@pytest.fixture(scope="module")
def samples():
    cfg = SyntheticConfig(**SYN)
    return render_object_samples(make_object("mug", 5), cfg, np.random.default_rng(1))


def test_sample_corners_are_the_projections_of_the_box_in_every_crop(samples) -> None:
    for q in range(len(samples.query_rgb)):
        c = samples.corners_obj[q]
        uv = project(samples.query_K[q], samples.query_T[q], c)
        np.testing.assert_allclose(samples.query_uv[q], uv, atol=1e-3)
        for k, j in enumerate(samples.ref_idx[q]):
            uv = project(samples.ref_K[j], samples.ref_T[j], c)
            np.testing.assert_allclose(samples.ref_uv[q, k], uv, atol=1e-3)


def test_sparse_references_are_projected_and_keep_only_known_correspondences(samples) -> None:
    from perception.training.data import sparse_references

    rng = np.random.default_rng(3)
    k = samples.ref_idx.shape[1]
    for q in range(len(samples.query_rgb)):
        idx, uv, corr = sparse_references(samples, q, rng)
        assert len(set(idx.tolist())) == k and uv.shape == (k, 8, 2) and corr.shape[1] == k
        stored = samples.ref_idx[q].tolist()
        for c, j in enumerate(idx.tolist()):
            expected = project(samples.ref_K[j], samples.ref_T[j], samples.corners_obj[q])
            np.testing.assert_allclose(uv[c], expected, atol=1e-3)
            if j in stored:
                np.testing.assert_array_equal(corr[:, c], samples.corr[q][:, stored.index(j)])
            else:
                assert (corr[:, c] == -1).all()


def test_neighbourhood_references_are_the_views_nearest_the_viewpoint_estimate(samples) -> None:
    from geometry import farthest_point_indices, viewing_directions
    from perception.reference_choice import nearest_references
    from perception.training.data import neighbourhood_references

    rng = np.random.default_rng(4)
    m, stored = len(samples.ref_rgb), samples.ref_idx.shape[1]
    for q in range(len(samples.query_rgb)):
        center = samples.corners_obj[q].mean(0)
        for k in (1, 3, m):
            idx, uv, corr = neighbourhood_references(samples, q, rng, k, False, 0.0, 0.0)
            nearest = nearest_references(samples.ref_T, samples.query_T[q], center, k).numpy()
            np.testing.assert_array_equal(idx, nearest)  # exact estimate: the true nearest
            assert uv.shape == (k, 8, 2) and corr.shape == (samples.corr.shape[1], k)
            for c, j in enumerate(idx.tolist()):
                expected = project(samples.ref_K[j], samples.ref_T[j], samples.corners_obj[q])
                np.testing.assert_allclose(uv[c], expected, atol=1e-3)
                known = j in samples.ref_idx[q].tolist()
                assert known or (corr[:, c] == -1).all()
        # sparse: at most the stored number, all of one farthest-point set of the database
        dirs = viewing_directions(samples.ref_T, center)
        fps_sets = [set(farthest_point_indices(dirs, stored, s).tolist()) for s in range(m)]
        idx, uv, _ = neighbourhood_references(samples, q, rng, m, True)
        assert len(idx) == stored and set(idx.tolist()) in fps_sets


def test_pool_batches_feed_the_asked_number_of_references(tmp_path) -> None:
    cache = tmp_path / "cache"
    generate_objects(cache, "train", 0, 1, 1, 0, SYN)
    pool = ObjectPool(cache, "train")
    pool.refresh()
    rng = np.random.default_rng(0)
    for k in (1, 2, 5):
        b = pool.batch(rng, 3, sparse_prob=0.5, n_refs=k)
        assert b["refs"].shape[:2] == (3, k) and b["ref_uv"].shape == (3, k, 8, 2)
        assert b["corr"].shape[2] == k


def test_an_object_is_the_same_whichever_objects_its_worker_made_before(tmp_path) -> None:
    # Object 1 made after object 0 (one worker, never stopped) and made alone (a run killed
    # after object 0 and resumed, or the second of two workers): the same arrays, so a killed
    # generation resumes into the data of a run never killed.
    after, alone = tmp_path / "after", tmp_path / "alone"
    generate_objects(after, "train", 0, 2, 1, 0, SYN)
    generate_objects(alone, "train", 1, 2, 1, 0, SYN)
    with np.load(after / "train_000001.npz") as a, np.load(alone / "train_000001.npz") as b:
        assert a.files == b.files
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert not (alone / "train_000000.npz").exists()


def test_farthest_point_sampling_takes_one_point_of_each_far_cluster() -> None:
    from geometry import farthest_point_indices

    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    pts = np.concatenate([c + 0.1 * rng.normal(size=(10, 3)) for c in centres])
    idx = farthest_point_indices(pts, 3, start=4)
    assert idx[0] == 4 and sorted(i // 10 for i in idx) == [0, 1, 2]
    assert len(farthest_point_indices(pts, 99)) == len(pts)


def test_patch_correspondences_point_at_the_same_surface_point(samples) -> None:
    """A corresponding reference patch must hold object pixels (it sees the point)."""
    p = SYN["patch_size"]
    g = SYN["image_size"] // p
    found = 0
    for q in range(len(samples.query_rgb)):
        for k, j in enumerate(samples.ref_idx[q]):
            for idx in samples.corr[q, :, k]:
                if idx < 0:
                    continue
                r, c = divmod(int(idx), g)
                assert samples.ref_mask[j, r * p : (r + 1) * p, c * p : (c + 1) * p].any()
                found += 1
    assert found > 0


def test_box_rotation_augmentation_keeps_points_inside_the_box() -> None:
    pts = make_object("bottle", 2).model_points
    rng = np.random.default_rng(3)
    from perception.training.synthetic import random_rotation

    R = random_rotation(rng)
    corners = rotated_box_corners(pts, R)
    local = pts @ R.T
    lo, hi = (corners @ R.T).min(0), (corners @ R.T).max(0)
    assert (local >= lo - 1e-9).all() and (local <= hi + 1e-9).all()
    np.testing.assert_allclose(rotated_box_corners(pts, None)[6], pts.max(0))


def test_correspondence_loss_is_lower_for_matching_descriptors() -> None:
    torch.manual_seed(0)
    b, n, p, c = 2, 3, 4, 8
    ref = torch.nn.functional.normalize(torch.randn(b, n, p, c), dim=-1)
    corr = torch.full((b, p, n), -1, dtype=torch.long)
    corr[:, :, 1] = torch.arange(p)  # query patch i matches patch i of reference 1
    matching = ref[:, 1]
    random = torch.nn.functional.normalize(torch.randn(b, p, c), dim=-1)
    assert correspondence_nce(matching, ref, corr, 0.1) < correspondence_nce(random, ref, corr, 0.1)


def test_spread_term_pushes_shrunk_corners_back_out_and_is_zero_at_the_true_scale() -> None:
    from perception.corner_net import CornerNetOutput
    from perception.training.losses import LossWeights, corner_losses

    truth = torch.tensor(np.random.default_rng(2).uniform(20, 76, size=(1, 8, 2)))
    only_spread = LossWeights(heatmap=0.0, corners=0.0, correspondence=0.0, spread=1.0)
    heat = torch.zeros(1, 8, 96, 96)

    def loss(corners: torch.Tensor) -> torch.Tensor:
        out = CornerNetOutput(heat, corners, torch.zeros(1, 36, 8), None)
        return corner_losses(out, truth, torch.zeros(1, 36, 1), only_spread)["total"]

    moved = truth + torch.tensor([4.0, -3.0])  # same spread elsewhere in the crop
    assert loss(moved).item() == pytest.approx(0.0, abs=1e-6)
    shrunk = (truth.mean(1, keepdim=True) + 0.7 * (truth - truth.mean(1, keepdim=True))).float()
    shrunk.requires_grad_(True)
    loss(shrunk).backward()
    stepped = shrunk.detach() - 50.0 * shrunk.grad
    spread = lambda uv: (uv - uv.mean(1, keepdim=True)).pow(2).sum(-1).mean().sqrt()  # noqa: E731
    assert spread(shrunk.detach()) < spread(stepped) <= spread(truth.float()) * 1.05


def test_learning_rate_warms_up_then_decays_by_cosine() -> None:
    cfg = TrainConfig(steps=1000, warmup=100, lr=1e-3, min_lr_frac=0.1)
    assert lr_at(0, cfg) == pytest.approx(1e-5)
    assert lr_at(99, cfg) == pytest.approx(1e-3)
    assert lr_at(550, cfg) == pytest.approx(0.55e-3)
    assert lr_at(1000, cfg) == pytest.approx(1e-4)


@pytest.mark.parametrize("vary_refs", [False, True])
def test_resumed_training_gives_the_same_weights_as_an_uninterrupted_run(
    tmp_path, vary_refs: bool
) -> None:
    cache = tmp_path / "a" / "cache"
    generate_objects(cache, "train", 0, 2, 1, 0, SYN)
    generate_objects(cache, "test", 0, 1, 1, 1, SYN)
    assert ObjectPool(cache, "train").refresh() == 2
    shutil.copytree(cache, tmp_path / "b" / "cache")
    cfg = TrainConfig(
        steps=4,
        batch_size=2,
        warmup=2,
        val_every=1000,
        val_objects=1,
        train_objects=2,
        min_objects=2,
        threads=1,
        sparse_ref_prob=0.5,
        vary_refs=vary_refs,
        synthetic=SYN,
    )
    quiet = lambda *_: None  # noqa: E731
    train(TINY, cfg, tmp_path / "a", log=quiet)
    train(TINY, cfg, tmp_path / "b", log=quiet, until_step=2)
    assert load_weights(tmp_path / "b" / "last.safetensors") is not None
    train(TINY, cfg, tmp_path / "b", resume=True, log=quiet)
    wa = load_weights(tmp_path / "a" / "last.safetensors").state_dict()
    wb = load_weights(tmp_path / "b" / "last.safetensors").state_dict()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    assert (tmp_path / "a" / "curve.png").is_file()
    assert (tmp_path / "a" / "val.csv").is_file()


def test_starting_over_an_existing_run_without_resume_is_refused(tmp_path) -> None:
    from perception.exceptions import PerceptionError

    (tmp_path / "last.safetensors").write_bytes(b"x")
    cfg = dataclasses.replace(TrainConfig(), steps=1)
    with pytest.raises(PerceptionError, match="--resume"):
        train(TINY, cfg, tmp_path)


def test_set_error_ignores_which_corner_is_which() -> None:
    from perception.training.evaluate import _set_error

    truth = np.random.default_rng(0).uniform(0, 96, size=(8, 2))
    swapped = truth[[1, 0, 3, 2, 5, 4, 7, 6]]
    assert _set_error(swapped, truth) == pytest.approx(0.0, abs=1e-9)
    assert np.linalg.norm(swapped - truth, axis=1).mean() > 1.0
    assert _set_error(truth + [3.0, 4.0], truth) == pytest.approx(5.0)


def test_evaluation_reports_how_much_the_corners_shrink_and_the_box_recedes() -> None:
    from perception.training.evaluate import _spread, summarise

    truth = np.random.default_rng(1).uniform(0, 96, size=(8, 2))
    shrunk = truth.mean(0) + 0.5 * (truth - truth.mean(0)) + [3.0, -2.0]
    assert _spread(shrunk) / _spread(truth) == pytest.approx(0.5)
    row = dict(visible=1.0, add01d=False, adds_or_add_m=0.1, adds_m=0.1, proj2d_px=9.0)
    row |= dict(corner_px=9.0, corner_set_px=8.0, rot_err_deg=10.0, trans_err_cm=5.0)
    rows = [row | {"spread_ratio": r, "depth_ratio": d} for r, d in ((0.5, 2.0), (0.7, np.nan))]
    rows.append(row | {"spread_ratio": 0.9, "depth_ratio": 1.2})
    st = summarise(rows)["all"]
    assert st["spread_ratio_median"] == pytest.approx(0.7)
    assert st["depth_ratio_median"] == pytest.approx(1.6)  # failed PnP (NaN) left out
    assert summarise(rows[1:2])["all"]["depth_ratio_median"] is None


@pytest.mark.parametrize(
    ("field", "value", "named"),
    [
        ("n_refs", 20, "n_refs"),
        ("n_refs", 0, "n_refs"),
        ("patch_size", 20, "patch_size"),
        ("occlusion_prob", 1.5, "occlusion_prob"),
        ("queries_per_object", -1, "queries_per_object"),
    ],
)
def test_impossible_synthetic_configs_are_refused(field: str, value, named: str) -> None:
    from perception.exceptions import InvalidInputError

    with pytest.raises(InvalidInputError, match=named):
        SyntheticConfig(**{field: value})


def test_a_spent_time_budget_validates_checkpoints_and_stops(tmp_path) -> None:
    import json

    cache = tmp_path / "r" / "cache"
    generate_objects(cache, "train", 0, 1, 1, 0, SYN)
    generate_objects(cache, "test", 0, 1, 1, 1, SYN)
    cfg = TrainConfig(
        steps=3, batch_size=2, warmup=1, val_every=1000, val_objects=1, train_objects=1,
        min_objects=1, threads=1, synthetic=SYN,
    )  # fmt: skip
    lines: list[str] = []
    train(TINY, cfg, tmp_path / "r", log=lines.append, max_minutes=1e-9)
    progress = json.loads((tmp_path / "r" / "progress.json").read_text())
    assert progress["step"] == 1
    assert "stopped at step 1 of 3" in lines[-1]
    assert (tmp_path / "r" / "val.csv").read_text().count("\n") == 2  # header + the stop
    train(TINY, cfg, tmp_path / "r", resume=True, log=lines.append)
    assert json.loads((tmp_path / "r" / "progress.json").read_text())["step"] == 3


@pytest.fixture
def shipped_copy(tmp_path):
    """A copy of the shipped checkpoint in tmp_path, so a stray default JSON lands there."""
    from pathlib import Path

    src = Path(__file__).parents[2] / "perception" / "checkpoints" / "small.safetensors"
    return Path(shutil.copy(src, tmp_path / "small.safetensors"))


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        ([], "no test_*.npz samples in"),
        (["--objects", "0"], "--objects must be an integer >= 1, got 0"),
        (["--refs", "0"], "--refs"),
        (["--refs", "abc"], "--refs"),
        (["--attention", "bogus"], "bogus"),
        (["--near-deg", "nan"], "--near-deg"),
        (["--database", "0"], "--database must be an integer >= 1, got 0"),
        (["--threads", "0"], "--threads must be an integer >= 1, got 0"),
    ],
)
def test_evaluation_with_bad_input_exits_2_and_writes_no_json(
    shipped_copy, tmp_path, capsys, extra: list[str], says: str
) -> None:
    from perception.training.evaluate import main

    (tmp_path / "empty").mkdir()
    out = tmp_path / "x.json"
    args = ["--checkpoint", str(shipped_copy), "--cache", str(tmp_path / "empty")]
    assert main([*args, "--json", str(out), *extra]) == 2
    assert main(args + extra) == 2  # the default JSON beside the checkpoint
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0] == err[1] and says in err[0]
    assert not out.exists() and not shipped_copy.with_suffix(".eval.json").exists()


def test_evaluation_of_a_damaged_checkpoint_exits_2_naming_it(tmp_path, capsys) -> None:
    from perception.training.evaluate import main

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\xff" * 64)
    assert main(["--checkpoint", str(bad), "--cache", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.safetensors is damaged" in err and "\n" not in err
    assert not bad.with_suffix(".eval.json").exists()


@pytest.mark.parametrize(
    ("progress", "optim", "says"),
    [
        ("{", b"", "progress.json is damaged"),
        ('{"step": "x"}', b"", "progress.json is damaged"),
        (None, b"", "progress.json is missing"),
        ('{"step": 2, "wall_s": 1.0, "samples": 4}', b"garbage bytes", "last_optim.pt is damaged"),
        ('{"step": 2, "wall_s": 1.0, "samples": 4}', None, "last_optim.pt is missing"),
    ],
)
def test_resuming_a_damaged_run_raises_checkpoint_error(tmp_path, progress, optim, says) -> None:
    from perception.corner_net import CornerNet, save_weights
    from perception.exceptions import CheckpointError

    save_weights(CornerNet(TINY), tmp_path / "last.safetensors")
    if progress is not None:
        (tmp_path / "progress.json").write_text(progress)
    if optim is not None:
        (tmp_path / "last_optim.pt").write_bytes(optim)
    cfg = TrainConfig(steps=1, threads=1, synthetic=SYN)
    with pytest.raises(CheckpointError, match=f"{says}: delete the run folder"):
        train(TINY, cfg, tmp_path, resume=True)
    assert not (tmp_path / "config.json").exists()


def test_the_run_records_and_prints_its_precision_and_resume_keeps_it(tmp_path) -> None:
    """ "auto" resolves to the machine's `default_precision` (config.json and the log say
    which); a resumed run keeps its recorded precision unless another is asked for."""
    import json

    from perception.exceptions import PerceptionError
    from perception.precision import default_precision

    run = tmp_path / "r"
    generate_objects(run / "cache", "train", 0, 1, 1, 0, SYN)
    generate_objects(run / "cache", "test", 0, 1, 1, 1, SYN)
    cfg = TrainConfig(
        steps=3, batch_size=2, warmup=1, val_every=1000, val_objects=1, train_objects=1,
        min_objects=1, threads=1, synthetic=SYN,
    )  # fmt: skip
    recorded = lambda: json.loads((run / "config.json").read_text())["train"]["precision"]  # noqa: E731
    lines: list[str] = []
    train(TINY, cfg, run, log=lines.append, until_step=1)
    auto = default_precision()
    assert recorded() == auto
    assert f"precision: {auto} (auto: " in "\n".join(lines)
    other = "bf16" if auto == "fp32" else "fp32"
    asked = dataclasses.replace(cfg, precision=other)
    lines.clear()
    train(TINY, asked, run, resume=True, log=lines.append, until_step=2)
    assert recorded() == other and f"precision: {other} (asked)" in lines
    lines.clear()
    train(TINY, cfg, run, resume=True, log=lines.append)  # "auto": the run's, not the machine's
    assert recorded() == other
    assert any(line.startswith(f"precision: {other} (auto: kept") for line in lines)
    with pytest.raises(PerceptionError, match="fp16"):
        train(TINY, dataclasses.replace(cfg, precision="fp16"), tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
