"""The main window: the demo opens, screenshots are not blank, workers report progress/cancel/errors, workspaces
save, reopen and recover, unsaved changes are shown and asked about."""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np
import pytest
from PySide6.QtGui import QImage

from core.errors import DatabaseError
from core.progress import Progress
from gui.commands import SetModelParams, SetSelection
from gui.document import ModelParams
from gui.panels import WORKFLOW
from gui.workers import active_jobs, run_job
from tests.gui.conftest import use_fake_demo_generator, wait_idle


def _image_array(path) -> np.ndarray:
    image = QImage(str(path)).convertToFormat(QImage.Format.Format_RGB888)
    assert not image.isNull()
    width, height = image.width(), image.height()
    data = np.frombuffer(image.constBits(), dtype=np.uint8)
    return data.reshape(height, image.bytesPerLine())[:, : 3 * width].reshape(height, width, 3).copy()


@pytest.fixture
def fake_demo_generator(monkeypatch, database_folder):
    use_fake_demo_generator(monkeypatch, database_folder)
    return database_folder


def test_demo_opens_and_its_screenshot_is_not_blank(qtbot, tmp_path, fake_demo_generator):
    from gui.app import run_app

    png = tmp_path / "demo.png"
    code = run_app(argparse.Namespace(command="demo", screenshot=png, size="1300x850", desktop=True))
    assert code == 0
    pixels = _image_array(png)
    assert pixels.shape[:2] == (850, 1300)
    assert pixels.std() > 20  # not one flat colour
    # the 3D view shows a face: many skin-coloured pixels (FACE_COLOUR #d9b99b, shaded)
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    skin = (r > g) & (g > b) & (r - b > 30) & (r > 90)
    assert skin.sum() > 5000
    # the scatter shows coloured points on its dark background
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 500


def test_demo_shows_its_first_use_preparation_from_the_first_paint(qtbot, tmp_path, monkeypatch, capsys,
                                                                   database_folder):
    """The first `omote demo` generates the database: the Database panel says so, with the generator's progress, from
    the first paint on (not "No database open"), and the status bar's job can cancel it."""
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication

    from gui.app import run_app

    go_on = threading.Event()
    seen = {}

    def slow_first_use():
        yield Progress(0.0, "checking the demo database")
        yield Progress(0.4, "preparing the demo database (first use): 75 of 187 subjects")
        go_on.wait(60)
        return database_folder

    use_fake_demo_generator(monkeypatch, database_folder, slow_first_use)
    monkeypatch.setenv("OMOTE_STARTUP_PROBE", "1")

    def look() -> None:
        windows = [w for w in QApplication.topLevelWidgets() if w.objectName() == "omote_main_window"]
        if windows and not go_on.is_set():
            panel = windows[0].panels["database"]
            if "75 of 187" in panel.summary.text():
                seen["summary"] = panel.summary.text()
                seen["bar"] = (panel.loading_bar.isVisible(), panel.loading_bar.value())
                go_on.set()
                return
        QTimer.singleShot(20, look)

    QTimer.singleShot(0, look)
    code = run_app(argparse.Namespace(command="demo", screenshot=tmp_path / "demo.png", size="1200x800"))
    assert code == 0
    assert seen["summary"] == "Preparing the demo database (first use): 75 of 187 subjects…"
    assert seen["bar"] == (True, 360)  # 0.4 of the preparation, which is 0.9 of opening the demo
    events = {}
    for line in capsys.readouterr().out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "omote-startup":
            events[parts[1]] = float(parts[2])
    # the first painted window already showed the preparation (the probe reports it in the same turn)
    assert events["preparing"] - events["first_paint"] < 0.5


def test_a_failed_database_opening_clears_the_preparation(qtbot, main_window, tmp_path):
    panel = main_window.panels["database"]
    main_window.open_database(tmp_path / "no-such-database")
    assert panel.loading_bar.isVisible() and "Opening database no-such-database" in panel.summary.text()
    qtbot.waitUntil(lambda: not main_window.is_busy(), timeout=30_000)
    assert main_window.document.database_loading is None
    assert not panel.loading_bar.isVisible()
    assert panel.summary.text().startswith("No database open")


