"""Fit panel: fit an annotated simulated scan with live preview and cancel, show the result and the residuals,
approve with a note (stored in the workspace, still there after reopening), use the approved neutral fit as an
Estimate input, and add a subject's approved fits to a database. The shape prior choice: which items are available
and the default, the chosen prior reaching the fit (the open database's, the demo database's), the note when the fit
sets it aside, and the choice stored with the verdict."""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import pytest
from PySide6.QtCore import Qt

from core.annotation import annotation_from_positions
from core.database import FaceDatabase
from core.fitting import FitOptions
from core.synth.generate import default_database_path, generate_database
from core.synth.scan import ScanOptions, synthesize_scan
from core.template import load_template
from tests.gui.conftest import wait_idle
from tests.gui.synthetic_faces import face_database


@pytest.fixture(scope="module")
def simulated():
    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=3, clean=True,
                           options=ScanOptions(target_vertices=30_000))
    return scan, template


def truth_annotation(scan, template):
    """Every landmark at its truth position; each line's control points every few vertices of its truth chain."""
    lines = {}
    for name, line in template.feature_lines.items():
        chain = line.vertex_array()
        count = 10 if line.closed else 8
        picks = np.unique(np.linspace(0, len(chain) - (0 if line.closed else 1), count, endpoint=not line.closed)
                          .astype(int).clip(0, len(chain) - 1))
        lines[name] = scan.truth_vertices[chain[picks]]
    landmarks = {name: scan.landmarks[name] for name in template.landmarks if name in scan.landmarks}
    return annotation_from_positions(scan.mesh, template, landmarks, lines, where="test")


def _annotated(qtbot, window, scan, template, name="F101_neutral.ply"):
    annotate = window.panels["annotate"]
    annotate.open_scan(scan.mesh, name)
    annotate.push(truth_annotation(scan, template), "annotate from the truth")
    assert annotate.annotation.ready_to_fit(template)
    panel = window.panels["fit"]
    window.show_panel("fit")
    qtbot.wait(20)
    return panel


