"""The desktop app: QApplication, the main window (menus, docks, central views, status bar), and ``run_app``.

Window layout (see gui/panels/__init__.py): every registered panel is a dock (its controls) on the left, the docks
tabbed together in workflow order; a panel's big view (if any) is a tab of the central QTabWidget with the same
title. Raising a dock shows its view and vice versa. The status bar holds the running job's progress and Cancel.

Who computes what: the window owns the derived state of the Document. Opening a database runs one worker (load +
ShapeSet); a change of the model parameters (or a new ShapeSet) schedules a model build in a worker (debounced, the
previous build cancelled); results are handed to the Document, whose signals update the views.

Startup: ``MainWindow(first_panel="database")`` (what ``omote demo`` does) builds only that panel before the window is
shown; ``build_remaining_panels()`` builds the others one per event-loop turn after the first paint (importing the
3D views' pyvistaqt/VTK stack costs seconds), and results that need every panel wait for them (``after_panels``).
With ``OMOTE_STARTUP_PROBE=1`` the app prints ``omote-startup <event> <time.time()>`` on stdout for ``first_paint``
(the window's first paint is flushed), ``preparing`` (a painted window shows a database being opened or prepared),
``panels`` (every panel built) and ``model`` (the PCA model is built);
``OMOTE_STARTUP_PROBE=exit`` also quits once the model is ready (benchmarks/gui_latency.py). The probe also reports the UI
thread's stalls (``omote-stall``, from a 10 ms heartbeat timer; see ``_install_startup_probe``).

Panels never reach into the window: they read the Document and push commands; the window provides what they ask
the Document for (``recovery_workspace_factory``, ``view_requested``, ``database_requested``). The jobs it runs
are core.jobs generators.

Workspaces (core.workspace): File > Save writes the Document's state into the workspace's SQLite index; an autosave
timer writes a snapshot (into the open workspace, or into a recovery workspace in the user cache for untitled
work); reopening after a crash restores the snapshot. Layout, recent files and the last workspace are kept in
QSettings.
"""

from __future__ import annotations

import logging
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np
from PySide6.QtCore import QByteArray, QEventLoop, QPoint, QRect, QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QImage, QKeySequence, QPainter, QShortcut
from PySide6.QtWidgets import (
    QApplication,
    QDockWidget,
    QFileDialog,
    QMainWindow,
    QMessageBox,
    QTabWidget,
    QUndoView,
    QWidget,
)

from core.errors import OmoteError
from core.jobs import build_model_job, demo_database_job, load_database_job, read_mesh_job
from core.progress import Progress
from gui.document import Document
from gui.panels import WORKFLOW, panel_class, registered_panels
from gui.workers import JobProgress, active_jobs, report_error, run_job, set_default_progress, shutdown

log = logging.getLogger("omote.gui")

APP_NAME = "Omote"
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".vtk", ".vtp", ".gltf", ".glb", ".wrl")
AUTOSAVE_INTERVAL_MS = 30_000
MAX_RECENT = 8
HEARTBEAT_MS = 10  # the start-up probe's heartbeat (see _install_startup_probe)
STALL_REPORT_MS = 20  # gaps between heartbeats longer than this are stalls of the UI thread
STALL_SETTLE_MS = 500  # after the model: the views' redraw still counts


PRELOAD_MODULES = ("core.database", "core.io", "core.pca", "core.synth.generate", "vtk", "pyvista", "pyvistaqt",
                   "pyqtgraph")


def preload() -> None:
    """Import what the panels and the database jobs need and load the default template (a worker job, one at a
    time: imports hold the GIL only in short slices, so the UI thread keeps running; on the UI thread the same work
    stalled it for ~4 s at start-up)."""
    import importlib

    from gui.templates import default_template

    for name in PRELOAD_MODULES:
        importlib.import_module(name)
    default_template()


# -- the main window ---------------------------------------------------------------------------------------------


