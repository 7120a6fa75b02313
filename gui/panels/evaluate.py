"""The Evaluate panel: leave-one-subject-out accuracy of the estimator against baselines (core.evaluate).

Dock: which methods, components and neighbours, the sweeps, Run (a worker with progress; Cancel in the status bar).
View (the central "Evaluate" tab): the overall table (one row per method, best first), the per-posture table, a
bar chart of the error per posture per method, the two sweep curves, and the per-subject errors of one method.
Clicking a subject there opens its held-out estimate in the Estimate panel with the settings of that method (for
the methods the estimator expresses: paper, nearest, the k-NN methods, each with or without detail).
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QAbstractItemView, QComboBox, QFormLayout, QGroupBox, QHBoxLayout, QHeaderView, QLabel, QLineEdit, QListWidget,
    QListWidgetItem, QPushButton, QSpinBox, QSplitter, QTableWidget, QTableWidgetItem, QTabWidget, QVBoxLayout, QWidget,
)

from core.evaluate import (
    DEFAULT_COMPONENT_SWEEP, DEFAULT_NEIGHBOUR_SWEEP, METHODS, EvaluationReport, estimator_options, evaluate,
    evaluation_defaults,
)
from gui.commands import SetEstimateParams, SetInputMesh, SetInputSubject
from gui.panels import Panel, register_panel
from gui.workers import run_job

SUMMARY_COLUMNS = ("method", "mean mm", "median mm", "p95 mm", "relative")


def _parse_counts(text: str) -> list[int]:
    values = [int(v) for v in text.replace(" ", "").split(",") if v]
    if not values or min(values) < 1:
        raise ValueError(text)
    return values


class _NumberItem(QTableWidgetItem):
    """A table cell that shows a rounded number and sorts by its value."""

    def __init__(self, value: float, decimals: int = 3) -> None:
        super().__init__(f"{value:.{decimals}f}")
        self.value = float(value)
        self.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)

    def __lt__(self, other: QTableWidgetItem) -> bool:
        if isinstance(other, _NumberItem):
            return self.value < other.value
        return super().__lt__(other)


def _number_item(value: float, decimals: int = 3) -> QTableWidgetItem:
    return _NumberItem(value, decimals)


@register_panel
class EvaluatePanel(Panel):
    key = "evaluate"
    title = "Evaluate"
    object_name = "evaluate_panel"

    evaluation_finished = Signal()  # a report (or an error, or a cancel) arrived; tests wait for this

    def __init__(self, document, main_window) -> None:
        super().__init__(document, main_window)
        self.report: EvaluationReport | None = None
        self._job = None
        self._build_controls()
        self._build_view()
        document.database_changed.connect(self._on_database_changed)
        self._on_database_changed()

    # -- construction --------------------------------------------------------------------------------------------

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        box = QGroupBox("Leave one subject out")
        form = QFormLayout(box)
        self.methods = QListWidget()
        self.methods.setObjectName("evaluate_methods")
        for method in METHODS:
            item = QListWidgetItem(method)
            item.setFlags(item.flags() | Qt.ItemFlag.ItemIsUserCheckable)
            item.setCheckState(Qt.CheckState.Checked)
            self.methods.addItem(item)
        # every method in view, none behind a scroll bar
        rows = sum(self.methods.sizeHintForRow(i) for i in range(self.methods.count()))
        self.methods.setFixedHeight(rows + 2 * self.methods.frameWidth() + 4)
        self.methods.setVerticalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        form.addRow("Methods", self.methods)
        self.components = QSpinBox(minimum=1, maximum=1000, value=50)
        self.components.setToolTip("components of the held-out models for the method tables")
        form.addRow("Components", self.components)
        self.neighbours = QSpinBox(minimum=1, maximum=100, value=5)
        self.neighbours.setToolTip("neighbours of the uniform and inverse-distance k-NN methods")
        form.addRow("Neighbours", self.neighbours)
        self.component_sweep = QLineEdit(",".join(map(str, DEFAULT_COMPONENT_SWEEP)))
        form.addRow("Component sweep", self.component_sweep)
        self.neighbour_sweep = QLineEdit(",".join(map(str, DEFAULT_NEIGHBOUR_SWEEP)))
        form.addRow("Neighbour sweep", self.neighbour_sweep)
        layout.addWidget(box)
        buttons = QHBoxLayout()
        self.run_button = QPushButton("Run evaluation")
        self.run_button.setObjectName("run_evaluation")
        self.run_button.clicked.connect(self.run_evaluation)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(self.cancel)
        buttons.addWidget(self.run_button)
        buttons.addWidget(self.cancel_button)
        layout.addLayout(buttons)
        self.status = QLabel("")
        self.status.setWordWrap(True)
        self.status.setObjectName("evaluate_status")
        layout.addWidget(self.status)
        layout.addStretch(1)

    def _build_view(self) -> None:
        self._view = QSplitter(Qt.Orientation.Vertical)
        self._view.setObjectName("evaluate_view")
        tables = QTabWidget()
        self.summary_table = QTableWidget(0, len(SUMMARY_COLUMNS))
        self.summary_table.setObjectName("evaluate_summary")
        self.summary_table.setHorizontalHeaderLabels(SUMMARY_COLUMNS)
        self.posture_table = QTableWidget(0, 0)
        self.posture_table.setObjectName("evaluate_postures")
        for table in (self.summary_table, self.posture_table):
            table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
            table.setSortingEnabled(True)
            table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        tables.addTab(self.summary_table, "Overall")
        tables.addTab(self.posture_table, "Per posture (mean mm)")
        subjects = QWidget()
        subjects_layout = QVBoxLayout(subjects)
        row = QHBoxLayout()
        row.addWidget(QLabel("Method"))
        self.subject_method = QComboBox()
        self.subject_method.currentIndexChanged.connect(self._fill_subjects)
        row.addWidget(self.subject_method, 1)
        subjects_layout.addLayout(row)
        self.subject_table = QTableWidget(0, 2)
        self.subject_table.setObjectName("evaluate_subjects")
        self.subject_table.setHorizontalHeaderLabels(("subject", "mean mm"))
        self.subject_table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.subject_table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.subject_table.setSortingEnabled(True)
        self.subject_table.cellClicked.connect(lambda row, _column: self.open_subject(self._subject_at(row)))
        self.subject_table.setToolTip("Click a subject to open its held-out estimate in the Estimate panel")
        subjects_layout.addWidget(self.subject_table)
        tables.addTab(subjects, "Per subject")
        self._view.addWidget(tables)

        # the per-posture bars on the left, the two sweeps stacked on the right: three plots side by side need
        # more width than the view has (their titles' minimum widths pushed the third past the window)
        plots = QSplitter(Qt.Orientation.Horizontal)
        plots.setObjectName("evaluate_plots")
        self.posture_plot = pg.PlotWidget(background="#1e1e1e")
        self.posture_plot.addLegend(offset=(-5, 5), labelTextColor="#dddddd", brush=pg.mkBrush(20, 20, 20, 190))
        self.component_plot = pg.PlotWidget(background="#1e1e1e")
        self.neighbour_plot = pg.PlotWidget(background="#1e1e1e")
        for plot, title in ((self.posture_plot, "Mean error per posture (mm)"),
                            (self.component_plot, "Paper method against components"),
                            (self.neighbour_plot, "Inverse-distance k-NN against neighbours")):
            plot.setTitle(title, color="#dddddd", size="9pt")
        for plot, label in ((self.component_plot, "components"), (self.neighbour_plot, "neighbours")):
            plot.setLabel("bottom", label)
            plot.setLabel("left", "mean error (mm)")
            plot.showGrid(x=True, y=True, alpha=0.25)
        self.posture_plot.setLabel("left", "mean error (mm)")
        sweeps = QSplitter(Qt.Orientation.Vertical)
        sweeps.addWidget(self.component_plot)
        sweeps.addWidget(self.neighbour_plot)
        plots.addWidget(self.posture_plot)
        plots.addWidget(sweeps)
        plots.setStretchFactor(0, 3)
        plots.setStretchFactor(1, 2)
        self._view.addWidget(plots)
        self._view.setSizes([300, 500])

    def view(self) -> QWidget:
        return self._view

    # -- running -------------------------------------------------------------------------------------------------

    def selected_methods(self) -> list[str]:
        return [self.methods.item(i).text() for i in range(self.methods.count())
                if self.methods.item(i).checkState() == Qt.CheckState.Checked]

    def _on_database_changed(self) -> None:
        database = self.document.database
        self.run_button.setEnabled(database is not None and self._job is None)
        if database is not None:
            self.components.setMaximum(max(1, database.n_shapes - 2))
            # the defaults cut to what this database holds (a 12-subject database has no 20 neighbours)
            _, sweep, notes = evaluation_defaults(database, n_components=self.components.value())
            self.neighbour_sweep.setText(",".join(map(str, sweep)))
            self.status.setText(f"{len(database.subject_ids)} subjects to hold out in turn."
                                + "".join(f" Default {note}." for note in notes))
        else:
            self.status.setText("Open a database to evaluate the estimator on it.")

    def run_evaluation(self) -> None:
        database = self.document.database
        if database is None or self._job is not None:
            return
        try:
            component_sweep = _parse_counts(self.component_sweep.text())
            neighbour_sweep = _parse_counts(self.neighbour_sweep.text())
        except ValueError:
            self.status.setText("The sweeps must be comma-separated whole numbers >= 1, such as 10,20,50.")
            return
        methods = self.selected_methods()
        if not methods:
            self.status.setText("Choose at least one method.")
            return
        settings = dict(methods=methods, n_components=self.components.value(), n_neighbours=self.neighbours.value(),
                        component_sweep=component_sweep, neighbour_sweep=neighbour_sweep)
        shape_set = self.document.shape_set if self.document.shape_set is not None else None
        self.run_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        self.status.setText("Evaluating…")

        def finished() -> None:
            self._job = None
            self.run_button.setEnabled(self.document.database is not None)
            self.cancel_button.setEnabled(False)
            self.evaluation_finished.emit()

        def failed(error) -> None:
            self.status.setText(f"Evaluation failed: {error}")
            from gui.workers import report_error

            report_error(self, "evaluating", error)
            finished()

        def cancelled() -> None:
            self.status.setText("Evaluation cancelled.")
            finished()

        def done(report: EvaluationReport) -> None:
            self.show_report(report)
            best = min(report.methods, key=lambda m: report.methods[m]["overall"].mean_mm)
            self.status.setText(f"{report.settings['subjects']} subjects held out; best: {best} "
                                f"({report.methods[best]['overall'].mean_mm:.3f} mm).")
            finished()

        self._job = run_job(self, lambda: evaluate(database, shape_set=shape_set, **settings), done, failed,
                            description="evaluating the estimator (leave one subject out)", on_cancel=cancelled)

    def cancel(self) -> None:
        if self._job is not None:
            self._job.cancel()

    def is_busy(self) -> bool:
        return self._job is not None

    # -- showing -------------------------------------------------------------------------------------------------

    def show_report(self, report: EvaluationReport) -> None:
        self.report = report
        ranked = sorted(report.methods, key=lambda m: report.methods[m]["overall"].mean_mm)
        table = self.summary_table
        table.setSortingEnabled(False)
        table.setRowCount(len(ranked))
        for row, method in enumerate(ranked):
            overall = report.methods[method]["overall"]
            table.setItem(row, 0, QTableWidgetItem(method))
            for column, value in enumerate((overall.mean_mm, overall.median_mm, overall.p95_mm, overall.relative), 1):
                table.setItem(row, column, _number_item(value))
        table.setSortingEnabled(True)
        table.sortItems(1, Qt.SortOrder.AscendingOrder)

        postures = report.settings["postures"]
        table = self.posture_table
        table.setSortingEnabled(False)
        table.setColumnCount(1 + len(postures))
        table.setHorizontalHeaderLabels(["method", *postures])
        table.setRowCount(len(ranked))
        for row, method in enumerate(ranked):
            table.setItem(row, 0, QTableWidgetItem(method))
            for column, posture in enumerate(postures, 1):
                summary = report.methods[method]["postures"].get(posture)
                if summary is not None:
                    table.setItem(row, column, _number_item(summary.mean_mm))
        table.setSortingEnabled(True)
        table.sortItems(1, Qt.SortOrder.AscendingOrder)

        self.posture_plot.clear()
        colours = [pg.intColor(i, hues=max(len(ranked), 1), values=1, maxValue=230) for i in range(len(ranked))]
        width = 0.8 / max(len(ranked), 1)
        for i, method in enumerate(ranked):
            heights = [report.methods[method]["postures"][p].mean_mm if p in report.methods[method]["postures"]
                       else 0.0 for p in postures]
            x = np.arange(len(postures)) - 0.4 + width * (i + 0.5)
            bars = pg.BarGraphItem(x=x, height=heights, width=width, brush=colours[i], name=method)
            self.posture_plot.addItem(bars)
        self.posture_plot.getAxis("bottom").setTicks([list(enumerate(postures))])
        for plot, kind in ((self.component_plot, "components"), (self.neighbour_plot, "neighbours")):
            plot.clear()
            values = report.sweeps.get(kind, {})
            if values:
                plot.plot(list(values), list(values.values()), pen=pg.mkPen("#56B4E9", width=2), symbol="o",
                          symbolBrush="#E69F00")
        self.subject_method.blockSignals(True)
        self.subject_method.clear()
        self.subject_method.addItems(ranked)
        self.subject_method.setCurrentIndex(max(0, self.subject_method.findText("paper")))
        self.subject_method.blockSignals(False)
        self._fill_subjects()

    def _fill_subjects(self) -> None:
        if self.report is None:
            return
        method = self.subject_method.currentText()
        errors = self.report.subject_errors.get(method, {})
        table = self.subject_table
        table.setSortingEnabled(False)
        table.setRowCount(len(errors))
        for row, (subject, per_posture) in enumerate(errors.items()):
            table.setItem(row, 0, QTableWidgetItem(subject))
            table.setItem(row, 1, _number_item(float(np.mean(list(per_posture.values())))))
        table.setSortingEnabled(True)

    def _subject_at(self, row: int) -> str | None:
        item = self.subject_table.item(row, 0)
        return item.text() if item is not None else None

    def open_subject(self, subject: str | None) -> None:
        """Open `subject`'s held-out estimate in the Estimate panel, with the settings of the chosen method."""
        if subject is None or self.report is None:
            return
        method = self.subject_method.currentText()
        settings = self.report.settings
        options = estimator_options(method, settings["n_components"], settings["n_neighbours"])
        note = ""
        if options is None:  # mean-delta, ridge, tuned: show the paper method for this subject instead
            options = estimator_options("paper", settings["n_components"], settings["n_neighbours"])
            note = f" ({method} is not an estimator setting; showing the paper method)"
        from dataclasses import replace

        params = replace(self.document.estimate_params, group=None, metric="euclidean", **options)
        stack = self.document.undo_stack
        stack.beginMacro(f"open {subject}'s held-out estimate")
        if params != self.document.estimate_params:
            stack.push(SetEstimateParams(self.document, params, merge=False))
        if self.document.input_mesh is not None:
            stack.push(SetInputMesh(self.document, None))
        if subject != self.document.input_subject:
            stack.push(SetInputSubject(self.document, subject))
        stack.endMacro()
        self.document.request_view("estimate")
        self.document.status_message.emit(f"{subject} held out{note}")