def test_fit_preview_cancel_result_approve_reopen_estimate_database(qtbot, main_window, simulated, tmp_path,
                                                                    database_folder):
    scan, template = simulated
    window = main_window
    assert window.save_workspace_as(tmp_path / "ws")
    panel = _annotated(qtbot, window, scan, template)
    assert panel.subject_edit.text() == "F101" and panel.posture_combo.currentData() == "neutral"
    assert "ready to fit" in panel.input_label.text()

    # cancel: the worker thread stops within a second of the request (at the generator's next yield), nothing kept
    panel.run_fit()
    qtbot.waitUntil(lambda: panel.preview_count >= 2, timeout=30_000)
    job = panel._job
    with qtbot.waitSignal(panel.fit_finished, timeout=60_000) as blocker:
        started, started_cpu = time.monotonic(), time.process_time()
        panel.cancel_fit()
        assert "cancelling" in panel.summary_label.text()
        assert job.wait(60.0), "the fit was still running 60 s after Cancel"
        # the work done after the request, in CPU seconds (this thread only waits): load cannot fail it
        spent = time.process_time() - started_cpu
        stopped = time.monotonic() - started
    print(f"cancel: worker stopped {stopped:.3f} s after the request ({spent:.3f} CPU s)")
    assert spent < 1.0 * (os.cpu_count() or 1), f"{spent:.2f} CPU s of work after Cancel"
    assert blocker.args == ["cancelled"]
    assert panel.review is None and "fit" not in panel.plotter.actors
    assert not panel.approve_button.isEnabled()

    # a full fit: previews move the template's points in place, the result lands on the scan
    frames = []
    panel.preview_shown.connect(lambda: frames.append(np.array(panel._fit_poly.points)))
    with qtbot.waitSignal(panel.fit_finished, timeout=90_000) as blocker:
        panel.run_fit()
        assert panel.cancel_button.isEnabled() and not panel.fit_button.isEnabled()
    assert blocker.args == ["result"], panel.last_error
    assert len(frames) >= 3
    assert max(np.abs(frames[0] - f).max() for f in frames[1:]) > 0.5  # the preview really moved
    review = panel.review
    np.testing.assert_allclose(panel._fit_poly.points, review.result.vertices_in_scan_frame(), atol=1e-4)
    measured = review.measured
    assert len(measured) > 0.8 * scan.mesh.n_vertices
    assert np.median(measured) < 0.05 and np.percentile(measured, 95) < 0.2  # a clean scan of the template itself
    assert panel.histogram_counts.sum() == len(measured)
    assert panel.line_table.rowCount() == len(review.result.report["line_errors_mm"]) + \
        len(review.result.report["landmark_errors_mm"])
    assert "mean" in panel.summary_label.text()
    # the QA verdict, prominent; the summary counts the histogram's population, and what it left out
    qa = review.result.report["qa"]
    assert qa["verdict"] == "pass" and panel.qa_label.isVisible() and "QA: PASS" in panel.qa_label.text()
    assert "#7fd67f" in panel.qa_label.styleSheet()
    assert len(review.folds) == qa["flipped_triangles"] and ("folds" in panel.plotter.actors) == bool(len(review.folds))
    summary = panel.summary_label.text()
    assert f"over {len(measured):,} scan vertices on the skin the fit covers" in summary
    assert f"of {scan.mesh.n_vertices:,}" in summary and "left out:" in summary
    assert sum(review.excluded.values()) + len(measured) == scan.mesh.n_vertices
    assert f"{len(measured):,} scan vertices on the skin the fit covers" in panel.histogram.plotItem.titleLabel.text

    # display toggles, transparency, heat map with its colour bar in mm
    panel.show_fit_check.setChecked(False)
    assert not panel.plotter.actors["fit"].GetVisibility()
    panel.show_fit_check.setChecked(True)
    panel.opacity_slider.setValue(30)
    assert panel.plotter.actors["fit"].GetProperty().GetOpacity() == pytest.approx(0.3)
    panel.colour_combo.setCurrentIndex(panel.colour_combo.findData("residual"))
    assert "scan to fit (mm)" in panel.plotter.scalar_bars
    shown = np.asarray(panel._scan_poly.point_data["residual_mm"])
    np.testing.assert_array_equal(np.isnan(shown), np.isnan(review.residual_mm))
    # over the heat map the fit's outline (its border and holes) stands for it: its surface in front tinted the map
    actors = panel.plotter.actors
    assert not actors["fit"].GetVisibility() and actors["fit_outline"].GetVisibility()
    outline = actors["fit_outline"].GetMapper().GetInput()
    assert 0 < outline.GetNumberOfPoints() < 0.2 * template.n_vertices
    panel.show_fit_check.setChecked(False)
    assert not actors["fit_outline"].GetVisibility()
    panel.show_fit_check.setChecked(True)
    panel.colour_combo.setCurrentIndex(panel.colour_combo.findData("plain"))
    assert "scan to fit (mm)" not in panel.plotter.scalar_bars
    assert actors["fit"].GetVisibility() and not actors["fit_outline"].GetVisibility()

    # approve with a note: stored with its parameters and report
    fit_id = panel.set_verdict("accepted", "clean simulated scan, lines on the truth")
    assert fit_id is not None, panel.last_error
    record = next(f for f in window.workspace.fits() if f.id == fit_id)
    assert record.qa_verdict == "accepted" and record.qa_notes == "clean simulated scan, lines on the truth"
    assert record.parameters["subject"] == "F101" and record.parameters["posture"] == "neutral"
    assert record.parameters["options"]["stiffness"] == list(review.options.stiffness)
    # no demo database in this test's cache and no database open: fitted without a prior, and that is stored
    assert record.parameters["shape_prior"] == {"choice": "none", "database": None, "source": None}
    assert review.result.report["shape_prior"] is None and "No shape prior." in panel.summary_label.text()
    assert record.qa_metrics["surface_distance_mean_mm"] == pytest.approx(
        review.result.report["surface_distance_mean_mm"])

    # reopen the workspace: the verdict and the note are there, and in the panel's list
    folder = window.workspace.folder
    assert window.open_workspace(folder)
    fits = window.workspace.fits()
    assert [(f.id, f.qa_verdict, f.qa_notes) for f in fits] == [
        (fit_id, "accepted", "clean simulated scan, lines on the truth")]
    rows = {panel.fits_table.item(r, 0).text(): (panel.fits_table.item(r, 4).text(),
                                                 panel.fits_table.item(r, 5).text())
            for r in range(panel.fits_table.rowCount())}
    assert rows == {str(fit_id): ("approved", "clean simulated scan, lines on the truth")}

    # the approved neutral fit is an Estimate input
    estimate = window.panels["estimate"]
    assert estimate.kind_combo.findData("fit") >= 0
    estimate.kind_combo.setCurrentIndex(estimate.kind_combo.findData("fit"))
    assert estimate.fit_combo.findData(fit_id) >= 0
    estimate.choose_fit(fit_id)
    qtbot.waitUntil(lambda: window.document.input_mesh is not None, timeout=10_000)
    np.testing.assert_allclose(window.document.input_mesh.vertices, review.result.vertices, atol=1e-3)
    assert estimate.kind_combo.currentData() == "fit"

    # add the subject's approved fits to (a copy of) a database
    target = tmp_path / "db"
    shutil.copytree(database_folder, target)
    before = FaceDatabase.load(target)
    job = panel.add_subject_to_database("F101", target, {"sex": "female", "group": "asian", "age": 33,
                                                         "notes": "simulated"})
    qtbot.waitUntil(lambda: not job.running, timeout=20_000)
    assert job.outcome == "result", panel.last_error
    after = FaceDatabase.load(target)
    assert after.n_shapes == before.n_shapes + 1 and after.postures_of("F101") == ("neutral",)
    assert after.metadata["F101"] == {"sex": "female", "group": "asian", "age": 33, "notes": "simulated"}
    # the fit is already in the template's frame, so removing the head pose moves it little
    assert np.abs(after.shape("F101") - review.result.vertices).max() < 0.5
    assert panel.add_subject_to_database("nobody", target, {}) is None
    assert "no approved fits" in panel.last_error


