"""Cleanup that never damages a good scan: texture seams, holes that are features, honest change statistics.

Meshes: the default template cut along a uv seam and textured (tests/core/seamed.py), the ICT-FaceKit head (its own
seams; ../shared/data/ict-facekit), the real scan (../shared/data/scans/fran_cut.vtk) and simulated raw scans.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.alignment import closest_points_on_mesh
from core.cleanup import (CloseHoles, CropToHead, Pipeline, RecomputeNormals, RemoveDuplicates, RemoveSpikes,
                          TaubinSmooth, Decimate, KeepLargestPiece, boundary_holes, clean, default_pipeline)
from core.cleanup_changes import format_changes, measure_change, run_pipeline_measured
from core.errors import MeshError
from core.io import read_mesh, to_millimetres, write_mesh
from core.mesh import Mesh, weld_seams
from core.meshstats import mesh_stats
from core.progress import run
from tests.conftest import ict_dir
from tests.core.raw_scans import FRAN, face_scan
from tests.core.seamed import seam_split, seamed_template_mesh

ICT_NEUTRAL = ict_dir() / "FaceXModel" / "generic_neutral_mesh.obj"
ICT_HEAD_VERTICES = 11248  # ICT-FaceKit's face, head and neck: its vertices 0..11247
MEAN_LIMIT_MM, MAX_LIMIT_MM = 0.05, 0.5  # the limit for a clean scan


@pytest.fixture(scope="module")
def seamed() -> Mesh:
    return seamed_template_mesh()


@pytest.fixture(scope="module")
def ict_head(tmp_path_factory) -> Mesh:
    """The ICT-FaceKit head written as an OBJ (with its seams) and read back, in mm."""
    if not ICT_NEUTRAL.is_file():
        pytest.skip(f"ICT-FaceKit data not found at {ICT_NEUTRAL} (set OMOTE_ICT_DIR)")
    full = read_mesh(ICT_NEUTRAL, weld=False)
    keep = (full.faces < ICT_HEAD_VERTICES).all(axis=1)
    head = Mesh(full.vertices[:ICT_HEAD_VERTICES], full.faces[keep], wedge_uv=full.wedge_uv[keep])
    path = tmp_path_factory.mktemp("ict") / "ict_head.obj"
    write_mesh(path, head)
    return to_millimetres(read_mesh(path), "cm")


@pytest.fixture(scope="module")
def fran() -> Mesh:
    if not FRAN.is_file():
        pytest.skip(f"real scan {FRAN} is not present")
    return to_millimetres(read_mesh(FRAN), "m")


def _texture_at(mesh: Mesh, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(k, 3) float colour of the texture at surface points (nearest texel)."""
    uv = np.einsum("ij,ijk->ik", bary, mesh.corner_uv[face_ids])
    h, w = mesh.texture.shape[:2]
    col = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    row = np.clip(((1.0 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return mesh.texture[row, col, :3].astype(np.float64)


def _seam_faces(mesh: Mesh) -> np.ndarray:
    return np.flatnonzero((np.abs(mesh.wedge_uv - mesh.uv[mesh.faces]).max(axis=2) > 1e-6).any(axis=1))


def _texture_difference(before: Mesh, after: Mesh, n: int = 4000, faces: np.ndarray | None = None) -> float:
    """Mean colour difference (0..255) between `before` and `after` at the same surface points (on `faces` of
    `before`, all when None): what a render of each shows there."""
    rng = np.random.default_rng(0)
    face_ids = rng.choice(np.arange(before.n_faces) if faces is None else faces, n)
    bary = rng.dirichlet(np.ones(3), n)
    points = np.einsum("ij,ijk->ik", bary, before.vertices[before.faces[face_ids]])
    _, after_faces, after_bary, _ = closest_points_on_mesh(after, points)
    return float(np.abs(_texture_at(before, face_ids, bary) - _texture_at(after, after_faces, after_bary)).mean())


def _assert_unharmed(before: Mesh, after: Mesh) -> None:
    stats_before, stats_after = mesh_stats(before), mesh_stats(after)
    assert stats_after.n_pieces == 1 == stats_before.n_pieces
    assert stats_after.n_boundary_loops == stats_before.n_boundary_loops  # no hole added, no opening closed
    assert stats_after.n_non_manifold_edges == 0
    change = measure_change(before, after)
    assert change.mean_displacement_mm < MEAN_LIMIT_MM and change.max_displacement_mm < MAX_LIMIT_MM
    assert change.area_removed_mm2 < 1.0 and change.area_added_mm2 < 1.0
    assert after.area() == pytest.approx(before.area(), rel=1e-6)
    if before.texture is not None:
        assert after.corner_uv is not None and np.array_equal(after.texture, before.texture)
        assert _texture_difference(before, after) < 1.0
        if before.n_seam_corners:
            assert _texture_difference(before, after, faces=_seam_faces(before)) < 1.0


# -- reading and writing seams ------------------------------------------------------------------------------------


def test_the_seamed_template_is_one_piece_with_its_seam_per_corner(seamed):
    stats = mesh_stats(seamed)
    assert (stats.n_pieces, stats.n_boundary_loops, stats.n_non_manifold_edges) == (1, 4, 0)  # border, eyes, mouth
    assert seamed.n_seam_corners > 300 and seamed.wedge_uv is not None
    split = seam_split(seamed)
    assert split.n_vertices > seamed.n_vertices and mesh_stats(split).n_pieces == 2  # what the filters used to see
    assert _texture_difference(seamed, split) == 0.0


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".vtk", ".vtp"])
def test_reading_welds_seams_and_writing_gives_them_back(tmp_path, seamed, suffix):
    wedge_before = seamed.wedge_uv.copy()
    write_mesh(tmp_path / f"seamed{suffix}", seamed)
    back = read_mesh(tmp_path / f"seamed{suffix}")
    assert back.n_vertices == seamed.n_vertices and back.n_seam_corners == seamed.n_seam_corners
    np.testing.assert_allclose(back.vertices, seamed.vertices, atol=1e-5)
    np.testing.assert_array_equal(back.faces, seamed.faces)
    np.testing.assert_allclose(back.corner_uv, seamed.wedge_uv, atol=1e-6)  # float32 in PLY lists, VTK arrays
    assert back.metadata["uv_seam_vertices"] == seam_split(seamed).n_vertices - seamed.n_vertices
    np.testing.assert_array_equal(seamed.wedge_uv, wedge_before)


def test_a_file_split_at_its_seams_reads_as_one_piece(tmp_path, seamed):
    """A per-point uv file (VTK, per-vertex PLY) repeats the seam vertices: the reader welds them."""
    write_mesh(tmp_path / "split.ply", seam_split(seamed))  # per-vertex s, t: the seam vertices twice
    back = read_mesh(tmp_path / "split.ply")
    assert back.n_vertices == seamed.n_vertices and back.metadata["welded_vertices"] > 0
    assert mesh_stats(back).n_pieces == 1
    kept = read_mesh(tmp_path / "split.ply", weld=False)  # the file's own vertices (a template's topology)
    assert kept.n_vertices == seam_split(seamed).n_vertices


def test_wedge_uv_is_checked():
    mesh = face_scan(spacing=10.0)
    with pytest.raises(MeshError, match=r"wedge_uv must be \(\d+, 3, 2\)"):
        Mesh(mesh.vertices, mesh.faces, wedge_uv=np.zeros((mesh.n_faces, 2)))
    bad = np.zeros((mesh.n_faces, 3, 2))
    bad[0, 0, 0] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        Mesh(mesh.vertices, mesh.faces, wedge_uv=bad)


def test_weld_and_split_are_inverse(seamed):
    split, source = seamed.split_at_seams()
    np.testing.assert_array_equal(split.vertices, seamed.vertices[source])
    np.testing.assert_array_equal(source[split.faces], seamed.faces)
    np.testing.assert_allclose(split.uv[split.faces], seamed.wedge_uv)
    welded = weld_seams(split)
    np.testing.assert_array_equal(welded.faces, seamed.faces)
    np.testing.assert_array_equal(welded.wedge_uv, seamed.wedge_uv)
    assert weld_seams(welded) is welded
    plain = face_scan(spacing=10.0)
    assert weld_seams(plain) is plain and plain.corner_uv is None and plain.split_at_seams()[0] is plain


# -- the default pipeline leaves a clean scan alone ----------------------------------------------------------------


def test_default_pipeline_leaves_the_seamed_template_alone(seamed):
    _assert_unharmed(seamed, clean(seamed))


def test_default_pipeline_on_a_file_split_at_its_seams(tmp_path, seamed):
    write_mesh(tmp_path / "split.vtk", seam_split(seamed))
    mesh = read_mesh(tmp_path / "split.vtk")
    _assert_unharmed(mesh, clean(mesh))


def test_default_pipeline_leaves_the_ict_head_alone(ict_head):
    stats = mesh_stats(ict_head)
    assert (stats.n_pieces, stats.n_boundary_loops, stats.n_non_manifold_edges) == (1, 4, 0)  # eyes, mouth, neck
    assert ict_head.n_seam_corners > 500
    _assert_unharmed(ict_head, clean(ict_head))


def test_default_pipeline_leaves_the_real_scan_alone(fran):
    _assert_unharmed(fran, clean(fran))


def test_a_texture_that_lost_its_seam_is_told_apart(seamed):
    """The texture check above can fail: per-vertex uv on the welded mesh smear the seam triangles."""
    smeared = Mesh(seamed.vertices, seamed.faces, uv=seamed.uv, texture=seamed.texture)
    assert _texture_difference(seamed, smeared, faces=_seam_faces(seamed)) > 20.0


def test_every_pymeshlab_step_carries_the_seam(seamed):
    for step in (RemoveDuplicates(), RecomputeNormals(), TaubinSmooth(iterations=2)):
        result = step.apply(seamed)
        assert result.n_seam_corners == seamed.n_seam_corners, step.kind
    flipped = Mesh(seamed.vertices, seamed.faces[:, ::-1], texture=seamed.texture, wedge_uv=seamed.wedge_uv[:, ::-1])
    reoriented = RecomputeNormals().apply(flipped)  # VCG flips the corners back: the uv must follow them
    np.testing.assert_array_equal(np.sort(reoriented.faces, axis=1), np.sort(seamed.faces, axis=1))
    assert _texture_difference(seamed, reoriented) == 0.0
    decimated = Decimate(target_faces=8000).apply(seamed)
    assert decimated.wedge_uv is not None and mesh_stats(decimated).n_pieces == 1
    assert _texture_difference(seamed, decimated) < 12.0  # quadric collapse moves vertices, not uv: an approximation


# -- remove_spikes: spikes, not flat regions -----------------------------------------------------------------------


def _dome_on_a_flat_base() -> Mesh:
    """A closed bust-like shape: a finely meshed dome (radius 80 mm) on a flat base of a few large triangles."""
    import pyvista as pv

    dome = pv.Sphere(radius=80.0, theta_resolution=120, phi_resolution=60, end_phi=90.0)
    vertices = np.asarray(dome.points, dtype=np.float64)
    faces = np.asarray(dome.regular_faces, dtype=np.int64)
    rim = np.flatnonzero(np.abs(vertices[:, 2]) < 1e-6)
    rim = rim[np.argsort(np.arctan2(vertices[rim, 1], vertices[rim, 0]))]
    centre = len(vertices)
    base = np.stack([np.full(len(rim), centre), np.roll(rim, -1), rim], axis=1)  # a fan: 120 long thin triangles
    return weld_seams(Mesh(np.concatenate([vertices, [[0.0, 0.0, 0.0]]]), np.concatenate([faces, base])))


def test_remove_spikes_keeps_a_flat_base_of_large_triangles_and_removes_a_spike():
    bust = _dome_on_a_flat_base()
    assert mesh_stats(bust).n_boundary_loops == 0
    assert RemoveSpikes().apply(bust).n_faces == bust.n_faces
    top = int(np.argmax(bust.vertices[:, 2]))
    near_top = np.argsort(np.linalg.norm(bust.vertices - bust.vertices[top], axis=1))[5]
    spiky = bust.vertices.copy()
    spiky[near_top] *= 1.2  # 16 mm out of the dome
    cleaned = RemoveSpikes().apply(bust.with_vertices(spiky))
    assert cleaned.n_vertices == bust.n_vertices - 1
    assert np.linalg.norm(cleaned.vertices, axis=1).max() < 80.0 + 1e-3


def test_remove_spikes_removes_simulated_scanner_spikes():
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=1, unit="mm", options=ScanOptions(target_vertices=20000))
    removed = RemoveSpikes().spikes(scan.mesh)
    assert removed[scan.spikes].mean() > 0.6  # most thrown samples
    assert removed.sum() < 1.5 * len(scan.spikes)  # and few others


