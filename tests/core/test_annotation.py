"""Annotation model: edits, status, curves, file round trips and errors, mirroring, assisted placement accuracy."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from core.annotation import (
    Annotation, FeatureLineAnnotation, SurfacePoint, curve, export_pp, export_slicer, import_pp, import_slicer,
    load_annotation, mirror_line, read_landmarks_json, save_annotation, surface_of, symmetry_plane,
)
from core.errors import AnnotationError
from core.synth.scan import ScanOptions, synthesize_scan, write_scan_truth
from core.template import PRIMARY_LANDMARKS, load_template

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


@pytest.fixture(scope="module")
def template():
    return load_template("default")


@pytest.fixture(scope="module")
def scan(template):
    options = ScanOptions(target_vertices=30_000)
    return synthesize_scan(template.vertices, template, seed=5, clean=True, unit="cm", options=options)


@pytest.fixture(scope="module")
def annotated(scan, template):
    surface = surface_of(scan.mesh)
    annotation = Annotation.for_scan(scan.mesh, template, scan_id=3, scan_path="s.ply")
    for name in ("nose_tip", "eye_outer_left", "eye_outer_right"):
        annotation = annotation.with_landmark(name, surface.snap(scan.landmarks[name]))
    for name, step in (("brow_left", 6), ("eye_left", 5), ("nose_bridge", 8)):
        chain = template.feature_lines[name].vertex_array()
        for vertex in chain[::step]:
            annotation = annotation.add_point(name, surface.snap(scan.truth_vertices[vertex]))
    annotation = annotation.add_point("jaw", surface.snap(scan.truth_vertices[template.feature_lines["jaw"].vertices[0]]))
    return annotation


def test_edits_return_new_values_and_status(annotated, scan, template):
    surface = surface_of(scan.mesh)
    assert annotated.status("brow_left") == "complete" and annotated.status("jaw") == "partial"
    assert annotated.status("mouth") == "missing" and annotated.status("nose_tip") == "complete"
    assert annotated.status("chin") == "missing"
    point = surface.snap(scan.landmarks["chin"])
    moved = annotated.move_point("brow_left", 1, point)
    assert moved.line("brow_left").control_points[1] == point
    assert annotated.line("brow_left").control_points[1] != point  # the original is unchanged
    assert len(annotated.delete_point("brow_left", 0).line("brow_left")) == len(annotated.line("brow_left")) - 1
    inserted = annotated.insert_point("brow_left", 2, point)
    assert inserted.line("brow_left").control_points[2] == point
    with pytest.raises(AnnotationError, match="no control point 99"):
        annotated.move_point("brow_left", 99, point)
    assert not annotated.ready_to_fit(template)
    assert annotated.ready_to_fit(template, required=("brow_left", "eye_left", "nose_tip"))
    assert not annotated.ready_to_fit(template, required=("brow_left", "jaw"))


def test_curve_resampling(annotated, scan, template):
    for name in ("brow_left", "eye_left", "nose_bridge"):
        samples = template.feature_lines[name].samples
        points = curve(scan.mesh, annotated, name, samples)
        assert points.shape == (samples, 3)
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        assert steps.std() / steps.mean() < 0.2  # even by arc length
        truth = scan.truth_vertices[template.feature_lines[name].vertex_array()]
        from benchmarks.annotation_accuracy import point_to_polyline

        nearest = point_to_polyline(points, truth, template.feature_lines[name].closed) / 0.1  # cm -> mm
        assert nearest.mean() < 1.0, name
    loop = curve(scan.mesh, annotated, "eye_left", 24)
    closing = np.linalg.norm(loop[0] - loop[-1])
    assert closing == pytest.approx(np.linalg.norm(np.diff(loop, axis=0), axis=1).mean(), rel=0.5)  # a loop
    open_line = curve(scan.mesh, annotated, "brow_left", 12)
    np.testing.assert_allclose(open_line[0], annotated.line("brow_left").positions[0], atol=1e-3)
    assert curve(scan.mesh, annotated, "mouth", 10).shape == (0, 3)


def test_json_round_trip_and_errors(annotated, scan, template, tmp_path):
    path = save_annotation(tmp_path / "a.json", annotated)
    again = load_annotation(path, template, scan.mesh)
    assert again == annotated and again.scan_id == 3 and again.scan_path == "s.ply"
    assert again.line("eye_left").closed
    spec = json.loads(path.read_text())
    bad = json.loads(json.dumps(spec))
    bad["landmarks"]["nose_tipp"] = bad["landmarks"].pop("nose_tip")
    (tmp_path / "b.json").write_text(json.dumps(bad))
    with pytest.raises(AnnotationError, match="not a landmark"):
        load_annotation(tmp_path / "b.json", template)
    bad = json.loads(json.dumps(spec))
    bad["lines"]["brow_left"]["control_points"][0]["face"] = scan.mesh.n_faces + 5
    (tmp_path / "c.json").write_text(json.dumps(bad))
    with pytest.raises(AnnotationError, match="outside the scan"):
        load_annotation(tmp_path / "c.json", template)
    bad = json.loads(json.dumps(spec))
    bad["lines"]["brow_left"]["control_points"][0]["barycentric"] = [0.5, 0.5, 0.5]
    (tmp_path / "d.json").write_text(json.dumps(bad))
    with pytest.raises(AnnotationError, match="sum"):
        load_annotation(tmp_path / "d.json", template)
    bad = json.loads(json.dumps(spec))
    bad["version"] = 99
    (tmp_path / "e.json").write_text(json.dumps(bad))
    with pytest.raises(AnnotationError, match="version 99"):
        load_annotation(tmp_path / "e.json")
    (tmp_path / "f.json").write_text("{not json")
    with pytest.raises(AnnotationError, match="not a readable"):
        load_annotation(tmp_path / "f.json")
    bad = json.loads(json.dumps(spec))
    bad["lines"]["cheek"] = {"closed": False, "control_points": []}
    (tmp_path / "g.json").write_text(json.dumps(bad))
    with pytest.raises(AnnotationError, match="not a feature line"):
        load_annotation(tmp_path / "g.json", template)


def _same_points(a: Annotation, b: Annotation, tolerance: float = 1e-9) -> None:
    assert set(a.landmarks) == set(b.landmarks)
    for name in a.landmarks:
        assert np.linalg.norm(a.landmarks[name].position - b.landmarks[name].position) < tolerance
    for name, line in a.lines.items():
        assert len(line) == len(b.line(name)), name
        if len(line):
            assert np.abs(line.positions - b.line(name).positions).max() < tolerance, name


def test_meshlab_pp_round_trip_and_errors(annotated, scan, template, tmp_path):
    path = export_pp(tmp_path / "a.pp", annotated)
    assert path.read_text().startswith("<!DOCTYPE PickedPoints>")
    again = import_pp(path, scan.mesh, template)
    _same_points(annotated, again, 1e-6)
    (tmp_path / "b.pp").write_text('<PickedPoints><point x="0" y="0" z="0" name="ear" active="1"/></PickedPoints>')
    with pytest.raises(AnnotationError, match="'ear'"):
        import_pp(tmp_path / "b.pp", scan.mesh, template)
    (tmp_path / "c.pp").write_text('<PickedPoints><point x="a" y="0" z="0" name="chin"/></PickedPoints>')
    with pytest.raises(AnnotationError, match="x, y, z"):
        import_pp(tmp_path / "c.pp", scan.mesh, template)
    (tmp_path / "d.pp").write_text("<PickedPoints><point")
    with pytest.raises(AnnotationError, match="not a readable"):
        import_pp(tmp_path / "d.pp", scan.mesh, template)


def test_slicer_round_trip_coordinates_and_errors(annotated, scan, template, tmp_path):
    path = export_slicer(tmp_path / "a.mrk.json", annotated)
    spec = json.loads(path.read_text())
    kinds = {m["type"] for m in spec["markups"]}
    assert kinds == {"Fiducial", "Curve", "ClosedCurve"} and all(m["coordinateSystem"] == "LPS" for m in spec["markups"])
    _same_points(annotated, import_slicer(path, scan.mesh, template), 1e-6)
    # the same points written in RAS (x, y negated) read back to the same scan positions
    for markup in spec["markups"]:
        markup["coordinateSystem"] = "RAS"
        for point in markup["controlPoints"]:
            point["position"] = [-point["position"][0], -point["position"][1], point["position"][2]]
    (tmp_path / "ras.mrk.json").write_text(json.dumps(spec))
    _same_points(annotated, import_slicer(tmp_path / "ras.mrk.json", scan.mesh, template), 1e-6)
    (tmp_path / "b.mrk.json").write_text(json.dumps({"markups": [{"type": "Angle", "controlPoints": []}]}))
    with pytest.raises(AnnotationError, match="Angle"):
        import_slicer(tmp_path / "b.mrk.json", scan.mesh, template)
    (tmp_path / "c.mrk.json").write_text(json.dumps({"markups": [{"type": "Curve", "name": "tail", "controlPoints": [
        {"label": "x", "position": [0, 0, 0]}]}]}))
    with pytest.raises(AnnotationError, match="not named after a feature line"):
        import_slicer(tmp_path / "c.mrk.json", scan.mesh, template)
    (tmp_path / "d.mrk.json").write_text(json.dumps({"nothing": 1}))
    with pytest.raises(AnnotationError, match="markups"):
        import_slicer(tmp_path / "d.mrk.json", scan.mesh, template)


def test_import_snaps_to_the_surface(scan, template, tmp_path):
    off = scan.landmarks["nose_tip"] + np.array([0.2, 0.0, 0.0])  # 2 mm off, in cm
    (tmp_path / "a.pp").write_text(f'<PickedPoints><point x="{off[0]}" y="{off[1]}" z="{off[2]}" name="nose_tip"/>'
                                   "</PickedPoints>")
    point = import_pp(tmp_path / "a.pp", scan.mesh, template).landmarks["nose_tip"]
    corners = scan.mesh.vertices[scan.mesh.faces[point.face]]
    np.testing.assert_allclose(point.barycentric @ corners, point.position, atol=1e-12)
    assert np.linalg.norm(point.position - off) < 0.2


def test_mirror_across_symmetry_plane(annotated, scan, template):
    normal, offset = symmetry_plane({n: p.position for n, p in annotated.landmarks.items()})
    assert abs(normal @ scan.landmarks["nose_tip"] - offset) < 0.05  # 0.5 mm, in cm
    mirrored = mirror_line(annotated, scan.mesh, "eye_left", template)
    right = mirrored.line("eye_right")
    truth = scan.truth_vertices[template.feature_lines["eye_right"].vertex_array()]
    assert len(right) == len(annotated.line("eye_left")) and right.closed
    assert np.linalg.norm(right.positions[:, None] - truth[None], axis=2).min(axis=1).max() < 0.15
    assert annotated.line("eye_right").status == "missing"  # the original is unchanged
    with pytest.raises(AnnotationError, match="no mirror side"):
        mirror_line(annotated, scan.mesh, "midline", template)


def test_surface_point_validation():
    with pytest.raises(AnnotationError, match="sum to 1"):
        SurfacePoint(0, [0.2, 0.2, 0.2], [0, 0, 0])
    with pytest.raises(AnnotationError, match="whole number"):
        SurfacePoint(-1, [1, 0, 0], [0, 0, 0])
    with pytest.raises(AnnotationError, match="SurfacePoints"):
        FeatureLineAnnotation("jaw", ((0, [1, 0, 0], [0, 0, 0]),))


def test_assisted_placement_accuracy_reduced():
    """3 simulated raw scans (neutral, wide_open, open_smile) of one subject, with a shape prior built from a small
    generated database (12 subjects x 9 postures) that holds the scanned subject out; the benchmark's targets."""
    from benchmarks.annotation_accuracy import TARGETS_MM, scan_error
    from core.assist import shape_prior_from_database
    from core.synth.generate import generate_database

    database = generate_database(12, seed=3)
    held_out = database.subject_ids[0]
    prior = shape_prior_from_database(database, n_components=40, exclude_subjects=(held_out,))
    assert prior.model.n_samples == 11 * 9 and prior.starts.shape == (9, 40)
    for k, posture in enumerate(("neutral", "wide_open", "open_smile")):
        shape = np.asarray(database.shape(held_out, posture), dtype=np.float64)
        scan = synthesize_scan(shape, database.template, seed=100 + k, unit=("mm", "cm", "m")[k])
        errors = scan_error(scan.mesh, database.template, scan.truth_vertices, scan.landmarks, scan.unit, prior)
        target = TARGETS_MM["neutral" if posture == "neutral" else "other"]
        assert np.mean(list(errors.values())) < target, (posture, errors)


