"""The Annotate panel's files (a part of gui.panels.annotate.AnnotatePanel, kept in its own module): the autosave
into the workspace (or the recovery workspace) after every change, and Import / Export of .json, MeshLab .pp and 3D
Slicer .mrk.json annotations."""

from __future__ import annotations

import dataclasses

import logging
from pathlib import Path

from PySide6.QtWidgets import QFileDialog

from core.annotation import (
    export_pp, export_slicer, import_pp, import_slicer, load_annotation, save_annotation,
)
from core.errors import OmoteError
from gui.workers import report_error

log = logging.getLogger("omote.gui")

FILE_FILTER = "Omote annotation (*.json);;MeshLab picked points (*.pp);;3D Slicer markups (*.mrk.json)"


class AnnotationFiles:
    """Mixed into AnnotatePanel: needs its ``document``, ``template``, ``state``, ``scan``, ``scan_path`` and
    ``push``."""

    # -- workspace autosave --------------------------------------------------------------------------------------

    def autosave(self) -> bool:
        """Write the annotation into the workspace (one transaction). Called after every change."""
        annotation = self.state.annotation
        workspace = self.document.workspace_or_recovery()
        if annotation is None or workspace is None or self.scan is None:
            return False
        try:
            with workspace.transaction():
                if self._workspace_scan_id is None:
                    name = Path(self.scan_path).name if self.scan_path else "annotated scan"
                    self._workspace_scan_id = workspace.add_scan(
                        name, self.scan, source=self.scan_path, metadata={"sha256": annotation.scan_hash})
                workspace.set_annotation(self._workspace_scan_id, annotation.to_json())
        except (OmoteError, OSError) as error:
            self.last_autosave_error = str(error)
            log.warning("annotation autosave failed: %s", error)
            return False
        self.autosave_count += 1
        return True

    # -- files -----------------------------------------------------------------------------------------------------

    def import_file(self, path: str | Path) -> None:
        path = Path(path)
        annotation = self.state.annotation
        if annotation is None:
            raise OmoteError("open a scan before importing an annotation")
        name = path.name.lower()
        if name.endswith(".pp"):
            after = import_pp(path, self.scan, self.template, annotation)
        elif name.endswith(".mrk.json"):
            after = import_slicer(path, self.scan, self.template, annotation)
        else:
            loaded = load_annotation(path, self.template, self.scan)
            # the file's landmarks, lines, closed openings and confidence, on this scan's own record
            after = dataclasses.replace(loaded, lines={**annotation.lines, **loaded.lines},
                                        template_name=annotation.template_name, scan_id=annotation.scan_id,
                                        scan_path=annotation.scan_path, scan_hash=annotation.scan_hash,
                                        n_scan_faces=annotation.n_scan_faces)
        self.push(after, f"import {path.name}")

    def export_file(self, path: str | Path) -> Path:
        path = Path(path)
        annotation = self.state.annotation
        if annotation is None:
            raise OmoteError("nothing to export: open a scan first")
        name = path.name.lower()
        if name.endswith(".pp"):
            return export_pp(path, annotation)
        if name.endswith(".mrk.json"):
            return export_slicer(path, annotation)
        return save_annotation(path, annotation)

    def _import_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Import annotation", "", FILE_FILTER)
        if path:
            try:
                self.import_file(path)
            except OmoteError as error:
                report_error(self, "importing an annotation", error)

    def _export_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export annotation", "", FILE_FILTER)
        if path:
            try:
                self.export_file(path)
            except OmoteError as error:
                report_error(self, "exporting the annotation", error)
