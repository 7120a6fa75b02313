"""Reading and writing meshes: every format round-trips, every bad file gives its clear error; units and pose."""

from __future__ import annotations

import base64
import json
import struct

import numpy as np
import pytest

from core.errors import MeshError
from core.io import (ReadLimits, guess_unit, nose_tip_estimate, read_mesh, reconstruct_surface, rough_face_pose,
                     to_millimetres, transform_mesh, write_mesh)
from core.mesh import Mesh
from core.meshstats import mesh_stats
from tests.core.raw_scans import FRAN, NOSE_TIP_XY, face_scan, textured

needs_fran = pytest.mark.skipif(not FRAN.is_file(), reason=f"real scan {FRAN} is not present")


@pytest.fixture(scope="module")
def scan() -> Mesh:
    return textured(face_scan())


def _same_geometry(a: Mesh, b: Mesh, atol=1e-9):
    assert a.n_vertices == b.n_vertices and a.n_faces == b.n_faces
    np.testing.assert_allclose(a.vertices, b.vertices, atol=atol)
    np.testing.assert_array_equal(a.faces, b.faces)


# -- round trips -----------------------------------------------------------------------------------------------------


def test_ply_round_trip_keeps_uv_colours_and_texture(tmp_path, scan):
    before = scan.vertices.copy()
    write_mesh(tmp_path / "scan.ply", scan)
    back = read_mesh(tmp_path / "scan.ply")
    _same_geometry(scan, back)
    np.testing.assert_allclose(back.uv, scan.uv, atol=1e-12)
    np.testing.assert_array_equal(back.colors, scan.colors)
    np.testing.assert_array_equal(back.texture, scan.texture)
    assert (tmp_path / "scan.png").is_file()
    np.testing.assert_array_equal(scan.vertices, before)


def test_obj_round_trip_with_mtl_and_texture(tmp_path, scan):
    write_mesh(tmp_path / "scan.obj", scan)
    assert (tmp_path / "scan.mtl").is_file() and (tmp_path / "scan.png").is_file()
    back = read_mesh(tmp_path / "scan.obj")
    _same_geometry(scan, back)
    assert back.metadata["uv_seam_vertices"] == 0
    np.testing.assert_allclose(back.uv, scan.uv, atol=1e-12)
    np.testing.assert_array_equal(back.texture, scan.texture)
    np.testing.assert_allclose(back.colors.astype(int), scan.colors.astype(int), atol=1)


@pytest.mark.parametrize("suffix", [".stl", ".off", ".vtk", ".vtp"])
def test_other_formats_round_trip(tmp_path, scan, suffix):
    write_mesh(tmp_path / f"scan{suffix}", scan)
    back = read_mesh(tmp_path / f"scan{suffix}")
    if suffix == ".stl":  # STL stores a triangle soup in float32: welding recovers the vertices, in another order
        assert back.n_vertices == scan.n_vertices and back.n_faces == scan.n_faces
        np.testing.assert_allclose(np.sort(back.vertices, axis=0), np.sort(scan.vertices, axis=0), atol=1e-4)
        assert mesh_stats(back).area_mm2 == pytest.approx(scan.area(), rel=1e-5)
        np.testing.assert_allclose(back.vertices[back.faces].sum(axis=(0, 1)), scan.vertices[scan.faces].sum(axis=(0, 1)),
                                   rtol=1e-5)
    else:
        _same_geometry(scan, back, atol=1e-6 if suffix != ".off" else 1e-12)
    if suffix == ".off":
        np.testing.assert_array_equal(back.colors[:, :3], scan.colors)
    if suffix in (".vtk", ".vtp"):
        np.testing.assert_allclose(back.uv, scan.uv, atol=1e-6)
        np.testing.assert_array_equal(back.texture, scan.texture)


@needs_fran
def test_real_scan_reads_with_its_texture(tmp_path):
    fran = read_mesh(FRAN)
    assert (fran.n_vertices, fran.n_faces) == (2205, 4224)
    assert fran.uv is not None and fran.texture.shape == (256, 256, 4)
    assert 0 <= fran.uv.min() and fran.uv.max() <= 1
    write_mesh(tmp_path / "fran.obj", fran)
    back = read_mesh(tmp_path / "fran.obj")
    _same_geometry(fran, back, atol=1e-12)
    np.testing.assert_array_equal(back.texture, fran.texture)


# -- PLY variants ----------------------------------------------------------------------------------------------------


