"""The Estimate panel under Xvfb: a held-out subject or a mesh file in, nine faces in one 3x3 grid, exports."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("pytestqt")
pytestmark = pytest.mark.gui

from core.database import POSTURES  # noqa: E402
from core.io import read_mesh, write_mesh  # noqa: E402
from core.mesh import Mesh  # noqa: E402
from core.pca import ShapeSet  # noqa: E402
from tests.gui.synthetic_faces import face_database  # noqa: E402


@pytest.fixture(scope="module")
def database():
    return face_database(n_subjects=10, resolution=40, seed=1)


@pytest.fixture
def panel(qtbot, database):
    from PySide6.QtWidgets import QHBoxLayout, QWidget

    from gui.document import Document
    from gui.panels.estimate import EstimatePanel

    document = Document()
    document.set_database(database, None, ShapeSet(database.shapes))
    panel = EstimatePanel(document, None)
    window = QWidget()
    layout = QHBoxLayout(window)
    layout.addWidget(panel)
    layout.addWidget(panel.view(), 1)
    window.resize(1200, 700)
    qtbot.addWidget(window)
    window.show()
    yield panel
    from gui.workers import active_jobs

    qtbot.waitUntil(lambda: not active_jobs(), timeout=60_000)  # no job of this test outlives it
    panel.close_views()
    assert panel.grid.closed and (not panel.grid.has_plotter or panel.grid.plotter._closed)


def _run(qtbot, panel, subject="S002"):
    panel.choose_subject(subject)
    qtbot.waitUntil(lambda: panel.document.estimate is not None and not panel.is_busy(), timeout=30000)
    return panel.document.estimate


def test_estimate_puts_nine_template_sized_meshes_in_the_grid(qtbot, panel, database):
    estimate = _run(qtbot, panel)
    meshes = panel.grid.meshes()
    assert len(meshes) == 9
    assert all(mesh.n_points == database.n_vertices for mesh in meshes)
    assert panel.grid.postures == POSTURES
    assert [panel.grid._labels[k].GetText(2) for k in (0, 8)] == ["neutral (input)", "est. closed smile"]
    # the input is shown as given (not its reconstruction in the model), then the estimates
    assert np.allclose(meshes[0].points, database.shape("S002", "neutral"), atol=1e-4)
    assert not np.allclose(estimate.shapes["neutral"], database.shape("S002", "neutral"), atol=1e-2)
    for posture, mesh in list(zip(panel.grid.postures, meshes))[1:]:
        assert np.allclose(mesh.points, estimate.shapes[posture], atol=1e-4)
    assert panel.neighbour_table.horizontalHeaderItem(1).text() == "distance (mm)"
    # the held-out subject is neither in the model nor among its own neighbours
    assert "S002" not in {n.subject for n in estimate.neighbours}
    table = panel.neighbour_table
    assert table.rowCount() == 5
    assert [table.item(r, 0).text() for r in range(5)] == [n.subject for n in estimate.neighbours]
    assert sum(float(table.item(r, 2).text()) for r in range(5)) == pytest.approx(1.0, abs=2e-3)


def test_changing_an_option_reruns_and_is_undoable(qtbot, panel):
    _run(qtbot, panel)
    panel.neighbours_spin.setValue(3)
    qtbot.waitUntil(lambda: len(panel.document.estimate.neighbours) == 3 and not panel.is_busy(), timeout=30000)
    assert panel.neighbour_table.rowCount() == 3
    panel.document.undo_stack.undo()
    qtbot.waitUntil(lambda: len(panel.document.estimate.neighbours) == 5 and not panel.is_busy(), timeout=30000)
    assert panel.neighbours_spin.value() == 5


def test_bad_options_show_the_error_and_clear_the_estimate(qtbot, panel):
    _run(qtbot, panel)
    panel.neighbours_spin.setValue(7)  # the paper's weights are defined for 5 neighbours at most
    qtbot.waitUntil(lambda: panel.document.estimate is None and not panel.is_busy(), timeout=30000)
    assert "paper's weights" in panel.status.text()


def test_displacement_and_error_colourings_share_one_range(qtbot, panel, database):
    estimate = _run(qtbot, panel)
    panel.colour_combo.setCurrentIndex(panel.colour_combo.findData("displacement"))
    values = panel.colour_values()
    assert np.allclose(values["neutral"], 0)
    highest = max(v.max() for v in values.values())
    assert panel.grid.colour_range == pytest.approx((0.0, highest))
    assert not panel.grid.colour_bar.isHidden()
    assert panel.grid.colour_bar.title.text() == "displacement from neutral (mm)"
    qtbot.waitUntil(lambda: panel.grid.colour_bar.isVisible())
    bar, grid = panel.grid.colour_bar.geometry(), panel.grid.plotter.geometry()
    assert bar.left() >= grid.right() and bar.height() > grid.height() / 2  # one bar, beside the 3x3 grid
    assert panel.grid.colour_bar.tick_labels()[0] == f"{highest:.1f}"
    assert np.allclose(panel.grid.meshes()[4].point_data["scalars"], values["wide_open"], atol=1e-4)
    panel.colour_combo.setCurrentIndex(panel.colour_combo.findData("error"))
    errors = panel.colour_values()
    assert np.allclose(errors["neutral"], 0)  # the input is its own truth
    assert panel.grid.colour_bar.title.text() == "error against the true posture (mm)"
    true_open = database.shape("S002", "wide_open")
    assert np.allclose(errors["wide_open"], np.linalg.norm(estimate.shapes["wide_open"] - true_open, axis=1))
    panel.colour_combo.setCurrentIndex(panel.colour_combo.findData("plain"))
    assert panel.grid.colour_bar.isHidden()


def test_estimate_and_truth_are_labelled_side_by_side(qtbot, panel):
    _run(qtbot, panel)
    assert panel.grid._reference_labels[4].GetText(3) == ""
    panel.truth_check.setChecked(True)
    qtbot.waitUntil(lambda: panel.grid._reference_labels[4].GetText(3) == "true wide open")
    assert panel.grid._labels[4].GetText(2) == "est. wide open"
    panel.truth_check.setChecked(False)
    qtbot.waitUntil(lambda: panel.grid._reference_labels[4].GetText(3) == "")


def test_exported_meshes_load_back_and_the_contact_sheet_is_not_blank(qtbot, panel, database, tmp_path):
    estimate = _run(qtbot, panel)
    for suffix in (".ply", ".obj"):
        paths = panel.export_meshes(tmp_path / suffix[1:], suffix)
        assert len(paths) == 9
        for path in paths:
            posture = path.stem.split("_", 1)[1]
            mesh = read_mesh(path)
            assert mesh.n_vertices == database.n_vertices
            assert np.array_equal(mesh.faces, database.faces)
            assert np.allclose(mesh.vertices, estimate.shapes[posture], atol=1e-3)
    sheet = panel.export_sheet(tmp_path / "sheet.png")
    image = np.asarray(Image.open(sheet).convert("RGB")).astype(float)
    assert image.shape[0] > 300 and image.shape[1] > 400
    background = np.all(image > 245, axis=2)
    assert 0.1 < 1 - background.mean() < 0.9  # faces cover part of the sheet, not none and not all
    assert image.std() > 20


def test_a_mesh_file_input_is_not_held_out_and_has_no_true_postures(qtbot, panel, database, tmp_path):
    path = write_mesh(tmp_path / "someone.ply", Mesh(database.shape("S002"), database.faces))
    panel.open_mesh(path)
    qtbot.waitUntil(lambda: panel.document.input_mesh is not None, timeout=10000)
    qtbot.waitUntil(lambda: panel.document.estimate is not None and not panel.is_busy(), timeout=30000)
    assert panel.document.input_subject is None
    assert panel.kind_combo.currentData() == "file"
    assert panel.document.estimate.neighbours[0].subject == "S002"  # its own scans are in the database
    error_item = panel.colour_combo.model().item(panel.colour_combo.findData("error"))
    assert not error_item.isEnabled() and not panel.truth_check.isEnabled()
    # back to a subject: the file input goes away in the same undo step
    panel.choose_subject("S004")
    qtbot.waitUntil(lambda: panel.document.input_subject == "S004" and panel.document.input_mesh is None)


def test_a_mesh_in_another_topology_is_refused(qtbot, panel, tmp_path, monkeypatch):
    from gui.panels import estimate_inputs as estimate_module  # open_mesh lives there

    reported = []
    monkeypatch.setattr(estimate_module, "report_error", lambda parent, title, error: reported.append(str(error)))
    other = face_database(n_subjects=1, resolution=10)
    path = write_mesh(tmp_path / "small.ply", Mesh(other.shape("S000"), other.faces))
    panel.open_mesh(path)
    qtbot.waitUntil(lambda: bool(reported), timeout=10000)
    assert "topology" in reported[0]
    assert panel.document.input_mesh is None


def test_the_grid_turns_fxaa_back_on_after_a_drag_only_where_it_uses_fxaa(qtbot):
    """A drag turns the grid's FXAA off and its end back on; where enable_fxaa left it off (software OpenGL: its
    pass cost more than the frame) the end of a drag must not switch it on."""
    from gui.views.expression_grid import ExpressionGrid
    from gui.views.mesh_view import software_gl

    grid = ExpressionGrid()
    qtbot.addWidget(grid)
    grid.resize(600, 600)
    grid.show()
    renderers = grid.plotter.renderers
    grid.set_interacting(True)
    assert not any(renderer.GetUseFXAA() for renderer in renderers)
    grid.set_interacting(False)
    assert all(bool(renderer.GetUseFXAA()) != software_gl() for renderer in renderers)
    grid.close_plotter()
