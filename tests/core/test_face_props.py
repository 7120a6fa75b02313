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
        eye = props[f"eye_{side}"]
        assert np.allclose(eye.centre[:2], rim.mean(0)[:2])
        assert eye.centre[2] + eye.radii[2] < rim[:, 2].max() + 2.0  # behind the lids, not through them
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
