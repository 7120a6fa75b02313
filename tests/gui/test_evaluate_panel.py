"""The Evaluate panel under Xvfb: run with progress, tables and plots, and a subject's held-out estimate."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pytestqt")
pytestmark = pytest.mark.gui


def run_evaluation(qtbot, window, methods=("paper", "paper+detail", "mean-delta", "ridge")):
    panel = window.panels["evaluate"]
    for i in range(panel.methods.count()):
        item = panel.methods.item(i)
        from PySide6.QtCore import Qt

        item.setCheckState(Qt.CheckState.Checked if item.text() in methods else Qt.CheckState.Unchecked)
    panel.components.setValue(10)
    panel.component_sweep.setText("5,10")
    panel.neighbour_sweep.setText("1,5")
    with qtbot.waitSignal(panel.evaluation_finished, timeout=60_000):
        panel.run_button.click()
    return panel


def test_evaluation_fills_tables_and_plots(qtbot, loaded_window):
    panel = run_evaluation(qtbot, loaded_window)
    report = panel.report
    assert report is not None and set(report.methods) == {"paper", "paper+detail", "mean-delta", "ridge"}
    assert panel.summary_table.rowCount() == 4
    best = panel.summary_table.item(0, 0).text()
    assert best == min(report.methods, key=lambda m: report.methods[m]["overall"].mean_mm)
    assert panel.posture_table.columnCount() == 1 + len(report.settings["postures"])
    assert panel.subject_table.rowCount() == report.settings["subjects"]
    assert len(panel.posture_plot.getPlotItem().items) >= 4
    assert "best" in panel.status.text()


def test_clicking_a_subject_opens_the_same_held_out_estimate(qtbot, loaded_window):
    window = loaded_window
    panel = run_evaluation(qtbot, window)
    panel.subject_method.setCurrentIndex(panel.subject_method.findText("paper"))
    row = next(r for r in range(panel.subject_table.rowCount()) if panel.subject_table.item(r, 0).text() == "S003")
    before = (window.document.input_subject, window.document.estimate_params)
    estimate_panel = window.panels["estimate"]
    with qtbot.waitSignal(estimate_panel.estimate_finished, timeout=30_000):
        panel.subject_table.cellClicked.emit(row, 0)
    qtbot.waitUntil(lambda: not estimate_panel.is_busy(), timeout=30_000)
    assert window.document.input_subject == "S003"
    estimate = window.document.estimate
    params = window.document.estimate_params
    assert (params.n_components, params.n_neighbours, params.weights, params.keep_detail) == (10, 5, "paper", False)
    database = window.document.database
    region = database.template.region("face")
    for posture, expected in panel.report.subject_errors["paper"]["S003"].items():
        error = np.linalg.norm(estimate.shapes[posture] - database.shape("S003", posture), axis=1)[region].mean()
        assert error == pytest.approx(expected, rel=1e-5)
    # one undo step takes the whole "open" back
    window.document.undo_stack.undo()
    assert (window.document.input_subject, window.document.estimate_params) == before


def test_cancel_stops_the_evaluation(qtbot, loaded_window):
    panel = loaded_window.panels["evaluate"]
    panel.components.setValue(10)
    panel.component_sweep.setText("5,10")
    panel.neighbour_sweep.setText("1,5")
    with qtbot.waitSignal(panel.evaluation_finished, timeout=60_000):
        panel.run_button.click()
        panel.cancel()
    assert panel.report is None
    assert "cancelled" in panel.status.text()
    assert panel.run_button.isEnabled()


def test_plots_titles_and_methods_fit_in_the_window(qtbot, loaded_window):
    from PySide6.QtCore import QPoint, QRect

    window = loaded_window
    window.resize(1600, 1000)
    window.show_panel("evaluate")
    panel = window.panels["evaluate"]
    qtbot.waitUntil(lambda: panel.neighbour_plot.isVisible())
    shown = QRect(QPoint(0, 0), window.size())
    for plot in (panel.posture_plot, panel.component_plot, panel.neighbour_plot):
        corner = plot.mapTo(window, QPoint(0, 0))
        assert shown.contains(QRect(corner, plot.size())), plot.getPlotItem().titleLabel.text
        title = plot.getPlotItem().titleLabel
        assert title.item.boundingRect().width() <= plot.width()  # the whole title, not cut
    methods = panel.methods
    assert methods.verticalScrollBar().maximum() == 0  # every method in view
    last = methods.visualItemRect(methods.item(methods.count() - 1))
    assert methods.viewport().rect().contains(last)


def test_the_sweep_defaults_fit_the_open_database(loaded_window):
    """A 14-subject database has 13 neighbours for a held-out subject: the default sweep (up to 20) is cut, and the
    panel says so (the run failed with its own defaults before)."""
    panel = loaded_window.panels["evaluate"]
    sweep = [int(x) for x in panel.neighbour_sweep.text().split(",")]
    assert sweep and max(sweep) <= len(loaded_window.document.database.subject_ids) - 1
    assert "Default neighbours sweep" in panel.status.text()
