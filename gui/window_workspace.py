"""The main window's workspace and recent-file actions (a part of gui.app.MainWindow, kept in its own module).

File > New / Open / Save / Save As write the Document's state into a core.workspace.Workspace; the autosave timer
writes a snapshot (into the open workspace, or the recovery workspace in the user cache for untitled work), and a
restart after a crash restores it. Recent workspaces and databases are kept in QSettings.
"""

from __future__ import annotations

import logging
from pathlib import Path

from PySide6.QtWidgets import QFileDialog, QMessageBox

from core.errors import OmoteError

log = logging.getLogger("omote.gui")

APP_NAME = "Omote"
MAX_RECENT = 8


class WorkspaceActions:
    """Mixed into gui.app.MainWindow: needs its ``document``, ``settings``, ``workspace``, ``_recovery``,
    ``show_error``, ``recent_menu`` and ``open_database``."""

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