def _ply(path, header_lines, body: bytes | str):
    text = "ply\n" + "\n".join(header_lines) + "\nend_header\n"
    path.write_bytes(text.encode() + (body.encode() if isinstance(body, str) else body))
    return path


QUAD = ["element vertex 6", "property float x", "property float y", "property float z",
        "element face 3", "property list uchar int vertex_indices"]
QUAD_POINTS = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 0 0\n2 1 0\n"


def test_ascii_ply_with_mixed_polygons_is_fan_triangulated(tmp_path):
    path = _ply(tmp_path / "mixed.ply", ["format ascii 1.0"] + QUAD, QUAD_POINTS + "4 0 1 2 3\n3 1 4 5\n3 1 5 2\n")
    mesh = read_mesh(path)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    assert mesh.area() == pytest.approx(2.0)


def test_binary_big_endian_ply_with_quads_and_mixed(tmp_path):
    points = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [2, 1, 0]], ">f4")
    quads = b"".join(struct.pack(">B4i", 4, *q) for q in ([0, 1, 2, 3], [1, 4, 5, 2], [0, 1, 2, 3]))
    mesh = read_mesh(_ply(tmp_path / "quads.ply", ["format binary_big_endian 1.0"] + QUAD, points.tobytes() + quads))
    assert mesh.n_faces == 6 and mesh.area() == pytest.approx(3.0)
    mixed = struct.pack(">B4i", 4, 0, 1, 2, 3) + struct.pack(">B3i", 3, 1, 4, 5) + struct.pack(">B3i", 3, 1, 5, 2)
    mesh = read_mesh(_ply(tmp_path / "mixed.ply", ["format binary_big_endian 1.0"] + QUAD, points.tobytes() + mixed))
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])


def test_ply_uv_names_colours_and_per_corner_texcoords(tmp_path):
    header = ["format ascii 1.0", "element vertex 4", "property double x", "property double y", "property double z",
              "property float texture_u", "property float texture_v", "property uchar red", "property uchar green",
              "property uchar blue", "element face 2", "property list uchar int vertex_indices"]
    body = "0 0 0 0 0 255 0 0\n1 0 0 1 0 0 255 0\n1 1 0 1 1 0 0 255\n0 1 0 0 1 9 9 9\n3 0 1 2\n3 0 2 3\n"
    mesh = read_mesh(_ply(tmp_path / "uv.ply", header, body))
    np.testing.assert_allclose(mesh.uv, [[0, 0], [1, 0], [1, 1], [0, 1]])
    np.testing.assert_array_equal(mesh.colors[1], [0, 255, 0])
    # MeshLab's per-corner texcoord list: vertex 0 has two uv (a seam): one vertex, the uv per corner.
    header = ["format ascii 1.0", "element vertex 4", "property float x", "property float y", "property float z",
              "element face 2", "property list uchar int vertex_indices", "property list uchar float texcoord"]
    body = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2 6 0 0 .5 0 .5 .5\n3 0 2 3 6 .9 .9 .5 .5 0 .5\n"
    mesh = read_mesh(_ply(tmp_path / "texcoord.ply", header, body))
    assert mesh.n_vertices == 4 and mesh.metadata["uv_seam_vertices"] == 1 and mesh.n_seam_corners == 1
    np.testing.assert_allclose(mesh.wedge_uv[1], [[0.9, 0.9], [0.5, 0.5], [0, 0.5]], atol=1e-7)
    np.testing.assert_allclose(mesh.wedge_uv[0], [[0, 0], [0.5, 0], [0.5, 0.5]], atol=1e-7)
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3]])
    split, source = mesh.split_at_seams()  # what VTK draws: the seam vertex twice
    assert split.n_vertices == 5 and split.wedge_uv is None
    np.testing.assert_array_equal(source, [0, 1, 2, 3, 0])
    np.testing.assert_allclose(split.uv[split.faces], mesh.wedge_uv, atol=1e-7)


def test_obj_negative_indices_polygons_and_seams(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt .5 .5\n"
                    "f -4/1 -3/2 -2/3 -1/4\n"              # a quad with relative indices
                    "v 2 0 0\nf 2/5 5/5 3/5\n")           # vertices 2 and 3 get a second uv: two seam copies
    mesh = read_mesh(path)
    assert mesh.n_faces == 3 and mesh.n_vertices == 5 and mesh.metadata["uv_seam_vertices"] == 2
    assert mesh.area() == pytest.approx(1.5)
    np.testing.assert_allclose(mesh.corner_uv[0], [[0, 0], [1, 0], [1, 1]])
    np.testing.assert_allclose(mesh.corner_uv[2], [[0.5, 0.5]] * 3)
    assert mesh_stats(mesh).n_boundary_loops == 1  # one vertex per position: the seam is no hole


