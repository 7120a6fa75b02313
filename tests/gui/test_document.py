"""The Document owns the workflow state the panels share: the annotated scan and its annotation (edited through
SetAnnotation), the workspace or the recovery workspace, view and database requests, the model's build error."""

from __future__ import annotations

import numpy as np

from core.errors import OmoteError
from core.mesh import Mesh
from gui.commands import SetAnnotation
from gui.document import Document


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