def test_a_fit_is_never_approved_under_another_scan(qtbot, main_window, simulated, tmp_path):
    """Fit scan A, import scan B: A's fit is no longer shown or approvable (it was approved as fit 1 of scan A with
    B's subject); A's fit, approved before B came, is stored with A's own scan and subject."""
    scan, template = simulated
    window = main_window
    assert window.save_workspace_as(tmp_path / "ws")
    panel = _annotated(qtbot, window, scan, template, name="F101_neutral.ply")
    with qtbot.waitSignal(panel.fit_finished, timeout=120_000) as blocker:
        panel.run_fit()
    assert blocker.args == ["result"], panel.last_error
    assert panel.approve_button.isEnabled()
    fit_id = panel.set_verdict("accepted", "A, approved on A")
    other = synthesize_scan(template.vertices, template, seed=5, clean=True, options=ScanOptions(target_vertices=20_000))
    window.panels["annotate"].open_scan(other.mesh, "M202_open_smile.ply")
    qtbot.waitUntil(lambda: panel.subject_edit.text() == "M202", timeout=30_000)
    assert panel.review is None and not panel.approve_button.isEnabled() and not panel.reject_button.isEnabled()
    assert "fit" not in panel.plotter.actors and "was closed" in panel.summary_label.text()
    assert panel.set_verdict("accepted") is None and "run a fit first" in panel.last_error
    workspace = window.document.workspace or window.workspace
    stored = next(f for f in workspace.fits() if f.id == fit_id)
    assert stored.qa_verdict == "accepted" and len(workspace.fits()) == 1
    assert stored.parameters["subject"] == "F101" and stored.parameters["scan_name"] == "F101_neutral.ply"
    assert workspace.scan(stored.scan_id).name == "F101_neutral.ply"
    # approving was one undo step: undone (while B is open), A's fit is unreviewed again; redone, approved again
    stack = window.document.undo_stack
    assert stack.undoText() == f"approved fit {fit_id}: A, approved on A"
    stack.undo()
    stored = next(f for f in workspace.fits() if f.id == fit_id)
    assert (stored.qa_verdict, stored.qa_notes) == ("unreviewed", "")
    assert panel.fits_table.item(0, 4).text() == "unreviewed"
    stack.redo()
    stored = next(f for f in workspace.fits() if f.id == fit_id)
    assert (stored.qa_verdict, stored.qa_notes) == ("accepted", "A, approved on A")
    assert panel.fits_table.item(0, 4).text() == "approved" and len(workspace.fits()) == 1