def test_ascii_stl_is_welded(tmp_path):
    path = tmp_path / "two.stl"
    facets = [((0, 0, 0), (1, 0, 0), (1, 1, 0)), ((0, 0, 0), (1, 1, 0), (0, 1, 0))]
    path.write_text("solid two\n" + "".join(
        "facet normal 0 0 1\nouter loop\n" + "".join(f"vertex {x} {y} {z}\n" for x, y, z in f) + "endloop\nendfacet\n"
        for f in facets) + "endsolid two\n")
    mesh = read_mesh(path)
    assert (mesh.n_vertices, mesh.n_faces) == (4, 2)
    assert mesh_stats(mesh).n_pieces == 1


def _gltf_spec(points: np.ndarray, triangles: np.ndarray, uri: str) -> dict:
    return {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "buffers": [{"byteLength": points.nbytes + triangles.nbytes, **({"uri": uri} if uri else {})}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": points.nbytes},
                        {"buffer": 0, "byteOffset": points.nbytes, "byteLength": triangles.nbytes}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(points), "type": "VEC3",
                       "min": points.min(0).tolist(), "max": points.max(0).tolist()},
                      {"bufferView": 1, "componentType": 5125, "count": triangles.size, "type": "SCALAR"}],
    }


def test_gltf_and_glb_are_read(tmp_path):
    points = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], "<f4")
    triangles = np.array([[0, 1, 2], [0, 2, 3]], "<u4")
    blob = points.tobytes() + triangles.tobytes()
    spec = _gltf_spec(points, triangles, "data:application/octet-stream;base64," + base64.b64encode(blob).decode())
    (tmp_path / "square.gltf").write_text(json.dumps(spec))
    mesh = read_mesh(tmp_path / "square.gltf")
    assert mesh.n_faces == 2 and mesh.area() == pytest.approx(100.0)
    chunk = json.dumps(_gltf_spec(points, triangles, "")).encode()
    chunk += b" " * (-len(chunk) % 4)
    glb = (struct.pack("<I4s", len(chunk), b"JSON") + chunk + struct.pack("<I4s", len(blob), b"BIN\0") + blob)
    (tmp_path / "square.glb").write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(glb)) + glb)
    mesh = read_mesh(tmp_path / "square.glb")
    assert mesh.n_faces == 2 and mesh.area() == pytest.approx(100.0)


def test_vrml_is_read(tmp_path):
    (tmp_path / "square.wrl").write_text(
        "#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0, 10 0 0, 10 10 0, "
        "0 10 0 ] } coordIndex [ 0 1 2 3 -1 ] } }\n")
    mesh = read_mesh(tmp_path / "square.wrl")
    assert mesh.n_faces == 2 and mesh.area() == pytest.approx(100.0)


# -- bad files -------------------------------------------------------------------------------------------------------

TRIANGLE = ["element vertex 3", "property float x", "property float y", "property float z",
            "element face 1", "property list uchar int vertex_indices"]


