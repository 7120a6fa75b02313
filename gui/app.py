"""The desktop app: QApplication, the main window (menus, docks, central views, status bar), and ``run_app``.

Window layout (see gui/panels/__init__.py): every registered panel is a dock (its controls) on the left, the docks
tabbed together in workflow order (their one row of tabs on top); a panel's big view (if any) is a page of the central
QTabWidget (its own tab bar hidden). Raising a dock shows its view and vice versa. The status bar holds the running job's progress and Cancel.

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
thread's stalls (``omote-stall``, from a 10 ms heartbeat timer; see ``gui.startup._install_startup_probe``).

Panels never reach into the window: they read the Document and push commands; the window provides what they ask
the Document for (``recovery_workspace_factory``, ``view_requested``, ``database_requested``,
``workspace_requested``). The jobs it runs are core.jobs generators.

Workspaces (core.workspace): File > Save writes the Document's state into the workspace's SQLite index; an autosave
timer writes a snapshot (into the open workspace, or into a recovery workspace in the user cache for untitled
work); reopening after a crash restores the snapshot. Layout, recent files and the last workspace are kept in
QSettings.
"""

from __future__ import annotations

import logging
from pathlib import Path

from PySide6.QtCore import QByteArray, QSettings, Qt, QTimer, Signal
from PySide6.QtGui import QAction, QKeySequence, QShortcut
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
from gui.window_screenshot import ScreenshotActions
from gui.window_workspace import APP_NAME, WorkspaceActions
from gui.workers import JobProgress, active_jobs, report_error, run_job, set_default_progress, shutdown

log = logging.getLogger("omote.gui")

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".vtk", ".vtp", ".gltf", ".glb", ".wrl")
AUTOSAVE_INTERVAL_MS = 30_000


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


class MainWindow(WorkspaceActions, ScreenshotActions, QMainWindow):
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
        # one row of panel tabs, not two: the docks' (at their top, North) switches the view too (see
        # _show_view), so the central tab widget's own bar is hidden
        self.tabs.tabBar().hide()
        self.setTabPosition(Qt.DockWidgetArea.LeftDockWidgetArea, QTabWidget.TabPosition.North)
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
        doc.workspace_requested.connect(self.save_workspace_as_dialog)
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


# -- entry point (gui.startup) ------------------------------------------------------------------------------------


def run_app(args) -> int:
    """Open the desktop app for parsed `omote` arguments (gui.startup.run_app); returns the exit code."""
    from gui.startup import run_app as run

    return run(args)


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``--size 1600x1000`` as (width, height) (gui.startup.parse_size)."""
    from gui.startup import parse_size as parse

    return parse(text)