def test_fit_without_annotation_is_a_clear_error(qtbot, main_window):
    panel = main_window.panels["fit"]
    panel.run_fit()
    assert panel.last_error and "annotate it first" in panel.last_error
    assert panel._job is None
    assert panel.set_verdict("accepted") is None and "run a fit first" in panel.last_error


def _choose_prior(panel, choice: str) -> None:
    combo = panel.prior_combo
    combo.setCurrentIndex(combo.findData(choice))
    assert panel.prior_choice() == choice


def _item(panel, choice: str):
    """(enabled, tooltip) of a Shape prior item."""
    combo = panel.prior_combo
    index = combo.findData(choice)
    return combo.model().item(index).isEnabled(), combo.itemData(index, Qt.ItemDataRole.ToolTipRole)


def _fit(qtbot, panel) -> dict:
    with qtbot.waitSignal(panel.fit_finished, timeout=120_000) as blocker:
        panel.run_fit()
    assert blocker.args == ["result"], panel.last_error
    return panel.review.result.report


def test_shape_prior_choices_follow_the_open_database_and_the_demo_cache(qtbot, main_window):
    window = main_window
    panel = window.panels["fit"]
    window.show_panel("fit")
    # this test's cache has no demo database, and no database is open: only "none"
    assert panel.prior_choice() == "none"
    enabled, tip = _item(panel, "demo")
    assert not enabled and "not in the cache" in tip
    enabled, tip = _item(panel, "database")
    assert not enabled and "No database is open" in tip
    panel.prior_combo.setCurrentIndex(panel.prior_combo.findData("demo"))  # an unavailable item cannot be chosen
    assert panel.prior_choice() == "none"

    # the demo database appears in the cache (here a small generated one): it becomes the default
    generate_database(4, seed=3).save(default_database_path())
    window.set_database(face_database(3, resolution=20))  # another topology: "the open database" is refused
    wait_idle(qtbot, window)
    assert _item(panel, "demo")[0] and panel.prior_choice() == "demo"
    enabled, tip = _item(panel, "database")
    assert not enabled and "not in the topology" in tip and "400 vertices" in tip

    # a database in the template's topology: available, but not chosen by itself
    database = generate_database(4, seed=3)
    window.set_database(database)
    wait_idle(qtbot, window)
    enabled, tip = _item(panel, "database")
    assert enabled and "36 shapes of 4 subjects" in tip
    assert panel.prior_choice() == "demo"
    _choose_prior(panel, "database")
    request = panel.prior_request()
    assert (request.choice, request.database, request.database_name, request.prior) == (
        "database", database, "(in memory)", None)

    # the chosen database closes: the default is shown; the choice comes back with a database it can use
    window.set_database(face_database(3, resolution=20))
    wait_idle(qtbot, window)
    assert panel.prior_choice() == "demo"
    window.set_database(database)
    wait_idle(qtbot, window)
    assert panel.prior_choice() == "database"


