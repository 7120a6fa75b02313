"""The Document owns the workflow state the panels share: the annotated scan and its annotation (edited through
SetAnnotation), the last fit of that scan, the workspace or the recovery workspace, view and database requests, the model's build error."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from core.errors import OmoteError
from core.mesh import Mesh
from gui.commands import SetAnnotation
from gui.document import CurrentFit, Document


def _mesh(shift: float = 0.0) -> Mesh:
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float) + shift
    return Mesh(vertices, np.array([[0, 1, 2]]))


def test_annotation_edits_are_undoable_and_undo_brings_their_scan_back(qtbot):
    document = Document()
    a, b = _mesh(), _mesh(5.0)
    scans, edits = [], []
    document.annotated_scan_changed.connect(scans.append)
    document.annotation_changed.connect(edits.append)
    document.set_annotated_scan(a, "a.ply", "annotation of a")
    assert (document.annotated_scan, document.annotated_scan_path, document.annotation) == (a, "a.ply",
                                                                                             "annotation of a")
    assert scans == ["a.ply"] and edits == [""] and document.undo_stack.count() == 0  # opening is not an edit
    document.undo_stack.push(SetAnnotation(document, "a, nose tip placed", "place nose tip", "nose_tip"))
    assert document.annotation == "a, nose tip placed" and edits[-1] == "nose_tip"
    document.set_annotated_scan(b, "b.ply", "annotation of b")
    document.undo_stack.undo()  # the edit of a, undone while b is open: a comes back with its annotation
    assert document.annotated_scan is a and document.annotation == "annotation of a"
    document.undo_stack.redo()
    assert document.annotated_scan is a and document.annotation == "a, nose tip placed"


def test_the_current_fit_belongs_to_the_annotated_scan_and_its_id_to_the_workspace(qtbot):
    """The Document holds the last fit of the annotated scan: a fit of another scan is refused; annotating another
    scan drops it (undoing an edit of its scan brings the scan back, not its fit); another workspace forgets its
    stored id (that id is the other workspace's)."""
    document = Document()
    a, b = _mesh(), _mesh(5.0)
    changes = []
    document.fit_changed.connect(lambda: changes.append(document.fit))
    document.set_annotated_scan(a, "a.ply", "annotation of a")
    fit_of_a = CurrentFit(SimpleNamespace(scan=a), "a.ply")
    with pytest.raises(ValueError, match="another scan"):
        document.set_fit(CurrentFit(SimpleNamespace(scan=b), "b.ply"))
    document.set_fit(fit_of_a)
    assert document.fit is fit_of_a and changes == [fit_of_a]
    document.set_annotated_scan(a, "a.ply", "annotation of a, reread")  # the same scan: its fit stays
    assert document.fit is fit_of_a and len(changes) == 1
    stored = CurrentFit(fit_of_a.review, "a.ply", fit_id=3)
    document.set_fit(stored)
    document.workspace = object()
    assert document.fit.review is fit_of_a.review and document.fit.fit_id is None
    document.undo_stack.push(SetAnnotation(document, "a, nose tip placed", "place nose tip", "nose_tip"))
    document.set_annotated_scan(b, "b.ply", "annotation of b")
    assert document.fit is None and changes[-1] is None
    document.undo_stack.undo()
    assert document.annotated_scan is a and document.fit is None


def test_workspace_or_recovery_prefers_the_open_workspace(qtbot):
    document = Document()
    assert document.workspace_or_recovery() is None  # no workspace, no factory
    recovery, opened = object(), object()
    document.recovery_workspace_factory = lambda: recovery
    assert document.workspace_or_recovery() is recovery
    document.workspace = opened
    assert document.workspace_or_recovery() is opened

    def broken():
        raise OmoteError("the cache is read-only")

    document.workspace = None
    document.recovery_workspace_factory = broken
    assert document.workspace_or_recovery() is None


def test_requests_and_the_model_error(qtbot):
    document = Document()
    views, databases = [], []
    document.view_requested.connect(views.append)
    document.database_requested.connect(databases.append)
    document.request_view("estimate")
    document.request_database("/data/db")
    assert views == ["estimate"] and databases == ["/data/db"]
    document.set_model(None, error="only 1 shape(s) match the selection")
    assert document.model is None and document.model_error.startswith("only 1 shape")
    document.set_model(object())
    assert document.model_error is None
