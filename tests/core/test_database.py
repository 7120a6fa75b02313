import json
import time

import numpy as np
import pytest

from core.database import (
    POSTURES, FaceDatabase, align_subjects, export_database, import_manifest, rigid_transform,
)
from core.errors import DatabaseError
from core.progress import run
from tests.core.helpers import grid_template, random_database


def rotation(axis: int, degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def test_postures_order():
    assert POSTURES == ("neutral", "i", "o", "u", "wide_open", "clenched", "protrusion", "open_smile", "closed_smile")


def test_save_load_roundtrip_memory_mapped(tmp_path):
    database = random_database()
    database.save(tmp_path / "db")
    loaded = FaceDatabase.load(tmp_path / "db")
    assert isinstance(loaded.shapes, np.memmap)
    np.testing.assert_array_equal(loaded.shapes, database.shapes)
    assert loaded.subjects == database.subjects and loaded.postures == database.postures
    assert loaded.metadata == database.metadata
    np.testing.assert_array_equal(loaded.faces, database.faces)
    np.testing.assert_array_equal(loaded.template.regions["rigid"], database.template.regions["rigid"])
    spec = json.loads((tmp_path / "db" / "database.json").read_text())
    assert spec["format"] == "omote-database" and spec["version"] == 1 and spec["units"] == "mm"
    # saving again over an existing database replaces it atomically
    database.subset(database.select(postures=["neutral"])).save(tmp_path / "db")
    assert FaceDatabase.load(tmp_path / "db").n_shapes == 8
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "staging folders left behind"


def test_queries():
    database = random_database()
    assert database.subject_ids[:2] == ("S000", "S001")
    assert database.posture_names == ("neutral", "i", "wide_open")
    assert database.postures_of("S003") == ("neutral", "i", "wide_open")
    np.testing.assert_array_equal(database.shape("S002", "i"), database.shapes[7])
    assert len(database.select(postures=["i"], group="white")) == 3
    assert len(database.select(exclude_subjects=["S000"])) == 21
    with pytest.raises(DatabaseError, match="no subject 'X'"):
        database.index("X", "neutral")
    with pytest.raises(DatabaseError, match="has no 'o' shape"):
        database.index("S000", "o")
    with pytest.raises(DatabaseError, match="unknown posture"):
        database.select(postures=["smile"])
    summary = database.summary()
    assert summary["shapes"] == 24 and summary["complete_subjects"] == 8


def test_invalid_databases():
    database = random_database(n_subjects=2)
    with pytest.raises(DatabaseError, match="twice"):
        FaceDatabase(database.template, database.shapes[:2], ["A", "A"], ["neutral", "neutral"])
    with pytest.raises(DatabaseError, match="unknown posture"):
        FaceDatabase(database.template, database.shapes[:1], ["A"], ["smile"])
    with pytest.raises(DatabaseError, match="vertices"):
        FaceDatabase(database.template, database.shapes[:1, :10], ["A"], ["neutral"])


def test_load_errors(tmp_path):
    with pytest.raises(DatabaseError, match="no database.json"):
        FaceDatabase.load(tmp_path)
    random_database().save(tmp_path / "db")
    spec_path = tmp_path / "db" / "database.json"
    spec = json.loads(spec_path.read_text())
    spec["version"] = 99
    spec_path.write_text(json.dumps(spec))
    with pytest.raises(DatabaseError, match="version 99"):
        FaceDatabase.load(tmp_path / "db")
    spec_path.write_text("{broken")
    with pytest.raises(DatabaseError, match="not a readable database file"):
        FaceDatabase.load(tmp_path / "db")
    random_database().save(tmp_path / "db2")
    np.save(tmp_path / "db2" / "shapes.npy", np.zeros((3, 30, 3), np.float32))
    with pytest.raises(DatabaseError, match="does not match"):
        FaceDatabase.load(tmp_path / "db2")
    (tmp_path / "db2" / "shapes.npy").write_bytes(b"garbage")
    with pytest.raises(DatabaseError, match="unreadable"):
        FaceDatabase.load(tmp_path / "db2")


def test_rigid_transform_recovers_pose():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(50, 3)) * 30
    r = rotation(1, 25) @ rotation(0, -10)
    moved = points @ r.T + [5, -3, 12]
    rot, t = rigid_transform(points, moved)
    np.testing.assert_allclose(rot, r, atol=1e-10)
    np.testing.assert_allclose(t, [5, -3, 12], atol=1e-9)


