"""core.face_props: the eyes and mouth props sit behind the template's openings and follow the shape."""

import numpy as np
import pytest

from core.face_props import PROP_NAMES, face_props, has_props
from core.synth.generic_mesh import default_generic_mesh
from tests.gui.synthetic_faces import face_template


def test_props_sit_behind_the_openings_and_follow_the_shape():
    template = default_generic_mesh().template
    vertices = template.vertices.copy()
    props = {p.name: p for p in face_props(vertices, template)}
    assert tuple(props) == PROP_NAMES
    assert np.array_equal(vertices, template.vertices)  # input not modified
    for side in ("left", "right"):
        rim = template.vertices[list(template.feature_lines[f"eye_{side}"].vertices)]
        eye, iris = props[f"eye_{side}"], props[f"iris_{side}"]
        # the iris covers the ball's front in the middle of the opening
        theta, phi = np.meshgrid(np.linspace(0, np.pi, 181), np.linspace(0, 2 * np.pi, 361))
        unit = np.column_stack([(np.sin(theta) * np.cos(phi)).ravel(), (np.sin(theta) * np.sin(phi)).ravel(),
                                np.cos(theta).ravel()])
        ball = eye.points(unit)
        middle = ball[np.linalg.norm(ball[:, :2] - rim.mean(0)[:2], axis=1) < 0.5]
        front = middle[np.argmax(middle[:, 2])]
        assert np.linalg.norm(front - iris.centre) < iris.radii[0]
        # the ball behind the lids and the skin around the opening: every vertex in front of its outline is in
        # front of its surface (it came through that skin by up to 4.6 mm)
        local = (vertices - eye.centre) @ eye.axes / eye.radii  # in the unit sphere's frame
        ahead = (local[:, :2] ** 2).sum(axis=1) < 1.0
        ahead &= local[:, 2] > 0  # the face in front of it
        surface = np.sqrt(1.0 - (local[ahead, :2] ** 2).sum(axis=1))
        assert (local[ahead, 2] > surface).all()
        sample = eye.points(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]))
        assert np.allclose(np.linalg.norm((sample - eye.centre) @ eye.axes / eye.radii, axis=1), 1.0)
    mouth = template.vertices[list(template.feature_lines["mouth"].vertices)]
    assert props["mouth_interior"].centre[2] < mouth[:, 2].mean()
    moved = {p.name: p for p in face_props(vertices + [1.0, 2.0, 3.0], template)}
    assert np.allclose(moved["eye_left"].centre, props["eye_left"].centre + [1.0, 2.0, 3.0])


def test_no_props_without_the_feature_lines_and_a_clear_error_for_the_wrong_shape():
    plain = face_template(20)
    assert not has_props(plain) and face_props(plain.vertices, plain) == ()
    template = default_generic_mesh().template
    with pytest.raises(ValueError, match="vertices must be"):
        face_props(template.vertices[:10], template)