@pytest.mark.parametrize("name, content, message", [
    ("empty.ply", b"", "is empty"),
    ("magic.ply", b"plx\nformat ascii 1.0\nend_header\n", "not a PLY file"),
    ("noend.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n", "no end_header"),
    ("format.ply", b"ply\nformat binary_middle_endian 1.0\nend_header\n", "unknown PLY format"),
    ("type.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "bad PLY header line 4"),
    ("short.ply", "ply\nformat ascii 1.0\n" + "\n".join(TRIANGLE) + "\nend_header\n0 0 0\n1 0 0\n", "truncated"),
    ("nan.ply", "ply\nformat ascii 1.0\n" + "\n".join(TRIANGLE) + "\nend_header\n0 0 0\nnan 0 0\n0 1 0\n3 0 1 2\n",
     "vertex 1 has a NaN"),
    ("inf.ply", "ply\nformat ascii 1.0\n" + "\n".join(TRIANGLE) + "\nend_header\n0 0 0\n1 0 0\n0 inf 0\n3 0 1 2\n",
     "vertex 2 has a NaN or infinite"),
    ("index.ply", "ply\nformat ascii 1.0\n" + "\n".join(TRIANGLE) + "\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
     "refers to vertex 7"),
    ("text.ply", "ply\nformat ascii 1.0\n" + "\n".join(TRIANGLE) + "\nend_header\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n",
     "not a number"),
    ("line.ply", "ply\nformat ascii 1.0\n" + "\n".join(TRIANGLE) + "\nend_header\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n",
     "at least 3"),
    ("index.obj", "v 0 0 0\nv 1 0 0\nf 1 2 3\n", "line 3"),
    ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "refers to no vertex"),
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "vertex 2 has a NaN"),
    ("short.obj", "v 0 0\n", "needs x y z"),
    ("empty.obj", "# nothing\n", "no vertices"),
    ("short.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n", "truncated"),
    ("index.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "refers to vertex 5"),
    ("magic.off", "MESH\n3 1 0\n", "not an OFF file"),
    ("short.stl", b"\0" * 80 + struct.pack("<I", 5) + b"\0" * 60, "truncated"),
    ("tiny.stl", b"abc", "not an STL file"),
    ("bad.gltf", "{not json", "invalid JSON"),
    ("bad.glb", b"glTF" + struct.pack("<II", 2, 4000) + b"\0" * 20, "truncated"),
    ("buffer.gltf", json.dumps({"asset": {"version": "2.0"}, "buffers": [{"uri": "missing.bin", "byteLength": 4}]}),
     "missing.bin not found"),
    ("bad.vtk", "# vtk DataFile Version 3.0\ngarbage\n", "not a .vtk file"),
    ("scan.xyz", "0 0 0\n", "unknown mesh format"),
])
def test_bad_files_give_clear_errors(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(MeshError, match=message) as error:
        read_mesh(path)
    assert name in str(error.value)


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="no such mesh file"):
        read_mesh(tmp_path / "absent.ply")


def test_huge_declared_counts_are_refused_before_allocating(tmp_path):
    header = ["format binary_little_endian 1.0", "element vertex 1000000000", "property double x",
              "property double y", "property double z", "element face 0", "property list uchar int vertex_indices"]
    path = _ply(tmp_path / "liar.ply", header, b"\0" * 100)
    with pytest.raises(MeshError, match="liar.ply: PLY file is truncated"):
        read_mesh(path, limits=ReadLimits(max_vertices=2_000_000_000, max_faces=2_000_000_000))
    with pytest.raises(MeshError, match="over the limit.*decimate"):
        read_mesh(path)


def test_size_guard_refuses_large_files(tmp_path, scan):
    write_mesh(tmp_path / "scan.ply", scan)
    with pytest.raises(MeshError, match="over the 0.0 GB limit; decimate"):
        read_mesh(tmp_path / "scan.ply", limits=ReadLimits(max_bytes=1000))
    with pytest.raises(MeshError, match=r"faces \(triangles\) is over the limit"):
        read_mesh(tmp_path / "scan.ply", limits=ReadLimits(max_faces=100))
    write_mesh(tmp_path / "scan.obj", scan)
    with pytest.raises(MeshError, match=r"faces \(triangles\) is over the limit"):
        read_mesh(tmp_path / "scan.obj", limits=ReadLimits(max_faces=100))


def test_point_cloud_is_refused_then_reconstructed(tmp_path):
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(3000, 3))
    points = 50.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    write_mesh(tmp_path / "cloud.ply", Mesh(points, np.zeros((0, 3), int)))
    with pytest.raises(MeshError, match="cloud.ply: the file has 3000 points and no faces.*reconstruct"):
        read_mesh(tmp_path / "cloud.ply")
    cloud = read_mesh(tmp_path / "cloud.ply", allow_point_cloud=True)
    assert cloud.is_point_cloud
    surface = reconstruct_surface(cloud, depth=6)
    assert surface.n_faces > 1000
    radius = np.linalg.norm(surface.vertices, axis=1)
    assert np.median(radius) == pytest.approx(50.0, rel=0.05)
    with pytest.raises(MeshError, match="at least 10 points"):
        reconstruct_surface(Mesh(points[:5], np.zeros((0, 3), int)))


def test_unknown_write_format_and_missing_folder(tmp_path, scan):
    with pytest.raises(MeshError, match="cannot write format '.xyz'"):
        write_mesh(tmp_path / "scan.xyz", scan)
    with pytest.raises(MeshError, match="does not exist"):
        write_mesh(tmp_path / "no" / "scan.ply", scan)


