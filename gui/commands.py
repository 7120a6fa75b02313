"""Undoable edits of the Document. Every change a user makes is one of these, pushed onto ``document.undo_stack``.

Each command stores the value before and after and calls the Document's ``set_*`` method (which emits the signal).
Consecutive changes of one spin box merge into one undo step through ``id()`` / ``mergeWith``.

Sections: Database panel (model parameters, selection) / Estimate (input subject, estimator options). The Estimate
and Animate panels add their own commands in their section at the end of this file.
"""

from __future__ import annotations

from PySide6.QtGui import QUndoCommand

from gui.document import Document, EstimateParams, ModelParams

# Command ids for mergeWith (unique per mergeable command class).
_ID_MODEL_PARAMS = 1001
_ID_ESTIMATE_PARAMS = 1002


class _SetValue(QUndoCommand):
    """Base: set one Document value through `setter`, remembering the previous one."""

    def __init__(self, document: Document, before, after, text: str, merge: bool = False) -> None:
        super().__init__(text)
        self.document = document
        self.before = before
        self.after = after
        self.merge = merge

    def _apply(self, value) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def redo(self) -> None:
        self._apply(self.after)

    def undo(self) -> None:
        self._apply(self.before)


# -- Database panel ----------------------------------------------------------------------------------------------


class SetModelParams(_SetValue):
    """Change the Database panel's PCA parameters. With merge=True, consecutive changes are one undo step."""

    def __init__(self, document: Document, params: ModelParams, merge: bool = True) -> None:
        before = document.model_params
        super().__init__(document, before, params, _describe_model_change(before, params), merge)

    def _apply(self, value: ModelParams) -> None:
        self.document.set_model_params(value)

    def id(self) -> int:
        return _ID_MODEL_PARAMS if self.merge else -1

    def mergeWith(self, other: QUndoCommand) -> bool:
        if not isinstance(other, SetModelParams) or not other.merge:
            return False
        # merge a run of changes of the same field (spin-box steps), not a count change then a selection change
        if _changed_fields(self.before, self.after) != _changed_fields(other.before, other.after):
            return False
        self.after = other.after
        self.setText(_describe_model_change(self.before, self.after))
        if self.after == self.before:
            self.setObsolete(True)
        return True


def _describe_model_change(before: ModelParams, after: ModelParams) -> str:
    if before.selection != after.selection:
        return f"model shapes: {after.selection}"
    return f"model components: {after.n_components}"


class SetSelection(_SetValue):
    """Select subjects (in the table or the scatter plot)."""

    def __init__(self, document: Document, subjects) -> None:
        subjects = tuple(dict.fromkeys(str(s) for s in subjects))
        text = "clear selection" if not subjects else (
            f"select {subjects[0]}" if len(subjects) == 1 else f"select {len(subjects)} subjects")
        super().__init__(document, document.selected_subjects, subjects, text)

    def _apply(self, value) -> None:
        self.document.set_selection(value)


# -- Estimate ----------------------------------------------------------------------------------------------------


class SetInputSubject(_SetValue):
    """Choose the held-out database subject used as the estimation input."""

    def __init__(self, document: Document, subject: str | None) -> None:
        super().__init__(document, document.input_subject, subject,
                         f"input: {subject}" if subject else "clear input")

    def _apply(self, value) -> None:
        self.document.set_input_subject(value)


class SetEstimateParams(_SetValue):
    """Change the estimator options; consecutive changes of the same field merge into one undo step."""

    def __init__(self, document: Document, params: EstimateParams, merge: bool = True) -> None:
        before = document.estimate_params
        super().__init__(document, before, params, _describe_estimate_change(before, params), merge)

    def _apply(self, value: EstimateParams) -> None:
        self.document.set_estimate_params(value)

    def id(self) -> int:
        return _ID_ESTIMATE_PARAMS if self.merge else -1

    def mergeWith(self, other: QUndoCommand) -> bool:
        if not isinstance(other, SetEstimateParams) or not other.merge:
            return False
        if _changed_fields(self.before, self.after) != _changed_fields(other.before, other.after):
            return False
        self.after = other.after
        self.setText(_describe_estimate_change(self.before, self.after))
        if self.after == self.before:
            self.setObsolete(True)
        return True


def _changed_fields(before, after) -> tuple[str, ...]:
    return tuple(name for name in before.__dataclass_fields__ if getattr(before, name) != getattr(after, name))


def _describe_estimate_change(before: EstimateParams, after: EstimateParams) -> str:
    fields = _changed_fields(before, after)
    if not fields:
        return "estimate options"
    return "estimate " + ", ".join(f"{name.replace('_', ' ')}: {getattr(after, name)}" for name in fields)


# -- Estimate / Animate panels: commands added by those panels go below ----------------------------------------


class SetInputMesh(QUndoCommand):
    """Estimate panel: use a mesh file (in the template's topology), or the neutral fitted to a photograph (`photo`),
    as the input neutral instead of a subject.

    Stores the mesh, its photograph and the subject before and after, since the inputs are exclusive.
    """

    def __init__(self, document: Document, mesh, path=None, photo=None) -> None:
        name = getattr(path, "name", None) or (str(path) if path else "mesh")
        super().__init__((f"input: photograph {name}" if photo is not None else f"input: {name}")
                         if mesh is not None else "clear input mesh")
        self.document = document
        self.before = (document.input_mesh, document.input_mesh_path, document.input_subject, document.input_photo)
        self.after = (mesh, path, None if mesh is not None else document.input_subject, photo)

    def _apply(self, state) -> None:
        mesh, path, subject, photo = state
        self.document.set_input_subject(subject)
        self.document.set_input_mesh(mesh, path, photo)

    def redo(self) -> None:
        self._apply(self.after)

    def undo(self) -> None:
        self._apply(self.before)


