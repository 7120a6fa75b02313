"""What a cleanup preview changed: a table of every step's change and the per-step change map in the 3D view.

The table (one row per step and one for the whole pipeline: faces before -> after, area removed and added, the
largest and mean displacement) comes from a core.cleanup_changes.MeasuredCleanup. The map choice draws the preview
coloured by the chosen step's displacement in mm (each vertex of the result: how far that step moved it from the
surface it was given) with the triangles the step removed drawn over it in red, so damage is visible.
"""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QColor
from PySide6.QtWidgets import (QAbstractItemView, QComboBox, QHBoxLayout, QHeaderView, QLabel, QTableWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

CHANGE_COLUMNS = ("step", "faces", "removed mm²", "added mm²", "max moved mm", "mean mm")
REMOVED_COLOUR = "#e0413c"
CHANGED_COLOUR = "#c0392b"  # table rows of steps that removed or moved the surface (readable on light and dark)
MAP_FLOOR_MM = 0.5  # the colour range spans at least 0 .. this (the limit for a clean scan)


class CleanupChangesView(QWidget):
    """The change table and the change-map choice. ``map_chosen(int)``: -1 = the plain preview, k = step k,
    len(steps) = the whole pipeline."""

    map_chosen = Signal(int)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.table = QTableWidget(0, len(CHANGE_COLUMNS), objectName="cleanup_changes")
        self.table.setHorizontalHeaderLabels(list(CHANGE_COLUMNS))
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.horizontalHeader().setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.table.verticalHeader().hide()
        self.table.verticalHeader().setDefaultSectionSize(20)
        self.table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SelectionMode.SingleSelection)
        layout.addWidget(self.table)
        row = QHBoxLayout()
        row.addWidget(QLabel("Show"))
        self.map_combo = QComboBox(objectName="change_map")
        self.map_combo.setToolTip("Colour the preview by how far a step moved the surface (mm); what it removed is "
                                  "drawn in red")
        row.addWidget(self.map_combo, 1)
        layout.addLayout(row)
        self.measured = None
        self.map_combo.currentIndexChanged.connect(self._on_combo)
        self.table.currentCellChanged.connect(lambda r, _c, _pr, _pc: self.choose_map(r) if r >= 0 else None)
        self.set_changes(None)

    def set_changes(self, measured) -> None:
        """Show `measured` (a MeasuredCleanup, or None to clear); the map choice goes back to the plain preview."""
        self.measured = measured
        changes = () if measured is None else measured.steps + (measured.total,)
        self.table.blockSignals(True)
        self.map_combo.blockSignals(True)
        self.table.setRowCount(len(changes))
        for row, change in enumerate(changes):
            cells = (change.kind if row < len(changes) - 1 else "whole pipeline",
                     f"{change.n_faces_before:,} → {change.n_faces_after:,}", f"{change.area_removed_mm2:.1f}",
                     f"{change.area_added_mm2:.1f}", f"{change.max_displacement_mm:.3f}",
                     f"{change.mean_displacement_mm:.4f}")
            for column, text in enumerate(cells):
                item = QTableWidgetItem(text)
                item.setToolTip(change.label)
                if column:
                    item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                if change.area_removed_mm2 > 0 or change.max_displacement_mm > MAP_FLOOR_MM:
                    item.setForeground(QColor(CHANGED_COLOUR))  # this step changed the surface
                self.table.setItem(row, column, item)
        self.table.setFixedHeight(24 + 20 * max(len(changes), 1) + 4)
        self.map_combo.clear()
        self.map_combo.addItem("the preview (texture / shading)", -1)
        for index, change in enumerate(changes):
            name = change.label if index < len(changes) - 1 else "the whole pipeline"
            self.map_combo.addItem(f"change map: {name}", index)
        self.table.blockSignals(False)
        self.map_combo.blockSignals(False)
        self.setVisible(measured is not None)

    def choose_map(self, index: int) -> None:
        """Choose the map shown: -1 the plain preview, k step k, len(steps) the whole pipeline."""
        position = self.map_combo.findData(index)
        if position >= 0 and position != self.map_combo.currentIndex():
            self.map_combo.setCurrentIndex(position)

    @property
    def chosen(self) -> int:
        return -1 if self.map_combo.currentData() is None else int(self.map_combo.currentData())

    def _on_combo(self, _position: int) -> None:
        self.map_chosen.emit(self.chosen)

    def map_values(self, index: int) -> tuple[np.ndarray, np.ndarray, str] | None:
        """(per-vertex mm on the result (n,), removed triangles (k, 3, 3), label) of map `index`, None for -1."""
        if self.measured is None or index < 0:
            return None
        if index < len(self.measured.steps):
            change = self.measured.steps[index]
            return self.measured.step_maps[index], change.removed_triangles, change.label
        total = self.measured.total
        return total.displacement_mm, total.removed_triangles, "the whole pipeline"


def draw_change_map(plotter, display, values: np.ndarray, removed_triangles: np.ndarray) -> None:
    """Draw `display` (a gui.views.scan_display.DisplayMesh) coloured by `values` (per vertex of the mesh it shows,
    mm) as the actor "scan", and `removed_triangles` (k, 3, 3) in red as the actor "removed" (UI thread)."""
    import pyvista as pv

    from gui.views.scan_display import scan_polydata

    poly = scan_polydata(display)
    shown = np.nan_to_num(display.vertex_values(values), nan=0.0)
    poly.point_data["moved (mm)"] = shown
    top = max(float(shown.max(initial=0.0)), MAP_FLOOR_MM)
    plotter.remove_actor("scan", render=False)
    clear_change_map(plotter)
    actor = plotter.add_mesh(poly, scalars="moved (mm)", cmap="viridis", clim=(0.0, top), name="scan",
                             reset_camera=False, smooth_shading=False, render=False,
                             scalar_bar_args={"title": "moved (mm)", "vertical": True,
                                              "position_x": 0.86, "position_y": 0.1, "height": 0.8, "width": 0.06,
                                              "color": "white"})
    actor.prop.interpolation = "phong"
    if len(removed_triangles):
        corners = np.asarray(removed_triangles, dtype=np.float64).reshape(-1, 3)
        faces = np.arange(len(corners)).reshape(-1, 3)
        plotter.add_mesh(pv.PolyData.from_regular_faces(corners, faces), color=REMOVED_COLOUR, opacity=0.6,
                         name="removed", reset_camera=False, render=False)


def clear_change_map(plotter) -> None:
    """Remove what :func:`draw_change_map` added besides the scan actor."""
    plotter.remove_actor("removed", render=False)
    if plotter.scalar_bars:
        plotter.remove_scalar_bar()
