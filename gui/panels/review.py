"""The Review panel: the review queue of a batch folder (``omote batch MANIFEST --out DIR``).

Input
    "Open Batch Folder…" opens ``DIR`` (core.batch_review.BatchFolder: a folder with the batch's ``batch.sqlite``;
    anything else is refused with the reason) through gui.commands.OpenBatch: the Document's ``batch``, signal
    ``batch_changed``. The item table lists every item of the batch (subject/posture, QA verdict, review), filtered
    by QA verdict (pass / check / fail, or the items that failed) and by review state (unreviewed / approved /
    rejected); the filters are view settings, not edits.

Stepping
    Next / Previous (keys N or Page Down, P or Page Up; in the dock and in the view) walk the filtered table. The
    current item's files are read and its residuals measured in a worker (core.batch_review.load_item_job; progress
    and Cancel in the status bar); a newer request supersedes an older one. The view shows two linked viewports: the
    cleaned scan with the fit over it (its flipped triangles red), and the scan coloured by its distance to the fit
    (mm, grey where not measured: the fit report's rules), both framed on the fitted face from the front. The dock
    shows the QA banner (verdict and reasons, gui.views.fit_scene.show_qa) and the item's numbers.

Review
    Approve (key A) / Reject (key R) with the note store a core.batch_review.Review in the batch's ``reviews`` table
    through gui.commands.SetBatchReview, one undo step each; undo writes back the review before. Under the
    "unreviewed" filter a reviewed item leaves the table and the next one is shown. An item that failed can only be
    rejected.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import Qt, Signal
from PySide6.QtGui import QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QAbstractItemView,
    QComboBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QLineEdit,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from core.batch_review import (
    BatchFolder,
    BatchReviewError,
    ItemContent,
    Review,
    filter_items,
    load_item_job,
)
from core.fit_review import RESIDUAL_LIMIT_MM
from gui.commands import OpenBatch, SetBatchReview
from gui.panels import Panel, register_panel
from gui.templates import default_template
from gui.views import fit_scene
from gui.views.mesh_view import MeshView
from gui.views.scan_display import display_of, scan_polydata
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")

VERDICT_FILTERS = (("any verdict", None), ("pass", "pass"), ("check", "check"), ("fail", "fail"),
                   ("failed items", "failed"))
REVIEW_FILTERS = (("any review", None), ("unreviewed", "unreviewed"), ("approved", "approved"),
                  ("rejected", "rejected"))
REVIEW_COLOURS = {"approved": "#7fd67f", "rejected": "#ff7070", "unreviewed": "#bbbbbb"}
KEYS = {"next": ("N", "PgDown"), "previous": ("P", "PgUp"), "approve": ("A",), "reject": ("R",)}


def item_job(folder: BatchFolder, item, request: int):
    """Worker job: the item's ItemContent, the display meshes of its scan and the heat map's values on it, and its
    flipped triangles; returns (request, content, display, shown residuals, folds)."""
    from core.fit_quality import face_triangles, flipped_faces

    template = default_template()
    content: ItemContent = yield from load_item_job(folder, item, template)
    display = shown = folds = None
    if content.scan is not None:
        display = display_of(content.scan)
        if display is not None and content.residual_mm is not None:
            shown = display.vertex_values(content.residual_mm)
    if content.fit_vertices is not None:
        faces = face_triangles(template)
        folds = faces[flipped_faces(template, content.fit_vertices)[faces]]
    return request, content, display, shown, folds


@register_panel
class ReviewPanel(Panel):
    key = "review"
    title = "Review"
    object_name = "review_panel"

    item_shown = Signal(str)  # "subject/posture" of the item drawn ("" for none); tests wait for this

    def __init__(self, document, main_window=None) -> None:
        super().__init__(document, main_window)
        self._items: list = []  # every item of the batch (core.batch_review.ReviewItem), as its table holds them
        self._listed: list = []  # those the filters let through, as the table lists them
        self._current: str | None = None  # key of the current item
        self.content: ItemContent | None = None  # the current item as drawn
        self._job = None
        self._request = 0
        self._build_controls()
        self._build_view()
        self._build_shortcuts()
        document.batch_changed.connect(self._on_batch_changed)
        document.batch_review_changed.connect(self._on_batch_review_changed)
        self._on_batch_changed()

    # -- widgets -------------------------------------------------------------------------------------------------

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        batch = QGroupBox("Batch")
        form = QFormLayout(batch)
        self.open_button = QPushButton("Open Batch Folder…", objectName="open_batch")
        self.open_button.setToolTip("A folder written by `omote batch MANIFEST --out DIR`")
        form.addRow(self.open_button)
        self.batch_label = QLabel(objectName="batch_label", wordWrap=True)
        form.addRow(self.batch_label)
        self.verdict_combo = QComboBox(objectName="verdict_filter")
        for text, value in VERDICT_FILTERS:
            self.verdict_combo.addItem(text, value)
        self.review_combo = QComboBox(objectName="review_filter")
        for text, value in REVIEW_FILTERS:
            self.review_combo.addItem(text, value)
        row = QHBoxLayout()
        row.addWidget(self.verdict_combo)
        row.addWidget(self.review_combo)
        form.addRow("Show", row)
        layout.addWidget(batch)

        self.item_table = QTableWidget(0, 3, objectName="batch_items")
        self.item_table.setHorizontalHeaderLabels(["item", "QA", "review"])
        self.item_table.horizontalHeader().setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
        self.item_table.verticalHeader().setVisible(False)
        self.item_table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.item_table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.item_table.setSelectionMode(QAbstractItemView.SelectionMode.SingleSelection)
        layout.addWidget(self.item_table, 2)
        row = QHBoxLayout()
        self.previous_button = QPushButton("◀ Previous", objectName="previous_item", toolTip="Previous item (P, Page Up)")
        self.position_label = QLabel(objectName="item_position", alignment=Qt.AlignmentFlag.AlignCenter)
        self.next_button = QPushButton("Next ▶", objectName="next_item", toolTip="Next item (N, Page Down)")
        row.addWidget(self.previous_button)
        row.addWidget(self.position_label, 1)
        row.addWidget(self.next_button)
        layout.addLayout(row)

        self.qa_label = QLabel(objectName="review_qa", wordWrap=True, textFormat=Qt.TextFormat.RichText)
        self.qa_label.setVisible(False)
        layout.addWidget(self.qa_label)
        self.summary_label = QLabel(objectName="review_summary", wordWrap=True)
        layout.addWidget(self.summary_label)

        review = QGroupBox("Review")
        form = QFormLayout(review)
        self.note_edit = QLineEdit(objectName="review_note", placeholderText="note (why approved / rejected)")
        form.addRow("Note", self.note_edit)
        row = QHBoxLayout()
        self.approve_button = QPushButton("Approve", objectName="approve_item", toolTip="Approve this item's fit (A)")
        self.reject_button = QPushButton("Reject", objectName="reject_item", toolTip="Reject this item (R)")
        row.addWidget(self.approve_button)
        row.addWidget(self.reject_button)
        form.addRow(row)
        self.review_label = QLabel(objectName="review_state", wordWrap=True)
        form.addRow(self.review_label)
        layout.addWidget(review)

        self.open_button.clicked.connect(self.open_batch_dialog)
        self.verdict_combo.currentIndexChanged.connect(lambda _index: self._refresh_items())
        self.review_combo.currentIndexChanged.connect(lambda _index: self._refresh_items())
        self.item_table.itemSelectionChanged.connect(self._on_row_selected)
        self.previous_button.clicked.connect(lambda: self.step(-1))
        self.next_button.clicked.connect(lambda: self.step(1))
        self.approve_button.clicked.connect(lambda: self.review_current("approved"))
        self.reject_button.clicked.connect(lambda: self.review_current("rejected"))

    def _build_view(self) -> None:
        self.mesh_view = MeshView(caption="no batch open", camera_buttons=True, shape=(1, 2))
        self.mesh_view.setObjectName("review_view")

    def _build_shortcuts(self) -> None:
        actions = {"next": lambda: self.step(1), "previous": lambda: self.step(-1),
                   "approve": lambda: self.review_current("approved"), "reject": lambda: self.review_current("rejected")}
        self.shortcuts: list[QShortcut] = []
        for widget in (self, self.mesh_view):  # in the dock and in the view (a note being typed keeps its letters)
            for name, keys in KEYS.items():
                for key in keys:
                    shortcut = QShortcut(QKeySequence(key), widget)
                    shortcut.setContext(Qt.ShortcutContext.WidgetWithChildrenShortcut)
                    shortcut.activated.connect(actions[name])
                    self.shortcuts.append(shortcut)

    def view(self) -> QWidget:
        return self.mesh_view

    def close_views(self) -> None:
        self.mesh_view.close()

    def is_busy(self) -> bool:
        return self._job is not None and self._job.running

    # -- the batch -----------------------------------------------------------------------------------------------

    def open_batch_dialog(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Open batch folder (omote batch --out)")
        if path:
            self.open_batch(path)

    def open_batch(self, path: str | Path) -> bool:
        """Open the batch folder `path` for review (one undo step); an error dialog when it is not a batch."""
        try:
            folder = BatchFolder.open(path)
            folder.items()  # a table with unsafe rows is refused here, not item by item
        except BatchReviewError as error:
            report_error(self, "opening a batch folder", error)
            return False
        self.document.undo_stack.push(OpenBatch(self.document, folder))
        return True

    def _on_batch_changed(self) -> None:
        folder = self.document.batch
        self._current = None
        self.batch_label.setText("No batch open" if folder is None else str(folder.path))
        self._refresh_items()

    def _on_batch_review_changed(self, key: str) -> None:
        self._refresh_items(prefer=key)

    def _read_items(self) -> list:
        if self.document.batch is None:
            return []
        try:
            return self.document.batch.items()
        except BatchReviewError as error:
            report_error(self, "reading the batch", error)
            return []

    def _refresh_items(self, prefer: str | None = None) -> None:
        """Re-read the items, list those the filters let through, and keep the current item (or `prefer`; when it
        left the list, the one now at its row)."""
        self._items = self._read_items()
        keys = [item.key for item in self._listed]
        row = keys.index(self._current) if self._current in keys else 0
        self._listed = filter_items(self._items, self.verdict_combo.currentData(), self.review_combo.currentData())
        self.item_table.blockSignals(True)
        self.item_table.setRowCount(len(self._listed))
        for k, item in enumerate(self._listed):
            cells = (item.key, item.verdict or item.state, item.review_state)
            for column, text in enumerate(cells):
                cell = QTableWidgetItem(text)
                if column == 2:
                    cell.setForeground(Qt.GlobalColor.black)
                    cell.setBackground(_colour(REVIEW_COLOURS[text]))
                elif column == 1:
                    cell.setForeground(Qt.GlobalColor.black)
                    cell.setBackground(_colour(fit_scene.QA_COLOURS.get(item.verdict, "#bbbbbb")))
                if column == 0 and item.review is not None and item.review.note:
                    cell.setToolTip(item.review.note)
                self.item_table.setItem(k, column, cell)
        self.item_table.blockSignals(False)
        keys = [item.key for item in self._listed]
        target = prefer if prefer in keys else (
            self._current if self._current in keys else (keys[min(row, len(keys) - 1)] if keys else None))
        self._select(target)

    def _select(self, key: str | None) -> None:
        keys = [item.key for item in self._listed]
        self.item_table.blockSignals(True)
        if key in keys:
            self.item_table.selectRow(keys.index(key))
            self.item_table.scrollToItem(self.item_table.item(keys.index(key), 0))
        else:
            self.item_table.clearSelection()
        self.item_table.blockSignals(False)
        changed = key != self._current
        self._current = key
        self._update_controls()
        if changed or (key is not None and (self.content is None or self.content.item.key != key)):
            self._load_current()
        elif key is not None:
            self._show_review_state()

    def _on_row_selected(self) -> None:
        rows = self.item_table.selectionModel().selectedRows()
        if rows:
            self._select(self._listed[rows[0].row()].key)

    def current_item(self):
        return next((item for item in self._items if item.key == self._current), None)

    def listed_items(self) -> list:
        return list(self._listed)

    def step(self, by: int) -> None:
        """Show the next (`by` = 1) or previous (-1) item of the filtered table."""
        keys = [item.key for item in self._listed]
        if not keys:
            return
        row = keys.index(self._current) + by if self._current in keys else 0
        self._select(keys[max(0, min(row, len(keys) - 1))])

    # -- review --------------------------------------------------------------------------------------------------

    def review_current(self, decision: str) -> None:
        """Approve or reject the current item with the note (one undo step, written to the batch's table)."""
        item = self.current_item()
        if item is None or (decision == "approved" and item.state != "done"):
            return
        review = Review(decision, self.note_edit.text().strip(), time.time())
        try:
            command = SetBatchReview(self.document, item.subject, item.posture, review)
        except BatchReviewError as error:
            report_error(self, "reviewing a batch item", error)
            return
        self.document.undo_stack.push(command)

    def _update_controls(self) -> None:
        keys = [item.key for item in self._listed]
        item = self.current_item()
        position = keys.index(self._current) if self._current in keys else -1
        self.position_label.setText(f"{position + 1} of {len(keys)}" if position >= 0 else
                                    f"0 of {len(keys)}" + (f" (of {len(self._items)})" if self._items else ""))
        self.previous_button.setEnabled(position > 0)
        self.next_button.setEnabled(0 <= position < len(keys) - 1)
        self.approve_button.setEnabled(item is not None and item.state == "done")
        self.reject_button.setEnabled(item is not None)
        self.note_edit.setEnabled(item is not None)
        self._show_review_state()

    def _show_review_state(self) -> None:
        item = self.current_item()
        if item is None:
            self.review_label.setText("")
            return
        review = item.review
        if review is None:
            self.review_label.setText("not reviewed yet")
        else:
            when = time.strftime("%Y-%m-%d %H:%M", time.localtime(review.reviewed))
            self.review_label.setText(f"{review.decision} {when}" + (f": {review.note}" if review.note else ""))
        self.review_label.setStyleSheet(f"color: {REVIEW_COLOURS[item.review_state]};")
        self.note_edit.setText("" if review is None else review.note)

    # -- the current item --------------------------------------------------------------------------------------

    def _load_current(self) -> None:
        item, folder = self.current_item(), self.document.batch
        self._request += 1
        if self._job is not None and self._job.running:
            self._job.cancel()
        if item is None or folder is None:
            self.content = None
            self._job = None
            self._clear_view("no batch open" if folder is None else "no item shown (see the filters)")
            return
        request = self._request
        self._job = run_job(self, lambda: item_job(folder, item, request), self._on_item_loaded,
                            on_error=lambda error: self._on_item_failed(item, error), description=f"reading {item.key}")

    def _on_item_failed(self, item, error) -> None:
        report_error(self, f"reading {item.key}", error)
        self._clear_view(f"{item.key}: cannot be shown")

    def _on_item_loaded(self, result) -> None:
        request, content, display, shown, folds = result
        if request != self._request or self.mesh_view.closed:
            return  # another item was asked for meanwhile
        self.content = content
        self._show_summary(content)
        self._draw(content, display, shown, folds)
        self.item_shown.emit(content.item.key)

    def _show_summary(self, content: ItemContent) -> None:
        item = content.item
        fit_scene.show_qa(self.qa_label, content.qa)
        if item.state != "done":
            self.summary_label.setText(f"{item.key}: {item.state}: {item.error or 'no error recorded'}")
            return
        parts = [item.key]
        if item.distance_mean_mm is not None:
            parts.append(f"mean surface distance {item.distance_mean_mm:.3f} mm")
        if content.residual_mm is not None:
            measured = content.residual_mm[np.isfinite(content.residual_mm)]
            if len(measured):
                parts.append(f"scan to fit p95 {np.percentile(measured, 95):.3f} mm over {len(measured):,} vertices")
        if item.seconds is not None:
            parts.append(f"{item.seconds:.1f} s")
        if content.scan is None:
            parts.append("no cleaned scan in the item's folder (the batch ran without the clean step)")
        self.summary_label.setText("; ".join(parts))

    def _clear_view(self, caption: str) -> None:
        self.qa_label.setVisible(False)
        if self._current is None:
            self.summary_label.setText("")
        self.mesh_view.set_caption(caption)
        if self.mesh_view.closed or not self.mesh_view.has_plotter:
            return
        plotter = self.mesh_view.plotter
        fit_scene.remove_scalar_bar(plotter)
        for name in ("scan", "fit", "folds", "heat", "left_title", "right_title"):
            plotter.remove_actor(name, render=False)
        plotter.render()
        self.item_shown.emit("")

    def _draw(self, content: ItemContent, display, shown, folds) -> None:
        plotter = self.mesh_view.plotter
        fit_scene.remove_scalar_bar(plotter)
        for name in ("scan", "fit", "folds", "heat"):
            plotter.remove_actor(name, render=False)
        item = content.item
        plotter.subplot(0, 0)
        plotter.add_text("scan and fit", position="upper_left", font_size=10, color="white", name="left_title")
        if display is not None:
            fit_scene.draw_scan(plotter, scan_polydata(display), name="scan")
        if content.fit_vertices is not None:
            fit_scene.draw_fit(plotter, fit_scene.fit_polydata(content.fit_vertices, content.faces), 0.5)
            fit_scene.draw_folds(plotter, content.fit_vertices, None if folds is None else content.faces[folds])
        plotter.subplot(0, 1)
        plotter.add_text("distance to the fit", position="upper_left", font_size=10, color="white",
                         name="right_title")
        if display is not None and shown is not None:
            measured = content.residual_mm[np.isfinite(content.residual_mm)]
            p95 = float(np.percentile(measured, 95)) if len(measured) else 1.0
            limit = float(np.clip(2 * p95, 0.1, RESIDUAL_LIMIT_MM))  # a scale that shows the spread
            fit_scene.draw_scan(plotter, scan_polydata(display), shown, limit, name="heat",
                                bar=fit_scene.residual_bar("mm", position_x=0.84))
        plotter.subplot(0, 0)
        if content.fit_vertices is not None:
            self.mesh_view.set_front(*fit_scene.face_front(default_template(), content.fit_vertices,
                                                           content.template_to_scan))
        self.mesh_view.look("reset", render=False)
        caption = f"{item.key}: QA {item.verdict}" if item.verdict else f"{item.key}: {item.state}"
        self.mesh_view.set_caption(caption)
        plotter.render()


def _colour(name: str):
    from PySide6.QtGui import QColor

    return QColor(name)
