"""The Estimate panel's export (a part of gui.panels.estimate.EstimatePanel, kept in its own module): each posture
as PLY / OBJ, and a contact-sheet PNG of the grid."""

from __future__ import annotations

from pathlib import Path

from PySide6.QtWidgets import QFileDialog

from core.errors import OmoteError
from gui.export import export_postures, save_contact_sheet
from gui.workers import report_error


class EstimateExport:
    """Mixed into EstimatePanel: needs its Document, ``grid``, ``export_format``, ``_input_texture`` and
    ``_input_colours``."""

    # -- export --------------------------------------------------------------------------------------------------

    def export_meshes(self, folder: str | Path, suffix: str = ".ply") -> list[Path]:
        estimate = self.document.estimate
        if estimate is None:
            raise OmoteError("run an estimate first")
        texture = self._input_texture()
        prefix = self.document.input_subject or (self.document.input_mesh_path.stem
                                                  if self.document.input_mesh_path else "estimate")
        return export_postures(folder, estimate.shapes, self.document.database.faces, suffix, prefix,
                               *(texture or (None, None)), colors=None if texture else self._input_colours())

    def export_meshes_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Export the estimated postures into")
        if folder:
            try:
                paths = self.export_meshes(folder, self.export_format.currentText())
            except OmoteError as error:
                report_error(self, "exporting the postures", error)
                return
            self._show_status(f"wrote {len(paths)} meshes to {folder}")

    def caption(self) -> str:
        estimate = self.document.estimate
        if estimate is None:
            return ""
        source = self.document.input_subject or (self.document.input_mesh_path.name
                                                  if self.document.input_mesh_path else "mesh")
        neighbours = ", ".join(f"{n.subject} ({n.weight:.2f})" for n in estimate.neighbours)
        return (f"Omote expression estimate of {source}: {estimate.n_components} components, {estimate.weights} "
                f"weights, {estimate.metric} distance; neighbours {neighbours}")

    def export_sheet(self, path: str | Path) -> Path:
        if self.document.estimate is None:
            raise OmoteError("run an estimate first")
        return save_contact_sheet(path, self.grid.screenshot(), self.caption())

    def export_sheet_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save the contact sheet", "estimate.png", "PNG images (*.png)")
        if path:
            try:
                self.export_sheet(path)
            except OmoteError as error:
                report_error(self, "saving the contact sheet", error)
