"""Fit QA (core.fit_quality): the skin a fit covers, the left-out scan points by reason, folds and collapsed
triangles, the openings, the verdict; closed mouths (FitOptions.closed_openings) fitted closed."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from core.alignment import SurfaceIndex
from core.fit_quality import (
    EXCLUSION_REASONS, MEASURED, QaThresholds, opening_gaps, opening_rims, scan_distances, triangle_quality, verdict,
)
from core.fitting import FitOptions, FittingError, fit, fit_report
from core.io import read_mesh
from core.mesh import Mesh, vertex_normals
from core.progress import Progress, TextProgress
from core.synth import face, generate
from core.synth.scan import ScanOptions, synthesize_scan
from core.template import Template, load_template


@pytest.fixture(scope="module")
def template():
    return load_template()


def perfect_annotation(scan, template, lines=None):
    names = template.feature_lines if lines is None else lines
    return ({name: scan.landmarks[name] for name in template.landmarks},
            {name: scan.truth_vertices[template.feature_lines[name].vertex_array()] for name in names})


def closed_mouth(template: Template, vertices: np.ndarray) -> np.ndarray:
    """A copy of a face with its lips together: each mouth rim vertex moved to the other rim (repeated halving)."""
    closed = vertices.copy()
    ids, a, b, w = opening_rims(template, "mouth").pairs()
    for _ in range(30):
        closed[ids] = 0.5 * (closed[ids] + (1 - w)[:, None] * closed[a] + w[:, None] * closed[b])
    return closed


@pytest.fixture(scope="module")
def closed_mouth_scan(template):
    """A clean simulated scan of a neutral face whose lips are together: its surface spans the mouth (the
    template's mouth hole is filled with the strip core.fit_quality spans it with)."""
    identity = face.sample_identity(np.random.default_rng(9), "female", "white")
    truth = closed_mouth(template, generate.generate_face(identity, "neutral"))
    spanned = Template(template.name, template.vertices,
                       np.concatenate([template.faces, opening_rims(template, "mouth").fill_faces()]),
                       template.feature_lines, template.landmarks, template.regions, template.symmetry)
    return synthesize_scan(truth, spanned, seed=9, unit="mm", clean=True, options=ScanOptions(target_vertices=40_000))


@pytest.fixture(scope="module")
def good_fit(template, closed_mouth_scan):
    landmarks, lines = perfect_annotation(closed_mouth_scan, template)
    return fit(closed_mouth_scan.mesh, template, landmarks, lines, FitOptions(closed_openings=("mouth",)))


def test_opening_rims_pair_the_upper_and_lower_rims(template):
    for name in ("mouth", "eye_left", "eye_right"):
        rims = opening_rims(template, name)
        loop = set(template.feature_lines[name].vertices)
        assert set(rims.upper) | set(rims.lower) == loop and rims.upper[0] == rims.lower[0]
        assert rims.upper[-1] == rims.lower[-1]  # the two corners are shared
        assert template.vertices[rims.upper, 1].mean() > template.vertices[rims.lower, 1].mean()
        ids, a, b, w = rims.pairs()
        assert len(ids) == len(loop) - 2 and ((w >= 0) & (w <= 1)).all()
        assert len(rims.fill_faces()) == len(loop) - 2  # a strip: one triangle per rim edge but the first two
    gaps = opening_gaps(template, template.vertices)
    assert 1.0 < gaps["mouth"].mean() < 2.0 and 6.0 < gaps["eye_left"].mean() < 7.5  # the template: lips 1.5 mm apart
    quality = triangle_quality(template, template.vertices)
    assert quality["flipped_triangles"] == quality["degenerate_triangles"] == 0
    assert abs(quality["max_stretch"] - 1.0) < 1e-9


def test_a_good_fit_passes_and_a_folded_one_fails(template, good_fit, closed_mouth_scan):
    report = good_fit.report
    qa = report["qa"]
    assert qa["verdict"] == "pass" and qa["reasons"] == []
    assert qa["degenerate_triangles"] == 0 and qa["flipped_triangles"] <= 2  # measured 2, on the chin
    assert report["surface_distance_mean_mm"] < 0.05 and report["fit_to_scan_p95_mm"] < 0.1
    assert set(report["surface_points_excluded"]) == set(EXCLUSION_REASONS)
    assert report["surface_points_measured"] + sum(report["surface_points_excluded"].values()) == \
        report["surface_points_sampled"] <= report["surface_points_total"]
    # fold the nose: mirror its vertices through a plane in front of the face
    to_scan = np.linalg.inv(good_fit.scan_to_template)
    scan_vertices = closed_mouth_scan.mesh.vertices @ good_fit.scan_to_template[:3, :3].T + \
        good_fit.scan_to_template[:3, 3]
    folded = good_fit.vertices.copy()
    nose = np.linalg.norm(template.vertices[:, :2] - template.vertices[template.landmarks["nose_tip"], :2],
                          axis=1) < 15
    folded[nose, 2] = 2 * (folded[nose, 2].min()) - folded[nose, 2]
    before = folded.copy()
    bad = fit_report(template, folded, scan_vertices, closed_mouth_scan.mesh.faces, {}, {})
    assert np.array_equal(folded, before) and to_scan.shape == (4, 4)
    assert bad["qa"]["verdict"] == "fail" and bad["qa"]["flipped_triangles"] > 100
    assert any("flipped" in reason for reason in bad["qa"]["reasons"])


def test_shuffled_landmarks_fail(template, closed_mouth_scan):
    landmarks, lines = perfect_annotation(closed_mouth_scan, template)
    names = list(landmarks)
    order = np.random.default_rng(0).permutation(len(names))
    shuffled = {name: landmarks[names[k]] for name, k in zip(names, order)}
    result = fit(closed_mouth_scan.mesh, template, shuffled, lines)
    qa = result.report["qa"]
    assert qa["verdict"] == "fail" and qa["flipped_triangles"] > 1000  # measured 11,531 on a raw scan
    assert result.report["surface_points_excluded"]["beyond_gate"] > 0


def test_closed_mouth_fits_closed(template, closed_mouth_scan, good_fit):
    """Lips together on the scan, no mouth line annotated (so nothing but the closure brings the template's
    1.5 mm apart rims together): closed, the rims meet within 0.5 mm without a fold at the mouth; open (not marked
    closed), they stay apart and the QA sees skin across the slot."""
    landmarks, lines = perfect_annotation(closed_mouth_scan, template,
                                          [n for n in template.feature_lines if n != "mouth"])
    options = dict(required_lines=())
    results = {closed: fit(closed_mouth_scan.mesh, template, landmarks, lines,
                           FitOptions(closed_openings=closed, **options)) for closed in ((), ("mouth",))}
    lips = set(template.region("lips").tolist())
    for closed, result in results.items():
        qa = result.report["qa"]
        gap = opening_gaps(template, result.vertices)["mouth"]
        folded_lips = [f for f in qa["flipped_ids"] if set(template.faces[f].tolist()) & lips]
        assert not folded_lips and qa["degenerate_triangles"] == 0
        if closed:
            assert gap.max() < 0.5 and qa["openings"]["mouth"]["closed"]  # measured 0.012 mm
            assert result.report["closed_openings"] == ["mouth"] and qa["verdict"] == "pass"
        else:
            assert gap.max() > 1.0 and qa["openings"]["mouth"]["scan_across"] > 0.5  # measured 1.58 mm, 0.73
    assert opening_gaps(template, good_fit.vertices)["mouth"].max() < 0.5  # with the mouth line too
    with pytest.raises(FittingError, match="closed openings must be among"):
        FitOptions(closed_openings=("nose",))


def test_points_under_an_open_slot_are_counted_not_measured(template, closed_mouth_scan, good_fit):
    """The issue's fran_cut observation: a fit with an open mouth over closed lips. The scan points on the lips
    between the fit's rims find their closest point on the span, are left out as inside_opening, and the surface
    distance stays that of the skin the fit covers; the open slot over skin fails the fit."""
    transform = good_fit.scan_to_template
    scan_vertices = closed_mouth_scan.mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    opened = good_fit.vertices.copy()
    rims = opening_rims(template, "mouth")
    lift = np.r_[0.0, np.sin(np.linspace(0, np.pi, len(rims.upper)))[1:-1], 0.0] * 4.0
    opened[rims.upper, 1] += lift
    opened[rims.lower, 1] -= np.interp(rims.lower_t, rims.upper_t, lift)
    normals = vertex_normals(scan_vertices, closed_mouth_scan.mesh.faces)
    distances, reasons = scan_distances(template, opened, scan_vertices, normals=normals)
    inside = reasons == EXCLUSION_REASONS.index("inside_opening") + 1
    _, _, _, unspanned = SurfaceIndex(Mesh(opened, template.faces)).query(scan_vertices[inside])
    assert inside.sum() > 100 and unspanned.max() > 1.0  # to the fit alone: what they would add to the mean
    report = fit_report(template, opened, scan_vertices, closed_mouth_scan.mesh.faces, {}, {})
    assert report["surface_distance_mean_mm"] < 0.1 and report["surface_points_excluded"]["inside_opening"] > 100
    assert report["qa"]["verdict"] == "fail" and any("mouth open" in r for r in report["qa"]["reasons"])
    assert (reasons == MEASURED).sum() == report["surface_points_measured"]  # the report's rules, every vertex


def test_a_surface_behind_the_face_is_left_out_as_facing_away(template, closed_mouth_scan, good_fit):
    """A scan closed behind the face (a thin shell: the skin and, 3 mm behind it, the same surface wound the other
    way) puts points behind the fit inside its face region, off its rims: without the facing test they are measured
    (mean 1.5 mm for a fit 0.02 mm from the skin), with it they are counted as facing_away."""
    transform = good_fit.scan_to_template
    skin = closed_mouth_scan.mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    normals = vertex_normals(skin, closed_mouth_scan.mesh.faces)
    normals *= np.sign(np.median(normals[:, 2]))  # outward (+z, the template's front)
    faces = closed_mouth_scan.mesh.faces
    shell = np.concatenate([skin, skin - 3.0 * normals])
    shell_faces = np.concatenate([faces, faces[:, ::-1] + len(skin)])
    outward = np.concatenate([normals, -normals])
    distances, reasons = scan_distances(template, good_fit.vertices, shell, normals=outward)
    back = np.arange(len(shell)) >= len(skin)
    facing_away = EXCLUSION_REASONS.index("facing_away") + 1
    assert (reasons[back] == facing_away).mean() > 0.9 and (reasons[~back] == facing_away).mean() < 0.01
    assert distances[reasons == MEASURED].mean() < 0.05
    unchecked, reasons_unchecked = scan_distances(template, good_fit.vertices, shell)
    assert unchecked[reasons_unchecked == MEASURED].mean() > 1.0  # what the report said before
    report = fit_report(template, good_fit.vertices, shell, shell_faces, {}, {})
    assert report["surface_distance_mean_mm"] < 0.05 and report["surface_points_excluded"]["facing_away"] > \
        0.4 * report["surface_points_sampled"]


def test_verdict_thresholds():
    measures = {"flipped_triangles": 0, "degenerate_triangles": 0, "stretch_p99": 1.2, "max_stretch": 9.0,
                "surface_distance_p95_mm": 0.3, "fit_to_scan_p95_mm": 0.0, "surface_points_measured": 900,
                "surface_points_sampled": 1000, "openings": {}}
    assert verdict(measures, {"nose_tip": 0.5}) == ("pass", [])
    grade, reasons = verdict({**measures, "flipped_triangles": 12}, {})
    assert grade == "check" and "12 flipped" in reasons[0]
    assert verdict({**measures, "flipped_triangles": 340}, {})[0] == "fail"
    assert verdict({**measures, "surface_distance_p95_mm": float("nan"), "surface_points_measured": 0}, {})[0] == "fail"
    assert verdict(measures, {"chin": 9.0})[0] == "fail"
    assert verdict({**measures, "flipped_triangles": 12}, {}, QaThresholds(check_flipped=20))[0] == "pass"
    closed = {"closed": True, "gap_mean_mm": 0.4, "gap_max_mm": 0.8, "scan_across": 0.0}
    assert verdict({**measures, "openings": {"mouth": closed}}, {})[0] == "fail"
    lids = {"closed": False, "gap_mean_mm": 7.0, "gap_max_mm": 10.0, "scan_across": 1.0}
    grade, reasons = verdict({**measures, "openings": {"eye_left": lids}}, {})
    assert grade == "check" and "closed lids?" in reasons[0]


FRAN_CUT = Path(__file__).resolve().parents[3] / "shared" / "data" / "scans" / "fran_cut.vtk"
HAND_LANDMARKS = Path(__file__).resolve().parents[1] / "data" / "real_scan_hand_landmarks.json"


def _subdivided(mesh: Mesh) -> Mesh:
    """Each triangle split into four at its edge midpoints (the same surface, 4x the vertices)."""
    vertices, faces = mesh.vertices, mesh.faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    keys, inverse = np.unique(edges[:, 0] * len(vertices) + edges[:, 1], return_inverse=True)
    middle = len(vertices) + inverse.reshape(3, -1).T
    a, b, c = faces.T
    ab, bc, ca = middle.T
    return Mesh(np.concatenate([vertices, (vertices[keys // len(vertices)] + vertices[keys % len(vertices)]) / 2]),
                np.concatenate([np.stack(corners, axis=1) for corners in
                                ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]))


@pytest.mark.skipif(not FRAN_CUT.is_file(), reason=f"{FRAN_CUT} (VTK example data, ../shared) is absent")
def test_fran_cut_surface_distance_is_the_visible_skin(template):
    """fran_cut (closed mouth and eyes), subdivided twice (34k vertices, the same surface, like the dense scan of
    the issue) and fitted from the hand landmarks: the surface distance is the visible skin's (0.13 mm), the
    points over the fit's open eyes are counted as inside_opening, and the QA asks whether the lids are closed."""
    from core.annotation import curves
    from core.assist import propose

    scan = read_mesh(FRAN_CUT)
    spec = json.loads(HAND_LANDMARKS.read_text())
    proposal = propose(scan, template, {name: np.array(p) for name, p in spec["landmarks"].items()})
    landmarks = {name: point.position for name, point in proposal.landmarks.items()}
    lines = curves(scan, proposal, template)
    dense = _subdivided(_subdivided(scan))
    report = fit(dense, template, landmarks, lines).report
    qa = report["qa"]
    assert report["surface_distance_mean_mm"] < 0.2 and report["surface_distance_p95_mm"] < 0.5  # 0.13 / 0.35
    excluded = report["surface_points_excluded"]
    assert excluded["inside_opening"] > 300 and excluded["outside_face_region"] > 1000  # measured 615, 4,415
    assert report["surface_points_measured"] > 0.75 * report["surface_points_sampled"]
    for eye in ("eye_left", "eye_right"):
        assert qa["openings"][eye]["scan_across"] > 0.9 and qa["openings"][eye]["gap_mean_mm"] > 5
        assert any(reason.startswith(eye.replace("_", " ") + " open") for reason in qa["reasons"])
    assert qa["verdict"] != "pass"


def test_text_progress_on_a_pipe_and_on_a_terminal():
    class Clock:
        now = 0.0

        def __call__(self):
            return self.now

    pipe = io.StringIO()
    progress = TextProgress(pipe, interval=2.0, delay=1.0, lines=True)
    clock = progress._clock = Clock()
    progress._start = 0.0
    for t, message in ((0.5, "aligning"), (1.2, "warping"), (1.3, "non-rigid ICP: stiffness 50"),
                       (1.4, "non-rigid ICP: stiffness 20"), (3.5, "non-rigid ICP: stiffness 5")):
        clock.now = t
        progress(Progress(t / 4, message))
    progress.close()
    assert [line.strip() for line in pipe.getvalue().splitlines()] == [
        "30.0%  warping", "32.5%  non-rigid ICP: stiffness 50", "87.5%  non-rigid ICP: stiffness 5"]
    quiet = io.StringIO()  # a pipe by default: nothing but the error line a failing command prints
    progress = TextProgress(quiet, lines=False)
    progress(Progress(0.5, "fitting"))
    assert quiet.getvalue() == ""

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    terminal = Terminal()
    progress = TextProgress(terminal)
    progress(Progress(0.5, "fitting"))
    progress.close()
    assert terminal.getvalue().startswith("\r 50.0%  fitting") and terminal.getvalue().endswith("\r")
    assert "\n" not in terminal.getvalue()


def test_zero_click_closed_mouth_fits_closed(template, closed_mouth_scan, tmp_path, capsys):
    """The user's path on a scan with the lips together: `omote annotate SCAN` (no landmarks) finds the mouth
    closed, then `omote fit` closes the template's mouth: rims within 0.5 mm, no fold at the lips."""
    from core.cli import main
    from core.io import write_mesh

    path = write_mesh(tmp_path / "closed.ply", closed_mouth_scan.mesh)
    assert main(["annotate", str(path), "--out", str(tmp_path / "a.json")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "mouth" in summary["closed_openings"]
    assert "mouth" in json.loads((tmp_path / "a.json").read_text())["closed_openings"]
    assert main(["fit", str(path), "--annotations", str(tmp_path / "a.json"), "--out", str(tmp_path / "f.ply"),
                 "--report", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert "mouth" in report["closed_openings"] and report["qa"]["openings"]["mouth"]["gap_max_mm"] < 0.5
    lips = set(template.region("lips").tolist())
    assert not [f for f in report["qa"]["flipped_ids"] if set(template.faces[f].tolist()) & lips]
    assert report["qa"]["verdict"] != "fail"


def test_zero_click_statue_with_closed_eyes_and_mouth(template, tmp_path, capsys):
    """A statue's face (another identity, uniform grey, no texture): eyes carved closed and lips together, so the
    surface spans all three openings. `omote annotate` (zero clicks) finds the face and all three closed, in mm;
    `omote fit` closes them (rims within 0.5 mm) and folds no triangle of the face region (measured: 0 flipped,
    0 degenerate)."""
    from core.cli import main
    from core.io import write_mesh

    identity = face.sample_identity(np.random.default_rng(11), "male", "asian")
    truth = closed_mouth(template, generate.generate_face(identity, "neutral"))
    fills = [opening_rims(template, name).fill_faces() for name in ("mouth", "eye_left", "eye_right")]
    for name in ("eye_left", "eye_right"):  # lids together, as the lips
        ids, a, b, w = opening_rims(template, name).pairs()
        for _ in range(30):
            truth[ids] = 0.5 * (truth[ids] + (1 - w)[:, None] * truth[a] + w[:, None] * truth[b])
    spanned = Template(template.name, template.vertices, np.concatenate([template.faces, *fills]),
                       template.feature_lines, template.landmarks, template.regions, template.symmetry)
    statue = synthesize_scan(truth, spanned, seed=11, unit="mm", clean=True, options=ScanOptions(target_vertices=40_000))
    path = write_mesh(tmp_path / "statue.ply", statue.mesh)
    assert main(["annotate", str(path), "--out", str(tmp_path / "a.json")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary["closed_openings"]) == {"mouth", "eye_left", "eye_right"}
    assert summary["unit_from_face"] == "mm"
    assert main(["fit", str(path), "--annotations", str(tmp_path / "a.json"), "--out", str(tmp_path / "f.ply"),
                 "--report", str(tmp_path / "r.json")]) == 0
    qa = json.loads((tmp_path / "r.json").read_text())["qa"]
    assert all(qa["openings"][name]["gap_max_mm"] < 0.5 for name in ("mouth", "eye_left", "eye_right"))
    assert qa["flipped_triangles"] == 0 and qa["degenerate_triangles"] == 0, qa["reasons"]
    assert qa["verdict"] != "fail", qa["reasons"]
