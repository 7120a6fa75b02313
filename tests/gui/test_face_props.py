"""The eyes and mouth are not see-through: the props (gui.views.face_props) are drawn behind the openings."""

import numpy as np
import pytest

from core.database import POSTURES
from core.synth.generic_mesh import default_generic_mesh
from gui.views.expression_grid import ExpressionGrid

pytestmark = pytest.mark.gui


def _display_point(renderer, point) -> tuple[int, int]:
    renderer.SetWorldPoint(*point, 1.0)
    renderer.WorldToDisplay()
    x, y, _ = renderer.GetDisplayPoint()
    return int(round(x)), int(round(y))


def test_grid_draws_eyeballs_and_mouth_interior_behind_the_holes(qtbot):
    template = default_generic_mesh().template
    grid = ExpressionGrid(lod=False, fxaa=False)
    qtbot.addWidget(grid)
    grid.resize(900, 900)
    grid.show()
    qtbot.waitExposed(grid)
    try:
        shapes = {p: template.vertices for p in POSTURES}
        grid.set_shapes(shapes, template.faces)  # no template: the holes show the white background
        renderer = grid.plotter.renderers[0]
        eye = template.vertices[list(template.feature_lines["eye_left"].vertices)].mean(0)
        image = grid.screenshot()
        x, y = _display_point(renderer, eye)
        assert image[image.shape[0] - 1 - y, x].min() > 240  # white: a see-through hole
        grid.set_shapes(shapes, template.faces, template=template)
        image = grid.screenshot()
        x, y = _display_point(renderer, eye)
        pixel = image[image.shape[0] - 1 - y, x].astype(int)
        assert pixel.max() < 140  # the iris, dark, where the hole was
        mouth = template.vertices[list(template.feature_lines["mouth"].vertices)].mean(0)
        x, y = _display_point(renderer, mouth)
        assert image[image.shape[0] - 1 - y, x].min() < 235  # teeth or the dark interior, not the background
    finally:
        grid.close_plotter()