# -- close_holes: small holes by size, never the template's openings -----------------------------------------------


def test_close_holes_keeps_a_small_hole_at_an_eye_landmark():
    manifold = face_scan(small_holes=True)
    small = sorted(boundary_holes(manifold), key=lambda hole: hole.size_mm)[0]
    at_hole = (small.low + small.high) / 2
    landmarks = {"eye_inner_left": at_hole, "nose_tip": np.array([0.0, 0.0, 85.0])}
    assert mesh_stats(CloseHoles().apply(manifold)).n_boundary_loops == 4
    assert mesh_stats(CloseHoles().apply(manifold, landmarks)).n_boundary_loops == 5
    assert mesh_stats(clean(manifold, landmarks=landmarks)).n_boundary_loops == 5
    assert mesh_stats(CloseHoles().apply(manifold, {"nose_tip": at_hole})).n_boundary_loops == 4  # not an opening


def test_close_holes_leaves_the_template_eyes_and_mouth_open(seamed):
    """The template's openings are larger than the default size: a sculpted head keeps its eyes and mouth."""
    sizes = sorted(hole.size_mm for hole in boundary_holes(seamed))
    assert sizes[0] > CloseHoles().max_size_mm
    assert CloseHoles().apply(seamed) is seamed


def test_close_holes_patches_carry_the_texture():
    from tests.core.raw_scans import textured

    scan = textured(face_scan(small_holes=True))
    wedge = scan.uv[scan.faces] * 0.5
    wedge[scan.vertices[scan.faces].mean(axis=1)[:, 0] < 0, :, 0] += 0.5  # a seam down the middle
    seamed_scan = weld_seams(Mesh(scan.vertices, scan.faces, texture=scan.texture, wedge_uv=wedge))
    assert seamed_scan.n_seam_corners > 0
    closed = CloseHoles().apply(seamed_scan)
    assert closed.n_faces > seamed_scan.n_faces
    np.testing.assert_allclose(closed.wedge_uv[seamed_scan.n_faces:], closed.uv[closed.faces[seamed_scan.n_faces:]])
    np.testing.assert_allclose(closed.wedge_uv[: seamed_scan.n_faces], seamed_scan.wedge_uv, atol=1e-6)  # float32


