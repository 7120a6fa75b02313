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

from PySide6.QtCore import QByteArray, QSettings, Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QApplication,
    QDockWidget,
    QMainWindow,
    QMessageBox,
    QTabWidget,
    QWidget,
)

from gui.document import Document
from gui.panels import WORKFLOW, panel_class, registered_panels
from gui.window_database import DatabaseActions
from gui.window_menus import MenuActions
from gui.window_screenshot import ScreenshotActions
from gui.window_workspace import APP_NAME, WorkspaceActions
from gui.workers import JobProgress, UiThreadGarbageCollector, run_job, set_default_progress, shutdown

log = logging.getLogger("omote.gui")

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
    from gui.views.mesh_view import check_gl_backend

    check_gl_backend()  # (here, not on the UI thread under a shown window: see check_gl_backend)
    for key in WORKFLOW:  # the panels' modules too (50-100 ms each on the UI thread as it built them)
        importlib.import_module(f"gui.panels.{key}")


def use_vtk_surface_format() -> None:
    """Make VTK's OpenGL format (desktop OpenGL 3.2 core, RGBA8, no multisampling: pyvistaqt.rwi._default_format)
    the process default before the window exists, as pyvistaqt asks (a later one composites black on Wayland, its
    comment says). pyvistaqt sets it with its first QtInteractor, which a fully built window used to make before it
    was shown; every plotter is now made on first use, after the window is on screen."""
    from PySide6.QtGui import QSurfaceFormat

    current = QSurfaceFormat.defaultFormat()
    if current.renderableType() == QSurfaceFormat.RenderableType.OpenGL \
            and current.profile() == QSurfaceFormat.OpenGLContextProfile.CoreProfile \
            and (current.majorVersion(), current.minorVersion()) >= (3, 2):
        return  # (what pyvistaqt keeps too)
    fmt = QSurfaceFormat()
    fmt.setRenderableType(QSurfaceFormat.RenderableType.OpenGL)
    fmt.setProfile(QSurfaceFormat.OpenGLContextProfile.CoreProfile)
    fmt.setVersion(3, 2)
    fmt.setSwapBehavior(QSurfaceFormat.SwapBehavior.DoubleBuffer)
    for size in (fmt.setRedBufferSize, fmt.setGreenBufferSize, fmt.setBlueBufferSize, fmt.setDepthBufferSize,
                 fmt.setAlphaBufferSize):
        size(8)
    fmt.setStencilBufferSize(0)
    fmt.setSamples(0)
    QSurfaceFormat.setDefaultFormat(fmt)


# -- the main window ---------------------------------------------------------------------------------------------


class MainWindow(MenuActions, DatabaseActions, WorkspaceActions, ScreenshotActions, QMainWindow):
    """Omote's main window. ``settings=None`` with ``persist=False`` keeps nothing (screenshots, tests).

    first_panel : build only this panel now and the others with :meth:`build_remaining_panels` (after the window is
        painted); None builds every panel now.
    """

    first_painted = Signal()
    panels_built = Signal()

    def __init__(self, settings: QSettings | None = None, persist: bool = True, autosave: bool = True,
                 first_panel: str | None = None) -> None:
        use_vtk_surface_format()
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
        self._stand_ins: dict[str, QDockWidget] = {}  # their docks, empty until each is built
        self._views_prepared = first_panel is None  # Panel.prepare_view called (first_panel startup)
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
            from gui.views.mesh_view import check_gl_backend

            check_gl_backend()  # before the window is shown (the plotters are made on first use, after)
            for cls in registered_panels():
                self._add_panel(cls)
            if self.docks:
                next(iter(self.docks.values())).raise_()
        else:
            self._add_panel(first)
            self._pending_panels = [key for key in WORKFLOW if key != first.key]  # imported one per turn later
            self._stand_in_docks(first.key)
        self.tabs.currentChanged.connect(self._on_tab_changed)

    def _stand_in_docks(self, first: str) -> None:
        """The docks of the panels still to build, empty, tabified in workflow order beside the first panel's before
        the window is shown: its first paint has its final dock layout, so building a panel later fills a hidden
        dock (the first tabbed dock, made on screen, relaid and repainted the whole window: ~0.2 s)."""
        for key in self._pending_panels:
            dock = self._new_dock(key, key.capitalize())  # (the panel's title when it is built)
            dock.setWidget(QWidget())
            self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, dock)
            self._stand_ins[key] = dock
        docks = [self.docks[key] if key == first else self._stand_ins[key] for key in WORKFLOW
                 if key == first or key in self._stand_ins]
        for previous, dock in zip(docks, docks[1:]):
            self.tabifyDockWidget(previous, dock)
        self.docks[first].raise_()

    def _new_dock(self, key: str, title: str) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(f"{key}_panel_dock")
        dock.setFeatures(QDockWidget.DockWidgetFeature.DockWidgetMovable
                         | QDockWidget.DockWidgetFeature.DockWidgetFloatable
                         | QDockWidget.DockWidgetFeature.DockWidgetClosable)
        dock.visibilityChanged.connect(
            lambda visible, key=key: visible and not self._adding_panels and self._show_view(key))
        return dock

    def _add_panel(self, cls: type) -> None:
        """Build one panel: its dock (tabified in workflow order) and its view's tab (at its workflow position)."""
        panel = cls(self.document, self)
        dock = self._stand_ins.pop(cls.key, None)
        if dock is not None:  # (already tabified in its place)
            stand_in = dock.widget()
            dock.setWidget(panel)
            dock.setWindowTitle(cls.title)
            stand_in.deleteLater()
        else:
            dock = self._new_dock(cls.key, cls.title)
            dock.setWidget(panel)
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

    def build_remaining_panels(self) -> None:
        """Build the panels a ``first_panel`` startup left out, one per event-loop turn (the window stays responsive
        and keeps the dock the user sees raised); then order docks and menus as a full build does, restore the saved
        layout, emit ``panels_built`` and run the ``after_panels`` work."""
        if self._closing:
            return
        if self._pending_panels and self._preload != "done":
            # the 3D and plot stack (VTK, pyvista, pyvistaqt, pyqtgraph: ~3.5 s), the panels' modules and the
            # template are loaded in a worker first, not on the UI thread by the first panel that needs them
            self.after_preload(self.build_remaining_panels)
            return
        if not self._views_prepared:  # the shown view's plotter, in a turn of its own (Panel.prepare_view)
            self._views_prepared = True
            for panel in list(self.panels.values()):
                panel.prepare_view()
            QTimer.singleShot(0, self.build_remaining_panels)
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
        UiThreadGarbageCollector.freeze_long_lived()  # (the panels live as long as the window)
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
            UiThreadGarbageCollector.freeze_long_lived()  # (the 3D and plot stack, imported for good)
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