class MainWindow(QMainWindow):
    """Omote's main window. ``settings=None`` with ``persist=False`` keeps nothing (screenshots, tests).

    first_panel : build only this panel now and the others with :meth:`build_remaining_panels` (after the window is
        painted); None builds every panel now.
    """

    first_painted = Signal()
    panels_built = Signal()

    def __init__(self, settings: QSettings | None = None, persist: bool = True, autosave: bool = True,
                 first_panel: str | None = None) -> None:
        super().__init__()
        self.setObjectName("omote_main_window")
        self.setWindowTitle(APP_NAME)
        self.persist = persist
        self.settings = settings if settings is not None else (QSettings() if persist else None)
        self.document = Document(self)
        self.document.recovery_workspace_factory = self._recovery_workspace
        self.workspace = None  # core.workspace.Workspace
        self._recovery = None  # the untitled-work recovery workspace
        self.last_error: tuple[str, str] | None = None
        self._model_job = None
        self._database_job = None
        self._closing = False
        self._painted = False
        self._deferred = first_panel is not None  # panels still to build (build_remaining_panels)
        self._preload = "no"  # "no" | "running" | "done": see after_preload
        self._after_preload: list = []
        self._adding_panels = False
        self._pending_panels: list[str] = []  # keys of the panels still to build (first_panel startup)
        self._after_panels: list = []  # callables waiting for every panel

        self.tabs = QTabWidget()
        self.tabs.setObjectName("views")
        self.tabs.setDocumentMode(True)
        self.setCentralWidget(self.tabs)
        self.progress = JobProgress(self)
        self.statusBar().addPermanentWidget(self.progress)
        set_default_progress(self.progress)

        self.panels: dict[str, QWidget] = {}
        self.docks: dict[str, QDockWidget] = {}
        self.views: dict[str, QWidget] = {}
        self._build_panels(first_panel)
        self._build_undo_dock()
        self._build_actions()
        self._build_menus()
        self.setAcceptDrops(True)

        doc = self.document
        doc.modified_changed.connect(self._update_title)
        doc.database_changed.connect(self._update_title)
        doc.database_changed.connect(self._update_actions)
        doc.model_changed.connect(self._update_actions)
        doc.status_message.connect(lambda text: self.statusBar().showMessage(text, 5000))
        doc.view_requested.connect(self.show_panel)
        doc.database_requested.connect(self.open_database)
        doc.model_params_changed.connect(self.schedule_model)
        doc.shape_set_changed.connect(self.schedule_model)
        self._model_timer = QTimer(self, singleShot=True, interval=120)
        self._model_timer.timeout.connect(self._build_model)

        self._autosave_timer = QTimer(self, interval=AUTOSAVE_INTERVAL_MS)
        self._autosave_timer.timeout.connect(self.autosave)
        if autosave:
            self._autosave_timer.start()
        self._restore_geometry()
        if not self._pending_panels:
            self._restore_layout()
        self._update_title()
        self._update_actions()

    # -- construction --------------------------------------------------------------------------------------------

    def _build_panels(self, first_panel: str | None = None) -> None:
        first = panel_class(first_panel) if first_panel is not None else None
        if first is None:
            for cls in registered_panels():
                self._add_panel(cls)
            if self.docks:
                next(iter(self.docks.values())).raise_()
        else:
            self._add_panel(first)
            self._pending_panels = [key for key in WORKFLOW if key != first.key]  # imported one per turn later
        self.tabs.currentChanged.connect(self._on_tab_changed)

    def _add_panel(self, cls: type) -> None:
        """Build one panel: its dock (tabified in workflow order) and its view's tab (at its workflow position)."""
        panel = cls(self.document, self)
        dock = QDockWidget(cls.title, self)
        dock.setObjectName(f"{cls.object_name}_dock")
        dock.setWidget(panel)
        dock.setFeatures(QDockWidget.DockWidgetFeature.DockWidgetMovable
                         | QDockWidget.DockWidgetFeature.DockWidgetFloatable
                         | QDockWidget.DockWidgetFeature.DockWidgetClosable)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, dock)
        if self.docks:
            self.tabifyDockWidget(list(self.docks.values())[-1], dock)
        self.panels[cls.key] = panel
        self.docks[cls.key] = dock
        view = panel.view()
        if view is not None:
            position = sum(WORKFLOW.index(key) < WORKFLOW.index(cls.key) for key in self.views)
            self.views[cls.key] = view
            self.tabs.insertTab(position, view, cls.title)
        dock.visibilityChanged.connect(
            lambda visible, key=cls.key: visible and not self._adding_panels and self._show_view(key))

    def build_remaining_panels(self) -> None:
        """Build the panels a ``first_panel`` startup left out, one per event-loop turn (the window stays responsive
        and keeps the dock the user sees raised); then order docks and menus as a full build does, restore the saved
        layout, emit ``panels_built`` and run the ``after_panels`` work."""
        if self._closing:
            return
        if self._pending_panels and self._preload != "done":
            # the 3D and plot stack (VTK, pyvista, pyvistaqt, pyqtgraph: ~3.5 s) and the template are loaded in a
            # worker first, not on the UI thread by the first panel that needs them
            self.after_preload(self.build_remaining_panels)
            return
        if self._pending_panels:
            key = self._pending_panels.pop(0)
            cls = panel_class(key)
            if cls is not None:
                current = self.tabs.currentWidget()
                self._adding_panels = True
                try:
                    self._add_panel(cls)
                    self._raise_current(current)
                finally:
                    self._adding_panels = False
            QTimer.singleShot(0, self.build_remaining_panels)
            return
        if not self._deferred:
            return
        self._deferred = False
        for registry in (self.panels, self.docks, self.views):
            ordered = {key: registry[key] for key in WORKFLOW if key in registry}
            registry.clear()
            registry.update(ordered)
        current = self.tabs.currentWidget()
        self._adding_panels = True
        try:
            docks = list(self.docks.values())
            for previous, dock in zip(docks, docks[1:]):
                self.tabifyDockWidget(previous, dock)  # puts `dock` right after `previous`: workflow order
            self._raise_current(current)
        finally:
            self._adding_panels = False
        self._fill_view_menu()
        self._update_import_action()
        self._restore_layout()
        self.panels_built.emit()
        waiting, self._after_panels = self._after_panels, []
        for work in waiting:
            work()

    def after_preload(self, work) -> None:
        """Run `work()` once the heavy modules and the template are loaded (:func:`preload`, in a worker, started
        by the first call); now when they are."""
        if self._preload == "done":
            work()
            return
        self._after_preload.append(work)
        if self._preload == "running":
            return
        self._preload = "running"

        def done(*_args) -> None:
            self._preload = "done"
            waiting, self._after_preload = self._after_preload, []
            for queued in waiting:
                queued()

        run_job(self, preload, done, on_error=lambda error: (log.warning("preloading: %s", error), done()),
                description="preparing the views", show_progress=False)

    def _raise_current(self, view: QWidget | None) -> None:
        """Keep `view` the current tab and its panel's dock raised (tabifying a new dock raises that one)."""
        if view is None:
            return
        self.tabs.setCurrentWidget(view)
        for key, candidate in self.views.items():
            if candidate is view and key in self.docks:
                self.docks[key].raise_()

    def after_panels(self, work) -> None:
        """Run `work()` now, or once every panel is built (a ``first_panel`` startup)."""
        if self._deferred:
            self._after_panels.append(work)
        else:
            work()

    def _build_undo_dock(self) -> None:
        self.undo_view = QUndoView(self.document.undo_stack)
        self.undo_view.setEmptyLabel("(opened)")
        # whole entries ("approved fit 3: the chin is clipped, refit"), wrapped, never elided
        self.undo_view.setWordWrap(True)
        self.undo_view.setTextElideMode(Qt.TextElideMode.ElideNone)
        self.undo_view.setResizeMode(QUndoView.ResizeMode.Adjust)
        self.undo_view.setUniformItemSizes(False)
        self.undo_dock = QDockWidget("Undo history", self)
        self.undo_dock.setObjectName("undo_history_dock")
        self.undo_dock.setWidget(self.undo_view)
        self.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, self.undo_dock)
        self.undo_dock.hide()

    def _action(self, text: str, slot, shortcut=None, tip: str = "") -> QAction:
        action = QAction(text, self)
        if shortcut is not None:
            action.setShortcut(QKeySequence(shortcut))
        if tip:
            action.setStatusTip(tip)
            action.setToolTip(tip)
        action.triggered.connect(lambda checked=False: slot())
        return action

    def _build_actions(self) -> None:
        keys = QKeySequence.StandardKey
        self.new_action = self._action("&New Workspace", self.new_workspace, keys.New, "Start an empty workspace")
        self.open_action = self._action("&Open Workspace…", self.open_workspace_dialog, keys.Open,
                                        "Open a workspace folder")
        self.save_action = self._action("&Save Workspace", self.save_workspace, keys.Save, "Save the workspace")
        self.save_as_action = self._action("Save Workspace &As…", self.save_workspace_as_dialog, keys.SaveAs,
                                           "Save the workspace into a new folder")
        self.import_scan_action = self._action("&Import Scan…", self._import_scans_dialog, "Ctrl+I")
        self._update_import_action()
        self.open_database_action = self._action("Open &Database…", self.open_database_dialog, "Ctrl+Shift+O",
                                                 "Open a face database folder")
        self.open_demo_action = self._action("Open D&emo Database", self.open_demo, "Ctrl+Shift+D",
                                             "Open Omote's generated demo database")
        self.export_screenshot_action = self._action("Window &Screenshot…", self.export_screenshot_dialog, "Ctrl+E",
                                                     "Save a PNG of the whole window")
        self.export_model_action = self._action("PCA &Model…", self.export_model_dialog, None,
                                                "Save the Database panel's PCA model as .npz")
        self.quit_action = self._action("&Quit", self.close, keys.Quit, "Quit Omote")

        stack = self.document.undo_stack
        self.undo_action = stack.createUndoAction(self, "&Undo")
        self.undo_action.setShortcut(QKeySequence(keys.Undo))
        self.redo_action = stack.createRedoAction(self, "&Redo")
        self.redo_action.setShortcuts([QKeySequence(keys.Redo), QKeySequence("Ctrl+Y")])
        self.addAction(self.undo_action)
        self.addAction(self.redo_action)

        self.cancel_shortcut = QShortcut(QKeySequence(Qt.Key.Key_Escape), self)
        self.cancel_shortcut.activated.connect(self.progress.cancel_current)
        for index in range(9):  # (an index past the last tab does nothing)
            shortcut = QShortcut(QKeySequence(f"Ctrl+{index + 1}"), self)
            shortcut.activated.connect(lambda i=index: self.tabs.setCurrentIndex(i))

    def _build_menus(self) -> None:
        bar = self.menuBar()
        file_menu = bar.addMenu("&File")
        file_menu.addActions([self.new_action, self.open_action, self.save_action, self.save_as_action])
        file_menu.addSeparator()
        file_menu.addAction(self.import_scan_action)
        file_menu.addAction(self.open_database_action)
        file_menu.addAction(self.open_demo_action)
        self.recent_menu = file_menu.addMenu("Open &Recent")
        self.recent_menu.aboutToShow.connect(self._fill_recent_menu)
        file_menu.addSeparator()
        export_menu = file_menu.addMenu("E&xport")
        export_menu.addActions([self.export_screenshot_action, self.export_model_action])
        file_menu.addSeparator()
        file_menu.addAction(self.quit_action)

        edit_menu = bar.addMenu("&Edit")
        edit_menu.addAction(self.undo_action)
        edit_menu.addAction(self.redo_action)
        edit_menu.addSeparator()
        edit_menu.addAction(self._action("Select &None", self._select_none, "Ctrl+Shift+A",
                                         "Clear the subject selection"))
        edit_menu.addAction(self._action("&Cancel Running Job", self.progress.cancel_current, None,
                                         "Stop the job shown in the status bar (Esc)"))

        self.view_menu = bar.addMenu("&View")
        self._view_actions: list[QAction] = []
        self._fill_view_menu()

        help_menu = bar.addMenu("&Help")
        help_menu.addAction(self._action("&About Omote", self.show_about))
        help_menu.addAction(self._action("About &Qt", QApplication.aboutQt))

    def _fill_view_menu(self) -> None:
        self.view_menu.clear()
        for action in self._view_actions:
            action.deleteLater()
        self._view_actions = []
        for key, dock in self.docks.items():
            self.view_menu.addAction(dock.toggleViewAction())
        self.view_menu.addAction(self.undo_dock.toggleViewAction())
        self.view_menu.addSeparator()
        for index, key in enumerate(self.views):
            action = self._action(f"Show {self.tabs.tabText(index)} View", lambda key=key: self._show_view(key),
                                  f"Ctrl+{index + 1}" if index < 9 else None)
            action.setShortcutContext(Qt.ShortcutContext.WidgetShortcut)  # the QShortcut above handles the key
            self._view_actions.append(action)
        self._view_actions.append(self._action("&Reset Layout", self.reset_layout, None, "Restore the default layout"))
        self.view_menu.addActions(self._view_actions[:-1])
        self.view_menu.addSeparator()
        self.view_menu.addAction(self._view_actions[-1])

    def _update_import_action(self) -> None:
        action = self.import_scan_action
        action.setEnabled("scan" in self.panels)
        if "scan" in self.panels:
            action.setToolTip("Import range scans into the workspace")
        elif self._deferred:
            action.setToolTip("Importing scans: the Scan panel is still being built")
        else:
            action.setToolTip("Importing scans needs the Scan panel, which is not in this build yet")
        action.setStatusTip(action.toolTip())

    # -- title, actions ------------------------------------------------------------------------------------------

    def window_title(self) -> str:
        """"<workspace>[*] — <database> — Omote"; untitled work names its database instead ("Demo database[*] —
        Omote"), and "Untitled" only when there is neither."""
        from core.fit_review import database_identity

        doc = self.document
        database = ""
        if doc.database is not None:
            name, demo = database_identity(doc.database, doc.database_path)
            database = "Demo database" if demo else ("Unsaved database" if doc.database_path is None else name)
        if self.workspace is not None:
            return f"{self.workspace.name}[*]" + (f" — {database}" if database else "") + f" — {APP_NAME}"
        return f"{database or 'Untitled'}[*] — {APP_NAME}"

    def _update_title(self, *_args) -> None:
        self.setWindowTitle(self.window_title())
        self.setWindowModified(self.document.modified)

    def _update_actions(self, *_args) -> None:
        self.export_model_action.setEnabled(self.document.model is not None)

    def show_panel(self, key: str) -> None:
        """Raise a panel's dock and show its view."""
        if key in self.docks:
            self.docks[key].show()
            self.docks[key].raise_()
        self._show_view(key)

    def _show_view(self, key: str) -> None:
        view = self.views.get(key)
        if view is not None and self.tabs.currentWidget() is not view:
            self.tabs.setCurrentWidget(view)

    def _on_tab_changed(self, index: int) -> None:
        widget = self.tabs.widget(index)
        for key, view in self.views.items():
            if view is widget and key in self.docks and not self.docks[key].isHidden():
                self.docks[key].raise_()

    def _select_none(self) -> None:
        from gui.commands import SetSelection

        if self.document.selected_subjects:
            self.document.undo_stack.push(SetSelection(self.document, ()))

    # -- errors --------------------------------------------------------------------------------------------------

    def show_error(self, title: str, message: str, details: str = "") -> None:
        """A non-blocking error dialog (the app keeps running); the last error is kept for tests."""
        self.last_error = (title, message)
        self.statusBar().showMessage(message.splitlines()[0] if message else title, 10000)
        if self._closing:
            return
        box = QMessageBox(QMessageBox.Icon.Critical, title, message, QMessageBox.StandardButton.Ok, self)
        box.setObjectName("error_dialog")
        if details:
            box.setDetailedText(details)
        box.setAttribute(Qt.WidgetAttribute.WA_DeleteOnClose)
        box.setModal(False)
        box.show()

    def show_about(self) -> None:
        from core import __version__

        QMessageBox.about(self, f"About {APP_NAME}", (
            f"<h3>Omote {__version__}</h3><p>3D face-shape research: scans, annotation, template fitting, PCA face "
            "databases, and the estimation of facial expressions from a neutral face following T. Kuratate, "
            "<i>Estimation of Face Expressions from Neutral 3D Faces Using a 3D Face Database</i>.</p>"
            "<p>Every face shown is generated by Omote's own synthetic face model unless you open your own data.</p>"))

    # -- database and model ------------------------------------------------------------------------------------

    def open_database(self, path: str | Path, then=None) -> None:
        """Open a database folder in a worker; `then()` runs after it is in the Document."""
        path = Path(path)
        if self._database_job is not None and self._database_job.running:
            self._database_job.cancel()

        def done(result):
            database, shape_set = result
            self.document.set_database_loading(None)
            self.document.set_database(database, path, shape_set)
            self.add_recent("database", path)
            self.document.status_message.emit(
                f"opened {path.name}: {database.n_shapes} shapes of {len(database.subject_ids)} subjects")
            if then is not None:
                then()

        self._start_database_job(lambda: load_database_job(path), done, f"opening database {path.name}")

    def open_demo(self, then=None) -> None:
        """Open the default demo database (generated the first time, then cached); `then()` runs after it is in the
        Document."""
        def use(result):
            database, shape_set, path = result
            self.document.set_database_loading(None)
            self.document.set_database(database, path, shape_set)
            self.document.status_message.emit(
                f"demo database: {database.n_shapes} shapes of {len(database.subject_ids)} subjects")
            self.show_panel("database")
            if then is not None:
                then()

        def done(result):
            self.after_panels(lambda: use(result))

        # What the job imports is imported first, by the preload worker alone: a worker importing matplotlib
        # (core.synth) while another thread imports it too (pyvista, for the panels built after the first paint) can
        # meet a half-initialised module and fail ("cannot import name ... from partially initialized module").
        self.after_preload(lambda: self._start_database_job(demo_database_job, done, "opening the demo database"))

    def _start_database_job(self, job_factory, done, description: str) -> None:
        """Run a database-opening job; the Document's ``database_loading`` follows its progress (the Database
        panel shows it) until `done` hands the database over, or the job fails or is cancelled."""
        self.document.set_database_loading(Progress(0.0, description))

        def ended(job) -> None:
            if job is self._database_job:
                self.document.set_database_loading(None)

        job = run_job(self, job_factory, done, description=description)
        self._database_job = job
        job.progressed.connect(lambda report: job is self._database_job and self.document.set_database_loading(report))
        job.failed.connect(lambda _error: ended(job))
        job.cancelled.connect(lambda: ended(job))

    def set_database(self, database, path=None) -> None:
        """Use an in-memory database (the ShapeSet is prepared in a worker)."""
        from core.pca import ShapeSet

        self.document.set_database(database, path)
        self._database_job = run_job(self, lambda: ShapeSet(database.shapes),
                                     lambda shape_set: database is self.document.database
                                     and self.document.set_shape_set(shape_set),
                                     description="preparing shapes for PCA")

    def schedule_model(self) -> None:
        self._model_timer.start()

    def _build_model(self) -> None:
        doc = self.document
        if self._model_job is not None and self._model_job.running:
            self._model_job.cancel()
        if doc.database is None or doc.shape_set is None:
            return
        params, shape_set = doc.model_params, doc.shape_set
        rows = params.rows(doc.database)

        def done(result):
            if doc.shape_set is not shape_set or doc.model_params != params:
                return  # stale: a newer build is scheduled
            model, model_rows, coefficients = result
            doc.set_model(model, model_rows, coefficients, params)

        def failed(error):
            if doc.model_params != params:
                return
            doc.set_model(None, error=str(error))
            if isinstance(error, OmoteError):
                doc.status_message.emit(f"no model: {error}")
            else:
                report_error(self, "building the PCA model", error, self._model_job.traceback_text)

        self._model_job = run_job(self, lambda: build_model_job(shape_set, rows, params.n_components), done,
                                  on_error=failed, description="building the PCA model")

    def is_busy(self) -> bool:
        """Whether anything is still loading or computing (screenshots wait for this to be False)."""
        return bool(active_jobs()) or self._deferred or self._model_timer.isActive() or any(
            getattr(panel, "is_busy", lambda: False)() for panel in self.panels.values())

    # -- workspaces ----------------------------------------------------------------------------------------------

    def ask_save_changes(self) -> str:
        """'save', 'discard' or 'cancel' (tests replace this method)."""
        answer = QMessageBox.question(
            self, APP_NAME, "The workspace has unsaved changes. Save them?",
            QMessageBox.StandardButton.Save | QMessageBox.StandardButton.Discard | QMessageBox.StandardButton.Cancel,
            QMessageBox.StandardButton.Save)
        return {QMessageBox.StandardButton.Save: "save", QMessageBox.StandardButton.Discard: "discard"}.get(
            answer, "cancel")

    def maybe_save(self) -> bool:
        """True when it is fine to drop the current state (saved, discarded, or nothing changed)."""
        if not self.document.modified:
            return True
        answer = self.ask_save_changes()
        if answer == "save":
            return self.save_workspace()
        return answer == "discard"

    def _reset_document(self) -> None:
        doc = self.document
        doc.set_database(None)
        doc.apply_state({})
        doc.set_model(None)
        doc.undo_stack.clear()
        doc.mark_saved()

    def _close_workspace(self) -> None:
        if self.workspace is not None:
            try:
                self.workspace.close()
            except OmoteError as error:
                log.warning("closing the workspace: %s", error)
        self.workspace = None
        self.document.workspace = None

    def new_workspace(self) -> bool:
        if not self.maybe_save():
            return False
        self._close_workspace()
        self._reset_document()
        self._discard_recovery()
        self._update_title()
        return True

    def open_workspace_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Open workspace folder")
        if folder:
            self.open_workspace(folder)

    def open_workspace(self, folder: str | Path, check_unsaved: bool = True) -> bool:
        """Open a workspace; after a crash its last autosave is restored (and left unsaved)."""
        from core.workspace import Workspace

        if check_unsaved and not self.maybe_save():
            return False
        try:
            workspace = Workspace.open(folder)
        except OmoteError as error:
            self.show_error("Omote: opening a workspace", str(error))
            return False
        self._close_workspace()
        self._reset_document()
        self.workspace = workspace
        self.document.workspace = workspace
        recovered = workspace.recovery_state()
        state = recovered if recovered is not None else (workspace.saved_state() or {})
        self._restore_state(state, recovered is not None)
        self.add_recent("workspace", workspace.folder)
        if self.settings is not None:
            self.settings.setValue("last_workspace", str(workspace.folder))
        self._update_title()
        return True

    def _restore_state(self, state: dict, recovered: bool) -> None:
        doc = self.document

        def apply():
            doc.apply_state(state)
            doc.undo_stack.clear()
            if recovered:
                doc.mark_modified()
                doc.status_message.emit("restored unsaved work from the last autosave")
            else:
                doc.mark_saved()
            self._update_title()

        database_path = state.get("database_path") or (
            self.workspace.database_path() if self.workspace is not None else None)
        if database_path:
            self.open_database(database_path, then=apply)
        else:
            apply()

    def save_workspace(self) -> bool:
        if self.workspace is None:
            return self.save_workspace_as_dialog()
        return self._save_into(self.workspace)

    def _save_into(self, workspace) -> bool:
        doc = self.document
        try:
            with workspace.transaction():
                workspace.set_database(doc.database_path, doc.database.summary() if doc.database is not None else {})
                if doc.estimate is not None and getattr(doc, "_saved_estimate", None) is not doc.estimate:
                    workspace.add_estimate(doc.input_subject or "input", doc.estimate_params.to_json(),
                                           doc.estimate.summary(), doc.estimate.shapes)
                workspace.save_state(doc.state())
        except OmoteError as error:
            self.show_error("Omote: saving the workspace", str(error))
            return False
        doc._saved_estimate = doc.estimate
        doc.mark_saved()
        self._discard_recovery()
        self.document.status_message.emit(f"saved {workspace.folder}")
        self._update_title()
        return True

    def save_workspace_as_dialog(self) -> bool:
        folder = QFileDialog.getExistingDirectory(self, "Save workspace into folder")
        return bool(folder) and self.save_workspace_as(folder)

    def save_workspace_as(self, folder: str | Path) -> bool:
        from core.workspace import Workspace

        try:
            workspace = Workspace.open_or_create(folder)
        except OmoteError as error:
            self.show_error("Omote: saving the workspace", str(error))
            return False
        self._close_workspace()
        self.workspace = workspace
        self.document.workspace = workspace
        self.add_recent("workspace", workspace.folder)
        if self.settings is not None:
            self.settings.setValue("last_workspace", str(workspace.folder))
        return self._save_into(workspace)

    def _recovery_workspace(self):
        from core.resources import cache_dir
        from core.workspace import Workspace

        if self._recovery is None:
            self._recovery = Workspace.open_or_create(cache_dir() / "recovery")
        return self._recovery

    def _discard_recovery(self) -> None:
        if self._recovery is not None:
            self._recovery.discard_autosave()

    def autosave(self) -> None:
        """Write a snapshot of unsaved state (into the workspace, or the recovery workspace when untitled)."""
        if not self.document.modified:
            return
        try:
            target = self.workspace if self.workspace is not None else self._recovery_workspace()
            target.autosave(self.document.state())
        except OmoteError as error:
            log.warning("autosave failed: %s", error)

    def restore_session(self) -> None:
        """At startup: restore untitled work after a crash, else reopen the last workspace."""
        try:
            recovery = self._recovery_workspace()
            state = recovery.recovery_state()
        except OmoteError as error:
            log.warning("recovery workspace unusable: %s", error)
            state = None
        if state:
            self._restore_state(state, recovered=True)
            return
        last = self.settings.value("last_workspace") if self.settings is not None else None
        if last and Path(last).is_dir():
            self.open_workspace(last, check_unsaved=False)

    # -- recent files ------------------------------------------------------------------------------------------

    def recent(self) -> list[tuple[str, str]]:
        if self.settings is None:
            return []
        entries = self.settings.value("recent", []) or []
        if isinstance(entries, str):
            entries = [entries]
        return [tuple(e.split(":", 1)) for e in entries if ":" in e]

    def add_recent(self, kind: str, path) -> None:
        if self.settings is None:
            return
        entry = f"{kind}:{Path(path)}"
        entries = [f"{k}:{p}" for k, p in self.recent() if f"{k}:{p}" != entry]
        self.settings.setValue("recent", [entry, *entries][:MAX_RECENT])

    def _fill_recent_menu(self) -> None:
        self.recent_menu.clear()
        entries = [(k, p) for k, p in self.recent() if Path(p).exists()]
        if not entries:
            action = self.recent_menu.addAction("(no recent files)")
            action.setEnabled(False)
            return
        for kind, path in entries:
            label = f"{'Workspace' if kind == 'workspace' else 'Database'}: {path}"
            if kind == "workspace":
                self.recent_menu.addAction(label, lambda p=path: self.open_workspace(p))
            else:
                self.recent_menu.addAction(label, lambda p=path: self.open_database(p))

    # -- other file actions --------------------------------------------------------------------------------------

    def open_database_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Open face database folder")
        if folder:
            self.open_database(folder)

    def _import_scans_dialog(self) -> None:
        panel = self.panels.get("scan")
        if panel is None:
            return
        files, _ = QFileDialog.getOpenFileNames(self, "Import scans", "",
                                                "Meshes (" + " ".join(f"*{s}" for s in MESH_SUFFIXES) + ")")
        if files:
            panel.import_scans([Path(f) for f in files])

    def export_screenshot_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save window screenshot", "omote.png", "PNG images (*.png)")
        if path:
            self.save_screenshot(path)

    def export_model_dialog(self) -> None:
        model = self.document.model
        if model is None:
            return
        path, _ = QFileDialog.getSaveFileName(self, "Save PCA model", "model.npz", "Shape models (*.npz)")
        if path:
            saved = model.save(path)
            self.document.status_message.emit(f"wrote {saved}")

    # -- drag and drop -----------------------------------------------------------------------------------------

    def dragEnterEvent(self, event) -> None:  # noqa: N802 - Qt API
        if event.mimeData().hasUrls() and all(url.isLocalFile() for url in event.mimeData().urls()):
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802 - Qt API
        self.open_paths([Path(url.toLocalFile()) for url in event.mimeData().urls()])
        event.acceptProposedAction()

    def open_paths(self, paths: list[Path]) -> None:
        """Open dropped files: a workspace or database folder, or mesh files (imported as scans when the Scan panel
        exists, else shown in the Database panel's 3D view)."""
        from core.workspace import is_workspace

        meshes = [p for p in paths if p.is_file() and p.suffix.lower() in MESH_SUFFIXES]
        for path in paths:
            if path.is_dir() and is_workspace(path):
                self.open_workspace(path)
                return
            if path.is_dir() and (path / "database.json").is_file():
                self.open_database(path)
                return
        if meshes:
            if "scan" in self.panels:
                self.panels["scan"].import_scans(meshes)
            elif "database" in self.panels:
                path = meshes[0]
                run_job(self, lambda: read_mesh_job(path),
                        lambda mesh: self.panels["database"].show_mesh(mesh.vertices, mesh.faces, path.name),
                        description=f"reading {path.name}")
            return
        names = ", ".join(p.name for p in paths)
        self.show_error("Omote: cannot open", f"{names}: not a workspace, a database folder or a mesh file "
                                              f"({', '.join(MESH_SUFFIXES)})")

    # -- layout --------------------------------------------------------------------------------------------------

    def _restore_geometry(self) -> None:
        self._default_state = self.saveState()
        geometry = self.settings.value("window/geometry") if self.settings is not None and self.persist else None
        if isinstance(geometry, QByteArray):
            self.restoreGeometry(geometry)
        else:
            self.resize(1500, 950)

    def _restore_layout(self) -> None:
        """Keep the default dock layout (View > Reset Layout), then restore the saved one."""
        self._default_state = self.saveState()
        state = self.settings.value("window/state") if self.settings is not None and self.persist else None
        if isinstance(state, QByteArray):
            self.restoreState(state)

    def reset_layout(self) -> None:
        self.restoreState(self._default_state)
        for dock in self.docks.values():
            dock.show()
        if self.docks:
            next(iter(self.docks.values())).raise_()

    def _save_layout(self) -> None:
        if self.settings is not None and self.persist:
            self.settings.setValue("window/geometry", self.saveGeometry())
            if not self._deferred:  # (closed before every dock existed: keep the saved dock layout)
                self.settings.setValue("window/state", self.saveState())
            self.settings.sync()

    # -- screenshots -------------------------------------------------------------------------------------------

    def grab_window(self) -> QImage:
        """The whole window as an image, with every 3D view painted from its own render (OpenGL surfaces do not
        show in QWidget.grab)."""
        from pyvistaqt import QtInteractor

        QApplication.processEvents()
        image = self.grab().toImage()
        painter = QPainter(image)
        ratio = image.devicePixelRatio() or 1.0
        for interactor in self.findChildren(QtInteractor):
            if not interactor.isVisible() or getattr(interactor, "_closed", False):
                continue
            try:
                interactor.render()
                pixels = np.ascontiguousarray(interactor.screenshot(return_img=True))
            except Exception as error:  # noqa: BLE001 - a view that cannot render is left as grabbed
                log.warning("screenshot of a 3D view failed: %s", error)
                continue
            height, width = pixels.shape[:2]
            rendered = QImage(pixels.data, width, height, 3 * width, QImage.Format.Format_RGB888).copy()
            origin = interactor.mapTo(self, QPoint(0, 0))
            target = QRect(origin, interactor.size())
            painter.drawImage(QRect(int(target.x() * ratio), int(target.y() * ratio),
                                    int(target.width() * ratio), int(target.height() * ratio)), rendered)
        painter.end()
        return image

    def save_screenshot(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.grab_window().save(str(path), "PNG"):
            raise OmoteError(f"{path}: could not write the screenshot")
        return path

    def screenshot_when_ready(self, path: str | Path, on_done, timeout: float = 180.0) -> None:
        """Wait until nothing loads or computes (and stays so for 0.3 s), then save the window and call on_done."""
        started = time.monotonic()
        calm = {"polls": 0}
        timer = QTimer(self, interval=100)

        def poll():
            calm["polls"] = 0 if self.is_busy() else calm["polls"] + 1
            timed_out = time.monotonic() - started > timeout
            if calm["polls"] >= 3 or timed_out:
                timer.stop()
                if timed_out:
                    log.warning("screenshot: still busy after %.0f s; saving anyway", timeout)
                for panel in self.panels.values():
                    getattr(panel, "prepare_screenshot", lambda: None)()
                QApplication.processEvents()
                try:
                    saved = self.save_screenshot(path)
                    print(f"wrote {saved}")
                    on_done(True)
                except OmoteError as error:
                    print(f"omote: error: {error}", file=sys.stderr)
                    on_done(False)

        timer.timeout.connect(poll)
        timer.start()

    # -- closing -------------------------------------------------------------------------------------------------

    def paintEvent(self, event) -> None:  # noqa: N802 - Qt API
        super().paintEvent(event)
        if not self._painted:
            self._painted = True
            QTimer.singleShot(0, self.first_painted.emit)  # the next turn: this paint is flushed to the screen

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt API
        if not self._closing and not self.maybe_save():
            event.ignore()
            return
        self._closing = True
        self._save_layout()
        self._autosave_timer.stop()
        self._model_timer.stop()
        self.progress.cancel_all()
        shutdown(10_000)
        QApplication.processEvents()
        for panel in self.panels.values():
            try:
                panel.close_views()
            except Exception:  # noqa: BLE001 - closing must go on
                log.exception("closing the views of %s", type(panel).__name__)
        self._close_workspace()
        if self._recovery is not None:
            if not self.document.modified:
                self._recovery.discard_autosave()
            self._recovery.close()
            self._recovery = None
        set_default_progress(None)
        event.accept()


# -- entry point -------------------------------------------------------------------------------------------------


def parse_size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise OmoteError(f"--size must look like 1600x1000, got {text!r}") from None
    if width < 200 or height < 150:
        raise OmoteError(f"--size {text} is too small (at least 200x150)")
    return width, height


def _install_excepthook() -> None:
    """Exceptions in UI-thread slots: log them, show a dialog, keep running."""
    def hook(kind, error, tb):
        if issubclass(kind, KeyboardInterrupt):
            sys.__excepthook__(kind, error, tb)
            return
        text = "".join(traceback.format_exception(kind, error, tb))
        window = next((w for w in QApplication.topLevelWidgets() if isinstance(w, MainWindow)), None)
        report_error(window, "handling an event", error, text)

    sys.excepthook = hook


def run_app(args) -> int:
    """Open the desktop app for parsed `omote` arguments (see core/cli.py); returns the exit code."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    size = parse_size(getattr(args, "size", None))
    screenshot = getattr(args, "screenshot", None)
    existing = QApplication.instance()
    app = existing or QApplication([sys.argv[0] if sys.argv else "omote"])
    app.setApplicationName(APP_NAME)
    app.setOrganizationName(APP_NAME)
    _apply_style(app)
    _install_excepthook()
    command = getattr(args, "command", None)
    # The demo shows the Database panel: build it alone, paint the window, then load the database and build the
    # other panels (see MainWindow.build_remaining_panels).
    window = MainWindow(persist=screenshot is None, autosave=screenshot is None,
                        first_panel="database" if command == "demo" else None)
    if command == "demo":  # the first paint already says what is coming (the first use prepares the database)
        window.document.set_database_loading(Progress(0.0, "opening the demo database"))
    if size is not None:
        window.resize(*size)
    probe = os.environ.get("OMOTE_STARTUP_PROBE")
    if probe:
        _install_startup_probe(window, exit_when_ready=probe == "exit")
    started = {"done": False}

    def start() -> None:
        if started["done"]:
            return
        started["done"] = True
        if command == "demo":
            view, colouring = getattr(args, "view", None), getattr(args, "colouring", None)
            window.open_demo(then=lambda: show_demo_view(window, view, colouring))
        elif command is None and screenshot is None:
            window.restore_session()
        window.build_remaining_panels()
        if screenshot is not None:
            window.screenshot_when_ready(screenshot, done)

    window.first_painted.connect(start)
    QTimer.singleShot(10_000, start)  # in case the window is never painted (minimised, no compositor)
    window.show()
    if screenshot is None:
        return int(app.exec())
    # An app that already runs (tests, scripts) keeps running: wait in a local event loop instead of app.exec/quit.
    loop = QEventLoop()
    exit_code = {"value": 1}

    def done(ok: bool) -> None:
        exit_code["value"] = 0 if ok else 1
        window._closing = True
        window.close()
        loop.quit()

    loop.exec()
    window.deleteLater()
    return exit_code["value"]


def show_demo_view(window: MainWindow, view: str | None, colouring: str | None = None) -> None:
    """``omote demo --view/--colouring``: raise a panel; for estimate and animate, hold out the demo's first subject
    and estimate its postures (the Animate panel follows the estimate)."""
    database = window.document.database
    if database is None or view in (None, "database"):
        return
    if view in ("estimate", "animate") and "estimate" in window.panels:
        estimate = window.panels["estimate"]
        estimate.choose_subject(database.subject_ids[0])
        if colouring is not None:
            estimate.colour_combo.setCurrentIndex(max(0, estimate.colour_combo.findData(colouring)))
    if view in window.panels:
        window.show_panel(view)
    else:
        window.show_error("Omote: demo", f"the {view} panel is not in this build")


def _install_startup_probe(window: MainWindow, exit_when_ready: bool) -> None:
    """Print ``omote-startup <event> <time.time()>`` for first_paint, preparing, panels and model
    (OMOTE_STARTUP_PROBE), and the UI thread's stalls: a heartbeat timer every :data:`HEARTBEAT_MS` notes each gap
    between its beats longer than :data:`STALL_REPORT_MS`; once the model is built (and :data:`STALL_SETTLE_MS`
    later, so the views' redraw is counted) the longest are printed as ``omote-stall <ms> <time.time() at its
    end> <the last event before it>``, longest first, then ``omote-stall-max <ms>`` (0 when none)."""
    reported: list[str] = []
    stalls: list[tuple[float, float, str]] = []
    last_beat = {"at": None}

    def report(event: str) -> None:
        if event not in reported:
            reported.append(event)
            print(f"omote-startup {event} {time.time():.4f}", flush=True)

    def beat() -> None:
        now = time.perf_counter()
        if last_beat["at"] is not None:
            gap_ms = (now - last_beat["at"]) * 1000 - HEARTBEAT_MS
            if gap_ms > STALL_REPORT_MS:
                stalls.append((gap_ms, time.time(), reported[-1] if reported else "start"))
        last_beat["at"] = now

    heartbeat = QTimer(window, interval=HEARTBEAT_MS)
    heartbeat.setTimerType(Qt.TimerType.PreciseTimer)
    heartbeat.timeout.connect(beat)
    heartbeat.start()

    def report_stalls() -> None:
        for gap_ms, at, after in sorted(stalls, reverse=True)[:8]:
            print(f"omote-stall {gap_ms:.1f} {at:.4f} {after}", flush=True)
        print(f"omote-stall-max {max((s[0] for s in stalls), default=0.0):.1f}", flush=True)

    def on_model() -> None:
        if window.document.model is not None and "model" not in reported:
            report("model")
            QTimer.singleShot(STALL_SETTLE_MS, report_stalls)
            if exit_when_ready:
                QTimer.singleShot(STALL_SETTLE_MS + 50, quit_)

    def quit_() -> None:
        window._closing = True  # a measurement run: no "save changes?" question
        window.close()
        QApplication.instance().quit()

    def on_loading() -> None:  # the Database panel shows a database being prepared, on a painted window
        if window._painted and window.document.database_loading is not None:
            report("preparing")

    window.first_painted.connect(lambda: report("first_paint"))
    window.first_painted.connect(on_loading)
    window.document.database_loading_changed.connect(on_loading)
    window.panels_built.connect(lambda: report("panels"))
    if not window._deferred:
        window.first_painted.connect(lambda: report("panels"))
    window.document.model_changed.connect(on_model)


def _apply_style(app: QApplication) -> None:
    from core.resources import resources_dir

    style = resources_dir() / "style.qss"
    if style.is_file():
        app.setStyleSheet(style.read_text(encoding="utf-8"))