def test_landmarks_json_and_missing_primary(scan, template, tmp_path):
    from core.assist import propose

    truth = write_scan_truth(tmp_path / "truth.json", scan)
    landmarks = read_landmarks_json(truth)
    assert set(PRIMARY_LANDMARKS) <= set(landmarks)
    with pytest.raises(AnnotationError, match="mouth_corner_left"):
        propose(scan.mesh, template, {n: landmarks[n] for n in PRIMARY_LANDMARKS if n != "mouth_corner_left"})
    (tmp_path / "bad.json").write_text(json.dumps({"landmarks": {"chin": [1, 2]}}))
    with pytest.raises(AnnotationError, match="3 finite numbers"):
        read_landmarks_json(tmp_path / "bad.json")


def test_cli_annotate(scan, template, tmp_path, capsys):
    from core.cli import main
    from core.io import write_mesh

    write_mesh(tmp_path / "scan.ply", scan.mesh)
    write_scan_truth(tmp_path / "truth.json", scan)
    assert main(["annotate", str(tmp_path / "scan.ply"), "--landmarks", str(tmp_path / "truth.json"),
                 "--out", str(tmp_path / "a.json")]) == 0
    annotation = load_annotation(tmp_path / "a.json", template)
    assert annotation.ready_to_fit(template)
    assert '"shape_prior": "none"' in capsys.readouterr().out  # the default (never whatever is cached)
    assert main(["annotate", str(tmp_path / "scan.ply"), "--landmarks", str(tmp_path / "truth.json"),
                 "--out", str(tmp_path / "n.json"), "--model", "none"]) == 0
    assert '"shape_prior": "none"' in capsys.readouterr().out
    assert main(["annotate", str(tmp_path / "scan.ply"), "--landmarks", str(tmp_path / "truth.json"),
                 "--out", str(tmp_path / "m.json"), "--model", str(tmp_path / "no-such-db")]) == 2
    (tmp_path / "l.json").write_text(json.dumps({"landmarks": {"nose_tip": [0, 0, 0]}}))
    assert main(["annotate", str(tmp_path / "scan.ply"), "--landmarks", str(tmp_path / "l.json"),
                 "--out", str(tmp_path / "b.json"), "--no-detect"]) == 2
    assert "missing the landmarks" in capsys.readouterr().err
    assert main(["annotate", str(tmp_path / "scan.ply"), "--no-detect", "--out", str(tmp_path / "c.json")]) == 2
    assert "--no-detect needs --landmarks" in capsys.readouterr().err


