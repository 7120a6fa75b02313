"""The Database panel: scatter click and lasso select subjects, table <-> Document, PCA parameters undo/redo."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import QPointF, Qt

from gui.commands import SetInputSubject, SetSelection
from gui.views.pc_scatter import points_in_polygon
from tests.gui.conftest import on_screen, wait_idle


def _panel(window):
    return window.panels["database"]


def test_model_and_scatter_show_every_shape(loaded_window):
    doc = loaded_window.document
    panel = _panel(loaded_window)
    assert doc.database.n_shapes == 14 * 9
    assert len(panel.scatter.positions) == doc.database.n_shapes
    # the scatter shows PC1/PC2 coefficients of the model of all shapes
    np.testing.assert_allclose(panel.scatter.positions, doc.model_coefficients[:, :2])
    projected = doc.model.project(np.asarray(doc.database.shapes[5], dtype=float))
    np.testing.assert_allclose(doc.model_coefficients[5], projected, atol=1e-6)
    assert panel.table_model.rowCount() == 14
    # legend: one entry per posture
    assert len(panel.scatter.legend.items) == 9
    assert len(panel.variance_bars.opts["height"]) == doc.model.n_components


def test_clicking_a_scatter_point_selects_that_subject_and_shows_the_face(qtbot, loaded_window):
    doc = loaded_window.document
    panel = _panel(loaded_window)
    scatter = panel.scatter
    index = 31  # a point of subject S003 (9 postures per subject, database order)
    subject, posture = doc.database.subjects[index], doc.database.postures[index]
    # find the real point under its scene position and emit the scatter item's own click signal with it
    scene_pos = scatter.view_box.mapViewToScene(QPointF(*scatter.positions[index]))
    points = scatter.scatter.pointsAt(scatter.view_box.mapSceneToView(scene_pos))
    assert index in [int(p.data()) for p in points]
    point = next(p for p in points if int(p.data()) == index)
    with qtbot.waitSignal(doc.selection_changed, timeout=2000):
        scatter.scatter.sigClicked.emit(scatter.scatter, [point], None)
    assert doc.selected_subjects == (subject,)
    # the face follows on the next event-loop turn (the click itself answers without waiting for the 3D render)
    qtbot.waitUntil(lambda: panel.shown_face == (subject, posture), timeout=2000)
    np.testing.assert_allclose(panel.mesh_view.points, doc.database.shapes[index], atol=1e-4)
    # the table follows the Document
    selected = [i.data() for i in panel.table.selectionModel().selectedRows(0)]
    assert selected == [subject]
    # arrows from the neutral to the 8 other postures of the selected subject
    assert len(scatter.arrow_heads) == 8
    # the selection is one undo step
    doc.undo_stack.undo()
    assert doc.selected_subjects == ()
    assert panel.table.selectionModel().selectedRows(0) == []


def test_hover_reports_subject_and_posture(loaded_window):
    panel = _panel(loaded_window)
    scatter = panel.scatter
    scene_pos = scatter.view_box.mapViewToScene(QPointF(*scatter.positions[40]))
    index = scatter.hover_at_scene(scene_pos)
    assert index >= 0
    database = loaded_window.document.database
    assert panel.hover_text.text().startswith(database.subjects[index])
    far = scatter.view_box.mapViewToScene(QPointF(*(scatter.positions.max(axis=0) * 10)))
    assert scatter.hover_at_scene(far) == -1
    assert panel.hover_text.text() == ""


def test_lasso_selects_the_subjects_inside(loaded_window):
    doc = loaded_window.document
    scatter = _panel(loaded_window).scatter
    centre = scatter.positions[0]
    radius = np.linalg.norm(scatter.positions - centre, axis=1)
    r = np.sort(radius)[5] + 1e-9  # the six nearest points
    angles = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    polygon = centre + r * 1.01 * np.column_stack([np.cos(angles), np.sin(angles)])
    inside = scatter.select_polygon(polygon)
    expected = set(np.flatnonzero(points_in_polygon(scatter.positions, polygon)))
    assert set(inside.tolist()) == expected and len(expected) >= 1
    wanted = {doc.database.subjects[i] for i in expected}
    assert set(doc.selected_subjects) == wanted


def test_points_in_polygon():
    square = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], dtype=float)
    points = np.array([[1, 1], [3, 1], [-0.1, 0.5], [1.9, 1.9]])
    assert points_in_polygon(points, square).tolist() == [True, False, False, True]
    assert not points_in_polygon(points, square[:2]).any()


def test_component_count_change_is_undoable(qtbot, loaded_window):
    doc = loaded_window.document
    panel = _panel(loaded_window)
    assert doc.model_params.n_components == 50
    built = doc.model.n_components
    panel.components_spin.setValue(7)
    assert doc.model_params.n_components == 7
    assert doc.modified and loaded_window.isWindowModified()
    wait_idle(qtbot, loaded_window)
    assert doc.model.n_components == 7 and panel.x_combo.count() == 7
    doc.undo_stack.undo()
    assert doc.model_params.n_components == 50
    assert panel.components_spin.value() == 50
    wait_idle(qtbot, loaded_window)
    assert doc.model.n_components == built
    doc.undo_stack.redo()
    assert panel.components_spin.value() == 7 and doc.model_params.n_components == 7
    wait_idle(qtbot, loaded_window)
    assert doc.model.n_components == 7


def test_spin_steps_merge_into_one_undo_step(loaded_window):
    doc = loaded_window.document
    panel = _panel(loaded_window)
    before = doc.undo_stack.count()
    for value in (40, 30, 20):
        panel.components_spin.setValue(value)
    assert doc.undo_stack.count() == before + 1
    doc.undo_stack.undo()
    assert doc.model_params.n_components == 50


def test_shape_selection_builds_a_posture_model(qtbot, loaded_window):
    doc = loaded_window.document
    panel = _panel(loaded_window)
    panel.shapes_combo.setCurrentIndex(panel.shapes_combo.findData("posture:neutral"))
    assert doc.model_params.selection == "posture:neutral"
    wait_idle(qtbot, loaded_window)
    assert doc.model.n_samples == 14
    assert len(panel.scatter.positions) == 14
    assert doc.model_params.n_components <= 13
    doc.undo_stack.undo()
    assert doc.model_params.selection == "all" and panel.shapes_combo.currentData() == "all"


def test_table_filter_and_selection(loaded_window):
    doc = loaded_window.document
    panel = _panel(loaded_window)
    panel.filter_edit.setText("white")
    visible = {panel.proxy.index(r, 0).data() for r in range(panel.proxy.rowCount())}
    assert visible == {s for s, m in doc.database.metadata.items() if m["group"] == "white"}
    panel.filter_edit.clear()
    # sort by age, descending: the oldest subject first
    panel.table.sortByColumn(3, Qt.SortOrder.DescendingOrder)
    assert panel.proxy.index(0, 0).data() == "S013"
    panel.table.selectRow(0)
    assert doc.selected_subjects == ("S013",)


def test_legend_axes_arrows_and_neighbours_read_as_the_paper_figure(qtbot, loaded_window):
    from core.estimate import ExpressionEstimator

    doc = loaded_window.document
    panel = _panel(loaded_window)
    scatter = panel.scatter
    legend = [label.text for _, label in scatter.legend.items]
    assert "wide open" in legend and "wide_open" not in legend  # as the captions write it
    assert scatter.plot.getAxis("bottom").labelText.startswith("PC 1 (mm)")
    assert scatter.plot.getAxis("left").labelText.startswith("PC 2 (mm)")
    doc.undo_stack.push(SetSelection(doc, ["S003"]))
    shafts = {line.opts["pen"].color().name() for line in scatter.arrow_lines}
    assert len(shafts - {"#000000"}) == 8  # each posture's arrow in its own colour (and a dark outline)
    estimator = ExpressionEstimator(doc.database, 10, exclude_subjects=["S004"])
    doc.set_estimate(estimator.estimate(doc.database.shape("S004"), n_neighbours=5))
    box = scatter.neighbour_box
    assert box.isVisible() and box.toPlainText().count("mm)") == 5
    inside = box.mapRectToItem(scatter.view_box, box.boundingRect())
    assert scatter.view_box.boundingRect().contains(inside)  # one box, not clipped by the plot's edges
    doc.set_estimate(None)


def test_colour_by_metadata_changes_the_legend(loaded_window):
    panel = _panel(loaded_window)
    panel.colour_combo.setCurrentIndex(panel.colour_combo.findData("sex"))
    labels = sorted(label.text for _, label in panel.scatter.legend.items)
    assert labels == ["female", "male"]


def test_input_and_neighbours_are_highlighted(loaded_window):
    from core.estimate import ExpressionEstimator

    doc = loaded_window.document
    panel = _panel(loaded_window)
    doc.undo_stack.push(SetInputSubject(doc, "S004"))
    neutral = doc.database.index("S004", "neutral")
    np.testing.assert_allclose(panel.scatter.input_marker.data["x"], [doc.model_coefficients[neutral, 0]])
    estimator = ExpressionEstimator(doc.database, 10, exclude_subjects=["S004"])
    estimate = estimator.estimate(doc.database.shape("S004"), n_neighbours=3)
    doc.set_estimate(estimate)
    sizes = panel.scatter.neighbour_rings.data["size"]
    assert len(sizes) == 3
    assert sizes[0] > sizes[2]  # sized by weight (0.50 vs 0.10 of the paper's weights, rescaled)
    doc.undo_stack.undo()
    assert len(panel.scatter.input_marker.data) == 0


def test_selection_command_round_trip(loaded_window):
    doc = loaded_window.document
    doc.undo_stack.push(SetSelection(doc, ["S001", "S002"]))
    assert len(_panel(loaded_window).scatter.arrow_heads) == 16
    doc.undo_stack.undo()
    assert len(_panel(loaded_window).scatter.arrow_heads) == 0


def test_a_click_in_a_dense_cluster_picks_the_point_under_the_cursor_not_the_topmost(qtbot, loaded_window):
    """Zoomed out, the points overlap; a real mouse click at one point's own pixel selects that point (the one
    nearest the cursor on screen), not the topmost of those under the cursor."""
    from PySide6.QtTest import QTest

    doc = loaded_window.document
    panel = _panel(loaded_window)
    scatter = panel.scatter
    positions = scatter.positions
    low, high = positions.min(axis=0), positions.max(axis=0)
    span = high - low
    scatter.view_box.setRange(xRange=(low[0] - 6 * span[0], high[0] + 6 * span[0]),
                              yRange=(low[1] - 6 * span[1], high[1] + 6 * span[1]), padding=0)
    qtbot.wait(50)
    view = scatter.plot_widget
    pixels = np.array([[q.x(), q.y()] for q in (view.mapFromScene(scatter.view_box.mapViewToScene(QPointF(*p)))
                                                for p in positions)], dtype=float)
    chosen = None
    for k in range(len(positions)):  # a point on its own pixel, under which the topmost point is another one
        nearest = np.argmin(np.hypot(*(pixels - pixels[k]).T))
        under = scatter.scatter.pointsAt(scatter.view_box.mapSceneToView(view.mapToScene(*pixels[k].astype(int))))
        if nearest == k and len(under) > 3 and int(under[0].data()) != k \
                and np.hypot(*(pixels[int(under[0].data())] - pixels[k])) > 0:
            chosen = k
            break
    assert chosen is not None, "no dense cluster to click in"
    subject, posture = doc.database.subjects[chosen], doc.database.postures[chosen]
    with qtbot.waitSignal(doc.selection_changed, timeout=2000):
        QTest.mouseClick(view.viewport(), Qt.MouseButton.LeftButton, pos=view.mapFromScene(
            view.mapToScene(*pixels[chosen].astype(int))))
    assert doc.selected_subjects == (subject,)
    qtbot.waitUntil(lambda: panel.shown_face == (subject, posture), timeout=2000)


def test_the_face_view_frames_the_whole_face(qtbot, loaded_window):
    """The Database panel's 3D view shows the whole face (forehead, chin and both cheeks inside the view)."""
    panel = _panel(loaded_window)
    doc = loaded_window.document
    panel.show_face(doc.database.subjects[0], doc.database.postures[0])  # framed before the view has its size
    loaded_window.show_panel("database")
    qtbot.waitUntil(lambda: panel.mesh_view.plotter.renderer.GetSize()[0] > 100, timeout=5000)
    qtbot.wait(50)
    low, high, size = on_screen(panel.mesh_view, panel.mesh_view.points)  # the face drawn
    assert (low >= 0).all() and (high <= size).all(), "the face is cut off"
    assert ((high - low) / size).max() > 0.6  # and fills the view


