"""core.facing: the camera axes (view_axes) and the framing (face_view) that show a scan's face from the front, in any pose."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.facing import view_axes
from core.mesh import Mesh
from core.template import load_template


def _rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_a_face_looking_along_z_is_seen_along_z():
    template = load_template("default")
    toward, up = view_axes(Mesh(template.vertices, template.faces))
    np.testing.assert_allclose(toward, [0, 0, 1])
    np.testing.assert_allclose(up, [0, 1, 0], atol=1e-9)  # (its mirror symmetry's plane is x = 0)


def test_a_turned_face_is_seen_from_its_front():
    template = load_template("default")
    rotation = _rotation_y(70)
    vertices = np.asarray(template.vertices) @ rotation.T + [30.0, -10.0, 400.0]
    before = vertices.copy()
    toward, up = view_axes(Mesh(vertices, template.faces))
    expected = rotation @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(toward @ expected, -1, 1))) < 20
    assert abs(toward @ up) < 1e-9 and up[1] > 0.9  # up is the face's (the file's +y), perpendicular to the view
    np.testing.assert_array_equal(vertices, before)


def test_no_axes_for_a_point_cloud_or_a_scan_of_many_pieces():
    template = load_template("default")
    mesh = Mesh(template.vertices, template.faces)
    assert view_axes(mesh, n_pieces=3) is None
    cloud = Mesh(np.asarray(template.vertices), np.zeros((0, 3), dtype=np.int64))
    assert view_axes(cloud) is None


def test_the_face_of_a_raw_scan_in_a_random_pose_is_framed_not_its_neck_and_hair():
    """core.facing.face_view on a simulated raw scan (two camera pieces, neck and shoulders, hair cap, islands) turned
    at random: it looks at the face from the front, centred on it, and frames the face, not the whole scan."""
    from scipy.spatial.transform import Rotation

    from core.facing import face_view
    from core.meshstats import mesh_stats
    from core.synth.scan import ScanOptions, synthesize_scan

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=1, options=ScanOptions(
        target_vertices=30_000, max_rotation_deg=0.0, max_translation_mm=0.0))
    rotation = Rotation.from_euler("xyz", [-30, 65, 20], degrees=True).as_matrix()
    mesh = Mesh(np.asarray(scan.mesh.vertices) @ rotation.T + [40.0, -20.0, 300.0], scan.mesh.faces)
    before = np.array(mesh.vertices)
    face = (np.asarray(scan.truth_vertices) @ rotation.T + [40.0, -20.0, 300.0])[template.region("face")]
    view = face_view(mesh, mesh_stats(mesh).n_pieces)
    assert np.degrees(np.arccos(view.toward @ (rotation @ [0.0, 0.0, 1.0]))) < 15
    offset = view.centre - (face.min(axis=0) + face.max(axis=0)) / 2
    assert np.linalg.norm(offset - (offset @ view.toward) * view.toward) < 25  # centred on the face
    height = np.ptp(face @ view.up)
    assert 0.8 * height < view.size < 1.3 * height  # the face, not the 380 mm of scan with neck and hair
    assert np.ptp(mesh.vertices @ view.up) > 1.8 * height
    np.testing.assert_array_equal(mesh.vertices, before)


FRAN = Path(__file__).resolve().parents[3] / "shared" / "data" / "scans" / "fran_cut.vtk"


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_the_up_of_a_raw_scan_is_the_faces_own_in_any_pose_a_scanner_writes():
    """view_axes' up is the face's (its mirror symmetry): a simulated raw scan rolled and tilted within 55 degrees
    of the file's +y (the file's y across the view was up to 55 degrees off), and written z up (y says nothing: the
    wider half is up), turned about its vertical any way."""
    from scipy.spatial.transform import Rotation

    from core.facing import _largest_pieces
    from core.synth.scan import ScanOptions, synthesize_scan

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=4, options=ScanOptions(
        target_vertices=30_000, max_rotation_deg=0.0, max_translation_mm=0.0))
    rng = np.random.default_rng(3)
    poses = [Rotation.from_euler("yxz", [rng.uniform(-180, 180), rng.uniform(-35, 35), rng.uniform(-40, 40)],
                                 degrees=True).as_matrix() for _ in range(6)]
    z_up = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # the face's +y becomes the file's +z
    poses += [Rotation.from_euler("z", rng.uniform(-180, 180), degrees=True).as_matrix() @ z_up for _ in range(4)]
    for k, rotation in enumerate(poses):
        mesh = Mesh(np.asarray(scan.mesh.vertices) @ rotation.T, scan.mesh.faces)
        toward, up = view_axes(_largest_pieces(mesh), 2)
        assert _angle(toward, rotation @ [0.0, 0.0, 1.0]) < 10, k
        assert _angle(up, rotation @ [0.0, 1.0, 0.0]) < 8, (k, _angle(up, rotation @ [0.0, 1.0, 0.0]))


@pytest.mark.skipif(not FRAN.is_file(), reason=f"real scan {FRAN} is not present")
def test_the_up_of_the_real_scan_is_its_own():
    from core.io import read_mesh

    mesh = read_mesh(FRAN)
    toward, up = view_axes(Mesh(np.asarray(mesh.vertices) * 1000.0, mesh.faces))
    assert _angle(up, [0.0, 1.0, 0.0]) < 10 and abs(toward @ up) < 1e-9