# -- crop_to_head ----------------------------------------------------------------------------------------------------


def test_crop_to_head_removes_shoulders_with_and_without_landmarks():
    scan = face_scan(shoulders=True)
    assert mesh_stats(scan).size_mm[0] > 370
    estimated = CropToHead(up=(0.0, 1.0, 0.0), detect=False).apply(scan)  # nose tip estimated, chin 72 mm below
    assert mesh_stats(estimated).size_mm[0] < 145 and mesh_stats(estimated).n_pieces == 1
    face_only = face_scan()  # without shoulders the pose is found: the cut lies 72 + 15 mm below the nose tip
    assert mesh_stats(CropToHead(detect=False).apply(face_only)).bbox_min[1] == pytest.approx(-87.0, abs=2.0)
    landmarks = {"chin": np.array([0.0, -80.0, 60.0]), "glabella": np.array([0.0, 40.0, 70.0]),
                 "eye_outer_left": np.array([45.0, 25.0, 55.0]), "eye_outer_right": np.array([-45.0, 25.0, 55.0]),
                 "nose_tip": np.array([0.0, 0.0, 85.0])}
    given = CropToHead(below_chin_mm=5.0).apply(scan, landmarks)
    frame_up = CropToHead().face_frame(scan, landmarks)[2][1]
    assert np.all((given.vertices - landmarks["chin"]) @ frame_up >= -5.0 - 1e-9)
    behind = CropToHead(behind_nose_tip_mm=30.0, chin=(0.0, -80.0, 60.0), nose_tip=(0.0, 0.0, 85.0),
                        up=(0.0, 1.0, 0.0)).apply(scan)
    assert behind.vertices[:, 2].min() >= 85.0 - 30.0 - 1.0 and behind.n_faces < estimated.n_faces


