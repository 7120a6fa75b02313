"""The Document: one workspace's state, one QUndoStack, and the signals views listen to.

Napari's pattern: views connect to the Document's ``*_changed`` signals and redraw (with their own signals
blocked); they change state only by pushing commands from :mod:`gui.commands` onto ``document.undo_stack``. The
``set_*`` methods below are what commands call; they store the value and emit the signal, and do nothing (emit
nothing) when the value does not change.

Derived state (``shape_set``, ``model``, ``model_coefficients``, ``estimate``) is computed in workers by the main
window and handed in through ``set_shape_set`` / ``set_model`` / ``set_estimate``; those are results, not edits, so
they are not on the undo stack. Opening a database (``set_database``) starts a new editing history: it clears the
undo stack, like opening a file in an editor.

Signals (past-tense snake_case):
    database_changed()          a new database (or None); shape_set/model/selection/input/estimate were reset
    shape_set_changed()         the ShapeSet of the current database is ready (or None)
    model_params_changed()      model_params changed (the model will be rebuilt)
    model_changed()             model / model_rows / model_coefficients changed
    selection_changed()         selected_subjects changed
    input_changed()             input_subject changed
    estimate_params_changed()   estimate_params changed
    estimate_changed()          estimate changed (or None)
    modified_changed(bool)      unsaved changes appeared / disappeared
    status_message(str)         a line for the status bar
    scan_changed(str)           the current scan (``scan_state``) changed; carries its scan_id ("" for none)
    workspace_changed()         another workspace (or none) is open (``document.workspace`` was assigned)
    fits_changed()              fits or their QA verdicts in the workspace changed (gui.commands.SetFitVerdict)
    annotated_scan_changed(str) another scan is being annotated (``annotated_scan``, its annotation restored)
    annotation_changed(str)     the annotation changed; carries the changed line / landmark ("" for many)
    fit_changed()               the current fit (``fit``, a CurrentFit of ``annotated_scan``, or None) changed: a new
                                fit, the one shown stored (its fit_id), or dropped because another scan is annotated
    view_requested(str)         a panel asks for a panel's view to be shown (the main window shows it)
    database_requested(str)     a panel asks for a database folder to be (re)opened (the main window opens it)
    workspace_requested()       a panel needs a workspace (the main window asks where to save one; connected
                                directly, so ``workspace`` is set, or still None, when ``request_workspace`` returns)
    batch_changed()             another batch folder (or none) is open for review (``batch``, gui.commands.OpenBatch)
    batch_review_changed(str)   the review of one batch item changed in its table; carries "subject/posture"

Workflow state shared by the panels lives here, never in a panel: the Scan panel's current scan (``scan_state``),
the scan being annotated with its annotation (``annotated_scan``, ``annotation``: the Annotate panel edits it
through gui.commands.SetAnnotation, the Fit panel fits it), the last fit of that scan (``fit``: a fit, its verdict
and its subject belong to the scan they were made on, so another annotated scan drops it), the workspace
(``workspace``, or for untitled work the recovery workspace the main window provides: ``workspace_or_recovery()``)
and the model's build error.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from PySide6.QtCore import QObject, Signal
from PySide6.QtGui import QUndoStack

from core.database import FaceDatabase, check_posture
from core.errors import OmoteError
from core.estimate import Estimate
from core.pca import ShapeModel, ShapeSet

log = logging.getLogger("omote.gui")

SELECTION_KINDS = ("all", "posture", "group")


@dataclass(frozen=True)
class ModelParams:
    """What the Database panel's PCA model is built from.

    n_components : leading components to keep (at most the number of shapes - 1; clamped when building).
    selection : "all", "posture:<name>" or "group:<name>".
    """

    n_components: int = 50
    selection: str = "all"

    def __post_init__(self) -> None:
        if isinstance(self.n_components, bool) or int(self.n_components) != self.n_components or self.n_components < 1:
            raise OmoteError(f"the component count must be a whole number >= 1, got {self.n_components!r}")
        object.__setattr__(self, "n_components", int(self.n_components))
        kind, _, value = self.selection.partition(":")
        if kind not in SELECTION_KINDS or (kind == "all") != (value == ""):
            raise OmoteError(f"model selection must be 'all', 'posture:<name>' or 'group:<name>', got {self.selection!r}")
        if kind == "posture":
            check_posture(value)

    def rows(self, database: FaceDatabase) -> np.ndarray:
        """Indices of the database shapes this selection means."""
        kind, _, value = self.selection.partition(":")
        if kind == "posture":
            return database.select(postures=[value])
        if kind == "group":
            return database.select(group=value)
        return np.arange(database.n_shapes)

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class EstimateParams:
    """Options of the expression estimator (see core.estimate.ExpressionEstimator.estimate)."""

    n_components: int = 50
    n_neighbours: int = 5
    weights: str | tuple[float, ...] = "paper"
    metric: str = "euclidean"
    group: str | None = None
    keep_detail: bool = False

    def to_json(self) -> dict:
        values = asdict(self)
        if isinstance(self.weights, tuple):
            values["weights"] = list(self.weights)
        return values

    @classmethod
    def from_json(cls, values: dict) -> EstimateParams:
        values = dict(values)
        if isinstance(values.get("weights"), list):
            values["weights"] = tuple(float(w) for w in values["weights"])
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in values.items() if k in known})


@dataclass(frozen=True, eq=False)
class ScanState:
    """The Scan panel's current scan. Meshes are shared references (never copied: a 1M-face scan is ~50 MB).

    raw : the scan as read, in the file's unit.  unit : 'mm', 'cm' or 'm', the unit the file is taken to be in.
    source : ``raw`` in millimetres (before cleanup).  mesh : the current scan in millimetres (after ``steps``).
    scan_id : names this import ("scan-<n>"); kept through cleanup.  path : the file it was read from.
    steps : the cleanup steps applied to ``source`` so far, as JSON (core.cleanup ``step.to_json()``).
    """

    raw: object
    unit: str
    source: object
    mesh: object
    scan_id: str
    path: Path | None = None
    steps: tuple = ()


@dataclass(frozen=True, eq=False)
class CurrentFit:
    """The last fit of the annotated scan (the Fit panel shows it): a result, not an edit (not on the undo stack).

    review : core.fit_review.FitReview (the fit, its residuals and QA, and ``review.scan``, the scan it was made on).
    scan_name : that scan's name.  fit_id : its id in the workspace once stored (approving stores it), else None.
    """

    review: object
    scan_name: str
    fit_id: int | None = None


@dataclass
class _Derived:
    """Results computed from the edited state (never on the undo stack)."""

    shape_set: ShapeSet | None = None
    model: ShapeModel | None = None
    model_rows: np.ndarray | None = None
    model_coefficients: np.ndarray | None = None
    model_for: ModelParams | None = None
    model_error: str | None = None
    estimate: Estimate | None = None
    extra: dict = field(default_factory=dict)


class Document(QObject):
    """The state of one workspace. See the module docstring for the signals and the editing rules."""

    database_changed = Signal()
    shape_set_changed = Signal()
    model_params_changed = Signal()
    model_changed = Signal()
    selection_changed = Signal()
    input_changed = Signal()
    estimate_params_changed = Signal()
    estimate_changed = Signal()
    modified_changed = Signal(bool)
    status_message = Signal(str)
    scan_changed = Signal(str)
    workspace_changed = Signal()
    fits_changed = Signal()
    fit_changed = Signal()
    database_loading_changed = Signal()
    annotated_scan_changed = Signal(str)
    annotation_changed = Signal(str)
    view_requested = Signal(str)
    database_requested = Signal(str)
    workspace_requested = Signal()
    batch_changed = Signal()
    batch_review_changed = Signal(str)

    def __init__(self, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.undo_stack = QUndoStack(self)
        self.undo_stack.cleanChanged.connect(self._on_clean_changed)
        self.database: FaceDatabase | None = None
        self.database_path: Path | None = None
        # While a database is being opened or prepared (the demo's first use generates it): the latest
        # core.progress.Progress of that job, else None (see set_database_loading)
        self.database_loading = None
        self.model_params = ModelParams()
        self.selected_subjects: tuple[str, ...] = ()
        self.input_subject: str | None = None
        # Estimate panel: a mesh-file input in the template's topology (exclusive with input_subject; see
        # gui.commands.SetInputMesh). input_mesh is a core.mesh.Mesh, input_mesh_path where it was read from.
        self.input_mesh = None
        self.input_mesh_path: Path | None = None
        # ... or a photograph: its fitted neutral is input_mesh (coloured from it), input_photo the
        # gui.panels.estimate_photo.PhotoInput (the image, its detected landmarks and the fit); else None
        self.input_photo = None
        self.estimate_params = EstimateParams()
        self._workspace = None  # core.workspace.Workspace | None (see the workspace property)
        self.scan_state: ScanState | None = None  # Scan panel (see gui.commands.SetScanState)
        # Annotate panel: the scan being annotated (core.mesh.Mesh; it follows scan_state once prepared, or is opened
        # directly), the file it came from, and its core.annotation.Annotation (see set_annotated_scan)
        self.annotated_scan = None
        self.annotated_scan_path: str | None = None
        self.annotation = None
        self.fit: CurrentFit | None = None  # the last fit of annotated_scan (see set_fit)
        # A callable returning the recovery workspace for untitled work (the main window's); see
        # workspace_or_recovery
        self.recovery_workspace_factory = None
        # Review panel: the batch folder under review (core.batch_review.BatchFolder; its reviews live in its table)
        self.batch = None
        self._derived = _Derived()
        self._extra_modified = False  # changes outside the undo stack (e.g. a new database) not yet saved

    def _on_clean_changed(self, clean: bool) -> None:
        self.modified_changed.emit(self._extra_modified or not clean)

    @property
    def workspace(self):
        """The open core.workspace.Workspace, or None. Assigning one emits workspace_changed."""
        return self._workspace

    @workspace.setter
    def workspace(self, workspace) -> None:
        if workspace is self._workspace:
            return
        self._workspace = workspace
        self.workspace_changed.emit()
        if self.fit is not None and self.fit.fit_id is not None:  # its id is another workspace's: not stored here
            self.set_fit(replace(self.fit, fit_id=None))

    def workspace_or_recovery(self):
        """Where work is written: the open workspace, else the recovery workspace for untitled work (made by
        ``recovery_workspace_factory`` on first use); None when there is neither (or it cannot be opened)."""
        if self._workspace is not None or self.recovery_workspace_factory is None:
            return self._workspace
        try:
            return self.recovery_workspace_factory()
        except OmoteError as error:
            log.warning("no recovery workspace: %s", error)
            return None

    def request_view(self, key: str) -> None:
        """Ask for panel `key`'s dock and view to be shown (panels never reach into the main window)."""
        self.view_requested.emit(key)

    def request_workspace(self) -> None:
        """Ask for a workspace to be made (the main window's Save Workspace As dialog); ``workspace`` is the new one
        afterwards, or still None when the user cancelled."""
        self.workspace_requested.emit()

    def request_database(self, path: str | Path) -> None:
        """Ask for the database folder `path` to be opened (again: a panel changed it on disk)."""
        self.database_requested.emit(str(path))

    # -- derived state (read-only properties) ------------------------------------------------------------------

    @property
    def shape_set(self) -> ShapeSet | None:
        return self._derived.shape_set

    @property
    def model(self) -> ShapeModel | None:
        """The PCA model of the shapes model_params selects (None while it is being built)."""
        return self._derived.model

    @property
    def model_rows(self) -> np.ndarray | None:
        """(m,) database shape indices the model was built from, in database order."""
        return self._derived.model_rows

    @property
    def model_coefficients(self) -> np.ndarray | None:
        """(M, k) coefficients of *every* database shape in the model (rows beyond model_rows are projections)."""
        return self._derived.model_coefficients

    @property
    def model_built_for(self) -> ModelParams | None:
        return self._derived.model_for

    @property
    def model_error(self) -> str | None:
        """Why there is no model (the last build failed), else None."""
        return self._derived.model_error

    @property
    def estimate(self) -> Estimate | None:
        return self._derived.estimate

    @property
    def modified(self) -> bool:
        return self._extra_modified or not self.undo_stack.isClean()

    # -- loading (resets history) ------------------------------------------------------------------------------

    def set_database_loading(self, report) -> None:
        """A database is being opened: `report` is its job's latest core.progress.Progress (None when done,
        failed or cancelled). Emits database_loading_changed."""
        self.database_loading = report
        self.database_loading_changed.emit()

    def set_database(self, database: FaceDatabase | None, path: str | Path | None = None,
                     shape_set: ShapeSet | None = None, keep_history: bool = False) -> None:
        """Use a new database. Clears the derived state, the selection, the input and the estimate."""
        self.database = database
        self.database_path = None if path is None else Path(path)
        self._derived = _Derived(shape_set=shape_set)
        if database is not None:
            known = set(database.subject_ids)
            self.selected_subjects = tuple(s for s in self.selected_subjects if s in known) if keep_history else ()
            if self.input_subject not in known or not keep_history:
                self.input_subject = None
            self.model_params = self._valid_params(self.model_params, database)
        else:
            self.selected_subjects, self.input_subject = (), None
        if not keep_history:
            self.undo_stack.clear()
        self.database_changed.emit()
        self.selection_changed.emit()
        self.input_changed.emit()
        self.estimate_changed.emit()
        self.model_changed.emit()
        if shape_set is not None:
            self.shape_set_changed.emit()
        self.mark_modified()

    @staticmethod
    def _valid_params(params: ModelParams, database: FaceDatabase) -> ModelParams:
        kind, _, value = params.selection.partition(":")
        if kind == "posture" and value not in database.posture_names:
            return replace(params, selection="all")
        if kind == "group" and value not in {m.get("group") for m in database.metadata.values()}:
            return replace(params, selection="all")
        return params

    def set_shape_set(self, shape_set: ShapeSet | None) -> None:
        if shape_set is self._derived.shape_set:
            return
        self._derived.shape_set = shape_set
        self.shape_set_changed.emit()

    def set_model(self, model: ShapeModel | None, rows: np.ndarray | None = None,
                  coefficients: np.ndarray | None = None, params: ModelParams | None = None,
                  error: str | None = None) -> None:
        """Hand in a built model (from a worker) with its rows and the coefficients of every shape; or None with
        the `error` that stopped its build."""
        self._derived.model_error = None if model is not None else error
        self._derived.model = model
        self._derived.model_rows = None if rows is None else np.asarray(rows)
        self._derived.model_coefficients = coefficients
        self._derived.model_for = params
        self.model_changed.emit()

    def set_estimate(self, estimate: Estimate | None) -> None:
        if estimate is self._derived.estimate:
            return
        self._derived.estimate = estimate
        self.estimate_changed.emit()

    # -- edited state (called by gui.commands) -----------------------------------------------------------------

    def set_model_params(self, params: ModelParams) -> None:
        if params == self.model_params:
            return
        self.model_params = params
        self.model_params_changed.emit()

    def set_selection(self, subjects) -> None:
        subjects = tuple(dict.fromkeys(str(s) for s in subjects))
        if subjects == self.selected_subjects:
            return
        self.selected_subjects = subjects
        self.selection_changed.emit()

    def set_input_subject(self, subject: str | None) -> None:
        if subject == self.input_subject:
            return
        if subject is not None and self.database is not None and subject not in self.database.metadata:
            raise OmoteError(f"no subject {subject!r} in the database")
        self.input_subject = subject
        self.input_changed.emit()

    def set_input_mesh(self, mesh, path: str | Path | None = None, photo=None) -> None:
        """Use a mesh (core.mesh.Mesh in the template's topology) as the estimation input, or None for none;
        `photo`: the photograph it was fitted to (see input_photo)."""
        if mesh is self.input_mesh:
            return
        self.input_mesh = mesh
        self.input_mesh_path = None if mesh is None or path is None else Path(path)
        self.input_photo = None if mesh is None else photo
        self.input_changed.emit()

    @property
    def scan(self):
        """The current scan (core.mesh.Mesh in millimetres), or None."""
        return None if self.scan_state is None else self.scan_state.mesh

    @property
    def scan_id(self) -> str:
        return "" if self.scan_state is None else self.scan_state.scan_id

    def set_scan_state(self, state: ScanState | None) -> None:
        if state is self.scan_state:
            return
        self.scan_state = state
        self.scan_changed.emit(self.scan_id)

    def set_annotated_scan(self, mesh, path: str | None = None, annotation=None) -> None:
        """Annotate `mesh` (None: nothing), starting from `annotation` (restored from the workspace, or a new one).
        Opening a scan, not an edit: not on the undo stack. Emits annotated_scan_changed then annotation_changed."""
        self.annotated_scan = mesh
        self.annotated_scan_path = None if path is None else str(path)
        self.annotation = annotation
        dropped = self.fit is not None and self.fit.review.scan is not mesh
        if dropped:  # a fit belongs to the scan it was made on: never shown, approved or stored under another
            self.fit = None
        self.annotated_scan_changed.emit(self.annotated_scan_path or "")
        self.annotation_changed.emit("")
        if dropped:
            self.fit_changed.emit()

    def set_fit(self, fit: CurrentFit | None) -> None:
        """The last fit of the annotated scan (None: none). Raises ValueError for a fit of another scan (a fit that
        finished after the input changed is not this scan's)."""
        if fit is self.fit:
            return
        if fit is not None and fit.review.scan is not self.annotated_scan:
            raise ValueError(f"the fit of {fit.scan_name} was made on another scan than the one annotated now")
        self.fit = fit
        self.fit_changed.emit()

    def set_annotation(self, annotation, changed: str = "") -> None:
        """The annotation of ``annotated_scan`` after an edit (gui.commands.SetAnnotation calls this)."""
        if annotation is self.annotation:
            return
        self.annotation = annotation
        self.annotation_changed.emit(changed)

    def set_batch(self, folder) -> None:
        """Review the batch folder `folder` (core.batch_review.BatchFolder, or None)."""
        if folder is self.batch:
            return
        self.batch = folder
        self.batch_changed.emit()

    def set_batch_review(self, subject: str, posture: str, review) -> None:
        """Store `review` (core.batch_review.Review, None: not reviewed) of one item of the open batch in its table
        (core.batch_review.BatchReviewError when it cannot be stored) and emit batch_review_changed."""
        self.batch.set_review(subject, posture, review)
        self.batch_review_changed.emit(f"{subject}/{posture}")

    def set_estimate_params(self, params: EstimateParams) -> None:
        if params == self.estimate_params:
            return
        self.estimate_params = params
        self.estimate_params_changed.emit()

    # -- saved / unsaved -------------------------------------------------------------------------------------

    def mark_modified(self) -> None:
        """Record a change that is not on the undo stack (a new database)."""
        was = self.modified
        self._extra_modified = True
        if not was:
            self.modified_changed.emit(True)

    def mark_saved(self) -> None:
        was = self.modified
        self._extra_modified = False
        self.undo_stack.setClean()
        if was:
            self.modified_changed.emit(False)

    # -- persistence of the edited state (JSON-able, for core.workspace) --------------------------------------

    def state(self) -> dict:
        """Everything a workspace needs to restore this document (the database by path)."""
        return {
            "database_path": None if self.database_path is None else str(self.database_path),
            "model_params": self.model_params.to_json(),
            "selected_subjects": list(self.selected_subjects),
            "input_subject": self.input_subject,
            "estimate_params": self.estimate_params.to_json(),
        }

    def apply_state(self, state: dict) -> None:
        """Restore edited state saved by `state()` (the database must already be set). Not undoable."""
        try:
            params = ModelParams(**state.get("model_params", {}))
        except (OmoteError, TypeError):
            params = ModelParams()
        if self.database is not None:
            params = self._valid_params(params, self.database)
            known = set(self.database.subject_ids)
        else:
            known = set()
        self.set_model_params(params)
        self.set_selection(s for s in state.get("selected_subjects", []) if s in known)
        subject = state.get("input_subject")
        self.set_input_subject(subject if subject in known else None)
        try:
            self.set_estimate_params(EstimateParams.from_json(state.get("estimate_params", {})))
        except TypeError:
            pass