def test_shape_model_fit_errors(scan, template):
    from core.alignment import SurfaceIndex, fit_shape_model
    from core.assist import propose
    from core.errors import OmoteError
    from core.pca import ShapeModel

    index = SurfaceIndex(scan.mesh)
    wrong = ShapeModel(np.zeros(30), np.eye(30)[:2], np.ones(2), 2.0, 3)
    landmarks = {n: scan.landmarks[n] for n in PRIMARY_LANDMARKS}
    with pytest.raises(OmoteError, match="not in the template's topology"):
        fit_shape_model(wrong, index, landmarks, template)
    with pytest.raises(AnnotationError, match="not in the template's topology"):
        propose(scan.mesh, template, landmarks, model=wrong)
    with pytest.raises(AnnotationError, match="model must be"):
        propose(scan.mesh, template, landmarks, model="everything")
    component = np.zeros((1, template.n_vertices * 3))
    component[0, 0] = 1.0
    model = ShapeModel(template.vertices.reshape(-1), component, np.ones(1), 1.0, 2)
    with pytest.raises(OmoteError, match="at least 3 landmarks"):
        fit_shape_model(model, index, {"nose_tip": scan.landmarks["nose_tip"]}, template)


def _bumpy_sheet():
    """A 60 x 60 mm height field z = 4 sin(x / 7) cos(y / 9) on a 0.5 mm grid (~29k faces), faces up (+z)."""
    from core.mesh import Mesh

    x, y = np.meshgrid(np.arange(-30.0, 30.01, 0.5), np.arange(-30.0, 30.01, 0.5), indexing="ij")
    vertices = np.column_stack([x.ravel(), y.ravel(), (4 * np.sin(x / 7) * np.cos(y / 9)).ravel()])
    n = x.shape[0]
    index = np.arange(n * n).reshape(n, n)
    quads = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], -1).reshape(-1, 4)
    return Mesh(vertices, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))