def test_crop_to_head_on_a_simulated_scan_in_its_own_pose():
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=2, unit="mm", options=ScanOptions(target_vertices=15000))
    cropped = CropToHead().apply(scan.mesh, scan.landmarks)
    chin, _, rotation = CropToHead().face_frame(scan.mesh, scan.landmarks)
    assert ((cropped.vertices - chin) @ rotation[1]).min() >= -15.0 - 1e-9
    assert ((scan.mesh.vertices - chin) @ rotation[1]).min() < -40.0  # the neck and shoulders were there
    nose_distance = np.linalg.norm(cropped.vertices - scan.landmarks["nose_tip"], axis=1)
    assert nose_distance.min() < 5.0  # the face stays
    # without landmarks: detected on the scan (MediaPipe), the cut within a few mm of the one the truth gives: the
    # chin's height along the face's up (what the cut uses) 7.8 mm off on this seed, the up axis 3.8 degrees
    detected_chin, _, detected_rotation = CropToHead().face_frame(scan.mesh)
    assert abs((detected_chin - scan.landmarks["chin"]) @ rotation[1]) < 10.0
    assert float(detected_rotation[1] @ rotation[1]) > np.cos(np.radians(10.0))
    by_detection = CropToHead().apply(scan.mesh)
    assert abs(by_detection.n_faces - cropped.n_faces) < 0.05 * cropped.n_faces


