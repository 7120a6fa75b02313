"""Landmark detection (MediaPipe on rendered views of a scan) and the zero-click annotation built on it.

The scans are Omote's own simulated raw scans (noise, spikes, holes, neck, hair, random pose) and the real scan in
../shared; every number asserted was measured first (see each comment).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.cli import main
import core.landmarks
from core.landmarks import (
    LANDMARK_POINTS, LINE_POINTS, N_POINTS, DetectionError, FaceLandmarker, check_unit, detect_landmarks,
    mediapipe_mirror, model_path, unit_from_face,
)
from core.mesh import Mesh
from core.synth import face, generate
from core.synth.scan import UNIT_SCALE, ScanOptions, synthesize_scan
from core.template import load_template

FRAN_CUT = Path(__file__).resolve().parents[3] / "shared" / "data" / "scans" / "fran_cut.vtk"
KEY_LANDMARKS = ("eye_outer_left", "eye_outer_right", "eye_inner_left", "eye_inner_right", "mouth_corner_left",
                 "mouth_corner_right", "nose_tip")


@pytest.fixture(scope="module")
def template():
    return load_template()


def neutral_scan(template, seed: int, unit: str = "mm", posture: str = "neutral"):
    rng = np.random.default_rng(seed)
    identity = face.sample_identity(rng, "female" if seed % 2 else "male", "asian" if seed % 3 else "white")
    vertices = generate.generate_face(identity, posture)
    return synthesize_scan(vertices, template, seed=seed, unit=unit, options=ScanOptions(target_vertices=60_000))


def recipe_scan(template, seed: int, posture: str):
    """A simulated raw scan in mm by benchmarks/fitting.py's recipe (the subject's own posture style)."""
    rng = np.random.default_rng(seed)
    identity = face.sample_identity(rng, "female" if seed % 2 else "male", ("asian", "white", "black")[seed % 3])
    vertices = generate.generate_face(identity, posture, generate.subject_style(identity, rng))
    return synthesize_scan(vertices, template, seed=seed, unit="mm")


@pytest.fixture(scope="module")
def scan_mm(template):
    return neutral_scan(template, 101)


@pytest.fixture(scope="module")
def detection_mm(scan_mm):
    return detect_landmarks(scan_mm.mesh)


def test_the_model_ships_with_its_licence_and_notice():
    folder = model_path().parent
    assert model_path().is_file() and model_path().stat().st_size == 3_758_596
    notice = (folder / "NOTICE").read_text()
    assert "64184e229b263107bc2b804c6625db1341ff2bb731874b0bcc2fe6544e0bc9ff" in notice
    assert "Apache License" in (folder / "LICENSE-Apache-2.0.txt").read_text()


def test_the_table_names_every_template_landmark_and_line(template):
    assert set(LANDMARK_POINTS) == set(template.landmarks)
    assert set(LINE_POINTS) == set(template.feature_lines)
    for specs in list(LANDMARK_POINTS.values()) + list(LINE_POINTS.values()):
        ids = np.concatenate([np.atleast_1d(s) for s in specs])
        assert ids.min() >= 0 and ids.max() < N_POINTS


def test_detects_the_landmarks_of_a_simulated_raw_scan(scan_mm, detection_mm):
    """A raw scan in a random pose (neck, hair, spikes, holes): the key landmarks within a few mm of the truth
    (measured mean 2.5 mm, max 4.6 mm on this seed), the frame's z out of the face, the unit from the face."""
    found = detection_mm.landmarks()
    errors = {n: float(np.linalg.norm(found[n] - scan_mm.landmarks[n])) for n in KEY_LANDMARKS}
    assert np.mean(list(errors.values())) < 4.0, errors
    assert max(errors.values()) < 8.0, errors
    assert detection_mm.unit == "mm" and 80 < detection_mm.eye_span < 110
    nose_out = (scan_mm.landmarks["nose_tip"] - (scan_mm.landmarks["eye_outer_left"]
                                                 + scan_mm.landmarks["eye_outer_right"]) / 2) @ detection_mm.frame[2]
    assert nose_out > 10.0  # z points out of the face
    assert detection_mm.found.mean() > 0.85
    assert len(detection_mm.views) == 3 and detection_mm.views[0].pixels.shape == (N_POINTS, 2)


def test_mediapipe_points_pair_left_with_right():
    with FaceLandmarker() as landmarker:
        pairing = mediapipe_mirror(landmarker)
    assert np.array_equal(pairing[pairing], np.arange(N_POINTS))
    for left, right in ((33, 263), (133, 362), (61, 291), (70, 300), (234, 454), (468, 473)):
        assert pairing[left] == right and pairing[right] == left
    for midline in (1, 4, 6, 10, 13, 14, 152, 168):
        assert pairing[midline] == midline


