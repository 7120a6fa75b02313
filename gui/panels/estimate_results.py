"""The Estimate panel's results (a part of gui.panels.estimate.EstimatePanel, kept in its own module): the grid of
the estimated postures and the neighbour table from the Document's estimate, the colouring, and the export (each
posture as PLY / OBJ, and a contact-sheet PNG of the grid)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFileDialog, QTableWidgetItem

from core.errors import OmoteError
from core.estimate import Estimate
from gui.export import export_postures, save_contact_sheet
from gui.workers import report_error


class EstimateResults:
    """Mixed into EstimatePanel: needs its Document, ``grid``, ``neighbour_table``, ``colour_combo``,
    ``export_format``, ``_truth``, ``_normals``, ``_input``, ``_input_texture`` and ``_input_colours``."""

    # -- results -------------------------------------------------------------------------------------------------

    def _on_estimate_changed(self) -> None:
        estimate: Estimate | None = self.document.estimate
        self.neighbour_table.setRowCount(0)
        if estimate is None or self.document.database is None:
            return
        unit = "sd" if estimate.metric == "mahalanobis" else "mm"  # PC scores are mm (orthonormal components)
        self.neighbour_table.setHorizontalHeaderLabels(["subject", f"distance ({unit})", "weight"])
        self.neighbour_table.setRowCount(len(estimate.neighbours))
        for row, neighbour in enumerate(estimate.neighbours):
            for col, text in enumerate((neighbour.subject, f"{neighbour.distance:.2f}", f"{neighbour.weight:.3f}")):
                item = QTableWidgetItem(text)
                if col:
                    item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                self.neighbour_table.setItem(row, col, item)
        labels = {p: ("neutral (input)" if p == "neutral" else f"est. {p.replace('_', ' ')}") for p in estimate.shapes}
        shapes = self.shown_shapes()
        normals = self._normals if all(p in self._normals for p in estimate.shapes) else None
        if normals is not None and shapes["neutral"] is not estimate.shapes["neutral"]:
            normals = {p: n for p, n in normals.items() if p != "neutral"}  # (the grid computes the input's)
        self.grid.set_shapes(shapes, self.document.database.faces, labels=labels, render=False,
                             normals=normals, template=self.document.database.template)
        texture = self._input_texture()
        self.grid.set_texture(*(texture or (None, None)))
        self.grid.set_vertex_colours(self._input_colours())
        self.grid.set_references(self._truth or None, render=False)
        self._update_colouring()

    def shown_shapes(self) -> dict[str, np.ndarray]:
        """The grid's shapes: the input neutral as given (not its reconstruction in the model, which is what
        ``estimate.shapes["neutral"]`` holds without keep_detail), then the estimated postures."""
        estimate = self.document.estimate
        shapes = dict(estimate.shapes)
        given, _subject = self._input()
        if given is not None and np.shape(given) == np.shape(shapes["neutral"]):
            shapes["neutral"] = np.asarray(given, dtype=np.float64)
        return shapes

    def colour_values(self) -> dict[str, np.ndarray] | None:
        """The per-vertex values of the current colouring (posture -> (N,) mm), or None for plain / texture."""
        estimate = self.document.estimate
        mode = self.colour_combo.currentData()
        if estimate is None:
            return None
        if mode == "displacement":  # each estimate from the estimated neutral (the input's own: zero)
            neutral = estimate.shapes["neutral"]
            values = {p: np.linalg.norm(s - neutral, axis=1) for p, s in estimate.shapes.items()}
            values["neutral"] = np.zeros(len(neutral))
            return values
        if mode == "error" and self._truth:
            return {p: np.linalg.norm(s - self._truth[p], axis=1) for p, s in self.shown_shapes().items()
                    if p in self._truth}
        return None

    def _update_colouring(self) -> None:
        if self.document.estimate is None:
            return
        mode = self.colour_combo.currentData()
        values = self.colour_values()
        if values is not None:
            self.grid.set_colouring("scalars", values, title=self.colour_combo.currentText())  # its words and unit
        else:
            self.grid.set_colouring("texture" if mode == "texture" else "plain")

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