def test_crop_to_head_errors():
    with pytest.raises(MeshError, match="crop_to_head removed every face"):
        CropToHead(chin=(0.0, 500.0, 0.0), nose_tip=(0.0, 0.0, 85.0)).apply(face_scan(spacing=6.0))


# -- measured changes ----------------------------------------------------------------------------------------------


def test_measured_changes_show_removed_area_and_displacement(seamed):
    smoothed = TaubinSmooth(iterations=5).apply(seamed)
    change = measure_change(seamed, smoothed)
    motion = np.linalg.norm(smoothed.vertices - seamed.vertices, axis=1)
    assert change.max_displacement_mm == pytest.approx(motion.max(), rel=1e-5) and change.max_displacement_mm > 0.1
    assert change.area_removed_mm2 == 0.0 and len(change.displacement_mm) == smoothed.n_vertices
    spiky = face_scan(spike=True)
    removed = RemoveSpikes().apply(spiky)
    spike_change = measure_change(spiky, removed)
    assert spike_change.area_removed_mm2 == pytest.approx(spiky.area() - removed.area(), rel=1e-9)
    assert spike_change.max_displacement_mm == 0.0 and len(spike_change.removed_faces) == 6
    closed = CloseHoles().apply(removed)
    assert measure_change(removed, closed).area_added_mm2 == pytest.approx(closed.area() - removed.area(), rel=1e-9)


def test_measured_pipeline_matches_the_plain_run_and_prints_a_table():
    raw = face_scan(small_holes=True, islands=3, spike=True, fin=True, noise_mm=0.2)
    pipeline = Pipeline(default_pipeline().steps + (TaubinSmooth(iterations=3),))
    measured = run(run_pipeline_measured(raw, pipeline))
    np.testing.assert_allclose(measured.mesh.vertices, clean(raw, pipeline).vertices, atol=1e-9)
    by_kind = {change.kind: change for change in measured.steps}
    assert by_kind["remove_small_pieces"].area_removed_mm2 > 200  # three islands of ~90 mm^2
    assert by_kind["close_holes"].area_added_mm2 > 10
    assert by_kind["taubin_smooth"].max_displacement_mm > 0.05
    assert measured.total.max_displacement_mm > 0.05  # (distance from the input surface: less than the motion)
    assert measured.total.area_removed_mm2 == pytest.approx(sum(c.area_removed_mm2 for c in measured.steps), rel=0.2)
    table = format_changes(measured)
    assert "remove_small_pieces" in table and "area removed" in table and len(table.splitlines()) == len(pipeline.steps) + 2


def test_measured_pipeline_on_the_seamed_template_changes_nothing(seamed):
    measured = run(run_pipeline_measured(seamed, default_pipeline()))
    assert all(change.area_removed_mm2 == 0 and change.max_displacement_mm == 0 for change in measured.steps)


def test_largest_piece_of_a_seamed_mesh_read_split_is_the_whole_mesh(tmp_path, seamed):
    write_mesh(tmp_path / "seamed.vtk", seamed)  # VTK: split at the seams in the file
    back = read_mesh(tmp_path / "seamed.vtk")
    assert KeepLargestPiece().apply(back).n_faces == seamed.n_faces


# -- omote clean: checks before work, never overwrites its input ---------------------------------------------------


