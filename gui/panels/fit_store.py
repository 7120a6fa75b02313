"""The Fit panel's review (a part of gui.panels.fit.FitPanel, kept in its own module): storing the shown fit in
the workspace, its verdict as an undoable gui.commands.SetFitVerdict, the workspace's fits, and appending one
subject's approved fits to a database (core.fit_review.add_subject_job in a worker; AddSubjectDialog)."""

from __future__ import annotations

import logging
from dataclasses import asdict, replace
from pathlib import Path

from PySide6.QtWidgets import (
    QComboBox, QDialog, QDialogButtonBox, QFileDialog, QFormLayout, QHBoxLayout, QLabel, QLineEdit, QPushButton,
    QSpinBox, QTableWidgetItem,
)

from core.database import POSTURES
from core.errors import OmoteError
from core.fit_review import add_subject_job
from gui.commands import VERDICT_LABELS, SetFitVerdict
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")


class FitStore:
    """Mixed into FitPanel: needs its ``document``, ``review``, ``fit_id``, ``template`` and the Review widgets."""

    # -- review and the workspace ----------------------------------------------------------------------------------

    def parameters(self) -> dict:
        review = self.review
        return {"subject": self.subject_edit.text().strip(), "posture": self.posture_combo.currentData(),
                "scan_name": self._scan_name, "options": asdict(review.options), "unit": review.result.unit,
                "relative_size": review.result.relative_size, "shape_prior": review.prior_parameters()}

    def store_fit(self) -> int:
        """Store the shown fit in the workspace (once); returns its fit id."""
        if self.review is None:
            raise OmoteError("nothing to store: run a fit first")
        if self.fit_id is not None:
            return self.fit_id
        workspace = self._workspace()
        if workspace is None:
            raise OmoteError("no workspace to store the fit in")
        if not self.subject_edit.text().strip():
            raise OmoteError("enter the subject of this fit first")
        review = self.review
        with workspace.transaction():
            record = self._scan_record(review.scan, create=True, name=self._scan_name)
            measured = review.measured
            metrics = {**review.result.report, "residual_points": int(len(measured)),
                       "residual_max_mm": float(measured.max()) if len(measured) else None}
            fit_id = workspace.add_fit(record.id, review.result.mesh("template"), self.template.name,
                                       self.parameters(), metrics)
        self.document.set_fit(replace(self.document.fit, fit_id=fit_id))
        return fit_id

    def set_verdict(self, verdict: str, note: str | None = None) -> int | None:
        """Approve ("accepted") or reject ("rejected") the shown fit with the note; stored in the workspace."""
        if note is not None:
            self.note_edit.setText(note)
        note = self.note_edit.text().strip()
        try:
            fit_id = self.store_fit()
            self.document.undo_stack.push(SetFitVerdict(self.document, self._workspace(), fit_id, verdict, note))
        except OmoteError as error:
            self.last_error = str(error)
            report_error(self, "storing the fit", error)
            return None
        return fit_id

    def _show_verdict(self) -> None:
        """The verdict label: the stored verdict of the shown fit (it follows fits_changed: approve, undo, redo)."""
        record = None if self.fit_id is None else next((f for f in self.workspace_fits() if f.id == self.fit_id),
                                                        None)
        if record is None:
            self.verdict_label.setText("" if self.review is None else "not reviewed yet")
            return
        label = VERDICT_LABELS.get(record.qa_verdict, record.qa_verdict)
        self.verdict_label.setText(f"fit {record.id}: {label}" + (f" — {record.qa_notes}" if record.qa_notes else ""))

    def workspace_fits(self):
        workspace = self._workspace()
        if workspace is None:
            return []
        try:
            return workspace.fits()
        except OmoteError as error:
            log.warning("listing fits: %s", error)
            return []

    def refresh_fits(self) -> None:
        workspace = self._workspace()
        fits = self.workspace_fits()
        names = {}
        if workspace is not None:
            try:
                names = {s.id: s.name for s in workspace.scans()}
            except OmoteError:
                names = {}
        self.fits_table.setRowCount(len(fits))
        for k, record in enumerate(fits):
            values = (str(record.id), names.get(record.scan_id, str(record.scan_id)),
                      str(record.parameters.get("subject", "")), str(record.parameters.get("posture", "")),
                      VERDICT_LABELS.get(record.qa_verdict, record.qa_verdict), record.qa_notes)
            for column, value in enumerate(values):
                self.fits_table.setItem(k, column, QTableWidgetItem(value))

    def approved_fits(self, subject: str | None = None) -> dict[str, object]:
        """posture -> the latest approved workspace Fit (of `subject`, or of any subject when None)."""
        chosen = {}
        for record in self.workspace_fits():
            if record.qa_verdict != "accepted":
                continue
            if subject is not None and record.parameters.get("subject") != subject:
                continue
            chosen[record.parameters.get("posture", "neutral")] = record
        return chosen

    def approved_subjects(self) -> list[str]:
        return sorted({str(r.parameters.get("subject")) for r in self.workspace_fits()
                       if r.qa_verdict == "accepted" and r.parameters.get("subject")})

    # -- adding a subject to a database ---------------------------------------------------------------------------

    def add_subject_to_database(self, subject: str, folder: str | Path, metadata: dict,
                                database_subject: str | None = None, on_done=None):
        """Append the approved fits of `subject` (latest per posture) to the database in `folder` (a worker)."""
        fits = self.approved_fits(subject)
        if not fits:
            error = OmoteError(f"no approved fits of subject {subject!r} in the workspace")
            self.last_error = str(error)
            report_error(self, "adding a subject", error)
            return None
        files = {posture: record.mesh_file for posture, record in fits.items()}
        folder = Path(folder)
        name = database_subject or subject

        def done(saved: Path) -> None:
            self.document.status_message.emit(f"added {name} ({', '.join(files)}) to {saved.name}")
            path = self.document.database_path
            if path is not None and Path(path).resolve() == saved.resolve():
                self.document.request_database(saved)  # the database in use changed: reload it
            if on_done is not None:
                on_done(saved)

        def failed(error) -> None:
            self.last_error = str(error)
            report_error(self, "adding a subject to the database", error, self._db_job.traceback_text)

        template = self.template
        self._db_job = run_job(self, lambda: add_subject_job(folder, name, files, metadata, template), done,
                               on_error=failed, description=f"adding {name} to {folder.name}")
        return self._db_job

    def add_subject_dialog(self) -> None:
        subjects = self.approved_subjects()
        if not subjects:
            report_error(self, "adding a subject", OmoteError("no approved fits in the workspace yet"))
            return
        dialog = AddSubjectDialog(self, subjects, self.approved_fits, getattr(self.document, "database_path", None))
        if dialog.exec() == QDialog.DialogCode.Accepted:
            values = dialog.values()
            self.add_subject_to_database(values["subject"], values["folder"], values["metadata"],
                                         values["database_subject"])

    def prepare_screenshot(self) -> None:
        if not self.mesh_view.closed:
            self.plotter.render()


