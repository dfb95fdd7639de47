"""Mesh parts: the builders make closed, outward-facing surfaces of the volume they describe."""

from __future__ import annotations

import numpy as np

from scenes.mesh_parts import box_points, closed_volume, concatenate, extrude, revolve


def test_extruded_rectangle_encloses_its_prism_volume() -> None:
    rect = np.array([[0.0, 0.0], [0.04, 0.0], [0.04, 0.06], [0.0, 0.06]])
    part = extrude(rect, -0.01, 0.09, axis=2)
    vertices, faces, uv = concatenate([part])
    assert faces.dtype == np.int32 and uv.dtype == np.float32
    assert np.isclose(closed_volume(vertices, faces), 0.04 * 0.06 * 0.10, rtol=1e-12)
    corners = box_points((0.0, 0.04), (0.0, 0.06), (-0.01, 0.09))
    assert {tuple(p) for p in vertices} == {tuple(p) for p in corners}


def test_revolved_rectangle_encloses_the_prism_on_its_polygon() -> None:
    r, h, n = 0.03, 0.1, 48  # revolve uses 48 columns: a regular 48-gon in section
    part = revolve(np.array([(0.0, 0.0), (r, 0.0), (r, h), (0.0, h)]))
    area = 0.5 * n * r**2 * np.sin(2 * np.pi / n)
    vertices, faces, _ = concatenate([part])
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert signed > 0  # faces turned outward
    assert np.isclose(closed_volume(vertices, faces), area * h, rtol=1e-9)
    assert (part.uv >= 0).all() and (part.uv <= 1).all()
