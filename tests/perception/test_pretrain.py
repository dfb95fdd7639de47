"""Encoder pretraining: view-pair correspondences from model points, and the InfoNCE step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.corner_net import CONFIGS, CornerNet, load_weights, save_weights
from perception.exceptions import InvalidInputError
from perception.training.data import save_samples
from perception.training.pretrain import (
    _object_batch,
    correspondence_agreement,
    main,
    patch_match_top1,
    pretrain_loss,
    pretrain_step,
    view_correspondences,
)
from perception.training.synthetic import SyntheticConfig, render_object_samples
from scenes.procedural import make_object

SMALL = CONFIGS["small"]


@pytest.fixture(scope="module")
def samples():
    """One rendered object (a dense mesh) at the small network's crop size: 6 database views,
    4 queries."""
    cfg = SyntheticConfig(
        image_size=SMALL.image_size,
        patch_size=SMALL.patch_size,
        crop_scale=SMALL.crop_scale,
        n_database=6,
        queries_per_object=4,
    )
    return render_object_samples(make_object("mug", 5), cfg, np.random.default_rng(2))


def _query_vs_refs(s, q: int) -> tuple[np.ndarray, np.ndarray]:
    """Point-based and depth-based correspondences of query q with its references."""
    idx = s.ref_idx[q].astype(int)
    K = np.concatenate([s.query_K[q : q + 1], s.ref_K[idx]])
    T = np.concatenate([s.query_T[q : q + 1], s.ref_T[idx]])
    masks = np.concatenate([s.query_mask[q : q + 1], s.ref_mask[idx]])
    return view_correspondences(s.points, K, T, masks, SMALL.patch_size)[0, :, 1:], s.corr[q]


def test_point_correspondences_agree_with_depth_within_a_patch(samples) -> None:
    """Where both the model-point rule and the rendered depth give a correspondence, they name
    the same reference patch or its neighbour (the rules differ at patch borders)."""
    g = SMALL.image_size // SMALL.patch_size
    near = both = 0
    for q in range(len(samples.query_rgb)):
        points, depth = _query_vs_refs(samples, q)
        m = (points >= 0) & (depth >= 0)
        both += m.sum()
        du = np.abs(points[m] % g - depth[m] % g)
        dv = np.abs(points[m] // g - depth[m] // g)
        near += ((du <= 1) & (dv <= 1)).sum()
    assert both >= 10
    assert near / both >= 0.75  # 0.82 here, 0.95 over cached training objects


def test_a_view_corresponds_to_itself_and_off_object_patches_to_nothing(samples) -> None:
    """A patch maps to itself (or, at a patch border, its neighbour) in its own view."""
    s = samples
    corr = view_correspondences(s.points, s.ref_K, s.ref_T, s.ref_mask, SMALL.patch_size)
    g = SMALL.image_size // SMALL.patch_size
    m, p = len(s.ref_rgb), g * g
    assert corr.shape == (m, p, m) and corr.dtype == np.int16
    c = (np.arange(SMALL.image_size // SMALL.patch_size) + 0.5) * SMALL.patch_size - 0.5
    ic = np.round(c).astype(int)
    exact = total = 0
    for a in range(m):
        on = s.ref_mask[a][np.ix_(ic, ic)].reshape(-1)
        i = np.arange(p)
        self_corr = corr[a, :, a]
        d = self_corr >= 0
        assert (np.abs(self_corr[d] // g - i[d] // g) <= 1).all()
        assert (np.abs(self_corr[d] % g - i[d] % g) <= 1).all()
        assert (corr[a, ~on] == -1).all()
        exact += (self_corr[on] == i[on]).sum()
        total += on.sum()
    assert exact >= 0.7 * total


def test_view_correspondences_refuse_bad_shapes(samples) -> None:
    s = samples
    with pytest.raises(InvalidInputError, match="points"):
        view_correspondences(s.points[:, :2], s.ref_K, s.ref_T, s.ref_mask, SMALL.patch_size)
    with pytest.raises(InvalidInputError, match="K must be"):
        view_correspondences(s.points, s.ref_K[:2], s.ref_T, s.ref_mask, SMALL.patch_size)


def test_one_pretraining_step_lowers_the_loss_and_moves_only_the_encoder(samples) -> None:
    torch.manual_seed(0)
    model = CornerNet(SMALL)
    opt = torch.optim.AdamW([*model.encoder.parameters(), *model.to_desc.parameters()], lr=3e-3)
    batch = _object_batch([samples], {}, np.random.default_rng(0), 2, 3, SMALL.patch_size)
    head_before = model.head.weight.detach().clone()
    blocks_before = [p.detach().clone() for p in model.blocks.parameters()]
    before = pretrain_loss(model, batch, 0.1)
    assert torch.isfinite(before["views"]) and torch.isfinite(before["queries"])
    for _ in range(5):
        pretrain_step(model, opt, batch, 0.1)
    after = pretrain_loss(model, batch, 0.1)
    assert float(after["total"].detach()) < float(before["total"].detach())
    assert torch.equal(model.head.weight, head_before)
    assert all(
        torch.equal(a, b) for a, b in zip(model.blocks.parameters(), blocks_before, strict=True)
    )


def test_top1_counts_only_patches_with_a_correspondence() -> None:
    desc = torch.nn.functional.normalize(torch.randn(1, 4, 8), dim=-1)
    ref = desc[:, None].clone()  # reference 0 is the query itself
    corr = torch.tensor([[[0], [1], [-1], [2]]])  # patch 3 labelled wrongly, patch 2 unlabelled
    assert patch_match_top1(desc, ref, corr) == (2, 3)


def test_command_line_pretrains_and_writes_a_loadable_checkpoint(samples, tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    save_samples(cache / "train_000000.npz", samples)
    save_samples(cache / "test_000000.npz", samples)
    init = tmp_path / "init.safetensors"
    torch.manual_seed(0)
    save_weights(CornerNet(SMALL), init)
    out = tmp_path / "pre" / "encoder.safetensors"
    args = ["--init", str(init), "--cache", str(cache), "--out", str(out), "--steps", "4",
            "--val-every", "2", "--objects-per-step", "1"]  # fmt: skip
    assert main(args) == 0
    model = load_weights(out, SMALL)
    start = load_weights(init, SMALL)
    assert not torch.equal(model.encoder.stem[0].weight, start.encoder.stem[0].weight)
    assert torch.equal(model.head.weight, start.head.weight)
    lines = out.with_suffix(".csv").read_text().strip().splitlines()
    assert [row.split(",")[0] for row in lines] == ["step", "0", "2", "4"]


def test_command_line_refuses_a_missing_checkpoint_with_one_line(tmp_path, capsys):
    args = ["--init", str(tmp_path / "nope.safetensors"), "--cache", str(tmp_path),
            "--out", str(tmp_path / "o.safetensors")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.safetensors" in err[0]
    assert not (tmp_path / "o.safetensors").exists()


def test_agreement_of_the_point_rule_with_depth_is_measured(samples) -> None:
    a = correspondence_agreement([samples], SMALL.patch_size)
    assert 0.5 <= a["same"] <= a["neighbour"] <= 1.0
    assert 0.3 <= a["recall"] <= 1.0


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--threads", "0"], "--threads 0"),
        (["--lr", "nan"], "--lr"),
        (["--lr", "0"], "--lr"),
        (["--queries-per-object", "0"], "--queries-per-object 0"),
        (["--val-objects", "0"], "--val-objects 0"),
        (["--train-objects", "0"], "--train-objects 0"),
    ],
)
def test_command_line_refuses_impossible_options_with_one_line(
    tmp_path, capsys, extra: list[str], says: str
) -> None:
    init, out = tmp_path / "init.safetensors", tmp_path / "o.safetensors"
    save_weights(CornerNet(CONFIGS["tiny"]), init)
    args = ["--init", str(init), "--cache", str(tmp_path), "--out", str(out), *extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0]
    assert not out.exists() and not out.with_suffix(".csv").exists()