def test_along_ray_lands_where_the_ray_crosses_the_surface():
    """A pick on a decimated display copy lies on the view ray up to a few tenths of a mm from the true surface:
    along_ray returns the exact crossing of that ray with the full surface (as a surface point of it)."""
    sheet = _bumpy_sheet()
    surface = surface_of(sheet)
    rng = np.random.default_rng(0)
    origin = np.array([10.0, -20.0, 250.0])
    faces = rng.choice(sheet.n_faces, 40, replace=False)
    weights = rng.dirichlet([2.0, 2.0, 2.0], 40)
    for face, bary in zip(faces, weights):
        target = bary @ sheet.vertices[sheet.faces[face]]
        direction = target - origin
        direction /= np.linalg.norm(direction)
        near = target + rng.uniform(-0.4, 0.4) * direction  # where the copy's surface met the ray
        near_before, direction_before = near.copy(), direction.copy()
        point = surface.along_ray(origin, direction, near)
        np.testing.assert_allclose(point.position, target, atol=1e-9)
        assert point.face == face or np.allclose(point.barycentric.min(), 0.0, atol=1e-9)  # or on a shared edge
        np.testing.assert_allclose(point.barycentric @ sheet.vertices[sheet.faces[point.face]], point.position,
                                   atol=1e-12)
        np.testing.assert_array_equal(near, near_before)
        np.testing.assert_array_equal(direction, direction_before)
    # the closest point would be off the ray (what snapping the copy's hit would give)
    target = sheet.vertices[sheet.faces[faces[0]]].mean(axis=0)
    direction = (target - origin) / np.linalg.norm(target - origin)
    near = target + 0.4 * direction
    assert np.linalg.norm(surface.snap(near).position - target) > 1e-3
    # a ray past the sheet's edge: the closest surface point to `near`
    point = surface.along_ray(np.array([40.0, 0.0, 250.0]), np.array([0.0, 0.0, -1.0]), np.array([40.0, 0.0, 0.0]))
    np.testing.assert_allclose(point.position, surface.snap([40.0, 0.0, 0.0]).position)