def test_panels_are_docked_in_workflow_order_and_menus_lead_somewhere(main_window):
    keys = list(main_window.docks)
    assert keys == sorted(keys, key=WORKFLOW.index)
    assert "database" in keys
    # "Import Scan" leads somewhere only when the Scan panel exists; otherwise it is disabled and says why
    assert main_window.import_scan_action.isEnabled() == ("scan" in keys)
    if "scan" not in keys:
        assert "Scan panel" in main_window.import_scan_action.toolTip()
    titles = [main_window.tabs.tabText(i) for i in range(main_window.tabs.count())]
    assert "Database" in titles
    assert titles == [cls_title for key, cls_title in ((k, main_window.docks[k].windowTitle()) for k in keys)
                      if cls_title in titles]
    assert not main_window.export_model_action.isEnabled()


def test_one_row_of_panel_tabs(qtbot, main_window):
    from PySide6.QtWidgets import QTabBar

    main_window.resize(1600, 1000)
    main_window.show()
    qtbot.waitExposed(main_window)
    rows = [bar for bar in main_window.findChildren(QTabBar) if bar.isVisible() and bar.count() > 1
            and {bar.tabText(i) for i in range(bar.count())} >= {"Database", "Estimate"}]
    assert len(rows) == 1 and rows[0] is not main_window.tabs.tabBar()
    rows[0].setCurrentIndex(next(i for i in range(rows[0].count()) if rows[0].tabText(i) == "Estimate"))
    qtbot.waitUntil(lambda: main_window.tabs.currentWidget() is main_window.views["estimate"])  # the view follows


def test_title_shows_unsaved_changes_and_save_clears_them(qtbot, loaded_window, tmp_path):
    doc = loaded_window.document
    doc.mark_saved()
    assert not loaded_window.isWindowModified()
    doc.undo_stack.push(SetModelParams(doc, ModelParams(9)))
    assert loaded_window.isWindowModified() and "[*]" in loaded_window.windowTitle()
    assert loaded_window.save_workspace_as(tmp_path / "ws")
    assert not loaded_window.isWindowModified()
    assert loaded_window.windowTitle().startswith("ws")
    assert loaded_window.export_model_action.isEnabled()


def test_the_demo_is_titled_by_its_database_and_undo_entries_are_whole(qtbot, main_window, database_folder,
                                                                       monkeypatch, tmp_path):
    import shutil

    from PySide6.QtCore import Qt

    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path / "cache"))
    from core.synth.generate import default_database_path

    assert main_window.windowTitle().replace("[*]", "") == "Untitled — Omote"
    shutil.copytree(database_folder, default_database_path())
    use_fake_demo_generator(monkeypatch, default_database_path())
    main_window.open_demo()
    qtbot.waitUntil(lambda: main_window.document.database is not None and not main_window.is_busy(), timeout=60_000)
    assert main_window.windowTitle().replace("[*]", "") == "Demo database — Omote"
    assert main_window.save_workspace_as(tmp_path / "ws")
    assert main_window.windowTitle().replace("[*]", "") == "ws — Demo database — Omote"
    view = main_window.undo_view
    assert view.wordWrap() and view.textElideMode() == Qt.TextElideMode.ElideNone


def test_closing_with_unsaved_changes_asks(qtbot, loaded_window):
    asked = []
    loaded_window.ask_save_changes = lambda: asked.append(1) or "cancel"
    doc = loaded_window.document
    doc.undo_stack.push(SetModelParams(doc, ModelParams(8)))
    assert not loaded_window.close()
    assert asked == [1] and loaded_window.isVisible()
    loaded_window.ask_save_changes = lambda: "discard"


def test_workspace_saves_and_reopens_the_state(qtbot, loaded_window, tmp_path, database_folder):
    from gui.app import MainWindow

    doc = loaded_window.document
    doc.undo_stack.push(SetModelParams(doc, ModelParams(6, "posture:neutral"), merge=False))
    doc.undo_stack.push(SetSelection(doc, ["S002", "S005"]))
    assert loaded_window.save_workspace_as(tmp_path / "ws")
    wait_idle(qtbot, loaded_window)

    other = MainWindow(settings=None, persist=False, autosave=False)
    other.ask_save_changes = lambda: "discard"
    qtbot.addWidget(other)
    try:
        assert other.open_workspace(tmp_path / "ws"), other.last_error
        qtbot.waitUntil(lambda: other.document.model is not None and not other.is_busy(), timeout=30_000)
        assert other.document.database_path == database_folder
        assert other.document.model_params == ModelParams(6, "posture:neutral")
        assert other.document.selected_subjects == ("S002", "S005")
        assert other.document.model.n_samples == 14
        assert not other.document.modified
    finally:
        other.close()


