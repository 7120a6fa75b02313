"""core.facing.view_axes: the camera axes that show a scan's face from the front, in any pose."""

from __future__ import annotations

import numpy as np

from core.facing import view_axes
from core.mesh import Mesh
from core.template import load_template


def _rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_a_face_looking_along_z_is_seen_along_z():
    template = load_template("default")
    toward, up = view_axes(Mesh(template.vertices, template.faces))
    np.testing.assert_allclose(toward, [0, 0, 1])
    np.testing.assert_allclose(up, [0, 1, 0])


def test_a_turned_face_is_seen_from_its_front():
    template = load_template("default")
    rotation = _rotation_y(70)
    vertices = np.asarray(template.vertices) @ rotation.T + [30.0, -10.0, 400.0]
    before = vertices.copy()
    toward, up = view_axes(Mesh(vertices, template.faces))
    expected = rotation @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(toward @ expected, -1, 1))) < 20
    assert abs(toward @ up) < 1e-9 and up[1] > 0.9  # up stays the file's +y, perpendicular to the view
    np.testing.assert_array_equal(vertices, before)


def test_no_axes_for_a_point_cloud_or_a_scan_of_many_pieces():
    template = load_template("default")
    mesh = Mesh(template.vertices, template.faces)
    assert view_axes(mesh, n_pieces=3) is None
    cloud = Mesh(np.asarray(template.vertices), np.zeros((0, 3), dtype=np.int64))
    assert view_axes(cloud) is None
