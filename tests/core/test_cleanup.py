"""Scan cleanup steps and pipelines on simulated raw scans and on the real scan."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.cleanup import (STEP_TYPES, boundary_holes, CleanupStep, CloseHoles, CropBox, CropPlane, CropSphere, Decimate,
                          IsotropicRemesh, KeepLargestPiece, Pipeline, PipelineError, RecomputeNormals,
                          RemoveDuplicates, RemoveSmallPieces, RemoveSpikes, RemoveUnreferencedVertices,
                          RepairNonManifold, TaubinSmooth, clean, default_pipeline, run_pipeline, step_parameters,
                          unique_rows)
from core.errors import MeshError
from core.io import read_mesh, to_millimetres, write_mesh
from core.mesh import Mesh
from core.meshstats import edge_face_counts, mesh_stats
from core.progress import Progress
from tests.core.raw_scans import FRAN, face_scan, textured

needs_fran = pytest.mark.skipif(not FRAN.is_file(), reason=f"real scan {FRAN} is not present")


@pytest.fixture(scope="module")
def raw() -> Mesh:
    return face_scan(small_holes=True, islands=3, spike=True, fin=True, noise_mm=0.2)


@pytest.fixture(scope="module")
def fran() -> Mesh:
    if not FRAN.is_file():
        pytest.skip(f"real scan {FRAN} is not present")
    return to_millimetres(read_mesh(FRAN), "m")


def _unchanged(mesh: Mesh, vertices: np.ndarray, faces: np.ndarray) -> None:
    np.testing.assert_array_equal(mesh.vertices, vertices)
    np.testing.assert_array_equal(mesh.faces, faces)


def test_removing_islands_leaves_one_piece(raw):
    vertices, faces = raw.vertices.copy(), raw.faces.copy()
    assert mesh_stats(raw).n_pieces == 4
    for step in (RemoveSmallPieces(min_diameter_mm=20.0), RemoveSmallPieces(min_diameter_mm=0, min_faces=100),
                 KeepLargestPiece()):
        cleaned = step.apply(raw)
        stats = mesh_stats(cleaned)
        assert stats.n_pieces == 1 and stats.n_unreferenced_vertices == 0
        assert cleaned.n_faces == raw.n_faces - 3 * 20
    _unchanged(raw, vertices, faces)


def test_closing_holes_leaves_eyes_mouth_and_outer_border():
    manifold = KeepLargestPiece().apply(face_scan(small_holes=True, islands=3, noise_mm=0.2))
    assert mesh_stats(manifold).n_boundary_loops == 4 + 3  # outer, eyes, mouth + three small holes
    for step in (CloseHoles(), CloseHoles(max_size_mm=20.0, max_hole_edges=20)):
        closed = step.apply(manifold)
        stats = mesh_stats(closed)
        assert stats.n_boundary_loops == 4
        assert stats.n_vertices == manifold.n_vertices  # hole filling adds faces only
        assert 0 < closed.n_faces - manifold.n_faces < 40
    sizes = sorted(hole.size_mm for hole in boundary_holes(manifold))
    assert 5.0 < sizes[2] < 10.0 < 25.0 < sizes[3]  # three small holes; eyes, mouth, border are larger
    assert mesh_stats(CloseHoles(max_size_mm=sizes[1] + 1e-6).apply(manifold)).n_boundary_loops == 5
    assert mesh_stats(CloseHoles(max_hole_edges=2).apply(manifold)).n_boundary_loops == 7  # too many edges
    everything = CloseHoles(max_size_mm=10_000).apply(manifold)
    assert mesh_stats(everything).n_boundary_loops < 4


def test_close_holes_on_a_non_manifold_mesh_says_what_to_do(raw):
    with pytest.raises(MeshError, match="close_holes.*repair_non_manifold"):
        CloseHoles().apply(raw)


def test_repair_non_manifold_removes_the_fin(raw):
    assert mesh_stats(raw).n_non_manifold_edges == 1
    repaired = RepairNonManifold().apply(raw)
    assert mesh_stats(repaired).n_non_manifold_edges == 0
    assert raw.n_faces - 2 <= repaired.n_faces < raw.n_faces


@pytest.mark.parametrize("target", [2000, 5000])
def test_decimation_hits_its_target_within_one_percent(raw, target):
    decimated = Decimate(target_faces=target).apply(KeepLargestPiece().apply(raw))
    assert abs(decimated.n_faces - target) <= 0.01 * target
    assert decimated.area() == pytest.approx(raw.area(), rel=0.05)


def test_decimation_of_the_real_scan_keeps_its_texture(fran):
    decimated = Decimate(target_faces=2000).apply(fran)
    assert abs(decimated.n_faces - 2000) <= 20
    assert decimated.uv is not None and np.array_equal(decimated.texture, fran.texture)
    assert 0 <= decimated.uv.min() and decimated.uv.max() <= 1
    unchanged = Decimate(target_faces=10_000).apply(fran)
    assert unchanged.n_faces == fran.n_faces


def test_crop_plane_removes_the_shoulders():
    scan = face_scan(shoulders=True)
    assert mesh_stats(scan).size_mm[0] > 370
    cropped = CropPlane(point=(0.0, -92.0, 0.0), normal=(0.0, 1.0, 0.0)).apply(scan)
    stats = mesh_stats(cropped)
    assert stats.size_mm[0] < 145 and stats.bbox_min[1] >= -92.0
    assert stats.n_pieces == 1
    assert cropped.n_faces == face_scan().n_faces


def test_crop_sphere_around_the_nose_tip_and_box():
    scan = face_scan(shoulders=True)
    sphere = CropSphere(radius_mm=60.0).apply(scan)
    distance = np.linalg.norm(sphere.vertices - [0.0, 0.0, 85.0], axis=1)
    assert distance.max() <= 60.0 + 4.0 and mesh_stats(sphere).size_mm[0] < 125
    box = CropBox(minimum=(-50, -50, -500), maximum=(50, 50, 500)).apply(scan)
    assert np.abs(box.vertices[:, :2]).max() <= 50
    with pytest.raises(MeshError, match="crop_box removed every face"):
        CropBox(minimum=(1000, 1000, 1000), maximum=(2000, 2000, 2000)).apply(scan)


def test_remove_duplicates_welds_a_triangle_soup_and_keeps_uv_seams_per_corner():
    face = textured(face_scan(spacing=4.0))
    soup = Mesh(face.vertices[face.faces].reshape(-1, 3), np.arange(3 * face.n_faces).reshape(-1, 3),
                uv=face.uv[face.faces].reshape(-1, 2))
    assert mesh_stats(Mesh(soup.vertices, soup.faces)).n_pieces == face.n_faces
    doubled = Mesh(soup.vertices, np.concatenate([soup.faces, soup.faces[:10, ::-1]]), uv=soup.uv)
    welded = RemoveDuplicates().apply(doubled)
    assert (welded.n_vertices, welded.n_faces) == (face.n_vertices, face.n_faces)
    assert mesh_stats(Mesh(welded.vertices, welded.faces)).n_pieces == 1
    seam_uv = soup.uv.copy()
    seam_uv[0] += 0.25  # corner 0 now has its own uv: one vertex still, the uv per corner
    kept = RemoveDuplicates().apply(Mesh(soup.vertices, soup.faces, uv=seam_uv))
    assert kept.n_vertices == face.n_vertices and kept.n_seam_corners == 1
    np.testing.assert_allclose(kept.wedge_uv[0, 0], seam_uv[0])
    np.testing.assert_allclose(kept.wedge_uv.reshape(-1, 2)[1:], seam_uv[1:])
    assert mesh_stats(kept).n_pieces == 1 and mesh_stats(kept).n_boundary_loops == 4


def test_remove_duplicates_without_uv_welds_through_pymeshlab_like_the_numpy_path():
    face = face_scan(spacing=4.0)
    soup = Mesh(face.vertices[face.faces].reshape(-1, 3), np.arange(3 * face.n_faces).reshape(-1, 3))
    doubled = Mesh(soup.vertices, np.concatenate([soup.faces, soup.faces[:10, ::-1], [[0, 0, 1]]]))
    step = RemoveDuplicates()
    assert step.runs_in_meshset(doubled) and not step.runs_in_meshset(textured(doubled))
    welded = step.apply(doubled)
    assert (welded.n_vertices, welded.n_faces) == (face.n_vertices, face.n_faces)
    assert mesh_stats(welded).n_pieces == 1
    by_numpy = step.apply(Mesh(doubled.vertices, doubled.faces, colors=np.full((doubled.n_vertices, 3), 9, np.uint8)))
    assert (by_numpy.n_vertices, by_numpy.n_faces) == (welded.n_vertices, welded.n_faces)
    np.testing.assert_allclose(np.sort(welded.vertices, axis=0), np.sort(by_numpy.vertices, axis=0))


def test_unique_rows_finds_exact_duplicates_in_first_order():
    table = np.array([[1.0, 2.0], [0.0, -0.0], [1.0, 2.0], [0.0, 0.0], [3.0, 1.0]])
    first, inverse = unique_rows(table)
    np.testing.assert_array_equal(first, [0, 1, 4])
    np.testing.assert_array_equal(inverse, [0, 1, 0, 1, 2])


def test_remove_unreferenced_vertices():
    face = face_scan(spacing=4.0)
    padded = Mesh(np.concatenate([face.vertices, [[500.0, 0, 0], [0, 500.0, 0]]]), face.faces)
    assert mesh_stats(padded).n_unreferenced_vertices == 2
    assert RemoveUnreferencedVertices().apply(padded).n_vertices == face.n_vertices


def _spike_height(mesh: Mesh) -> float:
    """Highest z within 3 mm (in x, y) of where face_scan(spike=True) puts its spike."""
    near = np.linalg.norm(mesh.vertices[:, :2] - [20.0, -20.0], axis=1) < 3.0
    return float(mesh.vertices[near, 2].max())


def test_remove_spikes_removes_the_spike_only():
    smooth = face_scan()
    assert RemoveSpikes().apply(smooth).n_vertices == smooth.n_vertices  # a smooth surface has no spikes
    spiky = face_scan(spike=True)
    cleaned = RemoveSpikes().apply(spiky)
    assert cleaned.n_vertices == spiky.n_vertices - 1
    assert _spike_height(cleaned) < _spike_height(smooth) + 0.5 < _spike_height(spiky) - 10
    assert mesh_stats(CloseHoles(max_hole_edges=10).apply(cleaned)).n_boundary_loops == 4


def test_taubin_smoothing_reduces_noise_without_shrinking():
    truth = face_scan()
    noisy = face_scan(noise_mm=0.4, seed=3)
    smoothed = TaubinSmooth(iterations=10).apply(noisy)
    error_before = np.abs(noisy.vertices[:, 2] - truth.vertices[:, 2]).mean()
    error_after = np.abs(smoothed.vertices[:, 2] - truth.vertices[:, 2]).mean()
    assert error_after < 0.7 * error_before
    assert smoothed.area() == pytest.approx(truth.area(), rel=0.02)


def test_isotropic_remeshing_reaches_the_edge_length():
    remeshed = IsotropicRemesh(target_edge_mm=3.0, iterations=5).apply(face_scan())
    edges, _ = edge_face_counts(np.asarray(remeshed.faces), remeshed.n_vertices)
    lengths = np.linalg.norm(remeshed.vertices[edges[:, 0]] - remeshed.vertices[edges[:, 1]], axis=1)
    assert np.median(lengths) == pytest.approx(3.0, rel=0.2)
    assert remeshed.area() == pytest.approx(face_scan().area(), rel=0.02)


def test_recompute_normals_makes_the_winding_coherent():
    face = face_scan(spacing=4.0)
    faces = face.faces.copy()
    faces[::3] = faces[::3, ::-1]
    fixed = RecomputeNormals().apply(Mesh(face.vertices, faces))
    normals = fixed.face_normals()
    assert (normals[:, 2] > 0).mean() > 0.97  # all faces like the majority (towards +z, the viewer)
    assert fixed.n_faces == face.n_faces


def test_default_pipeline_on_a_raw_scan(raw):
    vertices, faces = raw.vertices.copy(), raw.faces.copy()
    cleaned = clean(raw)
    stats = mesh_stats(cleaned)
    assert stats.n_pieces == 1 and stats.n_non_manifold_edges == 0 and stats.n_unreferenced_vertices == 0
    assert stats.n_boundary_loops == 4
    assert _spike_height(cleaned) < _spike_height(face_scan()) + 1.0  # the spike is gone
    _unchanged(raw, vertices, faces)


def test_default_pipeline_on_the_real_scan_keeps_texture_and_colour(fran):
    colored = Mesh(fran.vertices, fran.faces, uv=fran.uv, texture=fran.texture,
                   colors=np.full((fran.n_vertices, 3), 77, np.uint8))
    cleaned = clean(colored)
    stats = mesh_stats(cleaned)
    assert stats.n_pieces == 1 and stats.n_boundary_loops == 1
    assert cleaned.uv is not None and np.array_equal(cleaned.texture, fran.texture)
    np.testing.assert_array_equal(cleaned.colors, 77)
    assert cleaned.area() == pytest.approx(fran.area(), rel=0.03)


def test_pipeline_runs_as_a_generator_with_progress_and_can_be_cancelled(raw):
    pipeline = default_pipeline()
    job = run_pipeline(raw, pipeline)
    reports = []
    while True:
        try:
            reports.append(next(job))
        except StopIteration as stop:
            result = stop.value
            break
    assert len(reports) == len(pipeline.steps) + 1 and all(isinstance(r, Progress) for r in reports)
    assert [r.fraction for r in reports] == sorted(r.fraction for r in reports) and reports[-1].fraction == 1.0
    assert pipeline.steps[1].label in reports[1].message
    # the same steps one by one give the same mesh as the batched pymeshlab run
    one_by_one = raw
    for step in pipeline.steps:
        one_by_one = step.apply(one_by_one)
    np.testing.assert_allclose(one_by_one.vertices, result.vertices, atol=1e-9)
    job = run_pipeline(raw, pipeline)
    next(job), next(job)
    job.close()  # cancelling between steps


def test_pipeline_json_round_trip(tmp_path):
    pipeline = Pipeline((RemoveDuplicates(), CropSphere(radius_mm=90.0), CropPlane(point=(0, -80, 0), normal=(0, 1, 0)),
                         Decimate(target_faces=5000), CloseHoles(max_hole_edges=50), RecomputeNormals()))
    path = pipeline.save(tmp_path / "pipeline.json")
    assert Pipeline.load(path) == pipeline
    spec = json.loads(path.read_text())
    assert spec["steps"][1] == {"step": "crop_sphere", "radius_mm": 90.0, "center": None}
    assert Pipeline.from_json(default_pipeline().to_json()) == default_pipeline()


@pytest.mark.parametrize("spec, message", [
    ({"format": "other"}, "not an Omote cleanup pipeline"),
    ({"format": "omote-cleanup-pipeline", "version": 9, "steps": []}, "version 9"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": {}}, "'steps' must be a list"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "melt"}]}, "step 1 'melt' is not"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "decimate", "faces": 9}]},
     r"unknown parameters \['faces'\]"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "decimate", "target_faces": 5}]},
     "below the minimum 100"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "decimate", "target_faces": 1.5e3 + 0.5}]},
     "whole number"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "close_holes", "refine": "yes"}]},
     "true or false"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "crop_plane", "normal": [0, 0]}]},
     "three finite numbers"),
    ({"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "crop_plane", "normal": [0, 0, 0]}]},
     "must not be zero"),
    ({"format": "omote-cleanup-pipeline", "version": 1,
      "steps": [{"step": "repair_non_manifold", "edge_method": "glue"}]}, "must be one of"),
])
def test_bad_pipelines_give_clear_errors(tmp_path, spec, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(PipelineError, match=message):
        Pipeline.load(path)


def test_unreadable_pipeline_files(tmp_path):
    with pytest.raises(PipelineError, match="no such pipeline file"):
        Pipeline.load(tmp_path / "absent.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(PipelineError, match="broken.json: not a readable pipeline file"):
        Pipeline.load(tmp_path / "broken.json")


def test_every_step_describes_its_parameters_for_a_gui():
    assert len(STEP_TYPES) == 15
    for kind, step_type in STEP_TYPES.items():
        assert issubclass(step_type, CleanupStep) and step_type.kind == kind
        assert step_type.label and step_type.description
        step_type()  # the defaults are valid
        for info in step_parameters(step_type):
            assert info.label and info.label != info.name
            if info.type in (int, float):
                assert info.minimum is not None and info.maximum is not None and info.minimum <= info.default <= info.maximum
    decimate = {info.name: info for info in step_parameters(Decimate)}
    assert decimate["target_faces"].unit == "faces" and decimate["target_faces"].type is int


def test_clean_command_prints_statistics_and_writes_the_result(tmp_path, raw, capsys):
    from core.cli import main

    write_mesh(tmp_path / "raw.ply", raw)
    assert main(["clean", str(tmp_path / "raw.ply"), "--out", str(tmp_path / "clean.obj")]) == 0
    output = capsys.readouterr().out
    assert "pieces" in output and "boundary loops" in output and "after" in output
    assert mesh_stats(read_mesh(tmp_path / "clean.obj")).n_pieces == 1
    Pipeline((KeepLargestPiece(), Decimate(target_faces=3000))).save(tmp_path / "p.json")
    assert main(["clean", str(tmp_path / "raw.ply"), "--pipeline", str(tmp_path / "p.json"),
                 "--out", str(tmp_path / "small.ply")]) == 0
    assert abs(read_mesh(tmp_path / "small.ply").n_faces - 3000) <= 30
    assert main(["clean", str(tmp_path / "raw.ply"), "--write-default-pipeline", str(tmp_path / "d.json")]) == 0
    assert Pipeline.load(tmp_path / "d.json") == default_pipeline()


def test_clean_command_converts_units_and_reports_bad_files(tmp_path, raw, capsys):
    from core.cli import main

    write_mesh(tmp_path / "raw_m.ply", raw.with_vertices(raw.vertices / 1000))
    assert main(["clean", str(tmp_path / "raw_m.ply"), "--out", str(tmp_path / "clean.ply")]) == 0
    assert "unit: m" in capsys.readouterr().out
    assert mesh_stats(read_mesh(tmp_path / "clean.ply")).size_mm[1] > 150  # written in millimetres
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\n")
    assert main(["clean", str(tmp_path / "bad.ply"), "--out", str(tmp_path / "x.ply")]) == 2
    assert "bad.ply" in capsys.readouterr().err
    assert main(["clean", str(tmp_path / "raw_m.ply"), "--pipeline", str(tmp_path / "none.json"),
                 "--out", str(tmp_path / "x.ply")]) == 2


def test_mesh_info_command_shows_statistics_and_unit_guess(tmp_path, raw, capsys):
    from core.cli import main

    write_mesh(tmp_path / "raw.ply", raw.with_vertices(raw.vertices / 10))
    assert main(["mesh", "info", str(tmp_path / "raw.ply")]) == 0
    output = capsys.readouterr().out
    assert "unit: cm" in output and "pieces" in output and "4" in output
    assert main(["mesh", "info", str(tmp_path / "raw.ply"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["unit_guess"]["unit"] == "cm" and info["stats_mm"]["n_pieces"] == 4
    assert info["stats_mm"]["size_mm"][1] == pytest.approx(mesh_stats(raw).size_mm[1])


# -- simulated raw scans from core.synth.scan ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_scan():
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    return synthesize_scan(template.vertices, template, seed=1, unit="mm", options=ScanOptions(target_vertices=20000))


def _in_template_frame(simulated) -> tuple[Mesh, dict]:
    """The scan and its landmarks mapped back to the template frame (mm): y up, z out of the face."""
    from core.io import transform_mesh

    back = np.linalg.inv(simulated.pose)
    landmarks = {k: back[:3, :3] @ v + back[:3, 3] for k, v in simulated.landmarks.items()}
    return transform_mesh(simulated.mesh, back), landmarks


def test_synthetic_scan_islands_are_removed(synth_scan):
    from core.meshstats import face_components

    raw = synth_scan.mesh
    n_pieces, label = face_components(np.asarray(raw.faces), raw.n_vertices)
    diagonals = np.array([np.linalg.norm(np.ptp(raw.vertices[np.unique(raw.faces[label == k])], axis=0))
                          for k in range(n_pieces)])
    n_islands = int((diagonals < 40.0).sum())
    assert n_islands >= 2  # the scanner adds 2-5 stray islands, the sheets, neck, shoulders and hair are larger
    cleaned = RemoveSmallPieces().apply(raw)
    assert mesh_stats(cleaned).n_pieces == n_pieces - n_islands
    assert mesh_stats(KeepLargestPiece().apply(raw)).n_pieces == 1


def test_synthetic_scan_crop_removes_the_shoulders(synth_scan):
    scan, landmarks = _in_template_frame(synth_scan)
    chin = landmarks["chin"]
    assert mesh_stats(scan).size_mm[0] > 250  # shoulders
    cropped = CropPlane(point=tuple(chin - [0.0, 5.0, 0.0]), normal=(0.0, 1.0, 0.0)).apply(scan)
    stats = mesh_stats(cropped)
    assert stats.bbox_min[1] >= chin[1] - 5.0 - 1e-9
    assert stats.size_mm[0] < 200
    sphere = CropSphere(radius_mm=100.0, center=tuple(landmarks["nose_tip"])).apply(scan)
    assert mesh_stats(sphere).size_mm[0] < 200 and mesh_stats(sphere).size_mm[1] <= 200.0 + 1e-9


def test_synthetic_scan_default_cleanup_closes_the_spike_holes(synth_scan):
    raw = synth_scan.mesh
    spikes_removed = RemoveSpikes().apply(raw)
    assert raw.n_vertices - spikes_removed.n_vertices >= 200  # most of the 300 thrown samples
    cleaned = clean(raw)
    stats, before = mesh_stats(cleaned), mesh_stats(raw)
    assert stats.n_boundary_loops <= before.n_boundary_loops  # spike holes closed again, large openings stay
    assert stats.n_non_manifold_edges == 0 and stats.n_unreferenced_vertices == 0
    assert abs(Decimate(target_faces=10_000).apply(cleaned).n_faces - 10_000) <= 100


def test_default_pipeline_cleans_a_simulated_scan_whose_spike_holes_touch():
    """Seed 3 leaves two spike holes sharing a vertex: the repair must come after remove_spikes, or
    recompute_normals refuses the non-manifold mesh; small pieces after it, or the fragments spikes leave stay."""
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=3,
                           options=ScanOptions(target_vertices=40_000, max_rotation_deg=0.0, max_translation_mm=0.0))
    kinds = [step.kind for step in default_pipeline().steps]
    assert kinds.index("remove_spikes") < kinds.index("remove_small_pieces") < kinds.index("repair_non_manifold")
    stats = mesh_stats(clean(scan.mesh))
    assert stats.n_non_manifold_edges == 0
    assert stats.n_pieces < mesh_stats(scan.mesh).n_pieces  # islands gone, no fragments left by the spikes
