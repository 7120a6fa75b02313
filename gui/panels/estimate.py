"""The Estimate panel: a neutral face in, eight estimated postures out, in a 3x3 grid of linked views.

Input
    The input list holds the kinds of input this build can use: a database subject (held out: excluded from the
    model and from the neighbour search), a mesh file in the template's topology, an approved neutral fit of the
    workspace, or a photograph (the database's neutral model fitted to the face in it; shown beside the grid with
    its detected points; see gui.panels.estimate_inputs). Each kind is one :class:`InputKind` in
    ``EstimatePanel.input_kinds``.

Running
    Every change of the input or of an option re-runs the estimate (it is instant for one face). The expensive part,
    the held-out model and the coefficients of every database shape (``core.estimate.ExpressionEstimator`` over the
    Document's shared ShapeSet), is cached per (held-out subject, n_components) and built in a worker when missing;
    the estimate itself then runs on the UI thread in milliseconds.

Results (gui.panels.estimate_results)
    The grid shows the neutral (the input as the method sees it) and the estimated postures; colouring: plain,
    texture (when the input has one, or the colours of a photograph), displacement from the neutral in mm, or the error against the true posture
    (held-out subject only), with one colour bar for all nine views. The true postures can be shown beside the
    estimates. The neighbour table lists subject, distance and weight. Export: each posture as PLY / OBJ, and a
    contact-sheet PNG of the grid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
import numpy as np
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QCheckBox, QComboBox, QFormLayout, QGroupBox, QHBoxLayout, QHeaderView, QLabel, QLineEdit,
    QPushButton, QSpinBox, QSplitter, QStackedWidget, QTableWidget, QVBoxLayout, QWidget,
)

from core.errors import OmoteError
from core.estimate import METRICS, ExpressionEstimator
from gui.commands import SetEstimateParams, SetInputMesh, SetInputSubject
from gui.panels import Panel, register_panel
from gui.panels.estimate_inputs import EstimateInputs
from gui.panels.estimate_results import EstimateResults
from gui.views.expression_grid import ExpressionGrid, vertex_normals
from gui.views.photo_view import PhotoView
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")

WEIGHT_CHOICES = (("paper", "paper (0.50 0.25 0.10 0.10 0.05)"), ("uniform", "uniform"),
                  ("inverse-distance", "inverse distance"), ("custom", "custom…"))
COLOURINGS = (("plain", "plain"), ("texture", "texture"), ("displacement", "displacement from neutral (mm)"),
              ("error", "error against the true posture (mm)"))


@dataclass(frozen=True)
class InputKind:
    """One kind of input the panel offers: key, the label in the list, and whether it can be used now."""

    key: str
    label: str


def build_estimator(database, shape_set, subject: str | None, n_components: int) -> ExpressionEstimator:
    """Worker job: the estimator with `subject` held out (or none), over the shared ShapeSet."""
    excluded = [subject] if subject is not None else []
    return ExpressionEstimator(database, n_components, exclude_subjects=excluded, shape_set=shape_set)


def estimate_job(estimator: ExpressionEstimator, neutral: np.ndarray, params, faces: np.ndarray):
    """Worker job: the estimate and the vertex normals of every shape in it (for the grid)."""
    estimate = estimator.estimate(neutral, n_neighbours=params.n_neighbours, weights=params.weights,
                                  metric=params.metric, group=params.group, keep_detail=params.keep_detail)
    return estimate, {p: vertex_normals(s, faces) for p, s in estimate.shapes.items()}


@register_panel
class EstimatePanel(EstimateInputs, EstimateResults, Panel):
    key = "estimate"
    title = "Estimate"
    object_name = "estimate_panel"

    estimate_finished = Signal()  # an estimate (or an error) was shown; tests wait for this
    photo_finished = Signal()  # a photograph's fit failed or was cancelled (a fitted one: estimate_finished)

    def __init__(self, document, main_window=None) -> None:
        super().__init__(document, main_window)
        self.grid = ExpressionGrid()
        self.grid.setObjectName("expression_grid")
        self.photo_view = PhotoView()
        self.photo_view.setObjectName("estimate_photo")
        self.photo_view.setVisible(False)
        self._view = QSplitter(Qt.Orientation.Horizontal)
        self._view.setObjectName("estimate_view")
        self._view.addWidget(self.photo_view)
        self._view.addWidget(self.grid)
        self._view.setStretchFactor(0, 1)
        self._view.setStretchFactor(1, 3)
        self._photo_job = None
        self._photo_shown = None  # the input photograph the colouring was last chosen for
        self.setAcceptDrops(True)  # a photograph dropped on the panel (gui.panels.estimate_inputs)
        self._estimators: dict[tuple[str | None, int], ExpressionEstimator] = {}
        self._building: tuple | None = None
        self._job = None
        self._updating = False
        self._truth: dict[str, np.ndarray] = {}
        self._request = 0
        self._estimate_jobs: set = set()
        self._normals: dict[str, np.ndarray] = {}
        self.input_kinds = [InputKind("subject", "database subject (held out)"), InputKind("file", "mesh file"),
                            InputKind("fit", "approved neutral fit (workspace)"), InputKind("photo", "photograph")]
        self._build_controls()
        self._run_timer = QTimer(self, singleShot=True, interval=0)
        self._run_timer.timeout.connect(self.run_estimate)
        document.database_changed.connect(self._on_database_changed)
        document.shape_set_changed.connect(self._schedule)
        document.input_changed.connect(self._on_input_changed)
        document.estimate_params_changed.connect(self._on_params_changed)
        document.estimate_changed.connect(self._on_estimate_changed)
        self._on_database_changed()

    # -- controls ------------------------------------------------------------------------------------------------

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        source = QGroupBox("Input neutral")
        form = QFormLayout(source)
        self.kind_combo = QComboBox(objectName="input_kind")
        for kind in self.input_kinds:
            self.kind_combo.addItem(kind.label, kind.key)
        form.addRow("Kind", self.kind_combo)
        self.input_stack = QStackedWidget()
        self.subject_combo = QComboBox(objectName="input_subject")
        self.input_stack.addWidget(self.subject_combo)
        file_row = QWidget()
        file_layout = QHBoxLayout(file_row)
        file_layout.setContentsMargins(0, 0, 0, 0)
        self.file_label = QLabel("no file")
        self.file_button = QPushButton("Open…", objectName="open_input_mesh")
        file_layout.addWidget(self.file_label, 1)
        file_layout.addWidget(self.file_button)
        self.input_stack.addWidget(file_row)
        self.fit_combo = QComboBox(objectName="input_fit")  # approved neutral fits of the workspace (Fit panel)
        self.input_stack.addWidget(self.fit_combo)
        photo_row = QWidget()
        photo_layout = QHBoxLayout(photo_row)
        photo_layout.setContentsMargins(0, 0, 0, 0)
        self.photo_label = QLabel("no photograph", objectName="input_photo")
        self.photo_button = QPushButton("Open…", objectName="open_input_photo")
        self.photo_button.setToolTip("A photograph of one face seen from the front (or drop it on the panel)")
        photo_layout.addWidget(self.photo_label, 1)
        photo_layout.addWidget(self.photo_button)
        self.input_stack.addWidget(photo_row)
        form.addRow("Face", self.input_stack)
        layout.addWidget(source)

        options = QGroupBox("Options")
        form = QFormLayout(options)
        self.components_spin = QSpinBox(objectName="n_components", minimum=1, maximum=1000)
        self.components_spin.setToolTip("Principal components of the model over all shapes of all postures")
        self.neighbours_spin = QSpinBox(objectName="n_neighbours", minimum=1, maximum=100)
        self.weights_combo = QComboBox(objectName="weights")
        for key, label in WEIGHT_CHOICES:
            self.weights_combo.addItem(label, key)
        self.custom_weights = QLineEdit(objectName="custom_weights", placeholderText="e.g. 0.6, 0.3, 0.1")
        self.metric_combo = QComboBox(objectName="metric")
        for metric in METRICS:
            self.metric_combo.addItem(metric, metric)
        self.group_combo = QComboBox(objectName="group")
        self.detail_check = QCheckBox("keep the input's own detail", objectName="keep_detail")
        self.detail_check.setToolTip("Add the estimated change to the input itself instead of its PCA reconstruction")
        form.addRow("Components", self.components_spin)
        form.addRow("Neighbours", self.neighbours_spin)
        form.addRow("Weights", self.weights_combo)
        form.addRow("", self.custom_weights)
        form.addRow("Distance", self.metric_combo)
        form.addRow("Neighbour group", self.group_combo)
        form.addRow(self.detail_check)
        layout.addWidget(options)

        show = QGroupBox("Show")
        form = QFormLayout(show)
        self.colour_combo = QComboBox(objectName="colouring")
        for key, label in COLOURINGS:
            self.colour_combo.addItem(label, key)
        self.truth_check = QCheckBox("true postures beside the estimates", objectName="show_truth")
        form.addRow("Colour", self.colour_combo)
        form.addRow(self.truth_check)
        layout.addWidget(show)

        self.status = QLabel(objectName="estimate_status", wordWrap=True)
        layout.addWidget(self.status)
        self.neighbour_table = QTableWidget(0, 3, objectName="neighbours")
        self.neighbour_table.setHorizontalHeaderLabels(["subject", "distance", "weight"])
        self.neighbour_table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.neighbour_table.verticalHeader().setVisible(False)
        self.neighbour_table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        layout.addWidget(self.neighbour_table, 1)

        buttons = QHBoxLayout()
        self.run_button = QPushButton("Run", objectName="run_estimate")
        self.export_format = QComboBox(objectName="export_format")
        self.export_format.addItems([".ply", ".obj"])
        self.export_button = QPushButton("Export meshes…", objectName="export_meshes")
        self.sheet_button = QPushButton("Contact sheet…", objectName="export_sheet")
        buttons.addWidget(self.run_button)
        buttons.addWidget(self.export_format)
        buttons.addWidget(self.export_button)
        buttons.addWidget(self.sheet_button)
        layout.addLayout(buttons)

        self.kind_combo.currentIndexChanged.connect(self._on_kind_chosen)
        self.subject_combo.currentIndexChanged.connect(self._on_subject_chosen)
        self.file_button.clicked.connect(self.open_mesh_dialog)
        self.photo_button.clicked.connect(self.open_photo_dialog)
        self.photo_view.photo_dropped.connect(self.open_photo)
        self.fit_combo.activated.connect(lambda _index: self.choose_fit(self.fit_combo.currentData()))
        for signal in ("workspace_changed", "fits_changed"):
            if hasattr(self.document, signal):
                getattr(self.document, signal).connect(self.refresh_fits)
        for spin in (self.components_spin, self.neighbours_spin):
            spin.valueChanged.connect(self._on_option_edited)
        for combo in (self.weights_combo, self.metric_combo, self.group_combo):
            combo.currentIndexChanged.connect(self._on_option_edited)
        self.custom_weights.editingFinished.connect(self._on_option_edited)
        self.detail_check.toggled.connect(self._on_option_edited)
        self.colour_combo.currentIndexChanged.connect(self._update_colouring)
        self.truth_check.toggled.connect(self.grid.show_references)
        self.run_button.clicked.connect(self.run_estimate)
        self.export_button.clicked.connect(self.export_meshes_dialog)
        self.sheet_button.clicked.connect(self.export_sheet_dialog)

    def view(self) -> QWidget:
        return self._view

    def close_views(self) -> None:
        self.grid.close_plotter()

    def is_busy(self) -> bool:
        return self._job is not None or bool(self._estimate_jobs) or self._run_timer.isActive() or \
            (self._photo_job is not None and self._photo_job.running)

    # -- Document -> widgets ---------------------------------------------------------------------------------------

    def _on_database_changed(self) -> None:
        database = self.document.database
        self._estimators.clear()
        self._updating = True
        try:
            self.subject_combo.clear()
            self.subject_combo.addItem("(choose a subject)", None)
            self.group_combo.clear()
            self.group_combo.addItem("any", None)
            if database is not None:
                for subject in database.subject_ids:
                    self.subject_combo.addItem(subject, subject)
                for group in sorted({str(m["group"]) for m in database.metadata.values() if m.get("group")}):
                    self.group_combo.addItem(group, group)
                self.components_spin.setMaximum(max(1, database.n_shapes - 2))
        finally:
            self._updating = False
        self._show_params()
        self._on_input_changed()

    def _show_params(self) -> None:
        params = self.document.estimate_params
        self._updating = True
        try:
            self.components_spin.setValue(params.n_components)
            self.neighbours_spin.setValue(params.n_neighbours)
            if isinstance(params.weights, tuple):
                self.weights_combo.setCurrentIndex(self.weights_combo.findData("custom"))
                self.custom_weights.setText(", ".join(f"{w:g}" for w in params.weights))
            else:
                self.weights_combo.setCurrentIndex(max(0, self.weights_combo.findData(params.weights)))
            self.custom_weights.setVisible(isinstance(params.weights, tuple))
            self.metric_combo.setCurrentIndex(max(0, self.metric_combo.findData(params.metric)))
            self.group_combo.setCurrentIndex(max(0, self.group_combo.findData(params.group)))
            self.detail_check.setChecked(params.keep_detail)
        finally:
            self._updating = False

    def _on_params_changed(self) -> None:
        self._show_params()
        self._schedule()

    def _on_input_changed(self) -> None:
        document = self.document
        self._updating = True
        try:
            if document.input_mesh is not None:
                kind = "photo" if document.input_photo is not None else (
                    "fit" if self._fit_of(document.input_mesh_path) is not None else "file")
                self.kind_combo.setCurrentIndex(self.kind_combo.findData(kind))
                self.input_stack.setCurrentIndex(self._STACK[kind])
            elif self.kind_combo.currentData() == "subject" or document.input_subject is not None:
                self.kind_combo.setCurrentIndex(self.kind_combo.findData("subject"))
                self.input_stack.setCurrentIndex(0)
            name = document.input_mesh_path.name if document.input_mesh_path else "no file"
            self.file_label.setText(name if document.input_mesh is not None else "no file")
            self.subject_combo.setCurrentIndex(max(0, self.subject_combo.findData(document.input_subject)))
        finally:
            self._updating = False
        self._show_photo()
        self._truth = self._true_shapes()
        self.grid.set_references(self._truth or None, render=False)
        held_out = bool(self._truth)
        self.truth_check.setEnabled(held_out)
        self._set_item_enabled(self.colour_combo, "error", held_out)
        coloured = self._input_texture() is not None or self._input_colours() is not None
        self._set_item_enabled(self.colour_combo, "texture", coloured)
        if document.input_photo is not None and document.input_photo is not self._photo_shown:
            self.colour_combo.setCurrentIndex(self.colour_combo.findData("texture"))  # a new photograph: its colours
        self._photo_shown = document.input_photo
        self._schedule()

    @staticmethod
    def _set_item_enabled(combo: QComboBox, key: str, enabled: bool) -> None:
        item = combo.model().item(combo.findData(key))
        item.setEnabled(enabled)
        if not enabled and combo.currentData() == key:
            combo.setCurrentIndex(0)

    # -- widgets -> commands ---------------------------------------------------------------------------------------

    def _on_kind_chosen(self) -> None:
        if self._updating:
            return
        kind = self.kind_combo.currentData()
        self.input_stack.setCurrentIndex(self._STACK.get(kind, 1))
        if kind == "fit":
            self.refresh_fits()
        self._show_photo()
        if kind == "subject" and self.document.input_mesh is not None:
            self.document.undo_stack.push(SetInputMesh(self.document, None))

    def _on_subject_chosen(self) -> None:
        if self._updating:
            return
        subject = self.subject_combo.currentData()
        stack = self.document.undo_stack
        if self.document.input_mesh is not None:
            stack.beginMacro(f"input: {subject}")
            stack.push(SetInputMesh(self.document, None))
            stack.push(SetInputSubject(self.document, subject))
            stack.endMacro()
        else:
            stack.push(SetInputSubject(self.document, subject))

    def choose_subject(self, subject: str | None) -> None:
        """Use a database subject as the (held-out) input."""
        self.kind_combo.setCurrentIndex(self.kind_combo.findData("subject"))
        self.subject_combo.setCurrentIndex(max(0, self.subject_combo.findData(subject)))

    def _on_option_edited(self) -> None:
        if self._updating:
            return
        self.custom_weights.setVisible(self.weights_combo.currentData() == "custom")
        weights = self.weights_combo.currentData()
        if weights == "custom":
            try:
                weights = tuple(float(w) for w in self.custom_weights.text().replace(",", " ").split())
            except ValueError:
                self._show_status("custom weights must be numbers separated by commas", error=True)
                return
            if not weights:
                return
            if len(weights) != self.neighbours_spin.value():
                self._updating = True
                self.neighbours_spin.setValue(len(weights))
                self._updating = False
        params = replace(self.document.estimate_params, n_components=self.components_spin.value(),
                         n_neighbours=self.neighbours_spin.value(), weights=weights,
                         metric=self.metric_combo.currentData(), group=self.group_combo.currentData(),
                         keep_detail=self.detail_check.isChecked())
        if params != self.document.estimate_params:
            self.document.undo_stack.push(SetEstimateParams(self.document, params))

    # -- running -------------------------------------------------------------------------------------------------

    def _input(self) -> tuple[np.ndarray | None, str | None]:
        """(neutral vertices, held-out subject) of the current input, or (None, None)."""
        document = self.document
        if document.input_mesh is not None:
            return np.asarray(document.input_mesh.vertices), None
        if document.input_subject is not None and document.database is not None:
            return document.database.shape(document.input_subject, "neutral"), document.input_subject
        return None, None

    def _input_colours(self):
        mesh = self.document.input_mesh
        return None if mesh is None or mesh.colors is None else mesh.colors

    def _input_texture(self):
        mesh = self.document.input_mesh
        if mesh is not None and mesh.uv is not None and mesh.texture is not None:
            return mesh.uv, mesh.texture
        return None

    def _true_shapes(self) -> dict[str, np.ndarray]:
        document = self.document
        if document.input_mesh is not None or document.input_subject is None or document.database is None:
            return {}
        database, subject = document.database, document.input_subject
        return {p: database.shape(subject, p) for p in database.postures_of(subject)}

    def _schedule(self) -> None:
        self._run_timer.start()

    def run_estimate(self) -> None:
        document = self.document
        neutral, subject = self._input()
        if document.database is None:
            self._show_status("open a database first")
            return
        if neutral is None:
            self._show_status("choose an input neutral face")
            document.set_estimate(None)
            return
        if document.shape_set is None:
            self._show_status("preparing the database…")
            return
        params = document.estimate_params
        key = (subject, params.n_components)
        estimator = self._estimators.get(key)
        if estimator is None:
            self._build_estimator(key)
            return
        # The estimate itself takes milliseconds, the normals for the view a few more; both run in a worker so a
        # loaded machine never stalls the UI. A newer request makes an older result stale.
        self._request += 1
        request = self._request
        faces = document.database.faces

        def done(result):
            if request != self._request:
                return
            estimate, normals = result
            held = f", {subject} held out" if subject else ""
            self._show_status(f"{len(estimate.postures)} postures from {len(estimate.neighbours)} neighbours, "
                              f"{estimate.n_components} components{held}")
            self._normals = normals
            document.set_estimate(estimate)
            self.estimate_finished.emit()

        def failed(error):
            if request != self._request:
                return
            self._show_status(str(error), error=True)
            document.set_estimate(None)
            self.estimate_finished.emit()
            if not isinstance(error, OmoteError):
                report_error(self, "estimating", error)

        def finished():
            self._estimate_jobs.discard(job)

        job = run_job(self, lambda: estimate_job(estimator, neutral, params, faces), done, failed,
                      description="estimating", show_progress=False)
        self._estimate_jobs.add(job)
        job.finished.connect(finished)

    def _build_estimator(self, key) -> None:
        if self._building == key:
            return
        if self._job is not None:
            self._job.cancel()
        database, shape_set = self.document.database, self.document.shape_set
        subject, n_components = key
        self._building = key
        self._show_status(f"building the model{' without ' + subject if subject else ''}…")

        def done(estimator):
            if database is self.document.database:
                self._estimators[key] = estimator
                if len(self._estimators) > 8:  # keep the cache small: each holds (M, k) coefficients and a model
                    self._estimators.pop(next(iter(self._estimators)))
            self._schedule()

        def failed(error):
            self._show_status(str(error), error=True)
            self.estimate_finished.emit()
            if not isinstance(error, OmoteError):
                report_error(self, "building the estimator", error)

        def finished():
            self._job = None
            self._building = None

        self._job = run_job(self, lambda: build_estimator(database, shape_set, subject, n_components), done, failed,
                            description="building the held-out model")
        self._job.finished.connect(finished)

    def _show_status(self, text: str, error: bool = False) -> None:
        self.status.setText(text)
        self.status.setStyleSheet("color: #c0392b;" if error else "")