# -- Scan panel --------------------------------------------------------------------------------------------------


class SetScanState(QUndoCommand):
    """Scan panel: a new current scan (an import, a unit change, an applied cleanup step or pipeline).

    Stores references to the ScanState before and after (their meshes are shared, never copied).
    """

    def __init__(self, document: Document, state, text: str) -> None:
        super().__init__(text)
        self.document = document
        self.before = document.scan_state
        self.after = state

    def redo(self) -> None:
        self.document.set_scan_state(self.after)

    def undo(self) -> None:
        self.document.set_scan_state(self.before)


# -- Annotate panel ----------------------------------------------------------------------------------------------


class SetAnnotation(QUndoCommand):
    """One annotation edit (add, insert, move -- a whole drag --, delete, propose, mirror, import) of the Document's
    ``annotation``. Stores the annotated scan too: undone after another scan was opened, it brings its scan back.

    selection : the panel's view state (an object with ``selected_point``), set to `selected` / its value before.
    """

    def __init__(self, document: Document, after, text: str, changed: str = "", selection=None,
                 selected: int | None = None) -> None:
        super().__init__(text)
        self.document = document
        self.scan, self.path = document.annotated_scan, document.annotated_scan_path
        self.before = document.annotation
        self.after = after
        self.changed = changed
        self.selection = selection
        self.selected_before = getattr(selection, "selected_point", None)
        self.selected_after = selected

    def _apply(self, annotation, selected) -> None:
        if self.selection is not None:
            self.selection.selected_point = selected
        if self.document.annotated_scan is not self.scan:
            self.document.set_annotated_scan(self.scan, self.path, annotation)
        else:
            self.document.set_annotation(annotation, self.changed)

    def redo(self) -> None:
        self._apply(self.after, self.selected_after)

    def undo(self) -> None:
        self._apply(self.before, self.selected_before)


# -- Fit panel ---------------------------------------------------------------------------------------------------

VERDICT_LABELS = {"accepted": "approved", "rejected": "rejected", "unreviewed": "unreviewed",
                  "needs_work": "needs work"}


class SetFitVerdict(QUndoCommand):
    """Approve / reject a fit stored in the workspace (``Workspace.set_fit_verdict``). Undo restores the verdict
    and note it had before (a newly stored fit: "unreviewed"); the stored fit itself stays in the workspace.

    Raises core.errors.OmoteError (from the workspace) when pushed for a fit the workspace does not hold.
    """

    def __init__(self, document: Document, workspace, fit_id: int, verdict: str, note: str = "") -> None:
        label = VERDICT_LABELS.get(verdict, verdict)
        super().__init__(f"{label} fit {fit_id}" + (f": {note}" if note else ""))
        self.document = document
        self.workspace = workspace
        self.fit_id = fit_id
        record = next((f for f in workspace.fits() if f.id == fit_id), None)
        self.before = ("unreviewed", "") if record is None else (record.qa_verdict, record.qa_notes)
        self.after = (verdict, note)

    def _apply(self, value) -> None:
        verdict, note = value
        self.workspace.set_fit_verdict(self.fit_id, verdict, note)
        self.document.fits_changed.emit()
        self.document.status_message.emit(f"fit {self.fit_id} {VERDICT_LABELS.get(verdict, verdict)}")

    def redo(self) -> None:
        self._apply(self.after)

    def undo(self) -> None:
        self._apply(self.before)


# -- Review panel (a batch folder's review queue) ----------------------------------------------------------------


class OpenBatch(QUndoCommand):
    """Review another batch folder (core.batch_review.BatchFolder, or None to close it); undo reopens the one before."""

    def __init__(self, document: Document, folder) -> None:
        super().__init__(f"review batch {folder.path.name}" if folder is not None else "close the batch")
        self.document = document
        self.before, self.after = document.batch, folder

    def redo(self) -> None:
        self.document.set_batch(self.after)

    def undo(self) -> None:
        self.document.set_batch(self.before)


class SetBatchReview(QUndoCommand):
    """Approve or reject one batch item (a core.batch_review.Review, None: not reviewed), written to the batch's
    table. Undo writes back the review it had before (or none). Stores its batch folder: undone or redone after
    another batch was opened, it reopens its own first.

    Raises core.batch_review.BatchReviewError when built for an item the batch does not hold.
    """

    def __init__(self, document: Document, subject: str, posture: str, review) -> None:
        folder = document.batch
        label = "clear the review of" if review is None else {"approved": "approve", "rejected": "reject"}[
            review.decision]
        super().__init__(f"{label} {subject}/{posture}" + (f": {review.note}" if review is not None and review.note
                                                           else ""))
        self.document, self.folder, self.subject, self.posture = document, folder, subject, posture
        self.before = folder.review(subject, posture)
        self.after = review

    def _apply(self, review) -> None:
        if self.document.batch is not self.folder:
            self.document.set_batch(self.folder)
        self.document.set_batch_review(self.subject, self.posture, review)

    def redo(self) -> None:
        self._apply(self.after)

    def undo(self) -> None:
        self._apply(self.before)
