"""Simulated raw scans: density, truth on the surface, units, pose, pieces, truth file, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from core.cli import main
from core.errors import OmoteError, TemplateError
from core.io import read_mesh, write_mesh
from core.mesh import Mesh
from core.synth.scan import (
    UNIT_SCALE, ScanOptions, read_scan_truth, synthesize_scan, write_scan_truth,
)
from core.template import FeatureLine, Template
from tests.conftest import ict_dir


def height_field_face() -> Template:
    """A face-like height field on a 1.5 mm grid (ellipsoid cap, nose, brow ridges), with landmarks and brows."""
    xs, ys = np.arange(-72.0, 72.01, 1.5), np.arange(-100.0, 90.01, 1.5)
    gx, gy = np.meshgrid(xs, ys)
    x, y = gx.ravel(), gy.ravel()
    z = (60.0 * np.sqrt(np.clip(1.0 - (x / 80.0) ** 2 - (y / 110.0) ** 2, 0.02, None))
         + 22.0 * np.exp(-(x / 10.0) ** 2 - ((y + 5.0) / 20.0) ** 2)
         + 4.0 * np.exp(-((np.abs(x) - 32.0) / 14.0) ** 2 - ((y - 40.0) / 5.0) ** 2))
    nx = len(xs)
    a = (np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + nx + 1], 1), np.stack([a, a + nx + 1, a + nx], 1)])

    def vertex(px: float, py: float) -> int:
        return int(np.argmin((x - px) ** 2 + (y - py) ** 2))

    row = vertex(0.0, 40.0) // nx
    brow_left = tuple(row * nx + np.arange(vertex(18.0, 40.0) % nx, vertex(48.0, 40.0) % nx + 1))
    brow_right = tuple(row * nx + np.arange(vertex(-48.0, 40.0) % nx, vertex(-18.0, 40.0) % nx + 1))
    landmarks = {"nose_tip": vertex(0, -5), "subnasale": vertex(0, -27), "chin": vertex(0, -85),
                 "eye_outer_left": vertex(45, 25), "eye_outer_right": vertex(-45, 25)}
    return Template("heightfield", np.column_stack([x, y, z]), faces,
                    feature_lines={"brow_left": FeatureLine(brow_left), "brow_right": FeatureLine(brow_right)},
                    landmarks=landmarks)


@pytest.fixture(scope="module")
def face() -> Template:
    return height_field_face()


@pytest.fixture(scope="module")
def raw(face):
    return synthesize_scan(face.vertices, face, seed=11)


@pytest.fixture(scope="module")
def clean(face):
    return synthesize_scan(face.vertices, face, seed=11, clean=True)


def _components(mesh: Mesh) -> np.ndarray:
    """Connected-component sizes of a mesh's vertices, largest first."""
    f = mesh.faces
    rows, cols = np.concatenate([f[:, 0], f[:, 1], f[:, 2]]), np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(mesh.n_vertices, mesh.n_vertices))
    _, labels = connected_components(graph, directed=False)
    return np.sort(np.bincount(labels))[::-1]