def test_fit_with_the_open_database_then_set_aside_then_the_demo_prior(qtbot, main_window, simulated, tmp_path,
                                                                      monkeypatch):
    import threading

    import core.assist

    built_on_ui_thread = []  # one entry per prior built: whether it was built on the UI thread
    build = core.assist.shape_prior_job

    def recording_build(*args, **kwargs):
        built_on_ui_thread.append(threading.current_thread() is threading.main_thread())
        return (yield from build(*args, **kwargs))

    monkeypatch.setattr(core.assist, "shape_prior_job", recording_build)
    scan, template = simulated
    window = main_window
    assert window.save_workspace_as(tmp_path / "ws")
    database = generate_database(4, seed=3)
    window.set_database(database)
    wait_idle(qtbot, window)
    panel = _annotated(qtbot, window, scan, template)
    _choose_prior(panel, "database")

    # the open database's prior (built in the worker) reaches the fit and is used
    report = _fit(qtbot, panel)
    prior = panel.review.prior
    assert prior is not None and prior.model.n_samples == 36
    assert report["shape_prior"] == prior.source and prior.source.startswith("database (in memory): 4 subjects")
    assert report["shape_prior_residual_mm"] < FitOptions().prior_max_residual_mm and "shape_prior_note" not in report
    summary = panel.summary_label.text()
    assert "Shape prior: the open database (in memory) (36 shapes, 35 components)" in summary
    assert f"{report['shape_prior_residual_mm']:.2f} mm (RMS over the closest 80%)" in summary
    assert np.percentile(panel.review.measured, 95) < 0.2
    assert built_on_ui_thread == [False]
    fit_id = panel.set_verdict("accepted", "with the open database's prior")
    assert fit_id is not None, panel.last_error
    record = next(f for f in window.workspace.fits() if f.id == fit_id)
    assert record.parameters["shape_prior"] == {"choice": "database", "database": "(in memory)",
                                                "source": prior.source}
    assert record.qa_metrics["shape_prior"] == prior.source
    assert record.qa_metrics["shape_prior_residual_mm"] == pytest.approx(report["shape_prior_residual_mm"])

    # a caricature (40 % wider, 20 % shorter) no face of the database is like: the fit sets the prior aside
    centre = template.vertices.mean(axis=0)
    caricature = synthesize_scan(centre + (template.vertices - centre) * [1.4, 0.8, 1.0], template, seed=4,
                                 clean=True, options=ScanOptions(target_vertices=20_000))
    panel = _annotated(qtbot, window, caricature, template, name="F102_neutral.ply")
    assert panel.prior_choice() == "database"
    report = _fit(qtbot, panel)
    assert panel.review.prior is prior and built_on_ui_thread == [False]  # kept while the database is open
    assert report["shape_prior"] is None and report["shape_prior_residual_mm"] > FitOptions().prior_max_residual_mm
    note = report["shape_prior_note"]
    assert note.startswith("not used: the model fit lies")
    summary = panel.summary_label.text()
    assert "the open database (in memory)" in summary and "set aside" in summary and note in summary
    fit_id = panel.set_verdict("rejected", "prior set aside")
    record = next(f for f in window.workspace.fits() if f.id == fit_id)
    assert record.parameters["shape_prior"] == {"choice": "database", "database": "(in memory)",
                                                "source": prior.source}
    assert record.qa_metrics["shape_prior"] is None and record.qa_metrics["shape_prior_note"] == note

    # the demo database (a small generated one in this test's cache): model="auto", resolved in the worker
    generate_database(4, seed=3).save(default_database_path())
    window.set_database(database)  # the items are checked again when a database opens
    wait_idle(qtbot, window)
    panel = _annotated(qtbot, window, scan, template, name="F103_neutral.ply")
    _choose_prior(panel, "demo")
    report = _fit(qtbot, panel)
    assert report["shape_prior"].startswith("demo database ") and report["shape_prior"] == panel.review.prior.source
    assert "Shape prior: demo database (36 shapes, 35 components)" in panel.summary_label.text()
    assert built_on_ui_thread == [False, False]  # the demo prior, built once into the cache, in the worker
    fit_id = panel.set_verdict("accepted")
    record = next(f for f in window.workspace.fits() if f.id == fit_id)
    assert record.parameters["shape_prior"] == {"choice": "demo", "database": None, "source": report["shape_prior"]}


