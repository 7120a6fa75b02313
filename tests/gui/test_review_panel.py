"""Review panel: open a batch folder, step through its items (buttons and keys), each drawn as scan + fit + heat map
with its QA verdict; approve one, reject one with a note, undo / redo; after reopening, the table holds the
verdicts. The batch folder is made from core APIs in the layout `omote batch` writes (tests/core/batch_folders.py;
run_batch itself is tested in tests/core/test_batch.py)."""

from __future__ import annotations

import sqlite3

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFileDialog

from core.batch_review import BatchFolder


def _reviews(batch) -> dict:
    with sqlite3.connect(batch / "batch.sqlite") as table:
        return {(s, p): (d, n) for s, p, d, n in table.execute("SELECT subject, posture, decision, note FROM reviews")}


def _open(qtbot, window, batch, monkeypatch):
    panel = window.panels["review"]
    window.show_panel("review")
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", staticmethod(lambda *a, **k: str(batch)))
    with qtbot.waitSignal(panel.item_shown, timeout=60_000):
        panel.open_button.click()
    return panel


def test_step_approve_reject_undo_redo_reopen(qtbot, main_window, batch, monkeypatch):
    panel = _open(qtbot, main_window, batch, monkeypatch)
    document = main_window.document
    assert document.batch.path == batch.resolve()
    assert [item.key for item in panel.listed_items()] == ["s0/neutral", "s1/neutral", "s2/neutral"]
    assert panel.position_label.text() == "1 of 3" and not panel.previous_button.isEnabled()
    # the first item drawn: the scan and the fit in the left viewport, the heat map in the right one
    content = panel.content
    assert content.item.key == "s0/neutral" and content.qa["verdict"] == "pass"
    plotter = panel.mesh_view.plotter
    assert {"scan", "fit"} <= set(plotter.renderers[0].actors) and "heat" in plotter.renderers[1].actors
    values = np.asarray(plotter.renderers[1].actors["heat"].mapper.dataset.point_data["residual_mm"])
    assert np.nanmax(values) > 1.0 and np.nanmedian(values) < 1e-3  # the 2 mm bump on an otherwise exact fit
    assert panel.qa_label.isVisible() and "QA: PASS" in panel.qa_label.text()

    with qtbot.waitSignal(panel.item_shown, timeout=30_000):
        panel.next_button.click()
    assert panel.content.item.key == "s1/neutral" and "QA: CHECK" in panel.qa_label.text()
    assert "surface distance p95 1.20 mm" in panel.qa_label.text()
    # reject s1 with a note, by its key in the view
    panel.note_edit.setText("chin clipped, rescan")
    main_window.activateWindow()
    interactor = plotter.interactor
    interactor.setFocus()
    qtbot.waitUntil(interactor.hasFocus, timeout=5_000)
    qtbot.keyClick(interactor, Qt.Key.Key_R)
    assert _reviews(batch) == {("s1", "neutral"): ("rejected", "chin clipped, rescan")}
    assert panel.review_label.text().startswith("rejected") and "chin clipped" in panel.review_label.text()

    with qtbot.waitSignal(panel.item_shown, timeout=30_000):  # back to s0 by key, approve it
        qtbot.keyClick(interactor, Qt.Key.Key_P)
    assert panel.content.item.key == "s0/neutral" and panel.note_edit.text() == ""
    panel.approve_button.click()
    assert _reviews(batch) == {("s1", "neutral"): ("rejected", "chin clipped, rescan"),
                               ("s0", "neutral"): ("approved", "")}
    stack = document.undo_stack
    assert stack.text(stack.count() - 1) == "approve s0/neutral"
    assert stack.text(stack.count() - 2) == "reject s1/neutral: chin clipped, rescan"

    stack.undo()
    assert _reviews(batch) == {("s1", "neutral"): ("rejected", "chin clipped, rescan")}
    stack.undo()
    assert _reviews(batch) == {}
    assert panel.current_item().key == "s1/neutral"  # undo shows the item it changed
    stack.redo()
    stack.redo()
    assert _reviews(batch) == {("s1", "neutral"): ("rejected", "chin clipped, rescan"),
                               ("s0", "neutral"): ("approved", "")}

    # the failed item: no fit to draw or approve, only a rejection
    with qtbot.waitSignal(panel.item_shown, timeout=30_000):
        panel.step(2)
    assert panel.current_item().key == "s2/neutral" and not panel.approve_button.isEnabled()
    assert "failed: s2.ply: not a PLY file" in panel.summary_label.text()
    assert "fit" not in plotter.renderers[0].actors

    # reopened from disk: the table holds the verdicts
    reopened = {item.key: (item.review_state, item.review.note if item.review else "")
                for item in BatchFolder.open(batch).items()}
    assert reopened == {"s0/neutral": ("approved", ""), "s1/neutral": ("rejected", "chin clipped, rescan"),
                        "s2/neutral": ("unreviewed", "")}


def test_filters_and_the_unreviewed_queue_moves_on(qtbot, main_window, batch, monkeypatch):
    panel = _open(qtbot, main_window, batch, monkeypatch)
    panel.verdict_combo.setCurrentIndex(panel.verdict_combo.findData("check"))
    assert [item.key for item in panel.listed_items()] == ["s1/neutral"]
    panel.verdict_combo.setCurrentIndex(panel.verdict_combo.findData(None))
    panel.review_combo.setCurrentIndex(panel.review_combo.findData("unreviewed"))
    qtbot.waitUntil(lambda: not panel.is_busy(), timeout=30_000)
    assert panel.current_item().key == "s1/neutral"  # the current item stays while it is listed
    with qtbot.waitSignal(panel.item_shown, timeout=30_000):
        panel.approve_button.click()  # s1 leaves the unreviewed queue; the next one is shown
    assert [item.key for item in panel.listed_items()] == ["s0/neutral", "s2/neutral"]
    assert panel.current_item().key == "s2/neutral"
    with qtbot.waitSignal(panel.item_shown, timeout=30_000):
        main_window.document.undo_stack.undo()
    assert panel.current_item().key == "s1/neutral" and len(panel.listed_items()) == 3


def test_a_folder_that_is_not_a_batch_is_refused(qtbot, main_window, tmp_path):
    panel = main_window.panels["review"]
    assert not panel.open_batch(tmp_path)
    assert "not a batch folder" in main_window.last_error[1]
    assert main_window.document.batch is None and panel.listed_items() == []