def _boundary_vertices(mesh: Mesh) -> np.ndarray:
    edges = np.sort(np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    return np.unique(unique[counts == 1])


def point_triangle_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance of each point (k, 3) to its triangle (a, b, c each (k, 3)), by projection and edge clamping."""
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    height = np.einsum("ij,ij->i", points - a, normal)
    projected = points - height[:, None] * normal
    inside = np.ones(len(points), dtype=bool)
    for p, q in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(q - p, projected - p), normal) >= 0
    best = np.where(inside, np.abs(height), np.inf)
    for p, q in ((a, b), (b, c), (c, a)):
        t = np.clip(np.einsum("ij,ij->i", points - p, q - p) / np.einsum("ij,ij->i", q - p, q - p), 0, 1)
        best = np.minimum(best, np.linalg.norm(points - (p + t[:, None] * (q - p)), axis=1))
    return best


def distances_to_scan(points: np.ndarray, scan: Mesh, k: int = 12) -> np.ndarray:
    """Distance of each point to the scan surface, over the triangles around its k nearest scan vertices."""
    _, near = cKDTree(scan.vertices).query(points, k=k)
    incident = [[] for _ in range(scan.n_vertices)]
    candidates = np.flatnonzero(np.isin(scan.faces, near).any(axis=1))
    for face_id in candidates:
        for vertex in scan.faces[face_id]:
            incident[vertex].append(face_id)
    best = np.full(len(points), np.inf)
    for i, neighbours in enumerate(near):
        faces = np.unique([f for v in neighbours for f in incident[v]]).astype(np.int64)
        if faces.size:
            tri = scan.vertices[scan.faces[faces]]
            best[i] = point_triangle_distance(np.repeat(points[i:i + 1], len(faces), 0), tri[:, 0], tri[:, 1],
                                              tri[:, 2]).min()
    return best


def test_scan_has_its_own_topology_and_density(face, raw, clean):
    for scan in (raw, clean):
        assert 50_000 <= scan.mesh.n_vertices <= 200_000
        assert scan.mesh.n_vertices != face.n_vertices
        assert 0.3 < scan.pixel_pitch_mm < 1.0
    assert raw.truth_vertices.shape == face.vertices.shape


def test_clean_scan_lies_on_the_truth_surface(face, clean):
    # every clean sample lies on the truth triangle it was taken from
    on_face = clean.source_faces >= 0
    assert on_face.all()
    truth = clean.truth_vertices
    tri = truth[face.faces[clean.source_faces]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    assert np.abs(np.einsum("ij,ij->i", clean.mesh.vertices - tri[:, 0], normal)).max() < 1e-6
    # and the truth vertices the scan covers lie on the scan surface
    distance, nearest = cKDTree(clean.mesh.vertices).query(truth)
    boundary = np.zeros(clean.mesh.n_vertices, dtype=bool)
    boundary[_boundary_vertices(clean.mesh)] = True
    covered = np.flatnonzero((distance < 0.5 * clean.pixel_pitch_mm) & ~boundary[nearest])
    assert len(covered) > 0.6 * face.n_vertices
    sample = covered[:: max(len(covered) // 1500, 1)]
    to_surface = distances_to_scan(truth[sample], clean.mesh)
    # chordal error of the pixel-grid triangulation at the truth mesh's corners; measured 0.0027 / 0.014 / 0.048
    assert np.median(to_surface) < 0.01 and np.percentile(to_surface, 95) < 0.03 and to_surface.max() < 0.3


def test_raw_scan_noise_spikes_holes_and_pieces(face, raw, clean):
    truth = raw.truth_vertices
    samples = np.flatnonzero(raw.source_faces >= 0)
    spikes = np.zeros(raw.mesh.n_vertices, dtype=bool)
    spikes[raw.spikes] = True
    tri = truth[face.faces[raw.source_faces[samples]]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = np.abs(np.einsum("ij,ij->i", raw.mesh.vertices[samples] - tri[:, 0], normal))
    ordinary = offset[~spikes[samples]]
    assert 0.05 < np.median(ordinary) < 0.2  # |N(0, 0.15)| along rays at an angle to the surface
    assert 250 <= len(raw.spikes) <= 300 and np.median(offset[spikes[samples]]) > 3.0
    assert (raw.source_faces < 0).sum() > 1000  # neck, shoulders, hair, islands
    sizes = _components(raw.mesh)
    assert (sizes > 20).sum() >= 2 + 3 + 2  # two range sheets, neck, shoulders, hair, >= 2 islands
    assert (clean.source_faces < 0).sum() == 0
    assert (raw.source_faces >= 0).sum() < 0.97 * clean.mesh.n_vertices  # dropout holes took samples away


def test_units_pose_and_determinism(face, raw):
    in_cm = synthesize_scan(face.vertices, face, seed=11, unit="cm")
    in_m = synthesize_scan(face.vertices, face, seed=11, unit="m")
    assert np.allclose(in_cm.mesh.vertices, 0.1 * raw.mesh.vertices, atol=1e-9)
    assert np.allclose(in_m.truth_vertices, 0.001 * raw.truth_vertices, atol=1e-12)
    assert in_cm.unit == "cm" and UNIT_SCALE["m"] == 0.001
    rotation = in_cm.rotation
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12) and np.linalg.det(rotation) == pytest.approx(1.0)
    assert np.degrees(np.arccos((np.trace(rotation) - 1) / 2)) <= 25.0 + 1e-9
    assert np.allclose(in_cm.pose[:3, :3], 0.1 * rotation) and np.allclose(in_cm.pose[3], [0, 0, 0, 1])
    expected = 0.1 * (face.vertices @ rotation.T + in_cm.translation_mm)
    assert np.allclose(in_cm.truth_vertices, expected)
    for name, vertex in face.landmarks.items():
        assert np.allclose(in_cm.landmarks[name], in_cm.truth_vertices[vertex])
    again = synthesize_scan(face.vertices, face, seed=11)
    assert np.array_equal(again.mesh.vertices, raw.mesh.vertices) and np.array_equal(again.mesh.faces, raw.mesh.faces)
    other = synthesize_scan(face.vertices, face, seed=12)
    assert not np.allclose(other.pose, raw.pose)


def test_inputs_are_checked_and_not_modified(face):
    vertices = face.vertices.copy()
    vertices.flags.writeable = True
    before = vertices.copy()
    synthesize_scan(vertices, face, seed=1, clean=True, options=ScanOptions(target_vertices=60_000))
    assert np.array_equal(vertices, before)
    with pytest.raises(TemplateError, match="not in the template's topology"):
        synthesize_scan(vertices[:-1], face)
    with pytest.raises(OmoteError, match="unknown scan unit 'inch'"):
        synthesize_scan(vertices, face, unit="inch")


def test_truth_file_round_trips(tmp_path, raw):
    path = write_scan_truth(tmp_path / "truth.json", raw)
    truth = read_scan_truth(path)
    assert np.array_equal(truth.vertices, raw.truth_vertices) and np.array_equal(truth.pose, raw.pose)
    assert truth.unit == "mm" and set(truth.landmarks) == set(raw.landmarks)
    assert np.array_equal(truth.landmarks["chin"], raw.landmarks["chin"])
    assert truth.spec["spikes"] == raw.spikes.tolist()
    (tmp_path / "bad.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(OmoteError, match="not an Omote scan truth file"):
        read_scan_truth(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(OmoteError, match="not a readable truth file"):
        read_scan_truth(tmp_path / "broken.json")


def test_cli_scans_a_template_mesh(tmp_path, face, capsys):
    face.save(tmp_path / "template")
    write_mesh(tmp_path / "face.ply", face.mesh)
    args = ["synth-scan", "--mesh", str(tmp_path / "face.ply"), "--template", str(tmp_path / "template"),
            "--out", str(tmp_path / "scan.ply"), "--truth", str(tmp_path / "truth.json"), "--unit", "cm",
            "--seed", "4", "--clean"]
    assert main(args) == 0
    scan = read_mesh(tmp_path / "scan.ply")
    truth = read_scan_truth(tmp_path / "truth.json")
    assert truth.unit == "cm" and truth.vertices.shape == face.vertices.shape
    assert 50_000 <= scan.n_vertices <= 200_000
    assert np.abs(scan.vertices).max() < 40.0  # centimetres
    capsys.readouterr()
    assert main(["synth-scan", "--db", str(tmp_path), "--out", "x.ply", "--truth", "t.json"]) == 2
    assert "--subject" in capsys.readouterr().err


def test_synth_scan_without_unit_takes_every_unit_over_a_few_seeds(tmp_path, face, capsys):
    face.save(tmp_path / "template")
    write_mesh(tmp_path / "face.ply", face.mesh)
    units = []
    for seed in (0, 1, 2):
        truth = tmp_path / f"truth{seed}.json"
        assert main(["synth-scan", "--mesh", str(tmp_path / "face.ply"), "--template", str(tmp_path / "template"),
                     "--out", str(tmp_path / f"scan{seed}.ply"), "--truth", str(truth), "--seed", str(seed),
                     "--clean"]) == 0
        units.append(read_scan_truth(truth).unit)
        assert f"({units[-1]}, from the seed" in capsys.readouterr().out
    assert units == ["mm", "cm", "m"]


@pytest.mark.skipif(not (ict_dir() / "FaceXModel" / "generic_neutral_mesh.obj").is_file(),
                    reason=f"ICT-FaceKit data not found at {ict_dir()} (set OMOTE_ICT_DIR)")
def test_scan_of_an_ict_face_in_metres():
    from core.progress import run
    from core.synth.ict import import_ict

    database = run(import_ict(ict_dir(), subjects=1, seed=2))
    template, wide = database.template, database.shape("ict000", "wide_open")
    scan = synthesize_scan(wide, template, seed=5, unit="m")
    assert 50_000 <= scan.mesh.n_vertices <= 200_000 and np.abs(scan.mesh.vertices).max() < 1.0
    clean = synthesize_scan(wide, template, seed=5, clean=True)
    distance, _ = cKDTree(clean.mesh.vertices).query(clean.truth_vertices)
    covered = np.flatnonzero(distance < 0.5 * clean.pixel_pitch_mm)
    to_surface = distances_to_scan(clean.truth_vertices[covered[::3]], clean.mesh)
    assert np.median(to_surface) < 0.03 and np.percentile(to_surface, 90) < 0.1
