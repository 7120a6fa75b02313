"""Issue 15 against databases, manifests, workspaces and templates: hostile folders and files are refused with one
clear error, never followed outside their folder, never read without bound, and outputs are atomic."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import core.io
from core.cli import main
from core.database import FaceDatabase, export_database, import_manifest, read_manifest
from core.errors import DatabaseError, TemplateError
from core.io import write_mesh
from core.mesh import Mesh
from core.progress import run
from core.template import Template
from core.workspace import Workspace, WorkspaceError
from tests.core.helpers import grid_template, random_database


@contextlib.contextmanager
def answers_within(seconds: int):
    """Fail (instead of hanging the test run) when the block blocks longer than `seconds`."""
    def expire(signum, frame):
        raise AssertionError(f"no answer within {seconds} s (blocked on a FIFO?)")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _mesh(offset: float = 0.0) -> Mesh:
    vertices = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 1]], dtype=float) + offset
    return Mesh(vertices, np.array([[0, 1, 2], [1, 3, 2]]))


def _edit_spec(folder: Path, change) -> None:
    spec_path = folder / "database.json"
    spec = json.loads(spec_path.read_text())
    change(spec)
    spec_path.write_text(json.dumps(spec))


# -- 1 and 3: stored paths stay inside their folder ---------------------------------------------------------------


def test_workspace_rows_naming_files_outside_are_refused_and_never_removed(tmp_path):
    victim = tmp_path / "victim.ply"
    victim.write_text("keep me")
    with Workspace.create(tmp_path / "ws") as workspace:
        ids = [workspace.add_scan(name, _mesh()) for name in ("absolute", "climbing", "linked", "intact")]
    (tmp_path / "ws" / "meshes" / "link.ply").symlink_to(victim)
    with sqlite3.connect(tmp_path / "ws" / "workspace.sqlite") as connection:
        connection.execute("UPDATE scans SET mesh_file = ? WHERE id = ?", (str(victim), ids[0]))
        connection.execute("UPDATE scans SET mesh_file = '../victim.ply' WHERE id = ?", (ids[1],))
        connection.execute("UPDATE scans SET mesh_file = 'meshes/link.ply' WHERE id = ?", (ids[2],))
    with Workspace.open(tmp_path / "ws") as workspace:
        assert [scan.name for scan in workspace.scans()] == ["intact"]
        damaged = " | ".join(workspace.damaged())
        assert damaged.count("absolute path") == 1 and damaged.count("leads outside") == 2
        with pytest.raises(WorkspaceError, match="absolute path"):
            workspace.scan(ids[0])
        for scan_id in ids[:3]:
            workspace.remove_scan(scan_id)
        assert victim.read_text() == "keep me"
        assert workspace.damaged() == []
        workspace.remove_scan(ids[3])  # an intact scan's file inside the workspace is still removed
        assert not (tmp_path / "ws" / "meshes" / "scans" / f"{ids[3]}.ply").exists()


def test_template_mesh_outside_its_folder_is_refused(tmp_path):
    template = grid_template()
    template.save(tmp_path / "outside")
    template.save(tmp_path / "t")
    spec_path = tmp_path / "t" / "template.json"
    spec = json.loads(spec_path.read_text())
    for mesh, expected in ((str(tmp_path / "outside" / "template.ply"), "absolute path"),
                           ("../outside/template.ply", "leads outside")):
        spec_path.write_text(json.dumps({**spec, "mesh": mesh}))
        with pytest.raises(TemplateError, match=expected):
            Template.load(tmp_path / "t")
    spec_path.write_text(json.dumps({**spec, "mesh": "template.ply"}))
    assert Template.load(tmp_path / "t").n_vertices == template.n_vertices


# -- 2: subject ids are names, export paths stay under --out ----------------------------------------------------


@pytest.mark.parametrize("subject", ["/tmp/x/ABS", "../evil", "a/b", "..", ".hidden", "a..b", "S 1", ""])
def test_unsafe_subject_ids_are_refused_on_open(tmp_path, subject):
    random_database(n_subjects=2).save(tmp_path / "db")

    def rename(spec):
        for entry in spec["shapes"]:
            if entry["subject"] == "S000":
                entry["subject"] = subject
        spec["subjects"][subject] = spec["subjects"].pop("S000")

    _edit_spec(tmp_path / "db", rename)
    with pytest.raises(DatabaseError, match="is not allowed"):
        FaceDatabase.load(tmp_path / "db")
    with pytest.raises(DatabaseError, match="is not allowed"):
        FaceDatabase(grid_template(), np.zeros((1, 30, 3)), [subject], ["neutral"])


def test_unsafe_subject_ids_in_a_manifest_are_reported(tmp_path):
    write_mesh(tmp_path / "a.ply", grid_template().mesh)
    (tmp_path / "m.csv").write_text("subject,posture,file\nA,neutral,a.ply\n/tmp/x/ABS,neutral,a.ply\n")
    with pytest.raises(DatabaseError, match=r"row 3: subject id '/tmp/x/ABS' is not allowed"):
        run(import_manifest(tmp_path / "m.csv"))


def test_export_writes_only_under_out(tmp_path):
    database = random_database(n_subjects=2)
    with pytest.raises(DatabaseError, match="leads outside"):
        export_database(database, tmp_path / "out", mesh_format="ply/../../../escaped")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "thesis.tex").write_text("years of work")
    with pytest.raises(DatabaseError, match="not an Omote export"):
        export_database(database, tmp_path / "home")
    assert (tmp_path / "home" / "thesis.tex").read_text() == "years of work"


# -- 5: FIFOs, devices and lying .npy headers are refused at once ---------------------------------------------------


def test_fifo_and_device_manifests_are_refused_at_once(tmp_path):
    os.mkfifo(tmp_path / "fifo.csv")
    with answers_within(5):
        with pytest.raises(DatabaseError, match="not a regular file"):
            read_manifest(tmp_path / "fifo.csv")
        with pytest.raises(DatabaseError, match="not a regular file"):
            read_manifest("/dev/zero")
        (tmp_path / "m.csv").write_text("subject,posture,file\nA,neutral,fifo.ply\nB,neutral,/dev/zero\n")
        os.mkfifo(tmp_path / "fifo.ply")
        with pytest.raises(DatabaseError, match="row 2: .*fifo.ply: not a regular file.*row 3: /dev/zero: not a reg"):
            run(import_manifest(tmp_path / "m.csv"))


def test_fifo_device_and_lying_shapes_npy_are_refused_before_loading(tmp_path):
    database = random_database(n_subjects=2)
    database.save(tmp_path / "db")
    shapes_path = tmp_path / "db" / "shapes.npy"
    original = shapes_path.read_bytes()
    shapes_path.unlink()
    os.mkfifo(shapes_path)
    with answers_within(5):
        with pytest.raises(DatabaseError, match="not a regular file"):
            FaceDatabase.load(tmp_path / "db")
        shapes_path.unlink()
        shapes_path.symlink_to("/dev/zero")
        with pytest.raises(DatabaseError, match="not a regular file"):
            FaceDatabase.load(tmp_path / "db", mmap=False)
    shapes_path.unlink()
    header = np.lib.format.header_data_from_array_1_0(np.zeros((1, 1, 1), np.float32))
    for shape, expected in (((10**13, 30, 3), "declares 900,000,000,000,000 values"), ((6, 30, 3), "declares 540 values of 4 bytes, the file holds 64 bytes")):
        with open(shapes_path, "wb") as stream:
            np.lib.format.write_array_header_1_0(stream, {**header, "shape": shape})
            stream.write(b"\0" * 64)
        with pytest.raises(DatabaseError, match=expected):
            FaceDatabase.load(tmp_path / "db", mmap=False)
    with open(shapes_path, "wb") as stream:
        np.lib.format.write_array_header_1_0(stream, {**header, "shape": (6, 30, 3), "descr": "<f8"})
    with pytest.raises(DatabaseError, match="of dtype float64, expected float32"):
        FaceDatabase.load(tmp_path / "db")
    shapes_path.write_bytes(original)
    assert FaceDatabase.load(tmp_path / "db").n_shapes == 6


# -- 8: atomic outputs --------------------------------------------------------------------------------------------


def test_a_failed_export_leaves_the_old_folder_or_nothing(tmp_path, monkeypatch):
    database = random_database(n_subjects=3)
    real_write = core.io.write_mesh
    calls = []

    def dies_on_the_fifth(path, mesh, *args, **kwargs):
        calls.append(path)
        if len(calls) == 5:
            raise KeyboardInterrupt  # as a kill would stop it, half-way
        return real_write(path, mesh, *args, **kwargs)

    monkeypatch.setattr(core.io, "write_mesh", dies_on_the_fifth)
    with pytest.raises(KeyboardInterrupt):
        export_database(database, tmp_path / "out")
    assert list(tmp_path.iterdir()) == [], "a partial export (or its staging) was left behind"
    monkeypatch.setattr(core.io, "write_mesh", real_write)
    export_database(database.subset(database.select(postures=["neutral"])), tmp_path / "out")
    monkeypatch.setattr(core.io, "write_mesh", dies_on_the_fifth)
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        export_database(database, tmp_path / "out")
    assert run(import_manifest(tmp_path / "out" / "manifest.csv", align="none")).n_shapes == 3  # the old export


def _files_being_exported(folder: Path) -> int:
    count = 0
    for entry in folder.iterdir():
        if entry.name == "out" or entry.name.startswith(".out.omote-staging-"):
            with contextlib.suppress(OSError):  # renamed or removed meanwhile
                count += len(os.listdir(entry))
    return count


def test_a_sigkilled_export_leaves_nothing_that_imports_and_its_staging_goes_next_time(tmp_path):
    import subprocess
    import sys
    import time

    random_database(n_subjects=150).save(tmp_path / "db")
    root = Path(__file__).resolve().parents[2]
    command = [sys.executable, "-m", "core.cli", "db", "export", str(tmp_path / "db"), "--out", str(tmp_path / "out")]
    child = subprocess.Popen(command, cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and child.poll() is None:
        if _files_being_exported(tmp_path) > 20:
            child.kill()
            break
        time.sleep(0.005)
    child.wait()
    if child.returncode == 0:
        pytest.skip("the export finished before it could be killed")
    assert not (tmp_path / "out").exists(), "a killed export left a partial folder"
    assert [p for p in tmp_path.iterdir() if p.name.startswith(".out.omote-staging-")], "nothing was staged"
    export_database(random_database(n_subjects=2), tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db", "out"]


def test_staging_left_by_a_killed_run_is_removed_on_the_next_write(tmp_path):
    dead = 2**22 + 12345  # above Linux's pid_max: no such process
    for name in (f".db.omote-staging-{dead}-1", f".out.omote-staging-{dead}-2"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "shapes.npy").write_bytes(b"\0" * 1000)
    database = random_database(n_subjects=2)
    database.save(tmp_path / "db")
    export_database(database, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db", "out"]


def test_replacing_a_database_always_leaves_one_at_the_path(tmp_path, monkeypatch):
    random_database(n_subjects=3).save(tmp_path / "db")
    real_replace = os.replace
    seen = []

    def checked_replace(source, target, *args, **kwargs):
        real_replace(source, target, *args, **kwargs)
        seen.append((tmp_path / "db" / "database.json").is_file())

    import core.safefile

    real_exchange = core.safefile._exchange

    def checked_exchange(a, b):
        swapped = real_exchange(a, b)
        seen.append((tmp_path / "db" / "database.json").is_file())
        return swapped

    monkeypatch.setattr(os, "replace", checked_replace)
    monkeypatch.setattr(core.safefile, "_exchange", checked_exchange)
    random_database(n_subjects=2).save(tmp_path / "db")
    assert seen and all(seen), "there was a moment with no database at the path"
    assert FaceDatabase.load(tmp_path / "db").n_shapes == 6


# -- 9: a damaged workspace opens what is intact --------------------------------------------------------------------


def test_a_bad_metadata_row_hides_only_that_scan(tmp_path):
    with Workspace.create(tmp_path / "ws") as workspace:
        ids = [workspace.add_scan(f"scan {k}", _mesh(k), metadata={"k": k}) for k in range(3)]
        fit_id = workspace.add_fit(ids[0], _mesh(), "default")
    with sqlite3.connect(tmp_path / "ws" / "workspace.sqlite") as connection:
        connection.execute("UPDATE scans SET metadata = '{broken' WHERE id = ?", (ids[1],))
        connection.execute("UPDATE fits SET parameters = ? WHERE id = ?", ("[" * 100000 + "]" * 100000, fit_id))
    with Workspace.open(tmp_path / "ws") as workspace:
        assert [scan.metadata for scan in workspace.scans()] == [{"k": 0}, {"k": 2}]
        assert workspace.fits() == []
        damaged = workspace.check()
        assert len(damaged) == 2
        assert any(f"scan {ids[1]}" in line and "not a readable scan metadata" in line for line in damaged)
        assert any("nested too deeply" in line for line in damaged)
        with pytest.raises(WorkspaceError, match="not a readable scan metadata"):
            workspace.scan(ids[1])


def test_dropped_tables_are_recreated_or_a_clear_error(tmp_path):
    with Workspace.create(tmp_path / "ws") as workspace:
        workspace.add_scan("a", _mesh())
        workspace.save_state({"n": 1})
    path = tmp_path / "ws" / "workspace.sqlite"
    with sqlite3.connect(path) as connection:
        connection.execute("DROP TABLE fits")
        connection.execute("DROP TABLE sessions")
    with Workspace.open(tmp_path / "ws") as workspace:
        assert workspace.fits() == [] and len(workspace.scans()) == 1
        assert workspace.saved_state() == {"n": 1}
        assert sorted("'fits'" in line or "'sessions'" in line for line in workspace.damaged()) == [True, True]
        with sqlite3.connect(path) as connection:  # dropped while open
            connection.execute("DROP TABLE estimates")
        with pytest.raises(WorkspaceError, match="damaged .*no such table: estimates"):
            workspace.estimates()
        with pytest.raises(WorkspaceError, match="damaged .*no such table: estimates"):
            workspace.add_estimate("x", {}, {})
    with sqlite3.connect(path) as connection:
        connection.execute("DROP TABLE meta")
    with pytest.raises(WorkspaceError, match="corrupt"):
        Workspace.open(tmp_path / "ws")


def test_a_deeply_nested_saved_state_is_a_clear_error(tmp_path):
    with Workspace.create(tmp_path / "ws") as workspace:
        workspace.save_state({"n": 1})
    with sqlite3.connect(tmp_path / "ws" / "workspace.sqlite") as connection:
        connection.execute("UPDATE state SET content = ?", ("[" * 100000 + "]" * 100000,))
    with Workspace.open(tmp_path / "ws") as workspace:
        with pytest.raises(WorkspaceError, match="stored saved state .*nested too deeply"):
            workspace.saved_state()


def test_deeply_nested_database_and_template_files_are_clear_errors(tmp_path):
    random_database(n_subjects=2).save(tmp_path / "db")
    (tmp_path / "db" / "template" / "template.json").write_text("[" * 100000)
    with pytest.raises(DatabaseError, match="nested too deeply"):
        FaceDatabase.load(tmp_path / "db")
    (tmp_path / "db" / "database.json").write_text("{\"a\":" * 100000)
    with pytest.raises(DatabaseError, match="nested too deeply"):
        FaceDatabase.load(tmp_path / "db")


# -- 10: building from a manifest streams float32 -------------------------------------------------------------------


def test_building_from_many_rows_of_one_mesh_needs_about_the_result(tmp_path):
    template = grid_template(nx=40, ny=25)  # 1000 vertices
    write_mesh(tmp_path / "face.ply", template.mesh)
    rows = [f"S{k:03d},neutral,face.ply" for k in range(150)]
    (tmp_path / "m.csv").write_text("subject,posture,file\n" + "\n".join(rows) + "\n")
    tracemalloc.start()
    try:
        database = run(import_manifest(tmp_path / "m.csv", align="rigid"))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    result = database.shapes.nbytes
    assert database.shapes.dtype == np.float32 and database.n_shapes == 150
    assert peak < 2.0 * result, f"peak {peak / 2**20:.1f} MiB for a {result / 2**20:.1f} MiB result"
    np.testing.assert_allclose(database.shape("S007"), template.vertices, atol=1e-4)


# -- 12: CSV manifests --------------------------------------------------------------------------------------------


def _one_mesh(folder: Path) -> None:
    write_mesh(folder / "a.ply", grid_template().mesh)


def test_quoted_newlines_survive_and_rows_keep_their_line_numbers(tmp_path):
    _one_mesh(tmp_path)
    (tmp_path / "m.csv").write_text('subject,posture,file,notes\nA,neutral,a.ply,"first line\nsecond line"\n'
                                    "B,smile,a.ply,\n")
    rows = read_manifest(tmp_path / "m.csv")
    assert rows[0].metadata["notes"] == "first line\nsecond line"
    assert [row.line for row in rows] == [2, 4]
    with pytest.raises(DatabaseError, match="row 4: unknown posture 'smile'"):
        run(import_manifest(tmp_path / "m.csv"))


def test_a_repeated_column_and_an_oversized_cell_are_one_line_errors(tmp_path):
    _one_mesh(tmp_path)
    (tmp_path / "m.csv").write_text("subject,posture,file,file\nA,neutral,a.ply,../../etc/passwd\n")
    with pytest.raises(DatabaseError, match="column\\(s\\) 'file' more than once"):
        read_manifest(tmp_path / "m.csv")
    (tmp_path / "m.csv").write_text("subject,posture,file,notes\nA,neutral,a.ply,\"" + "x" * 200_000 + "\"\n")
    with pytest.raises(DatabaseError, match=r"m.csv:2: not a readable manifest \(field larger than field limit"):
        read_manifest(tmp_path / "m.csv")


def test_export_import_keeps_formulas_escaped_and_nested_metadata_exact(tmp_path):
    database = random_database(n_subjects=3)
    metadata = {
        "S000": {"notes": "=HYPERLINK(\"http://x\")", "style": ["short", {"k": 1}], "group": "+1", "age": 20},
        "S001": {"notes": "-2+3", "measurements": {"nose_mm": 51.5, "lips": [1, 2]}, "group": "@SUM(A1)"},
        "S002": {"notes": "'quoted", "group": "[not a list]", "sex": "{brace", "age": 31.5},
    }
    database = FaceDatabase(database.template, database.shapes, database.subjects, database.postures, metadata)
    export_database(database, tmp_path / "out")
    cells = (tmp_path / "out" / "manifest.csv").read_text()
    assert "'=HYPERLINK" in cells and "'-2+3" in cells and "'@SUM" in cells and "''quoted" in cells
    assert ",=" not in cells and ",@" not in cells and ",+" not in cells
    imported = run(import_manifest(tmp_path / "out" / "manifest.csv", align="none"))
    assert imported.metadata == metadata


def test_db_model_group_finds_what_db_info_lists(tmp_path, capsys):
    random_database(n_subjects=8).save(tmp_path / "db")
    assert main(["db", "info", str(tmp_path / "db")]) == 0
    groups = json.loads(capsys.readouterr().out)["groups"]
    assert groups == {"asian/female": 3, "asian/male": 2, "white/female": 1, "white/male": 2}
    database = FaceDatabase.load(tmp_path / "db")
    for label, count in groups.items():
        assert len(database.select(group=label, postures=["neutral"])) == count
    assert main(["db", "model", str(tmp_path / "db"), "--group", "asian/male", "--components", "2",
                 "--out", str(tmp_path / "model.npz")]) == 0
    assert "from 6 shapes" in capsys.readouterr().out