def test_the_scatters_axes_keep_their_size_and_hold_their_tick_labels(qtbot):
    """The scatter's axes have fixed sizes (an axis sized to its tick labels resized the plot at the first paint of
    new data, and that paint changed the view again: a cascade of whole-window repaints at start-up), wide enough
    for PC scores of tens of thousands beside the axis title."""
    from PySide6.QtGui import QFontMetrics

    from gui.views.pc_scatter import AXIS_WIDTH, PCScatter

    scatter = PCScatter()
    qtbot.addWidget(scatter)
    scatter.resize(700, 600)
    scatter.show()
    qtbot.waitExposed(scatter)
    left = scatter.plot.getAxis("left")
    metrics = QFontMetrics(left.style["tickFont"] or left.font())
    for scale in (1.0, 45_000.0):
        positions = np.random.default_rng(0).normal(size=(50, 2)) * scale
        scatter.set_points(positions, [str(k) for k in range(50)], ["neutral"] * 50,
                           axis_labels=("PC 1 (mm), 60.0% of the variance", "PC 2 (mm), 15.0% of the variance"))
        scatter.auto_range()
        qtbot.wait(100)
        assert left.width() == AXIS_WIDTH
        low, high = scatter.view_box.viewRange()[1]
        labels = [text for spacing, values in left.tickValues(low, high, left.height())
                  for text in left.tickStrings(values, left.autoSIPrefixScale, spacing)]
        needed = max(metrics.horizontalAdvance(text) for text in labels) + left.style["tickTextOffset"][0] \
            + max(left.style["tickLength"], 0) + left.label.boundingRect().height()
        assert needed < AXIS_WIDTH, (labels, needed)
