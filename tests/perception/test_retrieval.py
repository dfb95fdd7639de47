"""The view-retrieval head that chooses the corner network's references: it learns, it is
saved with the network, and a config without it falls back to pooled descriptors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from perception.corner_net import (
    CONFIGS,
    CornerNet,
    load_weights,
    pool_descriptors,
    save_weights,
)
from perception.exceptions import PerceptionError
from perception.training.retrieval import main, train_retrieval, view_directions

TINY_R = dataclasses.replace(CONFIGS["tiny"], name="tiny_r", retrieval_dim=16)


@pytest.fixture(scope="module")
def samples():
    """Real renders of one procedural object: 8 database views, 6 queries."""
    from perception.training.synthetic import SyntheticConfig, render_object_samples
    from scenes.procedural import make_object

    syn = SyntheticConfig(
        image_size=TINY_R.image_size,
        patch_size=TINY_R.patch_size,
        crop_scale=TINY_R.crop_scale,
        render_size=96,
        n_database=8,
        queries_per_object=6,
        occlusion_prob=0.0,
    )
    s = render_object_samples(make_object("mug", 5), syn, np.random.default_rng(1), augment=False)
    assert s is not None
    return s


def test_view_directions_point_from_the_object_to_the_camera() -> None:
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 2.0]  # camera 2 m in front of the object, looking along its -z
    np.testing.assert_allclose(view_directions(T), [0.0, 0.0, -1.0])


def test_training_the_head_lowers_its_loss_and_leaves_the_corner_network_unchanged(samples):
    torch.manual_seed(0)
    model = CornerNet(TINY_R)
    before = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("retrieval")}
    losses = train_retrieval(model, [samples], steps=40, seed=0, batch_size=6, lr=3e-3, log=None)
    assert np.mean(losses[-5:]) < 0.9 * np.mean(losses[:5])
    after = model.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert all(p.requires_grad for p in model.parameters())


def test_embeddings_are_unit_and_survive_a_checkpoint_round_trip(samples, tmp_path):
    torch.manual_seed(0)
    model = CornerNet(TINY_R).eval()
    path = tmp_path / "r.safetensors"
    save_weights(model, path)
    loaded = load_weights(path).eval()
    assert loaded.cfg.retrieval_dim == 16
    images, masks = torch.from_numpy(samples.ref_rgb), torch.from_numpy(samples.ref_mask)
    with torch.no_grad():
        a = model.view_embedding(*model.encode(images), masks)
        b = loaded.view_embedding(*loaded.encode(images), masks)
    assert a.shape == (8, 16)
    torch.testing.assert_close(a.norm(dim=-1), torch.ones(8))
    assert torch.equal(a, b)


def test_without_a_head_references_are_chosen_by_pooled_descriptors(samples):
    model = CornerNet(CONFIGS["tiny"]).eval()
    images, masks = torch.from_numpy(samples.ref_rgb), torch.from_numpy(samples.ref_mask)
    with torch.no_grad():
        feats, desc = model.encode(images)
        emb = model.view_embedding(feats, desc, masks)
    torch.testing.assert_close(emb, pool_descriptors(desc, masks, model.cfg.patch_size))
    with pytest.raises(PerceptionError, match="no retrieval head"):
        train_retrieval(model, [samples], steps=1)


def test_command_line_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "r.safetensors"
    code = main(
        ["--checkpoint", str(tmp_path / "none.safetensors"), "--cache", str(tmp_path)]
        + ["--out", str(out)]
    )
    assert code == 2 and not out.exists()
    assert "error:" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--steps", "0"], "--steps must be an integer >= 1, got 0"),
        (["--steps", "-3"], "--steps must be an integer >= 1, got -3"),
        (["--objects", "0"], "--objects must be an integer >= 1, got 0"),
        (["--threads", "0"], "--threads must be an integer >= 1, got 0"),
        (["--config", "huge"], "unknown config 'huge'"),
        ([], "no train_*.npz samples in"),  # the cache is named
    ],
)
def test_command_line_bad_counts_and_an_empty_cache_exit_2_and_write_nothing(
    tmp_path, capsys, extra: list[str], says: str
) -> None:
    ckpt, out = tmp_path / "net.safetensors", tmp_path / "out" / "r.safetensors"
    save_weights(CornerNet(TINY_R), ckpt)
    args = ["--checkpoint", str(ckpt), "--cache", str(tmp_path / "none"), "--out", str(out)]
    assert main(args + extra) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err
    assert not out.parent.exists()
    if not extra:
        assert str(tmp_path / "none") in err


def test_command_line_damaged_checkpoint_is_named_without_the_init_flag(tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\xff" * 64)
    out = tmp_path / "r.safetensors"
    assert main(["--checkpoint", str(bad), "--cache", str(tmp_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad.safetensors is damaged" in err and "--init" not in err and not out.exists()