def test_the_histogram_before_the_first_fit_is_an_empty_mm_axis(qtbot, main_window):
    """Before a fit there is nothing to count: the histogram shows 0..colour max mm, no count axis below zero (it ran
    -0.5..0.5 with a flat line at 0), and says so; a fit's residuals bring the counts, losing them the empty state."""
    window = main_window
    window.show_panel("fit")
    panel = window.panels["fit"]
    qtbot.waitUntil(lambda: panel.histogram.isVisible(), timeout=5000)
    qtbot.wait(200)  # painted: pyqtgraph applies its auto range before the first paint
    (x_low, x_high), (y_low, y_high) = panel.histogram.getViewBox().viewRange()
    limit = panel.limit_spin.value()
    assert y_low >= 0.0, "a count axis below zero"
    assert x_low <= 0.0 < limit <= x_high < 1.1 * limit
    assert panel.histogram_message.isVisible() and panel.histogram_message.toPlainText() == "no fit yet"
    assert not panel.histogram_curve.isVisible() and not panel.p95_line.isVisible()
    panel.limit_spin.setValue(2.5)  # the empty axis follows the colour scale
    assert panel.histogram.getViewBox().viewRange()[0][1] == pytest.approx(2.5, rel=0.05)

    measured = np.random.default_rng(0).gamma(2.0, 0.1, size=5000)
    panel._draw_histogram(measured, float(np.percentile(measured, 95)))
    qtbot.wait(50)
    (_x_low, x_high), (y_low, y_high) = panel.histogram.getViewBox().viewRange()
    assert not panel.histogram_message.isVisible() and panel.histogram_curve.isVisible()
    assert panel.histogram_counts.sum() == len(measured)
    assert y_low <= 0.0 and y_high >= panel.histogram_counts.max()  # the counts, autoscaled
    panel._clear_histogram()  # a fit dropped or replaced: empty again
    assert panel.histogram_message.isVisible() and panel.histogram.getViewBox().viewRange()[1][0] >= 0.0


def test_a_scan_imported_in_the_scan_panel_closes_the_fit_of_the_scan_before(qtbot, main_window, simulated,
                                                                               tmp_path):
    """The user's path: fit scan A, then import scan B in the Scan panel (the Annotate panel opens it once it is
    prepared). The Document drops A's fit as B becomes the annotated scan: nothing of A's is left to approve under B,
    and no fit of A can be set on the Document while B is annotated."""
    from core.io import write_mesh
    from gui.document import CurrentFit

    scan, template = simulated
    window = main_window
    panel = _annotated(qtbot, window, scan, template, name="F101_neutral.ply")
    with qtbot.waitSignal(panel.fit_finished, timeout=120_000) as blocker:
        panel.run_fit()
    assert blocker.args == ["result"], panel.last_error
    review = panel.review
    assert window.document.fit.review is review and panel.approve_button.isEnabled()
    other = synthesize_scan(template.vertices, template, seed=5, clean=True, options=ScanOptions(target_vertices=20_000))
    path = tmp_path / "M202_open_smile.ply"
    write_mesh(path, other.mesh)
    drops = []
    window.document.fit_changed.connect(lambda: drops.append(window.document.fit))
    window.panels["scan"].import_scans([path])
    qtbot.waitUntil(lambda: window.document.annotated_scan is not scan.mesh
                    and window.document.annotated_scan is not None, timeout=60_000)
    assert window.document.fit is None and drops == [None]
    assert panel.review is None and not panel.approve_button.isEnabled() and not panel.reject_button.isEnabled()
    assert "fit" not in panel.plotter.actors and "The fit of F101_neutral.ply was closed" in panel.summary_label.text()
    with pytest.raises(ValueError, match="another scan"):
        window.document.set_fit(CurrentFit(review, "F101_neutral.ply"))