def test_scan_hash_is_remembered_per_mesh(scan):
    from core.annotation import scan_hash
    from core.mesh import Mesh

    first = scan_hash(scan.mesh)
    assert scan_hash(scan.mesh) == first
    twin = Mesh(scan.mesh.vertices, scan.mesh.faces)  # another object, the same arrays' values: the same hash
    assert scan_hash(twin) == first
    moved = scan.mesh.with_vertices(scan.mesh.vertices + [0.0, 0.0, 1e-3])
    assert scan_hash(moved) != first


def test_closed_openings_persist_through_edits_and_files(annotated, scan, template, tmp_path):
    """Annotation.closed_openings: kept in template order by every edit, saved as "closed_openings", absent in an
    older file (nothing closed), unknown names refused."""
    closed = annotated.with_closed("eye_left").with_closed("mouth")
    assert closed.closed_openings == ("eye_left", "mouth") and annotated.closed_openings == ()
    surface = surface_of(scan.mesh)
    edited = closed.with_landmark("chin", surface.snap(scan.landmarks["chin"])).add_point(
        "jaw", surface.snap(scan.landmarks["chin"])).delete_point("jaw", 0)
    assert edited.closed_openings == ("eye_left", "mouth")
    assert closed != annotated and closed.with_closed("eye_left", False).with_closed("mouth", False) == annotated
    path = save_annotation(tmp_path / "closed.json", closed)
    assert json.loads(path.read_text())["closed_openings"] == ["eye_left", "mouth"]
    assert load_annotation(path, template, scan.mesh).closed_openings == ("eye_left", "mouth")
    spec = closed.to_json()
    del spec["closed_openings"]  # a file written before the field existed
    assert Annotation.from_json(spec, template, scan.mesh).closed_openings == ()
    with pytest.raises(AnnotationError, match="closed openings must be among"):
        Annotation.from_json({**spec, "closed_openings": ["nose"]}, template, scan.mesh)
    with pytest.raises(AnnotationError, match="closed_openings must be a list"):
        Annotation.from_json({**spec, "closed_openings": "mouth"}, template, scan.mesh)
    with pytest.raises(AnnotationError, match="closed openings"):
        annotated.with_closed("nostril")


