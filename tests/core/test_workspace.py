"""core.workspace: schema, stored meshes, transactions, autosave and crash recovery, clear errors."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from core.io import read_mesh
from core.mesh import Mesh
from core.workspace import SCHEMA_VERSION, WORKSPACE_FILE, Workspace, WorkspaceError


def _mesh(offset: float = 0.0) -> Mesh:
    vertices = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 1]], dtype=float) + offset
    return Mesh(vertices, np.array([[0, 1, 2], [1, 3, 2]]))


def test_records_round_trip_through_reopening(tmp_path):
    folder = tmp_path / "ws"
    mesh = _mesh(1.5)
    vertices_before = mesh.vertices.copy()
    with Workspace.create(folder) as workspace:
        scan_id = workspace.add_scan("S001 neutral", mesh, subject="S001", posture="neutral", metadata={"age": 30})
        cleaned_id = workspace.add_cleaned_scan(scan_id, _mesh(2.0), steps=["remove_small_components"])
        workspace.set_annotation(scan_id, {"landmarks": {"nose_tip": [3, [0.2, 0.3, 0.5]]}})
        fit_id = workspace.add_fit(scan_id, _mesh(3.0), "default", {"iterations": 20}, {"rms_mm": 0.8})
        workspace.set_fit_verdict(fit_id, "accepted", "good")
        workspace.set_database(tmp_path / "db", {"shapes": 12})
        estimate_id = workspace.add_estimate("S001", {"n_neighbours": 5}, {"neighbours": ["S002"]},
                                             {"i": np.ones((4, 3))})
        workspace.save_state({"model_params": {"n_components": 7}})
    np.testing.assert_array_equal(mesh.vertices, vertices_before)

    with Workspace.open(folder) as workspace:
        assert not workspace.previous_session_crashed
        (scan,) = workspace.scans()
        assert (scan.name, scan.subject, scan.posture, scan.metadata) == ("S001 neutral", "S001", "neutral", {"age": 30})
        assert scan.mesh_file.is_relative_to(folder)
        np.testing.assert_allclose(read_mesh(scan.mesh_file).vertices, vertices_before, atol=1e-5)
        assert workspace.cleaned_scans(scan_id)[0][0] == cleaned_id
        assert workspace.annotation(scan_id)["landmarks"]["nose_tip"][0] == 3
        (fit,) = workspace.fits(scan_id)
        assert (fit.qa_verdict, fit.qa_notes, fit.qa_metrics) == ("accepted", "good", {"rms_mm": 0.8})
        assert workspace.database_path() == tmp_path / "db"
        np.testing.assert_array_equal(workspace.estimate_shapes(estimate_id)["i"], np.ones((4, 3)))
        assert workspace.saved_state() == {"model_params": {"n_components": 7}}
        assert workspace.recovery_state() is None


def test_failed_transaction_leaves_no_rows_and_no_files(tmp_path):
    with Workspace.create(tmp_path / "ws") as workspace:
        with pytest.raises(RuntimeError):
            with workspace.transaction():
                workspace.add_scan("a", _mesh())
                workspace.add_scan("b", _mesh())
                raise RuntimeError("power cut")
        assert workspace.scans() == []
        assert not any((tmp_path / "ws" / "meshes" / "scans").glob("*.ply"))
        workspace.add_scan("c", _mesh())
        assert [s.name for s in workspace.scans()] == ["c"]


def test_crash_restores_the_last_autosave(tmp_path):
    folder = tmp_path / "ws"
    workspace = Workspace.create(folder)
    workspace.save_state({"n": 1})
    workspace.autosave({"n": 2})
    workspace.abandon()  # no clean close: a crash

    reopened = Workspace.open(folder)
    assert reopened.previous_session_crashed
    assert reopened.recovery_state() == {"n": 2}
    reopened.close()
    # after a clean close the autosave is not offered again
    with Workspace.open(folder) as again:
        assert again.recovery_state() is None
        assert again.saved_state() == {"n": 1}


def test_saving_supersedes_the_autosave(tmp_path):
    workspace = Workspace.create(tmp_path / "ws")
    workspace.autosave({"n": 2})
    workspace.save_state({"n": 3})
    workspace.abandon()
    with Workspace.open(tmp_path / "ws") as reopened:
        assert reopened.recovery_state() is None
        assert reopened.saved_state() == {"n": 3}


def test_bad_verdict_and_missing_records_are_clear_errors(tmp_path):
    with Workspace.create(tmp_path / "ws") as workspace:
        scan_id = workspace.add_scan("a", _mesh())
        fit_id = workspace.add_fit(scan_id, _mesh(), "default")
        with pytest.raises(WorkspaceError, match="unknown QA verdict 'great'"):
            workspace.set_fit_verdict(fit_id, "great")
        with pytest.raises(WorkspaceError, match="no fit 99"):
            workspace.set_fit_verdict(99, "accepted")
        with pytest.raises(WorkspaceError, match="no scan 42"):
            workspace.add_fit(42, _mesh(), "default")
        workspace.remove_scan(scan_id)
        assert workspace.fits() == [] and workspace.scans() == []
        with pytest.raises(WorkspaceError, match="already holds a workspace"):
            Workspace.create(tmp_path / "ws")


def test_corrupt_foreign_and_newer_files_are_refused(tmp_path):
    missing = tmp_path / "nothing"
    with pytest.raises(WorkspaceError, match="no such workspace folder"):
        Workspace.open(missing)
    (tmp_path / "empty").mkdir()
    with pytest.raises(WorkspaceError, match="no workspace.sqlite"):
        Workspace.open(tmp_path / "empty")

    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / WORKSPACE_FILE).write_bytes(b"this is not sqlite at all" * 10)
    with pytest.raises(WorkspaceError, match="not an SQLite database"):
        Workspace.open(garbage)

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    connection = sqlite3.connect(foreign / WORKSPACE_FILE)
    connection.execute("CREATE TABLE t (x)")
    connection.commit()
    connection.close()
    with pytest.raises(WorkspaceError, match="written by another program"):
        Workspace.open(foreign)

    newer = tmp_path / "newer"
    Workspace.create(newer).close()
    connection = sqlite3.connect(newer / WORKSPACE_FILE)
    connection.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    connection.commit()
    connection.close()
    with pytest.raises(WorkspaceError, match="newer than this Omote reads"):
        Workspace.open(newer)

    truncated = tmp_path / "truncated"
    Workspace.create(truncated).close()
    data = (truncated / WORKSPACE_FILE).read_bytes()
    (truncated / WORKSPACE_FILE).write_bytes(data[:100] + b"\xff" * (len(data) - 100))
    with pytest.raises(WorkspaceError, match="corrupt|not an Omote workspace"):
        Workspace.open(truncated)


def test_a_second_window_can_open_a_workspace_that_is_open(tmp_path):
    first = Workspace.create(tmp_path / "ws")
    first.save_state({"n": 1})
    second = Workspace.open(tmp_path / "ws")  # the header may still be in the write-ahead log
    assert second.saved_state() == {"n": 1}
    second.close()
    first.close()


def test_a_foreign_sqlite_file_is_left_unchanged(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    connection = sqlite3.connect(foreign / WORKSPACE_FILE)
    connection.execute("CREATE TABLE t (x)")
    connection.commit()
    connection.close()
    before = (foreign / WORKSPACE_FILE).read_bytes()
    with pytest.raises(WorkspaceError):
        Workspace.open(foreign)
    assert (foreign / WORKSPACE_FILE).read_bytes() == before
    assert not (foreign / (WORKSPACE_FILE + "-wal")).exists()


def test_staging_of_killed_writes_is_removed_by_the_next_write(tmp_path):
    """A killed add_scan / add_estimate left hidden .tmp files that nothing removed; the next write there does."""
    import subprocess
    import sys

    from core.safefile import STAGING_MARK

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    with Workspace.create(tmp_path / "ws") as workspace:
        left = []  # what a killed process left (its pid is gone)
        for folder in ("meshes/scans", "estimates"):
            (tmp_path / "ws" / folder).mkdir(parents=True, exist_ok=True)
            stale = tmp_path / "ws" / folder / f".x.ply{STAGING_MARK}{dead}-1"
            stale.write_bytes(b"half a file")
            left.append(stale)
        workspace.add_scan("next", _mesh(2.0))
        estimate_id = workspace.add_estimate("S001", {}, {}, {"i": np.ones((4, 3))})
        assert not [p for p in left if p.exists()]
        assert workspace.estimate_shapes(estimate_id)["i"].shape == (4, 3)
        assert not [p for p in (tmp_path / "ws").rglob("*") if STAGING_MARK in p.name]