class AddSubjectDialog(QDialog):
    """Which subject's approved fits, its metadata, and the database folder to append them to."""

    def __init__(self, parent, subjects: list[str], approved_fits, database_path) -> None:
        super().__init__(parent)
        self.setWindowTitle("Add subject to database")
        self._approved_fits = approved_fits
        form = QFormLayout(self)
        self.subject_combo = QComboBox(objectName="dialog_subject")
        self.subject_combo.addItems(subjects)
        self.postures_label = QLabel(wordWrap=True)
        self.id_edit = QLineEdit(objectName="dialog_database_subject")
        self.sex_combo = QComboBox(objectName="dialog_sex")
        self.sex_combo.addItems(["", "female", "male"])
        self.group_edit = QLineEdit(objectName="dialog_group")
        self.age_spin = QSpinBox(objectName="dialog_age", minimum=0, maximum=130, specialValueText="unknown")
        self.notes_edit = QLineEdit(objectName="dialog_notes")
        folder_row = QHBoxLayout()
        self.folder_edit = QLineEdit(str(database_path) if database_path else "", objectName="dialog_folder")
        browse = QPushButton("Browse…")
        folder_row.addWidget(self.folder_edit, 1)
        folder_row.addWidget(browse)
        form.addRow("Subject (fits)", self.subject_combo)
        form.addRow("Approved postures", self.postures_label)
        form.addRow("Subject id in the database", self.id_edit)
        form.addRow("Sex", self.sex_combo)
        form.addRow("Group", self.group_edit)
        form.addRow("Age", self.age_spin)
        form.addRow("Notes", self.notes_edit)
        form.addRow("Database folder", folder_row)
        buttons = QDialogButtonBox(QDialogButtonBox.StandardButton.Ok | QDialogButtonBox.StandardButton.Cancel)
        form.addRow(buttons)
        buttons.accepted.connect(self.accept)
        buttons.rejected.connect(self.reject)
        browse.clicked.connect(self._browse)
        self.subject_combo.currentTextChanged.connect(self._on_subject)
        self._on_subject(self.subject_combo.currentText())

    def _on_subject(self, subject: str) -> None:
        postures = list(self._approved_fits(subject))
        self.postures_label.setText(", ".join(p for p in POSTURES if p in postures) or "none")
        self.id_edit.setText(subject)

    def _browse(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Database folder")
        if folder:
            self.folder_edit.setText(folder)

    def values(self) -> dict:
        metadata = {"sex": self.sex_combo.currentText(), "group": self.group_edit.text().strip(),
                    "age": self.age_spin.value() or None, "notes": self.notes_edit.text().strip()}
        return {"subject": self.subject_combo.currentText(), "database_subject": self.id_edit.text().strip(),
                "metadata": metadata, "folder": self.folder_edit.text().strip()}