def test_a_detection_s_confidence_persists_until_a_person_edits_that_name(annotated, scan, template, tmp_path):
    """Annotation.confidence: saved as "confidence" and read back; an edit of a landmark or of a line (any point
    of it) drops that name's confidence (a person placed it) and no other's; absent in an older file (every name
    placed by hand); a value outside (0, 1] or an unknown name refused."""
    detected = annotated.with_confidence({"chin": 0.3, "jaw": 0.4, "brow_left": 0.5})
    assert detected.confidence == {"chin": 0.3, "jaw": 0.4, "brow_left": 0.5} and annotated.confidence == {}
    assert detected != annotated
    path = save_annotation(tmp_path / "detected.json", detected)
    assert json.loads(path.read_text())["confidence"] == {"chin": 0.3, "jaw": 0.4, "brow_left": 0.5}
    assert load_annotation(path, template, scan.mesh).confidence == detected.confidence
    surface = surface_of(scan.mesh)
    moved = detected.with_landmark("chin", surface.snap(scan.landmarks["chin"]))
    assert moved.confidence == {"jaw": 0.4, "brow_left": 0.5}
    edited = moved.add_point("jaw", surface.snap(scan.landmarks["chin"]))
    assert edited.confidence == {"brow_left": 0.5}
    assert edited.with_closed("mouth").confidence == {"brow_left": 0.5}  # marking an opening closed edits no name
    spec = detected.to_json()
    del spec["confidence"]  # a file written before the field existed
    assert Annotation.from_json(spec, template, scan.mesh).confidence == {}
    with pytest.raises(AnnotationError, match="confidence"):
        Annotation.from_json({**spec, "confidence": {"chin": 2.0}}, template, scan.mesh)
    with pytest.raises(AnnotationError, match="confidence"):
        Annotation.from_json({**spec, "confidence": {"nostril": 0.5}}, template, scan.mesh)
    with pytest.raises(AnnotationError, match="confidence"):
        annotated.with_confidence({"chin": 0.0})


