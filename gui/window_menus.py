"""The main window's menus and file actions (a part of gui.app.MainWindow, kept in its own module): the actions
and menus, the undo history dock, the View menu of panels, File dialogs (open a database, import scans, export a
screenshot or the model) and dropping files on the window."""

from __future__ import annotations

import logging
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtGui import QAction, QKeySequence, QShortcut
from PySide6.QtWidgets import QApplication, QDockWidget, QFileDialog, QUndoView

from core.jobs import read_mesh_job
from gui.workers import run_job

log = logging.getLogger("omote.gui")

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".vtk", ".vtp", ".gltf", ".glb", ".wrl")


class MenuActions:
    """Mixed into gui.app.MainWindow: needs its ``document``, ``panels``, ``docks``, ``views``, ``settings`` and the
    workspace actions."""

    # -- actions and menus ---------------------------------------------------------------------------------------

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

