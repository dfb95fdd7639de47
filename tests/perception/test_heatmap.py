import numpy as np
import pytest
import torch

from perception import heatmap, heatmap_torch
from perception.exceptions import InvalidInputError


def _corners(rng, n, size, margin=8):
    return rng.uniform(margin, size - 1 - margin, (n, 8, 2))


def test_heatmap_is_max_normalised_and_peaks_at_the_corner():
    uv = _corners(np.random.default_rng(0), 4, 96)
    h = heatmap.corner_heatmaps(uv, 96)
    assert h.shape == (4, 8, 96, 96) and h.dtype == np.float32
    np.testing.assert_allclose(h.max(axis=(-2, -1)), 1.0)
    peak = np.stack(np.unravel_index(h.reshape(4, 8, -1).argmax(-1), (96, 96)), -1)[..., ::-1]
    assert np.abs(peak - uv).max() <= 0.5 + 1e-9
    t = heatmap.heatmap_target(uv, 96)
    assert t.min() >= -1.0 and t.max() == 1.0


def test_heatmap_follows_the_paper_formula():
    uv = np.array(
        [[10.0, 10], [50, 10], [50, 50], [10, 50], [20, 20], [40, 20], [40, 40], [20, 40]]
    )
    h = heatmap.corner_heatmaps(uv, 64)
    r0 = np.linalg.norm(uv[0] - uv.mean(0))
    s0 = (r0 / 10) ** 2
    assert h[0, 10, 30] == pytest.approx(np.exp(-20 / s0), rel=1e-5)


def test_heatmap_guards_zero_spread():
    uv = np.full((8, 2), 30.0)  # every corner on the mean: r = 0
    h = heatmap.corner_heatmaps(uv, 64)
    assert np.isfinite(h).all() and h[:, 30, 30].tolist() == [1.0] * 8


def test_out_of_crop_corner_peaks_at_the_border():
    uv = _corners(np.random.default_rng(1), 1, 64)[0]
    uv[3] = [-40.0, 20.0]
    h = heatmap.corner_heatmaps(uv, 64)
    v, u = np.unravel_index(h[3].argmax(), h[3].shape)
    assert (u, v) == (0, 20)


@pytest.mark.parametrize("size", [64, 224])
def test_heatmap_then_decode_round_trips_under_a_pixel(size):
    uv = _corners(np.random.default_rng(size), 16, size, margin=size // 8)
    h = heatmap.corner_heatmaps(uv, size)
    assert np.abs(heatmap.decode_topk(h) - uv).max() < 1.0
    assert np.abs(heatmap.decode_topk(2 * h - 1) - uv).max() < 1.0
    assert np.abs(heatmap.decode_soft_argmax(h) - uv).max() < 1.0


def test_torch_heatmaps_and_decoders_agree_with_numpy():
    uv = _corners(np.random.default_rng(2), 3, 80, margin=10)
    h_np = heatmap.corner_heatmaps(uv, 80)
    uv_t = torch.tensor(uv, dtype=torch.float32, requires_grad=True)
    h_t = heatmap_torch.corner_heatmaps(uv_t, 80)
    np.testing.assert_allclose(h_t.detach().numpy(), h_np, atol=1e-5)
    np.testing.assert_allclose(heatmap_torch.decode_topk(h_t).numpy(), heatmap.decode_topk(h_np))
    soft = heatmap_torch.soft_argmax(h_t)
    np.testing.assert_allclose(soft.detach().numpy(), heatmap.decode_soft_argmax(h_np), atol=1e-3)
    soft.sum().backward()  # differentiable end to end
    assert torch.isfinite(uv_t.grad).all()


def test_heatmap_rejects_nan_corners():
    uv = np.zeros((8, 2))
    uv[2, 0] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        heatmap.corner_heatmaps(uv, 32)
