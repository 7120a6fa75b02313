"""The eyes and mouth are not see-through: the props (gui.views.face_props) are drawn behind the openings."""

import numpy as np
import pytest

from core.database import POSTURES
from core.synth.generic_mesh import default_generic_mesh
from gui.views.expression_grid import ExpressionGrid
from tests.gui.conftest import display_point

pytestmark = pytest.mark.gui


def _display_point(renderer, point) -> tuple[int, int]:
    x, y = display_point(renderer, point)
    return round(x), round(y)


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


def test_textures_are_interpolated_not_blocky(qtbot):
    """A 2x2 checker texture stretched over the whole view: interpolated, the middle is a blend, not a block."""
    import pyvista as pv

    from gui.views.mesh_view import smooth_texture

    checker = np.zeros((2, 2, 3), dtype=np.uint8)
    checker[0, 0] = checker[1, 1] = 255
    texture = smooth_texture(checker)
    plotter = pv.Plotter(off_screen=True, window_size=(200, 200))
    try:
        plotter.add_mesh(pv.Plane(i_size=1, j_size=1).texture_map_to_plane(), texture=texture, lighting=False)
        plotter.view_xy()
        plotter.camera.zoom(1.4)
        image = plotter.screenshot(return_img=True)
        middle_row = image[100, 20:180, 0].astype(int)
        assert ((middle_row > 40) & (middle_row < 215)).sum() > 60  # a gradient across, not two flat blocks
        assert texture.interpolate and texture.mipmap
    finally:
        plotter.close()


def test_the_grid_draws_an_input_texture_interpolated(qtbot):
    template = default_generic_mesh().template
    grid = ExpressionGrid(lod=False, fxaa=False)
    qtbot.addWidget(grid)
    try:
        grid.set_shapes({p: template.vertices for p in POSTURES}, template.faces, render=False)
        uv = np.column_stack([template.vertices[:, 0], template.vertices[:, 1]])
        grid.set_texture((uv - uv.min(0)) / np.ptp(uv, axis=0), np.full((8, 8, 3), 128, dtype=np.uint8))
        grid.set_colouring("texture", render=False)
        assert grid._actors[0].texture is not None and grid._actors[0].texture.interpolate
    finally:
        grid.close_plotter()


def test_the_eyeballs_show_only_through_the_eye_openings(qtbot):
    """Seen from the front, the white of the eyes lies inside the openings (the lids' outlines on screen): the
    eyeballs sit behind the lids and the skin around them (they came through the skin by up to 4.6 mm around the
    template's openings and showed as white bulges larger than the eyes)."""
    from matplotlib.path import Path as PolygonPath
    from scipy.ndimage import binary_dilation

    from gui.views.mesh_view import MeshView

    template = default_generic_mesh().template
    view = MeshView()
    qtbot.addWidget(view)
    view.resize(700, 800)
    view.show()
    qtbot.waitExposed(view)
    try:
        view.show_mesh(template.vertices, template.faces, template=template)
        view.look("front")
        image = np.asarray(view.plotter.screenshot(return_img=True)).astype(int)
        height, width = image.shape[:2]
        renderer = view.plotter.renderer
        openings = np.zeros((height, width), dtype=bool)
        rows, columns = np.mgrid[0:height, 0:width]
        pixels = np.column_stack([columns.ravel(), rows.ravel()])
        for side in ("left", "right"):
            rim = template.vertices[list(template.feature_lines[f"eye_{side}"].vertices)]
            outline = []
            for point in rim:
                x, y = _display_point(renderer, point)
                outline.append((x, height - 1 - y))
            openings |= PolygonPath(np.array(outline)).contains_points(pixels).reshape(height, width)
        white = (image.min(axis=2) > 150) & (np.ptp(image, axis=2) < 30)  # the sclera, not the skin (#d9b99b)
        inside = white & openings
        around = binary_dilation(openings, iterations=25) & ~binary_dilation(openings, iterations=2)  # not the teeth
        outside = white & around
        assert inside.sum() > 200  # the eyes are drawn
        assert outside.sum() < 0.02 * inside.sum(), f"{outside.sum()} white pixels outside the openings"
    finally:
        view.close()
