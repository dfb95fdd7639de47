"""ObjectViewRenderer with any pinhole intrinsics K: what it draws is where K projects the
object (fx != fy, the principal point off the centre), and a K of fovy's draws fovy's image."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geometry import make_T, project
from scenes.procedural import make_object
from sim.camera import intrinsics_from_fovy
from sim.exceptions import InvalidValueError
from sim.object_view import ObjectViewRenderer

W, H = 320, 240
ASSET = make_object("box", 3, textured=False)
POSES = [
    make_T(Rotation.from_euler("xyz", a, degrees=True).as_matrix(), t)
    for a, t in (((20, 30, 10), (0.02, -0.01, 0.45)), ((-50, 10, 75), (-0.04, 0.03, 0.6)))
]


@pytest.mark.parametrize(
    "K",
    [
        [[300.0, 0, 140.0], [0, 260.0, 131.5], [0, 0, 1]],  # fx != fy, principal point off
        [[250.0, 0, 171.3], [0, 330.0, 101.7], [0, 0, 1]],
    ],
)
def test_the_object_is_drawn_where_k_projects_it(K):
    K = np.asarray(K)
    pts = ASSET.model_points
    with ObjectViewRenderer(ASSET, W, H, K=K, multisamples=0) as r:
        for T in POSES:
            v = r.render(T)
            np.testing.assert_array_equal(v.K, K)
            uv = project(K, T, pts)
            ys, xs = np.nonzero(v.mask)
            # the silhouette's box is the projected vertices' box, to a pixel and a half (a
            # pixel is drawn where its centre is inside: a sharp corner may miss one)
            assert abs(xs.min() - uv[:, 0].min()) < 1.5 and abs(xs.max() - uv[:, 0].max()) < 1.5
            assert abs(ys.min() - uv[:, 1].min()) < 1.5 and abs(ys.max() - uv[:, 1].max()) < 1.5
            # and the depth at the silhouette's pixels is the model's (box corners' range)
            z = (pts @ T[:3, :3].T + T[:3, 3])[:, 2]
            d = v.depth[v.mask]
            assert d.min() >= z.min() - 1e-3 and d.max() <= z.max() + 1e-3


def test_a_k_of_fovy_s_draws_fovy_s_image():
    K = intrinsics_from_fovy(42.0, W, H)
    with ObjectViewRenderer(ASSET, W, H, 42.0, multisamples=0) as a:
        with ObjectViewRenderer(ASSET, W, H, K=K, multisamples=0) as b:
            for T in POSES:
                va, vb = a.render(T), b.render(T)
                assert (va.mask != vb.mask).sum() <= 0.002 * va.mask.sum()
                both = va.mask & vb.mask
                assert np.abs(va.depth[both] - vb.depth[both]).max() < 1e-4


def test_a_k_that_is_no_pinhole_camera_is_refused():
    with pytest.raises(InvalidValueError, match="pinhole"):
        ObjectViewRenderer(ASSET, W, H, K=np.eye(3) * [1, 1, 2])
    with pytest.raises(InvalidValueError, match="pinhole"):
        ObjectViewRenderer(ASSET, W, H, K=[[300.0, 5.0, 160], [0, 300, 120], [0, 0, 1]])