def test_the_demo_prior_is_named_by_its_folder_and_date_and_rebuilt_when_the_database_changes(tmp_path, monkeypatch):
    """`--model auto` printed `demo database <path> (1797511919753799326)`: a number nobody can read."""
    import re

    from core.assist import shape_prior_from_option
    from core.progress import run
    from core.synth import generate

    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(generate, "DEFAULT_SUBJECTS", 2)
    folder = generate.ensure_default_database()
    template = load_template()
    prior, used = run(shape_prior_from_option("auto", template))
    assert prior is not None
    assert re.fullmatch(rf"demo database {re.escape(str(folder))} \(generated \d{{4}}-\d\d-\d\d \d\d:\d\d:\d\d\)", used)
    assert run(shape_prior_from_option("auto", template))[1] == used  # the cached prior, the same name


def test_cli_annotate_refuses_landmarks_of_a_scan_in_another_unit(scan, template, tmp_path, capsys):
    """Landmarks of the cm scan given with the same scan in mm put all 14 landmarks at one point and were reported
    ready to fit; now it is one error line naming the unit mismatch, and nothing is written."""
    from core.cli import main
    from core.io import write_mesh
    from core.mesh import Mesh

    assert scan.unit == "cm"
    # landmarks in cm that do not say so (a truth file that records its unit is converted, see the next test)
    (tmp_path / "truth_cm.json").write_text(json.dumps({"landmarks": {n: p.tolist() for n, p in scan.landmarks.items()}}))
    in_mm = Mesh(scan.mesh.vertices * 10.0, scan.mesh.faces)
    write_mesh(tmp_path / "scan_mm.ply", in_mm)
    code = main(["annotate", str(tmp_path / "scan_mm.ply"), "--landmarks", str(tmp_path / "truth_cm.json"),
                 "--no-detect", "--out", str(tmp_path / "a.json")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "they look like cm while the scan is in mm" in err
    assert not (tmp_path / "a.json").exists()


def test_a_truth_file_in_cm_annotates_the_scan_cleaned_to_mm(scan, template, tmp_path, capsys):
    """synth-scan (cm) -> clean (writes mm, and records it) -> annotate --landmarks truth.json: the truth's landmarks
    are converted to the cleaned scan's unit (they were all put at one point before)."""
    from core.cli import main
    from core.io import read_mesh, write_mesh
    from core.mesh import Mesh

    write_mesh(tmp_path / "scan.ply", Mesh(scan.mesh.vertices, scan.mesh.faces, metadata={"unit": "cm"}))
    write_scan_truth(tmp_path / "truth.json", scan)
    assert main(["clean", str(tmp_path / "scan.ply"), "--out", str(tmp_path / "clean.ply")]) == 0
    assert read_mesh(tmp_path / "clean.ply").metadata["unit"] == "mm"
    capsys.readouterr()
    assert main(["annotate", str(tmp_path / "clean.ply"), "--landmarks", str(tmp_path / "truth.json"),
                 "--no-detect", "--out", str(tmp_path / "a.json")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["ready_to_fit"] and summary["landmarks"] == len(template.landmarks)
    annotation = json.loads((tmp_path / "a.json").read_text())
    assert annotation["format"] == "omote-annotation"



@pytest.mark.parametrize("beyond, placed", [(5.8, True), (25.0, False)])
def test_an_open_lines_end_just_off_the_scan_is_placed_one_far_beyond_its_edge_is_not(beyond, placed):
    """An open chain on the scan running past its edge: its end 5.8 mm beyond (no chain point within 1.5 mm of the edge near it) is put on the edge (dropped, the line would
    end short and the fit stretch the whole chain over the rest); 25 mm beyond, the scan is cut short of it and the
    line ends where the scan does."""
    from core.assist import CONTROL_RANGE, CONTROL_SPACING_MM, _control_points

    sheet = _bumpy_sheet()  # x from -30 to 30 mm
    right = float(sheet.vertices[:, 0].max())
    x = np.linspace(-20.0, right + beyond, 200)
    chain = np.column_stack([x, np.zeros_like(x), 4 * np.sin(x / 7)])  # on the sheet as far as it goes
    points = _control_points(surface_of(sheet), lambda p: p, chain, closed=False, scale=1.0)
    count = int(np.clip(round((x[-1] - x[0]) / CONTROL_SPACING_MM), *CONTROL_RANGE))  # one point per target
    ends = [point.position[0] for point in points]
    assert (len(points) == count) == placed, (len(points), count, ends)  # far beyond: the targets off it skipped
    assert max(ends) > right - 1.0  # either way the line reaches the scan's edge


def _plane_with_holes(inside) -> "Mesh":
    """A 1 mm grid over [-40, 40] x [-20, 20] (z = 0) without the triangles whose centre `inside` (k, 2) -> bool."""
    from core.mesh import Mesh

    xs, ys = np.meshgrid(np.arange(-40.0, 40.5, 1.0), np.arange(-20.0, 20.5, 1.0))
    nx = xs.shape[1]
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    quads = [(j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i)
             for j in range(xs.shape[0] - 1) for i in range(nx - 1)]
    faces = np.array([f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))])
    centres = vertices[faces].mean(axis=1)[:, :2]
    return Mesh(vertices, faces[~inside(centres)])


@pytest.mark.parametrize("dropout", [False, True])
def test_an_eye_hole_reaching_past_the_detected_corners_is_the_eye_one_run_into_a_dropout_is_not(dropout):
    """MediaPipe's eye contour ends short of the lids' corners on shaded renders: a hole whose rim runs on past its
    corners along the eye is the eye, its extremes the corners; a hole joined to a dropout below a corner is not."""
    from types import SimpleNamespace

    from core.assist import scan_openings

    def inside(c):  # an eye 30 mm wide, 10 mm high; the dropout a disc under its inner corner
        eye = (c[:, 0] / 15.0) ** 2 + (c[:, 1] / 5.0) ** 2 < 1.0
        return eye | (dropout & (np.hypot(c[:, 0] + 11.0, c[:, 1] + 7.0) < 4.5))

    scan = _plane_with_holes(inside)
    t = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    contour = np.column_stack([11.0 * np.cos(t), 4.2 * np.sin(t), np.zeros(16)])  # 22 mm: 4 mm short of each corner
    detection = SimpleNamespace(frame=np.eye(3), closed=(), openings={}, relief={},
                                lines=lambda: {"eye_left": contour})
    found = scan_openings(scan, detection)
    if dropout:
        assert "eye_left" not in found
    else:
        loop, corners = found["eye_left"]
        assert abs(corners["eye_inner_left"][0] + 15.0) < 1.0 and abs(corners["eye_outer_left"][0] - 15.0) < 1.0
        assert np.ptp(loop[:, 0]) > 28.0


def test_the_lip_lines_end_at_the_mouth_corners_taken_from_the_scan():
    """Where the mouth's corners come from the scan's opening, the outer lip lines (MediaPipe's contours, right corner
    to left) end there too: the template's lip chains and mouth loop share the corner vertices (a wide-open mouth,
    seed 220: 8 folded triangles at the corners when they differed)."""
    from core.assist import lips_to_corners

    lip = np.column_stack([np.linspace(-25.0, 25.0, 11), np.zeros(11), np.zeros(11)])
    corners = {"mouth_corner_right": np.array([-28.0, -2.0, -3.0]), "mouth_corner_left": np.array([27.0, -1.0, -3.0])}
    moved = lips_to_corners({"upper_lip": lip, "lower_lip": lip + [0.0, -10.0, 0.0], "jaw": lip}, corners)
    assert set(moved) == {"upper_lip", "lower_lip"}
    for curve in moved.values():
        assert np.array_equal(curve[0], corners["mouth_corner_right"])
        assert np.array_equal(curve[-1], corners["mouth_corner_left"]) and len(curve) == 11
    assert np.array_equal(moved["lower_lip"][1:-1], lip[1:-1] + [0.0, -10.0, 0.0])