def test_reopening_after_a_crash_restores_the_autosave(qtbot, loaded_window, tmp_path):
    from gui.app import MainWindow

    doc = loaded_window.document
    assert loaded_window.save_workspace_as(tmp_path / "ws")
    doc.undo_stack.push(SetModelParams(doc, ModelParams(4)))
    loaded_window.autosave()
    loaded_window.workspace.abandon()  # the process dies: the session never ends
    loaded_window.workspace = None

    other = MainWindow(settings=None, persist=False, autosave=False)
    other.ask_save_changes = lambda: "discard"
    qtbot.addWidget(other)
    try:
        assert other.open_workspace(tmp_path / "ws")
        qtbot.waitUntil(lambda: other.document.model is not None and not other.is_busy(), timeout=30_000)
        assert other.document.model_params.n_components == 4
        assert other.document.modified  # restored, not yet saved
    finally:
        other.close()


def test_untitled_work_is_recovered_from_the_user_cache(qtbot, loaded_window):
    from gui.app import MainWindow

    doc = loaded_window.document
    doc.undo_stack.push(SetModelParams(doc, ModelParams(5)))
    loaded_window.autosave()
    loaded_window._recovery.abandon()  # crash
    loaded_window._recovery = None

    other = MainWindow(settings=None, persist=False, autosave=False)
    other.ask_save_changes = lambda: "discard"
    qtbot.addWidget(other)
    try:
        other.restore_session()
        qtbot.waitUntil(lambda: other.document.model is not None and not other.is_busy(), timeout=30_000)
        assert other.document.model_params.n_components == 5
    finally:
        other.close()


def test_worker_progress_and_cancel(qtbot, main_window):
    closed = threading.Event()

    def endless():
        try:
            k = 0
            while True:
                k += 1
                time.sleep(0.01)
                yield Progress(min(k / 1000, 0.99), f"step {k}")
        finally:
            closed.set()

    results = []
    job = run_job(main_window, endless, results.append, description="counting")
    qtbot.waitUntil(lambda: main_window.progress.isVisible() and job.last_progress.fraction > 0, timeout=5000)
    assert main_window.progress.label.text().startswith("step")
    with qtbot.waitSignal(job.cancelled, timeout=5000):
        main_window.progress.cancel_button.click()
    assert closed.wait(2) and results == [] and job.outcome == "cancelled"
    assert not active_jobs()


def test_worker_errors_are_shown_and_the_app_keeps_running(qtbot, main_window, caplog):
    def fails_cleanly():
        yield Progress(0.1, "opening")
        raise DatabaseError("/nowhere: not an Omote database (no database.json)")

    def crashes():
        yield Progress(0.1, "working")
        raise ZeroDivisionError("boom")

    job = run_job(main_window, fails_cleanly, lambda result: None, description="opening a database")
    qtbot.waitUntil(lambda: job.outcome is not None, timeout=5000)
    assert main_window.last_error == ("Omote: opening a database", "/nowhere: not an Omote database (no database.json)")
    with caplog.at_level(logging.ERROR, logger="omote.gui"):
        job = run_job(main_window, crashes, lambda result: None, description="crunching")
        qtbot.waitUntil(lambda: job.outcome is not None, timeout=5000)
    assert "Unexpected error while crunching: ZeroDivisionError: boom" in main_window.last_error[1]
    assert "ZeroDivisionError" in caplog.text and "Traceback" in caplog.text
    # still alive: a database opens afterwards
    main_window.open_paths([])  # nothing to open: an error dialog, not a crash
    assert "not a workspace" in main_window.last_error[1]


def test_dropping_a_database_folder_opens_it(qtbot, main_window, database_folder):
    main_window.open_paths([database_folder])
    qtbot.waitUntil(lambda: main_window.document.model is not None and not main_window.is_busy(), timeout=30_000)
    assert main_window.document.database_path == database_folder
    assert ("database", str(database_folder)) in main_window.recent()


def test_bad_size_is_a_clear_error():
    from core.errors import OmoteError
    from gui.app import parse_size

    assert parse_size("1600x1000") == (1600, 1000)
    with pytest.raises(OmoteError, match="must look like 1600x1000"):
        parse_size("big")