def test_clean_command_checks_the_output_before_reading_the_scan(tmp_path, capsys):
    from core.cli import main

    (tmp_path / "broken.ply").write_text("ply\nformat ascii 1.0\n")  # reading it would fail: the output is checked first
    assert main(["clean", str(tmp_path / "broken.ply"), "--out", str(tmp_path / "clean.xyz")]) == 2
    assert "cannot write format '.xyz'" in capsys.readouterr().err
    assert main(["clean", str(tmp_path / "broken.ply"), "--out", str(tmp_path / "absent" / "clean.ply")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["clean", str(tmp_path / "broken.ply")]) == 2
    assert "--in-place" in capsys.readouterr().err


def test_clean_command_never_overwrites_its_input_unless_in_place(tmp_path, seamed, capsys):
    from core.cli import main

    scan = tmp_path / "head.obj"
    write_mesh(scan, seam_split(seamed))  # head.obj, head.mtl, head.png
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert main(["clean", str(scan), "--out", str(scan)]) == 2
    assert "would overwrite" in capsys.readouterr().err
    assert main(["clean", str(scan), "--out", str(tmp_path / "head.ply")]) == 2  # head.png is the scan's texture
    assert "head.png" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert main(["clean", str(scan), "--out", str(tmp_path / "cleaned.ply")]) == 0
    output = capsys.readouterr().out
    assert "largest vertex displacement 0.000 mm" in output and "area removed 0.0 mm^2" in output
    assert "close_holes" in output and "max moved (mm)" in output
    assert main(["clean", str(scan), "--in-place", "--unit", "mm"]) == 0
    back = read_mesh(scan)
    assert back.n_vertices == seamed.n_vertices and back.n_seam_corners == seamed.n_seam_corners  # welded, seams kept


def test_clean_command_uses_landmarks(tmp_path, capsys):
    import json

    from core.cli import main

    manifold = face_scan(small_holes=True)
    small = sorted(boundary_holes(manifold), key=lambda hole: hole.size_mm)[0]
    write_mesh(tmp_path / "face.ply", manifold.with_vertices(manifold.vertices / 10.0))  # in cm
    centre = ((small.low + small.high) / 2 / 10.0).tolist()
    (tmp_path / "landmarks.json").write_text(json.dumps({"landmarks": {"eye_inner_left": centre}}))
    assert main(["clean", str(tmp_path / "face.ply"), "--landmarks", str(tmp_path / "landmarks.json"),
                 "--out", str(tmp_path / "kept.ply")]) == 0
    assert mesh_stats(read_mesh(tmp_path / "kept.ply")).n_boundary_loops == 5
    assert main(["clean", str(tmp_path / "face.ply"), "--out", str(tmp_path / "closed.ply")]) == 0
    assert mesh_stats(read_mesh(tmp_path / "closed.ply")).n_boundary_loops == 4
    (tmp_path / "bad.json").write_text("{}")
    assert main(["clean", str(tmp_path / "face.ply"), "--landmarks", str(tmp_path / "bad.json"),
                 "--out", str(tmp_path / "x.ply")]) == 2
    assert "landmarks" in capsys.readouterr().err


def test_step_change_maps_on_the_result():
    raw = face_scan(small_holes=True, islands=3, spike=True, fin=True, noise_mm=0.2)
    pipeline = Pipeline(default_pipeline().steps + (TaubinSmooth(iterations=3),))
    measured = run(run_pipeline_measured(raw, pipeline, maps=True))
    assert len(measured.step_maps) == len(pipeline.steps)
    assert all(m.shape == (measured.mesh.n_vertices,) for m in measured.step_maps)
    np.testing.assert_array_equal(measured.step_maps[-1], measured.steps[-1].displacement_mm)  # the last step's own
    assert not measured.step_maps[0].any()
    spikes = measured.steps[2]
    assert spikes.kind == "remove_spikes" and spikes.removed_triangles.shape == (len(spikes.removed_faces), 3, 3)
    assert run(run_pipeline_measured(raw, pipeline)).step_maps == ()


def test_a_pipeline_file_of_an_older_omote_still_loads(tmp_path):
    import json

    from core.cleanup import Pipeline

    old = {"format": "omote-cleanup-pipeline", "version": 1, "steps": [
        {"step": "close_holes", "max_hole_edges": 30, "refine": False},
        {"step": "remove_spikes", "max_ratio": 3.0, "iterations": 3},
        {"step": "taubin_smooth", "lambda_": 0.5, "mu": -0.53, "iterations": 5}]}
    (tmp_path / "old.json").write_text(json.dumps(old))
    steps = Pipeline.load(tmp_path / "old.json").steps
    assert steps[0] == CloseHoles(max_hole_edges=30) and steps[0].max_size_mm == 10.0
    assert [s.kind for s in steps] == ["close_holes", "remove_spikes", "taubin_smooth"]
    assert "taubin_smooth" not in [s.kind for s in default_pipeline().steps]