def test_align_removes_head_pose_but_keeps_expression():
    database = random_database(n_subjects=3)
    shapes = np.array(database.shapes, dtype=float)
    r = rotation(1, 20)
    rows = database.select(subjects=["S001"])
    shapes[rows] = shapes[rows] @ r.T + [10, 0, 0]
    posed = FaceDatabase(database.template, shapes, database.subjects, database.postures, database.metadata)
    aligned = align_subjects(posed)
    reference = align_subjects(database)
    for posture in ("neutral", "i", "wide_open"):
        np.testing.assert_allclose(aligned.shape("S001", posture), reference.shape("S001", posture), atol=1e-3)
    # expression motion is not aligned away: the posture-minus-neutral change survives alignment (up to rotation)
    before = database.shape("S001", "wide_open") - database.shape("S001", "neutral")
    after = aligned.shape("S001", "wide_open") - aligned.shape("S001", "neutral")
    assert np.linalg.norm(after) == pytest.approx(np.linalg.norm(before), rel=1e-4)


def test_manifest_import_export_roundtrip(tmp_path):
    database = random_database(n_subjects=3)
    export_database(database, tmp_path / "export")
    manifest = (tmp_path / "export" / "manifest.csv").read_text().splitlines()
    assert manifest[0] == "subject,posture,file,sex,group,age"
    imported = run(import_manifest(tmp_path / "export" / "manifest.csv", align="none"))
    np.testing.assert_allclose(imported.shapes, database.shapes, atol=1e-6)
    assert imported.subjects == database.subjects and imported.postures == database.postures
    assert imported.metadata["S000"] == {"sex": "male", "group": "white", "age": 20}
    assert imported.template.regions.keys() == database.template.regions.keys()


def write_manifest(folder, rows, header="subject,posture,file,sex"):
    (folder / "m.csv").write_text("\n".join([header, *rows]) + "\n")
    return folder / "m.csv"


def test_bad_manifest_rows_are_reported_together_and_nothing_written(tmp_path):
    from core.io import write_mesh
    from core.mesh import Mesh

    template = grid_template()
    write_mesh(tmp_path / "a.ply", template.mesh)
    write_mesh(tmp_path / "b.ply", Mesh(template.vertices[:-1], template.faces[:-2]))
    nan = template.vertices.copy()
    nan[0, 0] = np.nan
    (tmp_path / "nan.ply").write_bytes((tmp_path / "a.ply").read_bytes())
    with open(tmp_path / "nan.ply", "r+b") as stream:  # overwrite x of vertex 0 with NaN
        header_end = (tmp_path / "nan.ply").read_bytes().index(b"end_header\n") + len(b"end_header\n")
        stream.seek(header_end)
        stream.write(np.array([np.nan]).tobytes())
    manifest = write_manifest(tmp_path, [
        "A,neutral,a.ply,female",
        "A,smile,a.ply,female",
        "A,neutral,a.ply,female",
        "B,neutral,missing.ply,male",
        "C,neutral,b.ply,male",
        "D,neutral,nan.ply,male",
        "E,i,a.ply,",
    ])
    with pytest.raises(DatabaseError) as caught:
        run(import_manifest(manifest))
    message = str(caught.value)
    for expected in ("row 3: unknown posture 'smile'", "row 4: duplicate subject+posture A/neutral",
                     "row 5: missing file", "row 6: b.ply has 29 vertices, expected 30", "row 7:", "NaN",
                     "subject 'E' has no neutral"):
        assert expected in message, expected
    assert not (tmp_path / "out").exists()


def test_manifest_needs_columns(tmp_path):
    manifest = write_manifest(tmp_path, ["A,neutral"], header="subject,posture")
    with pytest.raises(DatabaseError, match="needs columns subject, posture, file; missing file"):
        run(import_manifest(manifest))
    with pytest.raises(DatabaseError, match="no such manifest"):
        run(import_manifest(tmp_path / "none.csv"))
