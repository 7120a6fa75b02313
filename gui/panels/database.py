"""The Database panel: the subjects table, the PCA controls and explained-variance plot (the dock), and the PC-space
scatter with a 3D face view (the central "Database" tab).

Views listen, commands change: the table, the spin box, the combo boxes and the scatter push SetSelection /
SetModelParams; the Document's signals redraw everything here (with this panel's own signals blocked).
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QItemSelection, QItemSelectionModel, QSortFilterProxyModel, Qt, QTimer
from PySide6.QtGui import QStandardItem, QStandardItemModel
from PySide6.QtWidgets import (
    QAbstractItemView,
    QButtonGroup,
    QCheckBox,
    QComboBox,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QLineEdit,
    QRadioButton,
    QSpinBox,
    QSplitter,
    QTableView,
    QVBoxLayout,
    QWidget,
)
from superqt.utils import qdebounced

from gui.commands import SetModelParams, SetSelection
from gui.document import ModelParams
from gui.panels import Panel, register_panel
from gui.views.mesh_view import MeshView
from gui.panels.database_figure import DatabaseFigure, posture_caption
from gui.views.pc_scatter import PCScatter, fix_axis_sizes
from gui.workers import ProgressBar

COLUMNS = ("Subject", "Sex", "Group", "Age", "Postures")
FACE_DELAY_MS = 16  # a clicked point's face is rendered this long after the click's own response
SUBJECT_ROLE = Qt.ItemDataRole.UserRole + 1


@register_panel
class DatabasePanel(DatabaseFigure, Panel):
    key = "database"
    title = "Database"
    object_name = "database_panel"

    def __init__(self, document, main_window) -> None:
        super().__init__(document, main_window)
        self._point_rows = np.zeros(0, dtype=int)  # database shape index of each scatter point
        self._shown_face: tuple[str, str] | None = None
        self._pending_face: tuple[str, str] | None = None
        # A click answers at once (selection in the table and scatter); the 3D face follows a frame later, after that
        # repaint (Qt paints widget updates on a ~5 ms timer; rendering the face costs tens of ms with software
        # OpenGL), and clicks in between show only the last face.
        self._show_face_later = qdebounced(self._show_pending_face, timeout=FACE_DELAY_MS, parent=self)
        self._build_controls()
        self._build_view()
        doc = document
        doc.database_changed.connect(self._on_database_changed)
        doc.model_params_changed.connect(self._on_model_params_changed)
        doc.model_changed.connect(self._on_model_changed)
        doc.selection_changed.connect(self._on_selection_changed)
        doc.input_changed.connect(self._update_highlights)
        doc.estimate_changed.connect(self._update_highlights)
        doc.database_loading_changed.connect(self._on_database_loading_changed)
        self._on_database_changed()

    # -- construction --------------------------------------------------------------------------------------------

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        self.summary = QLabel("No database open. File > Open Database…, or File > Open Demo Database.")
        self.summary.setWordWrap(True)
        self.summary.setObjectName("database_summary")
        layout.addWidget(self.summary)
        # a database being opened or prepared (the demo's first use): its progress here, where the user looks
        self.loading_bar = ProgressBar()
        self.loading_bar.setObjectName("database_loading_bar")
        self.loading_bar.setRange(0, 1000)
        self.loading_bar.setTextVisible(False)
        self.loading_bar.setVisible(False)
        layout.addWidget(self.loading_bar)

        self.filter_edit = QLineEdit()
        self.filter_edit.setPlaceholderText("Filter subjects (id, sex, group, age)…")
        self.filter_edit.setClearButtonEnabled(True)
        layout.addWidget(self.filter_edit)
        self.table_model = QStandardItemModel(0, len(COLUMNS), self)
        self.table_model.setHorizontalHeaderLabels(COLUMNS)
        self.proxy = QSortFilterProxyModel(self)
        self.proxy.setSourceModel(self.table_model)
        self.proxy.setFilterKeyColumn(-1)
        self.proxy.setFilterCaseSensitivity(Qt.CaseSensitivity.CaseInsensitive)
        self.proxy.setSortRole(Qt.ItemDataRole.UserRole)
        self.filter_edit.textChanged.connect(self.proxy.setFilterFixedString)
        self.table = QTableView()
        self.table.setObjectName("subjects_table")
        self.table.setModel(self.proxy)
        self.table.setSortingEnabled(True)
        self.table.sortByColumn(0, Qt.SortOrder.AscendingOrder)
        self.table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SelectionMode.ExtendedSelection)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        self.table.verticalHeader().setDefaultSectionSize(20)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.selectionModel().selectionChanged.connect(self._on_table_selection)
        layout.addWidget(self.table, 3)

        pca = QGroupBox("PCA model")
        form = QFormLayout(pca)
        self.components_spin = QSpinBox()
        self.components_spin.setObjectName("components_spin")
        self.components_spin.setRange(1, 1)
        self.components_spin.setKeyboardTracking(False)
        self.components_spin.setToolTip("Leading principal components kept (at most the number of shapes - 1)")
        self.components_spin.valueChanged.connect(self._on_components_edited)
        form.addRow("Components", self.components_spin)
        self.shapes_combo = QComboBox()
        self.shapes_combo.setObjectName("shapes_combo")
        self.shapes_combo.setToolTip("Which shapes the model is built from")
        self.shapes_combo.currentIndexChanged.connect(self._on_shapes_edited)
        form.addRow("Shapes", self.shapes_combo)
        self.model_label = QLabel("")
        self.model_label.setWordWrap(True)
        form.addRow(self.model_label)
        layout.addWidget(pca)

        self.variance_plot = pg.PlotWidget(background="#1e1e1e")
        self.variance_plot.setObjectName("variance_plot")
        self.variance_plot.setMinimumHeight(170)
        self.variance_plot.setMenuEnabled(False)
        self.variance_plot.setMouseEnabled(False, False)
        plot = self.variance_plot.getPlotItem()
        plot.setTitle("Explained variance", color="#dddddd", size="9pt")
        plot.setLabel("bottom", "component")
        plot.setLabel("left", "%")
        plot.showGrid(y=True, alpha=0.2)
        fix_axis_sizes(plot, 46, 40)  # ("100" and "%"; the components' numbers and "component")
        self.variance_bars = pg.BarGraphItem(x=[], height=[], width=0.8, brush="#56B4E9")
        self.cumulative_curve = pg.PlotDataItem(pen=pg.mkPen("#E69F00", width=2), symbol="o", symbolSize=3,
                                                symbolBrush="#E69F00", symbolPen=None)
        plot.addItem(self.variance_bars)
        plot.addItem(self.cumulative_curve)
        legend = plot.addLegend(offset=(-5, 5), labelTextColor="#dddddd", brush=pg.mkBrush(20, 20, 20, 190))
        legend.addItem(self.variance_bars, "each")
        legend.addItem(self.cumulative_curve, "cumulative")
        layout.addWidget(self.variance_plot, 2)

    def _build_view(self) -> None:
        view = QWidget()
        view.setObjectName("database_view")
        outer = QVBoxLayout(view)
        outer.setContentsMargins(4, 4, 4, 4)
        bar = QHBoxLayout()
        self.x_combo, self.y_combo = QComboBox(), QComboBox()
        self.x_combo.setObjectName("x_pc_combo")
        self.y_combo.setObjectName("y_pc_combo")
        for label, combo in (("x:", self.x_combo), ("y:", self.y_combo)):
            bar.addWidget(QLabel(label))
            combo.setSizeAdjustPolicy(QComboBox.SizeAdjustPolicy.AdjustToContents)
            combo.currentIndexChanged.connect(self._redraw_scatter)
            bar.addWidget(combo)
        bar.addSpacing(12)
        bar.addWidget(QLabel("colour by:"))
        self.colour_combo = QComboBox()
        self.colour_combo.setObjectName("colour_combo")
        self.colour_combo.currentIndexChanged.connect(self._redraw_scatter)
        bar.addWidget(self.colour_combo)
        bar.addSpacing(12)
        self.mode_group = QButtonGroup(view)
        for mode, text, tip in (("pan", "Pan/zoom", "Drag to pan, wheel to zoom"),
                                ("box", "Box", "Drag a rectangle to select subjects"),
                                ("lasso", "Lasso", "Drag a free shape to select subjects")):
            button = QRadioButton(text)
            button.setToolTip(tip)
            button.setProperty("mode", mode)
            button.setChecked(mode == "pan")
            self.mode_group.addButton(button)
            bar.addWidget(button)
        self.mode_group.buttonToggled.connect(
            lambda button, checked: checked and self.scatter.set_mode(button.property("mode")))
        bar.addSpacing(12)
        self.arrows_check = QCheckBox("posture arrows")
        self.arrows_check.setToolTip("For selected subjects, arrows from the neutral to each posture (as in the "
                                     "paper's figure 1)")
        self.arrows_check.setChecked(True)
        self.arrows_check.toggled.connect(self._on_selection_changed)
        bar.addWidget(self.arrows_check)
        bar.addStretch(1)
        self.hover_text = QLabel("")
        self.hover_text.setObjectName("hover_text")
        bar.addWidget(self.hover_text)
        outer.addLayout(bar)

        splitter = QSplitter(Qt.Orientation.Horizontal)
        self.scatter = PCScatter()
        self.scatter.point_hovered.connect(self._on_point_hovered)
        self.scatter.point_clicked.connect(self._on_point_clicked)
        self.scatter.region_selected.connect(self._on_region_selected)
        splitter.addWidget(self.scatter)
        self.mesh_view = MeshView(caption="click a point to see that face")
        splitter.addWidget(self.mesh_view)
        splitter.setStretchFactor(0, 3)
        splitter.setStretchFactor(1, 2)
        splitter.setSizes([700, 450])
        outer.addWidget(splitter, 1)
        self._view = view

    def view(self) -> QWidget:
        return self._view

    def prepare_view(self) -> None:
        """The 3D view's QtInteractor while the database is still opening, when the view is on screen: made in this
        turn, shown (its first frame) in the next."""
        if self._view.isVisible() and not self.mesh_view.closed:
            self.mesh_view.make_plotter()
            QTimer.singleShot(0, self._show_plotter)

    def _show_plotter(self) -> None:
        if not self.mesh_view.closed:
            self.mesh_view.plotter  # noqa: B018 - shown on first use

    def close_views(self) -> None:
        self._show_face_later.cancel()
        self._pending_face = None
        self.mesh_view.close()

    def is_busy(self) -> bool:
        """A clicked face is still to be shown (screenshots wait for it)."""
        return self._pending_face is not None

    # -- Document -> widgets ------------------------------------------------------------------------------------

    def _on_database_loading_changed(self) -> None:
        report = self.document.database_loading
        self.loading_bar.setVisible(report is not None)
        if report is not None:
            self.loading_bar.setValue(int(round(1000 * min(max(report.fraction, 0.0), 1.0))))
            message = report.message[:1].upper() + report.message[1:] if report.message else "Opening a database"
            self.summary.setText(f"{message}…")
        elif self.document.database is None:
            self.summary.setText("No database open. File > Open Database…, or File > Open Demo Database.")

    def _on_database_changed(self) -> None:
        database = self.document.database
        self.table.selectionModel().blockSignals(True)
        self.table_model.removeRows(0, self.table_model.rowCount())
        self._point_rows = np.zeros(0, dtype=int)
        self.scatter.set_points(np.zeros((0, 2)), [], [])
        self.scatter.set_arrows(np.zeros((0, 2)), np.zeros((0, 2)))
        self.scatter.set_highlights(None)
        self._update_variance(None)
        if database is None:
            self._on_database_loading_changed()
            self.table.selectionModel().blockSignals(False)
            self.mesh_view.clear("click a point to see that face")
            self._fill_shapes_combo()
            return
        name = self.document.database_path.name if self.document.database_path else "demo database"
        n_postures = len(database.posture_names)
        self.summary.setText(
            f"<b>{name}</b>: {database.n_shapes} shapes of {len(database.subject_ids)} subjects in "
            f"{n_postures} postures, {database.n_vertices} vertices (template {database.template.name})")
        self.table.setSortingEnabled(False)
        for subject in database.subject_ids:
            meta = database.metadata[subject]
            postures = database.postures_of(subject)
            cells = [subject, meta.get("sex", ""), meta.get("group", ""), meta.get("age", ""),
                     f"{len(postures)}/{n_postures}"]
            sort_keys = [subject, str(cells[1]), str(cells[2]), _number(cells[3]), len(postures)]
            items = []
            for text, key in zip(cells, sort_keys):
                item = QStandardItem("" if text is None else str(text))
                item.setData(key, Qt.ItemDataRole.UserRole)
                item.setData(subject, SUBJECT_ROLE)
                items.append(item)
            items[4].setToolTip(", ".join(postures))
            self.table_model.appendRow(items)
        self.table.setSortingEnabled(True)
        self.table.selectionModel().blockSignals(False)
        self._fill_shapes_combo()
        self._fill_colour_combo()
        self._on_model_params_changed()
        self.model_label.setText("building the model…")
        first = database.subject_ids[0]
        # the face a turn later (as a clicked point's): filling the table and rendering the face are two stalls of
        # the UI thread, not one twice as long
        self._pending_face = (first, "neutral" if database.has(first, "neutral") else database.postures_of(first)[0])
        self._show_face_later()

    def _fill_shapes_combo(self) -> None:
        database = self.document.database
        self.shapes_combo.blockSignals(True)
        self.shapes_combo.clear()
        self.shapes_combo.addItem("all shapes", "all")
        if database is not None:
            for posture in database.posture_names:
                self.shapes_combo.addItem(f"posture: {posture_caption(posture)}", f"posture:{posture}")
            groups = sorted({str(m["group"]) for m in database.metadata.values() if m.get("group") not in (None, "")})
            for group in groups:
                self.shapes_combo.addItem(f"group: {group}", f"group:{group}")
        self.shapes_combo.blockSignals(False)

    def _fill_colour_combo(self) -> None:
        database = self.document.database
        current = self.colour_combo.currentData()
        self.colour_combo.blockSignals(True)
        self.colour_combo.clear()
        self.colour_combo.addItem("posture", "posture")
        keys = sorted({k for meta in database.metadata.values() for k in meta if k != "notes"}) if database else []
        for key in keys:
            self.colour_combo.addItem(key, key)
        index = self.colour_combo.findData(current)
        self.colour_combo.setCurrentIndex(max(index, 0))
        self.colour_combo.blockSignals(False)

    def _on_model_params_changed(self) -> None:
        params = self.document.model_params
        database = self.document.database
        self.components_spin.blockSignals(True)
        self.shapes_combo.blockSignals(True)
        if database is not None:
            self.components_spin.setRange(1, max(1, len(params.rows(database)) - 1))
        self.components_spin.setValue(params.n_components)
        index = self.shapes_combo.findData(params.selection)
        self.shapes_combo.setCurrentIndex(max(index, 0))
        self.components_spin.blockSignals(False)
        self.shapes_combo.blockSignals(False)
        if self.document.model_built_for != params and database is not None:
            self.model_label.setText("building the model…")

    def _on_model_changed(self) -> None:
        doc = self.document
        model = doc.model
        self._update_variance(model)
        if model is None:
            self._point_rows = np.zeros(0, dtype=int)
            self.scatter.set_points(np.zeros((0, 2)), [], [])
            error = doc.model_error
            self.model_label.setText(f"no model: {error}" if error and doc.database is not None else "")
            return
        ratio = model.variance_ratio
        self.model_label.setText(
            f"{model.n_components} components of {model.n_samples} shapes explain {ratio.sum() * 100:.1f}% "
            f"(PC1 {ratio[0] * 100:.1f}%)")
        for combo, default in ((self.x_combo, 0), (self.y_combo, min(1, model.n_components - 1))):
            current = combo.currentIndex()
            combo.blockSignals(True)
            combo.clear()
            for k in range(model.n_components):
                combo.addItem(f"PC{k + 1}  (mm, {ratio[k] * 100:.1f}%)", k)
            combo.setCurrentIndex(current if 0 <= current < model.n_components else default)
            combo.blockSignals(False)
        self._point_rows = np.asarray(doc.model_rows, dtype=int)
        self._redraw_scatter(autorange=True)

    def _update_variance(self, model) -> None:
        if model is None:
            self.variance_bars.setOpts(x=[], height=[])
            self.cumulative_curve.setData([], [])
            return
        ratio = model.variance_ratio * 100
        shown = min(len(ratio), 60)
        x = np.arange(1, shown + 1)
        self.variance_bars.setOpts(x=x, height=ratio[:shown], width=0.8)
        self.cumulative_curve.setData(x, np.cumsum(ratio)[:shown])
        self.variance_plot.getPlotItem().setRange(xRange=(0.3, shown + 0.7), yRange=(0, 100), padding=0.02)

    def _on_selection_changed(self, *_args) -> None:
        doc = self.document
        database = doc.database
        selected = set(doc.selected_subjects)
        # the table
        selection_model = self.table.selectionModel()
        selection_model.blockSignals(True)
        selection = QItemSelection()
        for row in range(self.table_model.rowCount()):
            if self.table_model.item(row, 0).text() in selected:
                left = self.proxy.mapFromSource(self.table_model.index(row, 0))
                right = self.proxy.mapFromSource(self.table_model.index(row, len(COLUMNS) - 1))
                if left.isValid():
                    selection.select(left, right)
        selection_model.select(selection, QItemSelectionModel.SelectionFlag.ClearAndSelect)
        selection_model.blockSignals(False)
        self.table.viewport().update()
        # the scatter
        if database is None or doc.model_coefficients is None or len(self._point_rows) == 0:
            return
        rows = self._point_rows
        chosen = np.array([database.subjects[r] in selected for r in rows], dtype=bool)
        self.scatter.set_selected(np.flatnonzero(chosen))
        self._update_arrows()

    # -- widgets -> commands ------------------------------------------------------------------------------------

    def _push(self, command) -> None:
        self.document.undo_stack.push(command)

    def _on_components_edited(self, value: int) -> None:
        params = self.document.model_params
        if value != params.n_components:
            self._push(SetModelParams(self.document, ModelParams(value, params.selection)))

    def _on_shapes_edited(self, _index: int) -> None:
        selection = self.shapes_combo.currentData()
        params = self.document.model_params
        if selection and selection != params.selection:
            database = self.document.database
            n = len(ModelParams(params.n_components, selection).rows(database)) if database is not None else 2
            count = max(1, min(params.n_components, n - 1))
            self._push(SetModelParams(self.document, ModelParams(count, selection), merge=False))

    def _on_table_selection(self, *_args) -> None:
        subjects = []
        for index in self.table.selectionModel().selectedRows(0):
            subjects.append(index.data(SUBJECT_ROLE))
        ordered = [s for s in (self.document.database.subject_ids if self.document.database else ())
                   if s in set(subjects)]
        if tuple(ordered) != self.document.selected_subjects:
            self._push(SetSelection(self.document, ordered))

    def _on_point_hovered(self, index: int) -> None:
        self.hover_text.setText(self.scatter.names[index] if index >= 0 else "")

    def _on_point_clicked(self, index: int, modifiers) -> None:
        database = self.document.database
        if database is None or not 0 <= index < len(self._point_rows):
            return
        row = self._point_rows[index]
        subject, posture = database.subjects[row], database.postures[row]
        current = self.document.selected_subjects
        if modifiers & Qt.KeyboardModifier.ControlModifier:
            subjects = tuple(s for s in current if s != subject) if subject in current else (*current, subject)
        else:
            subjects = (subject,)
        if subjects != current:
            self._push(SetSelection(self.document, subjects))
        self._pending_face = (subject, posture)
        self._show_face_later()

    def _show_pending_face(self) -> None:
        if self._pending_face is not None and not self.mesh_view.has_plotter and not self.mesh_view.closed:
            # the view's first face: its QtInteractor in this turn, the face and its first frame in the next (each
            # costs ~0.1-0.3 s of the UI thread with software OpenGL; not both in one stall)
            self.mesh_view.plotter  # noqa: B018 - made on first use
            QTimer.singleShot(0, self._show_pending_face)
            return
        if self._pending_face is not None:
            subject, posture = self._pending_face
            self._pending_face = None
            database = self.document.database
            if database is not None and database.has(subject, posture):
                self.show_face(subject, posture)

    def _on_region_selected(self, indices) -> None:
        database = self.document.database
        if database is None:
            return
        subjects = dict.fromkeys(database.subjects[self._point_rows[i]] for i in np.asarray(indices, dtype=int))
        if tuple(subjects) != self.document.selected_subjects:
            self._push(SetSelection(self.document, tuple(subjects)))

    # -- the 3D view -------------------------------------------------------------------------------------------

    def show_face(self, subject: str, posture: str) -> None:
        database = self.document.database
        if database is None:
            return
        self._pending_face = None
        self._shown_face = (subject, posture)
        self.mesh_view.show_mesh(database.shape(subject, posture), database.faces,
                                 f"{subject} · {posture_caption(posture)}", template=database.template)

    def show_mesh(self, vertices, faces, caption: str) -> None:
        """Show any mesh (a dropped file) in the 3D view."""
        self._shown_face = None
        self._pending_face = None
        self._show_face_later.cancel()
        self.mesh_view.show_mesh(vertices, faces, caption, reset_camera=True)
        self.document.request_view("database")

    @property
    def shown_face(self) -> tuple[str, str] | None:
        return self._shown_face


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("inf")
