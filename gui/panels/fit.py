"""The Fit panel: fit the template to the annotated scan, review the result, approve or reject it.

Input
    The Document's annotated scan and its annotation (``document.annotated_scan`` / ``annotation``, signals
    ``annotated_scan_changed`` / ``annotation_changed``): the Annotate panel opens the Document's current scan there,
    with the annotation stored for it in the workspace (matched by the scan's sha256). Landmarks are the annotated
    points, lines the annotated curves (core.annotation.curves), as ``omote fit`` reads them. A fit of another scan
    is dropped when the input changes.

Shape prior (Input group; ``fit_job(..., model=...)``, as ``omote fit --model none|auto|DB``)
    "none"; "demo database" (``model="auto"``: the cached demo database's prior; disabled, with a tooltip saying why,
    when the fit template is not the default one or the demo database is not in the cache); "the open database"
    (the Document's database, as the Database panel shows it; disabled unless it is in the fit template's topology:
    same vertex count and triangles). Default: "demo database" when it is available, else "none" -- never the open
    database by itself, which may hold the subject being fitted. The user's choice is kept while it is available
    (the items follow ``database_changed`` and are checked again when the panel is shown and before each fit) and
    falls back to that default when it is not. Like the other Input options (unit, required items) it is a plain
    widget value: not on the undo stack, not saved in the settings; each stored fit records it. The prior is
    resolved in the fit's worker (:func:`resolve_prior_job`: loading the demo prior, or building a PCA prior from
    the open database, takes seconds; the prior of the open database is kept while that database stays open). The
    fit itself sets the prior aside when its model fit lies too far from the annotation (``shape_prior_note``); the
    summary says which prior was used, or that note.

Running
    :func:`fit_review_job` (core.fitting.fit_job, then the residuals) runs in a worker (gui.workers.run_job): progress
    and Cancel in the status bar (and the panel's Cancel button). The generator's previews (the current template
    vertices in the scan's frame) update the fit's PolyData points in place, at most every
    :data:`PREVIEW_INTERVAL_MS`; the worker never touches VTK.

Result
    The central view shows the scan and the fit over it (each can be hidden; the fit's opacity is a slider), or the
    scan coloured by its residual: each scan vertex's distance to the fitted surface in mm, measured over the skin
    the fit covers by the fit report's rules (core.fit_quality.scan_distances: closest point inside the template's
    face region, off its rims, not across an eye or the mouth, nearer than :data:`RESIDUAL_LIMIT_MM`); elsewhere it
    is grey. A colour bar in mm; below, the histogram of those residuals (pyqtgraph). The dock shows the report's
    QA verdict (``pass`` / ``check`` / ``fail``, core.fit_quality.verdict) as a green / amber / red banner with its
    reasons (the fit's flipped triangles are drawn red over it), then the summary: the scan-to-fit distance over the
    same scan vertices as the histogram (all of them, not the report's subsample), with the left-out vertices counted per reason, and the report's fit-to-scan
    distance; then the per-feature-line and per-landmark errors. The scan is drawn as
    its shared display mesh (gui.views.scan_display: a decimated copy above DISPLAY_FACES faces, each of its vertices
    coloured by the mean residual of the scan vertices clustered into it); residuals, the histogram and the report
    use the full scan.

Review (gui.panels.fit_store; the drawing is gui.panels.fit_drawing)
    Approve / Reject with a note store the fit in the workspace (``Workspace.add_fit``: the fitted mesh in the
    template's frame and topology, the parameters -- subject, posture, the FitOptions, the scan's name, the shape
    prior (``{"choice": "none"|"demo"|"database", "database": its folder name, "source": the prior's source}``) --
    and the report as QA metrics, which hold ``shape_prior``, ``shape_prior_residual_mm`` and any
    ``shape_prior_note``) and its verdict (gui.commands.SetFitVerdict, one undo step: "accepted" / "rejected"; undo
    restores the verdict before); then ``document.fits_changed`` is emitted. The workspace's fits are listed with their verdicts and notes. The subject
    and posture of a fit are entered here (defaults: the workspace's scan record, else the scan's file name, e.g.
    ``S012_open_smile.ply``). An approved neutral fit is an input of the Estimate panel. "Add subject to database…"
    appends the approved fits of one subject (the latest per posture) to a database folder with the subject's
    metadata (core.database.add_subject; saved atomically).
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import pyqtgraph as pg
import pyvista as pv
from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QCheckBox, QComboBox, QFormLayout, QGroupBox, QHBoxLayout, QHeaderView,
    QLabel, QLineEdit, QPushButton, QSlider, QSplitter, QTableWidget, QVBoxLayout,
    QWidget, QDoubleSpinBox,
)
from superqt.utils import qthrottled

from core.database import POSTURES
from core.errors import OmoteError
from core.fit_quality import face_triangles, flipped_faces
from core.fit_review import (
    PRIOR_LABELS, RESIDUAL_LIMIT_MM, FitReview, PriorRequest, resolve_prior_job, scan_residuals,
)
from core.fitting import FitOptions, fit_job
from core.io.units import UNIT_SCALES
from core.mesh import Mesh
from core.progress import Progress, scaled
from gui.document import CurrentFit
from gui.panels import Panel, register_panel
from gui.panels.fit_drawing import NO_FIT, FitDrawing
from gui.panels.fit_input import FitInput
from gui.panels.fit_store import FitStore
from gui.templates import default_template
from gui.views.scan_display import display_of
from gui.views.scan_view import ScanView
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")

PREVIEW_INTERVAL_MS = 100

# -- jobs (worker side: arrays only) -------------------------------------------------------------------------------


def fit_review_job(scan: Mesh, template, landmarks: dict, lines: dict, options: FitOptions,
                   prior_request: PriorRequest | None = None):
    """Worker job: the shape prior (resolved here, never on the UI thread), the fit (yielding its progress and
    previews), then the residuals; returns a FitReview."""
    started = time.perf_counter()
    prior_request = prior_request or PriorRequest()
    building = []  # the prior's stage yields only when it builds one: then it takes the first quarter of the bar

    def prior_stage():
        stage = resolve_prior_job(prior_request, template)
        try:
            report = next(stage)
            while True:
                building.append(True)
                yield Progress(0.25 * report.fraction, report.message or "building the shape prior")
                report = next(stage)
        except StopIteration as finished:
            return finished.value

    prior = yield from prior_stage()
    start = 0.25 if building else 0.0
    result = yield from scaled(fit_job(scan, template, landmarks, lines, options, prior), start, 0.97)
    yield Progress(0.98, "measuring residuals")
    residual, excluded = scan_residuals(scan, result)
    shown = display_of(scan).vertex_values(residual)  # the heat map is drawn on the scan's display mesh
    faces = face_triangles(template)
    folds = faces[flipped_faces(template, result.vertices)[faces]]
    return FitReview(scan, result, options, residual, time.perf_counter() - started, shown, prior_request, prior,
                     excluded, folds)


# -- the panel -----------------------------------------------------------------------------------------------------


@register_panel
class FitPanel(FitInput, FitDrawing, FitStore, Panel):
    key = "fit"
    title = "Fit"
    object_name = "fit_panel"

    fit_finished = Signal(str)  # "result" | "cancelled" | "error"; tests wait for this
    preview_shown = Signal()

    def __init__(self, document, main_window=None) -> None:
        super().__init__(document, main_window)
        self.template = default_template()
        self._shown_fit = None  # the Document's CurrentFit the view shows (see _on_fit_changed)
        self.preview_count = 0
        self._job = None
        self._db_job = None
        self._scan_shown = None
        self._scan_poly: pv.PolyData | None = None
        self._fit_poly: pv.PolyData | None = None
        self._scalar_bar = False
        self.last_error: str | None = None
        self._input_scan = None
        self._framed = False  # the camera looks at the face of the shown scan (set after its first fit)
        self.histogram_counts = np.zeros(0, dtype=int)
        self._prior_wanted: str | None = None  # the user's shape prior choice; None: the default
        self._database_prior: tuple | None = None  # (database, ShapePrior): the last prior built from the open one
        # the worker's previews, the latest at most every PREVIEW_INTERVAL_MS (rendering is the slow part)
        self._show_preview = qthrottled(self._show_preview_now, timeout=PREVIEW_INTERVAL_MS, leading=False,
                                        parent=self)
        self._build_controls()
        self._build_view()
        document.annotated_scan_changed.connect(self._on_input_changed)
        document.annotation_changed.connect(self._on_annotation_changed)
        document.workspace_changed.connect(self.refresh_fits)
        document.fits_changed.connect(self.refresh_fits)
        document.fits_changed.connect(self._show_verdict)
        document.fit_changed.connect(self._on_fit_changed)
        document.database_changed.connect(self._update_prior_choices)
        self._update_prior_choices()
        self._on_input_changed()
        self._update_buttons()

    @property
    def review(self) -> FitReview | None:
        """The review of the shown fit: the Document's current fit (gui.document.CurrentFit), or None."""
        return None if self.document.fit is None else self.document.fit.review

    @property
    def fit_id(self) -> int | None:
        """The workspace fit id of the shown fit once stored, else None."""
        return None if self.document.fit is None else self.document.fit.fit_id

    @property
    def _scan_name(self) -> str:
        return "scan" if self.document.fit is None else self.document.fit.scan_name

    # -- construction ------------------------------------------------------------------------------------------

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        source = QGroupBox("Input")
        form = QFormLayout(source)
        self.input_label = QLabel(objectName="fit_input", wordWrap=True)
        form.addRow(self.input_label)
        self.subject_edit = QLineEdit(objectName="fit_subject")
        self.posture_combo = QComboBox(objectName="fit_posture")
        for posture in POSTURES:
            self.posture_combo.addItem(posture, posture)
        self.unit_combo = QComboBox(objectName="fit_unit")
        for unit in ("auto", *UNIT_SCALES):
            self.unit_combo.addItem(unit, None if unit == "auto" else unit)
        self.unit_combo.setToolTip("The scan's unit; auto takes the one nearest the landmarks' scale")
        self.prior_combo = QComboBox(objectName="fit_prior")
        for choice in PRIOR_LABELS:
            self.prior_combo.addItem(PRIOR_LABELS[choice], choice)
        self.require_check = QCheckBox("require the primary landmarks and closed lines", objectName="fit_require")
        self.require_check.setChecked(True)
        self.require_check.setToolTip("Off: fit with whatever is annotated (statues, dolls, partial scans)")
        form.addRow("Subject", self.subject_edit)
        form.addRow("Posture", self.posture_combo)
        form.addRow("Scan unit", self.unit_combo)
        form.addRow("Shape prior", self.prior_combo)
        form.addRow(self.require_check)
        buttons = QHBoxLayout()
        self.fit_button = QPushButton("Fit", objectName="run_fit")
        self.cancel_button = QPushButton("Cancel", objectName="cancel_fit")
        buttons.addWidget(self.fit_button)
        buttons.addWidget(self.cancel_button)
        form.addRow(buttons)
        layout.addWidget(source)

        show = QGroupBox("Show")
        form = QFormLayout(show)
        self.show_scan_check = QCheckBox("scan", objectName="show_scan", checked=True)
        self.show_fit_check = QCheckBox("fit", objectName="show_fit", checked=True)
        row = QHBoxLayout()
        row.addWidget(self.show_scan_check)
        row.addWidget(self.show_fit_check)
        form.addRow(row)
        self.opacity_slider = QSlider(Qt.Orientation.Horizontal, objectName="fit_opacity", minimum=0, maximum=100,
                                      value=60)
        form.addRow("Fit opacity", self.opacity_slider)
        self.colour_combo = QComboBox(objectName="fit_colouring")
        self.colour_combo.addItem("plain", "plain")
        self.colour_combo.addItem("residual heat map (mm)", "residual")
        form.addRow("Scan colour", self.colour_combo)
        self.limit_spin = QDoubleSpinBox(objectName="residual_limit", minimum=0.05, maximum=RESIDUAL_LIMIT_MM,
                                         singleStep=0.1, decimals=2, value=1.0, suffix=" mm")
        self.limit_spin.setToolTip("Top of the colour scale")
        form.addRow("Colour max", self.limit_spin)
        layout.addWidget(show)

        self.qa_label = QLabel(objectName="fit_qa", wordWrap=True)
        self.qa_label.setTextFormat(Qt.TextFormat.RichText)
        self.qa_label.setVisible(False)
        layout.addWidget(self.qa_label)
        self.summary_label = QLabel(objectName="fit_summary", wordWrap=True)
        layout.addWidget(self.summary_label)
        self.line_table = QTableWidget(0, 3, objectName="line_residuals")
        self.line_table.setHorizontalHeaderLabels(["line / landmark", "mean mm", "max mm"])
        self.line_table.horizontalHeader().setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.line_table.verticalHeader().setVisible(False)
        self.line_table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        layout.addWidget(self.line_table, 2)

        review = QGroupBox("Review")
        form = QFormLayout(review)
        self.note_edit = QLineEdit(objectName="fit_note", placeholderText="note (why approved / rejected)")
        form.addRow("Note", self.note_edit)
        row = QHBoxLayout()
        self.approve_button = QPushButton("Approve", objectName="approve_fit")
        self.reject_button = QPushButton("Reject", objectName="reject_fit")
        row.addWidget(self.approve_button)
        row.addWidget(self.reject_button)
        form.addRow(row)
        self.verdict_label = QLabel(objectName="fit_verdict", wordWrap=True)
        form.addRow(self.verdict_label)
        layout.addWidget(review)

        self.fits_table = QTableWidget(0, 6, objectName="workspace_fits")
        self.fits_table.setHorizontalHeaderLabels(["fit", "scan", "subject", "posture", "verdict", "note"])
        self.fits_table.horizontalHeader().setSectionResizeMode(5, QHeaderView.ResizeMode.Stretch)
        self.fits_table.verticalHeader().setVisible(False)
        self.fits_table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        layout.addWidget(self.fits_table, 1)
        self.database_button = QPushButton("Add subject to database…", objectName="add_subject_to_database")
        self.database_button.setToolTip("Append the approved fits of one subject (all its postures) to a database")
        layout.addWidget(self.database_button)

        self.fit_button.clicked.connect(self.run_fit)
        self.cancel_button.clicked.connect(self.cancel_fit)
        self.prior_combo.currentIndexChanged.connect(self._on_prior_chosen)
        self.show_scan_check.toggled.connect(self._update_visibility)
        self.show_fit_check.toggled.connect(self._update_visibility)
        self.opacity_slider.valueChanged.connect(self._update_visibility)
        self.colour_combo.currentIndexChanged.connect(self._draw_scan)
        self.limit_spin.valueChanged.connect(self._draw_scan)
        self.limit_spin.valueChanged.connect(self._on_limit_changed)
        self.approve_button.clicked.connect(lambda: self.set_verdict("accepted"))
        self.reject_button.clicked.connect(lambda: self.set_verdict("rejected"))
        self.database_button.clicked.connect(self.add_subject_dialog)

    def _build_view(self) -> None:
        self._view = QSplitter(Qt.Orientation.Vertical)
        self._view.setObjectName("fit_view")
        self.mesh_view = ScanView(caption="fit")
        self.histogram = pg.PlotWidget(background="#1e1e1e")
        self.histogram.setObjectName("residual_histogram")
        self.histogram.setLabel("bottom", "scan to fit distance (mm)")
        for side in ("bottom", "left"):  # mm stay mm (not 0..900 "(x0.001)"), counts stay counts
            self.histogram.getAxis(side).enableAutoSIPrefix(False)
        self.histogram.setLabel("left", "scan vertices")
        self.histogram.setMouseEnabled(x=False, y=False)
        self.histogram_curve = self.histogram.plot([0.0, 1.0], [0.0], stepMode="center", fillLevel=0,
                                                   brush=pg.mkBrush("#6fa8ff"), pen=pg.mkPen("#9cc4ff"))
        self.p95_line = pg.InfiniteLine(angle=90, pen=pg.mkPen("#ffcc55", width=1.5, style=Qt.PenStyle.DashLine),
                                        label="p95", labelOpts={"color": "#ffcc55", "position": 0.9})
        self.histogram.addItem(self.p95_line)
        self.p95_line.setVisible(False)
        self.histogram_message = pg.TextItem("", color="#aaaaaa", anchor=(0.5, 0.5))
        self.histogram.addItem(self.histogram_message, ignoreBounds=True)
        self._clear_histogram()  # before the first fit
        self._view.addWidget(self.mesh_view)
        self._view.addWidget(self.histogram)
        self._view.setStretchFactor(0, 4)
        self._view.setStretchFactor(1, 1)
        self._view.setSizes([700, 200])

    def view(self) -> QWidget:
        return self._view

    def close_views(self) -> None:
        self._show_preview.cancel()
        self.mesh_view.close()

    def is_busy(self) -> bool:
        return (self._job is not None and self._job.running) or (self._db_job is not None and self._db_job.running)

    @property
    def plotter(self):
        return self.mesh_view.plotter

    # -- input ---------------------------------------------------------------------------------------------------

    def showEvent(self, event) -> None:  # noqa: N802 - Qt API
        self._update_prior_choices()  # the demo database may have been cached meanwhile
        super().showEvent(event)

    # -- running -------------------------------------------------------------------------------------------------

    def run_fit(self) -> None:
        """Fit the template to the annotated scan in a worker, with live preview."""
        if self._job is not None and self._job.running:
            return
        try:
            scan, landmarks, annotation, name = self.fit_inputs()
            options = replace(self.options(), closed_openings=annotation.closed_openings,
                              confidence=annotation.confidence)
            prior_request = self.prior_request()
        except OmoteError as error:
            self.last_error = str(error)
            report_error(self, "fitting", error)
            return
        self.document.set_fit(None)
        self._input_scan = scan
        self.preview_count = 0
        self.last_error = None
        self._remove_fit_actor()  # first: the camera is framed on what is shown
        self._framed = scan is self._scan_shown and self._framed
        self._show_scan(scan)
        self.summary_label.setText("fitting…")
        self._clear_histogram("fitting…")  # not the residuals of the fit it replaces
        self.qa_label.setVisible(False)
        self.verdict_label.setText("")
        template = self.template

        def done(review: FitReview) -> None:
            request = review.prior_request
            if request.choice == "database" and not request.demo_folder and review.prior is not None \
                    and request.database is getattr(self.document, "database", None):
                self._database_prior = (request.database, review.prior)  # the next fit need not build it again
            self._show_preview.cancel()  # a preview still to come is older than the result
            if review.scan is not self.document.annotated_scan:  # the input changed while it ran: not its fit
                self._remove_fit_actor()
                self._say_fit_closed(name)
                return
            self.document.set_fit(CurrentFit(review, name))  # (shown by _on_fit_changed)

        def failed(error) -> None:
            self.last_error = str(error)
            self.summary_label.setText(f"fit failed: {error}")
            report_error(self, "fitting", error, self._job.traceback_text if self._job else "")

        def finished() -> None:
            outcome = self._job.outcome if self._job is not None else "cancelled"
            if outcome == "cancelled":
                self.summary_label.setText("fit cancelled")
                self._remove_fit_actor()
            if self.review is None:
                self._clear_histogram("the fit failed" if outcome == "error" else NO_FIT)
            self._update_buttons()
            self.fit_finished.emit(outcome or "cancelled")

        def job():  # called in the worker
            from core.annotation import curves

            return fit_review_job(scan, template, landmarks, curves(scan, annotation, template), options,
                                  prior_request)

        self._job = run_job(self, job, done, on_error=failed, preview=self._on_preview, description=f"fitting {name}")
        self._job.finished.connect(finished)
        self._update_buttons()

    def cancel_fit(self) -> None:
        if self._job is not None and self._job.running:
            self._job.cancel()
            self.summary_label.setText("cancelling the fit…")
            self.cancel_button.setEnabled(False)

    def _on_preview(self, vertices) -> None:
        self._show_preview(vertices)

    def _show_preview_now(self, vertices) -> None:
        if self.mesh_view.closed or not (self._job is not None and self._job.running):
            return
        self._set_fit_points(vertices)
        self.preview_count += 1
        self.plotter.render()
        self.preview_shown.emit()
