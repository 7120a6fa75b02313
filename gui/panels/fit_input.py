"""The Fit panel's input (a part of gui.panels.fit.FitPanel, kept in its own module): the shape prior choices, the
annotated scan to fit with its subject and posture (guessed from its name or its workspace record), dropping a fit
of another scan, and the fit's options."""

from __future__ import annotations

from pathlib import Path

from PySide6.QtCore import Qt

from core.errors import OmoteError
from core.fit_review import PriorRequest, database_identity, default_prior_choice, guess_subject_posture, prior_choices
from core.fitting import FitOptions


class FitInput:
    """Mixed into FitPanel: needs its ``document``, ``template``, the input widgets and the fit's state (``review``,
    ``_input_scan``, ``_scan_shown``, ...)."""

    # -- the shape prior -------------------------------------------------------------------------------------------

    def prior_choices(self) -> dict[str, tuple[bool, str]]:
        """choice -> (available, why / what it is): the tooltips of the Shape prior items."""
        return prior_choices(self.template, self.document.database, self.document.database_path)

    def default_prior_choice(self, choices: dict | None = None) -> str:
        return default_prior_choice(choices or self.prior_choices())

    def prior_choice(self) -> str:
        return self.prior_combo.currentData()

    def _update_prior_choices(self, *_args) -> None:
        """Enable the available Shape prior items (with their tooltips); keep the user's choice while it is
        available, else show the default."""
        choices = self.prior_choices()
        database = getattr(self.document, "database", None)
        if self._database_prior is not None and self._database_prior[0] is not database:
            self._database_prior = None  # another database: its prior is built anew at the next fit
        items = self.prior_combo.model()
        for k in range(self.prior_combo.count()):
            available, tip = choices[self.prior_combo.itemData(k)]
            items.item(k).setEnabled(available)
            self.prior_combo.setItemData(k, tip, Qt.ItemDataRole.ToolTipRole)
        wanted = self._prior_wanted
        if wanted is None or not choices[wanted][0]:
            wanted = self.default_prior_choice(choices)
        self.prior_combo.blockSignals(True)
        self.prior_combo.setCurrentIndex(self.prior_combo.findData(wanted))
        self.prior_combo.blockSignals(False)
        self.prior_combo.setToolTip(choices[wanted][1])

    def _on_prior_chosen(self, index: int) -> None:
        choice = self.prior_combo.itemData(index)
        if not self.prior_combo.model().item(index).isEnabled():  # set programmatically to an unavailable item
            self._update_prior_choices()
            return
        self._prior_wanted = choice
        self.prior_combo.setToolTip(self.prior_combo.itemData(index, Qt.ItemDataRole.ToolTipRole) or "")

    def prior_request(self) -> PriorRequest:
        """What the chosen Shape prior means now (references only: the prior is resolved in the fit's worker)."""
        self._update_prior_choices()
        choice = self.prior_choice()
        if choice != "database":
            return PriorRequest(choice)
        database = self.document.database
        name, demo = database_identity(database, self.document.database_path)
        cached = self._database_prior[1] if self._database_prior is not None else None
        return PriorRequest("database", database, name, demo, cached)

    def _workspace(self):
        return self.document.workspace_or_recovery()

    def current_input(self):
        """(scan, annotation, name) to fit: the Document's annotated scan and its annotation (the Annotate panel
        opens the Document's current scan once it is prepared, with the annotation stored for it in the workspace);
        None when there is no scan or no annotation."""
        document = self.document
        if document.annotated_scan is None or document.annotation is None:
            return None
        path = document.annotated_scan_path
        return document.annotated_scan, document.annotation, Path(path).name if path else "scan"

    def _scan_record(self, scan, create: bool = False, name: str = "scan"):
        """The workspace scan id of `scan` (matched by sha256), adding it when `create`; None when unknown."""
        from core.annotation import scan_hash

        workspace = self._workspace()
        if workspace is None:
            return None
        digest = scan_hash(scan)
        for record in workspace.scans():
            if record.metadata.get("sha256") == digest:
                return record
        if not create:
            return None
        scan_id = workspace.add_scan(name, scan, subject=self.subject_edit.text().strip() or None,
                                     posture=self.posture_combo.currentData(), metadata={"sha256": digest})
        return workspace.scan(scan_id)

    def _on_annotation_changed(self, _name: str = "") -> None:
        if self.document.annotated_scan is not self._input_scan:
            self._on_input_changed()  # another scan: new subject / posture defaults
        else:
            self._update_input_label()

    def _on_input_changed(self, *_args) -> None:
        current = self.current_input()
        self._input_scan = None if current is None else current[0]
        if current is not None:
            scan, _, name = current
            subject, posture = guess_subject_posture(name)
            try:
                record = self._scan_record(scan)
            except OmoteError:
                record = None
            if record is not None:
                subject, posture = record.subject or subject, record.posture or posture
            self.subject_edit.setText(subject)
            self.posture_combo.setCurrentIndex(max(0, self.posture_combo.findData(posture)))
            if scan is not self._scan_shown:
                self._show_scan(scan)  # the scan to fit, its face from the front, before the first fit
        self._update_input_label()

    def _on_fit_changed(self) -> None:
        """Show the Document's current fit: a new one drawn, a stored one's verdict, a dropped one cleared (the
        Document drops the fit of a scan no longer annotated: a fit, its verdict and its subject belong to the scan
        they were made on, so it can never be approved or stored under another)."""
        fit, shown = self.document.fit, self._shown_fit
        self._shown_fit = fit
        if fit is None:
            if shown is not None:
                self._remove_fit_actor()
                self._clear_histogram()
                self.qa_label.setVisible(False)
                self.verdict_label.setText("")
                if shown.review.scan is not self.document.annotated_scan:
                    self._say_fit_closed(shown.scan_name)
        elif shown is None or fit.review is not shown.review:
            self._show_review()
        else:  # the same fit, stored
            self._show_verdict()
        self._update_buttons()

    def _say_fit_closed(self, scan_name: str) -> None:
        self.summary_label.setText(f"The fit of {scan_name} was closed: the input is another scan now "
                                   "(fit it to review its own fit).")

    def _update_input_label(self) -> None:
        current = self.current_input()
        if current is None:
            self.input_label.setText("No annotated scan: import one in the Scan panel and annotate it.")
        else:
            scan, annotation, name = current
            missing = annotation.missing(self.template)
            state = "ready to fit" if not missing else f"{len(missing)} items not annotated"
            self.input_label.setText(f"{name}: {scan.n_vertices:,} vertices; annotation {state}")
        self._update_buttons()

    def _update_buttons(self) -> None:
        running = self._job is not None and self._job.running
        self.fit_button.setEnabled(not running)
        self.cancel_button.setEnabled(running)
        has_result = self.review is not None and not running
        self.approve_button.setEnabled(has_result)
        self.reject_button.setEnabled(has_result)

    def fit_inputs(self):
        """(scan, landmarks, annotation, name) from the current annotation (landmark positions in the scan's frame;
        the lines are the annotation's curves, core.annotation.curves, computed in the fit's worker: they need the
        scan's closest-point index, which the Annotate panel builds only once its view is shown)."""
        current = self.current_input()
        if current is None:
            raise OmoteError("nothing to fit: open a scan and annotate it first")
        scan, annotation, name = current
        landmarks = {n: p.position for n, p in annotation.landmarks.items()}
        return scan, landmarks, annotation, name

    def options(self) -> FitOptions:
        unit = self.unit_combo.currentData()
        if self.require_check.isChecked():
            return FitOptions(unit=unit)
        return FitOptions(unit=unit, required_landmarks=(), required_lines=())