def test_a_detector_biased_to_one_side_is_averaged_with_its_mirrored_run(monkeypatch):
    """A detector that puts every point 3 px to the image's right (as MediaPipe leans to one side) finds the face
    mirrored 3 px to the mirrored image's right, i.e. to the left once mapped back: the average has no bias."""
    with FaceLandmarker() as landmarker:
        pairing = mediapipe_mirror(landmarker)
    width = 200
    rng = np.random.default_rng(0)
    half = rng.uniform([10.0, 20.0], [90.0, 180.0], size=(N_POINTS, 2))
    truth = half.copy()
    right = pairing > np.arange(N_POINTS)  # one of each pair: its partner mirrored about x = 100
    truth[pairing[right]] = np.c_[width - half[right, 0], half[right, 1]]
    truth[pairing == np.arange(N_POINTS), 0] = width / 2
    image = np.zeros((200, width, 3), np.uint8)
    image[:, : width // 2] = 255  # bright on the left: the detector sees which way round the image is

    def biased(seen, _landmarker):
        unflipped = seen[0, 0, 0] == 255
        points = truth if unflipped else np.c_[width - truth[pairing, 0], truth[pairing, 1]]
        return points + np.array([3.0, 0.0])

    monkeypatch.setattr(core.landmarks, "_detect_anywhere", biased)
    with FaceLandmarker() as landmarker:
        direct = biased(image, None)
        mirrored = core.landmarks._mirrored_points(image, direct, landmarker)
    np.testing.assert_allclose(0.5 * (direct + mirrored), truth, atol=1e-9)


def test_a_face_first_seen_upside_down_is_not_the_made_up_face_mediapipe_finds_on_it(template):
    """Seen upside down (the first camera's up guessed the wrong way), MediaPipe "finds" an upright face over the
    mouth and nose: on this simulated scan (a subject of benchmarks/fitting.py's recipe, seed 303) every key
    landmark was 50-100 mm off and the eye span 61 mm. The view turned half round is also tried, and its face kept
    when it is clearly more like a face (core.landmarks._face_likeness: 0.11 eye spans upside down, 0.045 upright)."""
    scan = recipe_scan(template, 303, "protrusion")
    detection = detect_landmarks(scan.mesh)
    found = detection.landmarks()
    errors = {n: float(np.linalg.norm(found[n] - scan.landmarks[n])) for n in KEY_LANDMARKS}
    assert max(errors.values()) < 10.0, errors  # measured 1.4-5.9 mm
    assert 80 < detection.eye_span < 110


def test_a_wide_open_mouth_is_read_from_its_cavity(template):
    """MediaPipe reads the dark cavity of a wide-open mouth as closed lips at its upper rim (on this simulated scan,
    benchmarks/fitting.py's recipe, seed 112: the mouth was called closed, gap 0.9 mm, its inner-lip line 28 mm on
    average from the truth's). The frontal view's depth shows the cavity (core.landmarks.mouth_cavity): the mouth is
    open, its inner-lip line the cavity's rim (measured: truth to rim 1.0 mm mean, 2.7 mm max), its height the gap
    (36 mm, the truth's 31 mm), and the lower lip MediaPipe put over the cavity is left to the warp."""
    from scipy.spatial import cKDTree

    from core.assist import propose_from_detection_job
    from core.progress import run

    scan = recipe_scan(template, 112, "wide_open")
    detection = detect_landmarks(scan.mesh)
    assert "mouth" not in detection.closed and "mouth" in detection.openings
    truth = scan.truth_vertices[template.feature_lines["mouth"].vertex_array()]
    rim = detection.lines()["mouth"]
    to_rim = cKDTree(rim).query(truth)[0]
    assert to_rim.mean() < 2.0 and to_rim.max() < 5.0, to_rim
    assert np.median(cKDTree(truth).query(rim)[0]) < 2.5
    height = np.ptp(truth @ detection.frame[1])
    assert 0.7 * height < detection.gaps_mm["mouth"] < 1.4 * height
    assert {"lower_lip", "lower_lip_mid"} <= detection.misplaced()
    proposal = run(propose_from_detection_job(scan.mesh, template, detection))
    assert "mouth" not in proposal.closed_openings
    for name in ("mouth_corner_left", "mouth_corner_right"):
        assert np.linalg.norm(proposal.landmarks[name].position - scan.landmarks[name]) < 5.0


@pytest.mark.parametrize("unit", ["cm", "m"])
def test_the_unit_from_the_face_agrees_with_the_size_guess(template, detection_mm, unit):
    from core.io import guess_unit

    scan = neutral_scan(template, 101, unit=unit)
    detection = detect_landmarks(scan.mesh, yaws_deg=(0.0,))
    assert detection.unit == unit == guess_unit(scan.mesh).unit
    assert check_unit(detection, unit) is None
    assert detection.eye_span / UNIT_SCALE[unit] == pytest.approx(detection_mm.eye_span, rel=0.05)


def test_a_unit_disagreement_is_said():
    assert unit_from_face(0.092) == "m" and unit_from_face(9.2) == "cm" and unit_from_face(92.0) == "mm"
    with pytest.raises(DetectionError):
        unit_from_face(0.0)


def test_no_face_is_a_clear_error():
    import pyvista as pv

    sphere = pv.Sphere(radius=90.0, theta_resolution=60, phi_resolution=60).triangulate()
    mesh = Mesh(np.asarray(sphere.points, dtype=np.float64), np.asarray(sphere.faces).reshape(-1, 4)[:, 1:])
    with pytest.raises(DetectionError, match="no face was found.*by hand"):
        detect_landmarks(mesh)
    with pytest.raises(DetectionError, match="point cloud"):
        detect_landmarks(Mesh(mesh.vertices, np.zeros((0, 3), dtype=np.int64)))


def test_input_mesh_is_not_modified(scan_mm):
    before = scan_mm.mesh.vertices.copy()
    detect_landmarks(scan_mm.mesh, yaws_deg=(0.0,))
    assert np.array_equal(before, scan_mm.mesh.vertices)


@pytest.mark.skipif(not FRAN_CUT.is_file(), reason=f"{FRAN_CUT} (VTK example data, ../shared) is absent")
def test_detects_the_real_scan_closed_mouth_and_eyes():
    """fran_cut: a real textured partial face in metres, wound inwards (its mean normal points into the head: the
    first view sees the hollow back, mirrored, and is rejected). Measured: eye span 93 mm, 473 of 478 points on the
    surface; the nose tip is the face's most protruding point."""
    from core.io import read_mesh

    scan = read_mesh(FRAN_CUT)
    detection = detect_landmarks(scan)
    assert detection.unit == "m" and 85 < detection.eye_span * 1000 < 105
    assert detection.found.mean() > 0.9
    assert "mouth" in detection.closed and {"eye_left", "eye_right"} <= set(detection.closed)
    # textured: MediaPipe's mouth corners stand (they lie at the end of the dark line between the lips; the relief's
    # walk, core.commissure, ran 3-4 mm on down a crease into the cheek)
    assert detection.relief == {} and detection.to_json()["mouth_corners_from"] == "MediaPipe"
    landmarks = detection.landmarks()
    centre = (landmarks["eye_outer_left"] + landmarks["eye_outer_right"] + landmarks["mouth_corner_left"]
              + landmarks["mouth_corner_right"]) / 4
    near = scan.vertices[np.linalg.norm(scan.vertices - landmarks["nose_tip"], axis=1) < 0.015]
    heights = (near - centre) @ detection.frame[2]
    assert (landmarks["nose_tip"] - centre) @ detection.frame[2] > heights.max() - 0.003  # within 3 mm of the top
    hand = json.loads((Path(__file__).resolve().parents[1] / "data" / "real_scan_hand_landmarks.json").read_text())
    for name in ("eye_outer_left", "eye_outer_right", "mouth_corner_left", "mouth_corner_right"):
        assert np.linalg.norm(landmarks[name] - hand["landmarks"][name]) < 0.016  # our rough clicks: 4-14 mm off


def test_cli_landmarks_and_zero_click_annotate(template, scan_mm, tmp_path, capfd):
    from core.annotation import load_annotation
    from core.io import write_mesh

    scan_file = write_mesh(tmp_path / "scan.ply", scan_mm.mesh)
    assert main(["landmarks", str(scan_file), "--out", str(tmp_path / "l.json"), "--views",
                 str(tmp_path / "views")]) == 0
    spec = json.loads((tmp_path / "l.json").read_text())
    assert set(spec["landmarks"]) == set(template.landmarks) and len(spec["mediapipe_points"]) == N_POINTS
    assert spec["unit"] == "mm" and sorted(p.name for p in (tmp_path / "views").iterdir())[0] == "view0.png"
    assert spec["mouth_corners_from"] == "scan relief"  # untextured: the fissure's ends (core.commissure)
    assert main(["annotate", str(scan_file), "--out", str(tmp_path / "a.json")]) == 0
    out, err = capfd.readouterr()
    assert "INFO" not in err and "W0000" not in err  # MediaPipe's native log stays quiet
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ready_to_fit"] and summary["detected"] and summary["shape_prior"] == "none"
    assert summary["mouth_corners_from"] == "scan relief"
    annotation = load_annotation(tmp_path / "a.json", template)
    assert annotation.ready_to_fit(template)
    # the detected landmarks feed `annotate --landmarks` (the given points are kept as hard constraints)
    assert main(["annotate", str(scan_file), "--landmarks", str(tmp_path / "l.json"), "--out",
                 str(tmp_path / "b.json")]) == 0
    given = load_annotation(tmp_path / "b.json", template)
    for name in ("nose_tip", "chin"):
        assert np.linalg.norm(given.landmarks[name].position - np.array(spec["landmarks"][name])) < 1.0


def test_cli_annotate_without_a_face_says_what_to_do(tmp_path, capsys):
    import pyvista as pv

    from core.io import write_mesh

    sphere = pv.Sphere(radius=90.0).triangulate()
    path = write_mesh(tmp_path / "ball.ply", Mesh(np.asarray(sphere.points, float),
                                                  np.asarray(sphere.faces).reshape(-1, 4)[:, 1:]))
    assert main(["annotate", str(path), "--out", str(tmp_path / "a.json")]) == 2
    assert "place the five landmarks by hand" in capsys.readouterr().err
    assert not (tmp_path / "a.json").exists()


def test_nothing_is_printed_at_interpreter_exit(scan_mm, tmp_path):
    """MediaPipe's landmarker raises in __del__ at exit when left open; ours is closed explicitly."""
    from core.io import write_mesh

    path = write_mesh(tmp_path / "scan.ply", scan_mm.mesh)
    code = ("import sys; from core.io import read_mesh; from core.landmarks import detect_landmarks; "
            f"detect_landmarks(read_mesh({str(path)!r}), yaws_deg=(0.0,)); print('done')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 0 and done.stdout.strip() == "done"
    assert done.stderr.strip() == "", done.stderr[-2000:]


def test_a_ray_through_an_opening_onto_a_far_surface_is_not_a_hit():
    """A point cast through an eye opening seen from the side can land on a surface far from the lids around it at
    about their depth (an ICT-FaceKit face: an upper-lid point 97 mm from the eye): it is not taken as placed, as a
    ray past the outline onto the neck far behind is not."""
    from core.landmarks import View, _behind_neighbours

    view = View(np.zeros((8, 8, 3), np.uint8), np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), 20.0)
    columns, rows = np.meshgrid(np.arange(20.0), np.arange(20.0))
    pixels = np.column_stack([columns.ravel(), rows.ravel()]) * 10.0
    positions = np.column_stack([columns.ravel() * 5.0, rows.ravel() * 5.0, np.full(400, 300.0)])  # 5 mm apart
    stray, behind = 210, 150
    positions[stray, 0] += 60.0  # across, at the same depth
    positions[behind, 2] += 80.0  # far behind
    flagged = _behind_neighbours(view, pixels, positions)
    assert flagged[stray] and flagged[behind] and flagged.sum() == 2


def test_a_point_standing_out_towards_the_camera_is_a_hit():
    """The nose tip stands out of its 2D neighbours' points towards the camera by more than a stray's distance (2 cm
    on a held-out wide-open mouth): that is the surface, not a ray through an opening."""
    from core.landmarks import View, _behind_neighbours

    view = View(np.zeros((8, 8, 3), np.uint8), np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), 20.0)
    columns, rows = np.meshgrid(np.arange(20.0), np.arange(20.0))
    pixels = np.column_stack([columns.ravel(), rows.ravel()]) * 10.0
    positions = np.column_stack([columns.ravel() * 5.0, rows.ravel() * 5.0, np.full(400, 300.0)])
    tip, sunk = 210, 230
    positions[tip] += [3.0, 0.0, -25.0]  # 25 mm nearer the camera than its neighbours, 3 mm across
    positions[sunk] += [3.0, 0.0, 25.0]  # the same distance behind them: through an opening
    flagged = _behind_neighbours(view, pixels, positions)
    assert not flagged[tip] and flagged[sunk] and flagged.sum() == 1


def test_a_side_view_takes_a_point_only_where_it_sees_it_well():
    """A side view replaces the frontal view's point where it sees the surface more frontally by the margin, and
    never at a grazing angle, not even where the frontal view placed nothing (held-out seed 406: a mouth corner taken
    at cosine 0.03 landed 30 pixels off, on the cheek; left to its neighbours, it lies by MediaPipe's pixel)."""
    from core.landmarks import SIDE_VIEW_MARGIN, SIDE_VIEW_MIN_FACING, _replaces

    best = np.array([-np.inf, -np.inf, 0.5, 0.5, 0.2])
    side = np.array([0.03, 0.85, 0.5 + SIDE_VIEW_MARGIN / 2, 0.9, SIDE_VIEW_MIN_FACING - 0.01])
    assert _replaces(side, best, side=True).tolist() == [False, True, False, True, False]
    assert _replaces(side, best, side=False).all()  # the frontal view: wherever it sees better, grazing or not