# -- units and pose ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("unit, factor", [("mm", 1.0), ("cm", 0.1), ("m", 0.001)])
def test_unit_guess_for_mm_cm_and_m_versions(scan, unit, factor):
    guess = guess_unit(scan.with_vertices(scan.vertices * factor))
    assert guess.unit == unit and guess.confident
    assert guess.scale_to_mm == pytest.approx(1 / factor)
    assert "180 mm" in guess.reason
    np.testing.assert_allclose(to_millimetres(scan.with_vertices(scan.vertices * factor), unit).vertices,
                               scan.vertices, rtol=1e-12)


@needs_fran
@pytest.mark.parametrize("unit, factor", [("m", 1.0), ("cm", 100.0), ("mm", 1000.0)])
def test_unit_guess_on_the_real_scan(unit, factor):
    fran = read_mesh(FRAN)
    assert guess_unit(fran.with_vertices(fran.vertices * factor)).unit == unit


def test_unit_guess_is_unsure_for_a_non_face_size_and_units_are_checked(scan):
    assert not guess_unit(scan.with_vertices(scan.vertices * 30)).confident
    with pytest.raises(MeshError, match="unknown unit 'inch'"):
        to_millimetres(scan, "inch")


def _rotation(seed: int, degrees: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = np.radians(degrees)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rough_pose_recovers_a_rotated_face(seed):
    face = face_scan(spacing=3.0)
    move = np.eye(4)
    move[:3, :3] = _rotation(seed, 150.0)
    move[:3, 3] = [300.0, -40.0, 1000.0]
    moved = transform_mesh(face, move)
    flipped = Mesh(moved.vertices, moved.faces[:, ::-1])  # the winding must not matter
    for mesh in (moved, flipped):
        pose = rough_face_pose(mesh)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
        combined = pose[:3, :3] @ move[:3, :3]  # should be near the identity
        angles = np.degrees(np.arccos(np.clip(np.diag(combined), -1, 1)))
        assert angles.max() < 10.0, angles
    tip = nose_tip_estimate(moved)
    expected = transform_mesh(Mesh(np.array([[*NOSE_TIP_XY, 85.0]]), np.zeros((0, 3), int)), move).vertices[0]
    assert np.linalg.norm(tip - expected) < 4.0


@needs_fran
def test_rough_pose_of_the_real_scan():
    fran = read_mesh(FRAN)
    pose = rough_face_pose(fran, up_hint=(0, 1, 0))
    assert pose[2, 0] > 0.7  # the scan looks along +x
    assert pose[1, 1] > 0.99
    posed = transform_mesh(fran, pose)
    assert np.abs(posed.vertices.mean(axis=0)).max() < 1e-9
    with pytest.raises(MeshError, match="parallel"):
        rough_face_pose(fran, up_hint=pose[2, :3])


@pytest.mark.parametrize("unit", ["mm", "cm", "m"])
def test_unit_guess_and_pose_on_synthetic_scans(unit):
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    simulated = synthesize_scan(template.vertices, template, seed=2, unit=unit, clean=True,
                                options=ScanOptions(target_vertices=15000))
    guess = guess_unit(simulated.mesh)
    assert guess.unit == unit and guess.confident
    scan_mm = to_millimetres(simulated.mesh, unit)
    rotation = simulated.pose[:3, :3] / {"mm": 1.0, "cm": 0.1, "m": 0.001}[unit]  # template frame -> scan frame
    pose = rough_face_pose(scan_mm)
    angles = np.degrees(np.arccos(np.clip(np.diag(pose[:3, :3] @ rotation), -1, 1)))
    assert angles.max() < 20.0, angles


def test_omote_ply_files_record_their_unit_and_are_read_back_in_it(tmp_path):
    """`clean` guessed mm and `fit` cm for the same sculpture: files Omote writes record their unit, and every
    command reads them back in it rather than guessing from the size."""
    from core.io import guess_unit, to_millimetres

    tiny = Mesh(np.array([[0, 0, 0], [0.2, 0, 0], [0, 0.2, 0]], float), np.array([[0, 1, 2]]),
                metadata={"unit": "cm"})  # 2 mm across: its size alone says m
    write_mesh(tmp_path / "a.ply", tiny)
    back = read_mesh(tmp_path / "a.ply")
    assert back.metadata["unit"] == "cm"
    guess = guess_unit(back)
    assert guess.unit == "cm" and guess.recorded and "records its unit" in guess.reason
    assert guess_unit(Mesh(back.vertices, back.faces)).unit != "cm"  # without the record: a size guess
    in_mm = to_millimetres(back, "cm")
    assert in_mm.metadata["unit"] == "mm"
    write_mesh(tmp_path / "b.ply", in_mm)
    assert guess_unit(read_mesh(tmp_path / "b.ply")).unit == "mm"
