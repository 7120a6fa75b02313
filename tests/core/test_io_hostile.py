"""Hostile mesh files (issue 15): files that reach outside their folder, counts that would allocate without bound,
numbers that overflow or are not whole, files that are not regular files. Each gives one clear MeshError (or, for
an optional texture, a warning), never another exception, a hang or a huge allocation."""

from __future__ import annotations

import json
import os
import struct
import time

import numpy as np
import pytest

from core.errors import MeshError
from core.io import ReadLimits, read_mesh

SQUARE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"


def _ply(path, header: list[str], body: bytes):
    path.write_bytes(("\n".join(["ply", *header, "end_header"]) + "\n").encode() + body)
    return path


def _triangle_gltf(uri: str) -> dict:
    return {"asset": {"version": "2.0"}, "buffers": [{"uri": uri, "byteLength": 36}],
            "bufferViews": [{"buffer": 0, "byteLength": 36}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}], "nodes": [{"mesh": 0}],
            "scenes": [{"nodes": [0]}], "scene": 0}


# -- files that reach outside their folder ---------------------------------------------------------------------------


@pytest.mark.parametrize("uri", ["/etc/passwd", "../outside.bin", "sub/../../outside.bin", "%2E%2E/outside.bin"])
def test_gltf_buffer_outside_its_folder_is_refused(tmp_path, uri):
    (tmp_path / "outside.bin").write_bytes(np.zeros(9, "<f4").tobytes())
    folder = tmp_path / "scan"
    (folder / "sub").mkdir(parents=True)
    path = folder / "scan.gltf"
    path.write_text(json.dumps(_triangle_gltf(uri)))
    with pytest.raises(MeshError, match=r"scan.gltf: glTF buffer file .*(absolute path|leads outside)"):
        read_mesh(path)


def test_glb_with_an_external_buffer_outside_its_folder_is_refused(tmp_path):
    chunk = json.dumps(_triangle_gltf("../../etc/passwd")).encode()
    chunk += b" " * (-len(chunk) % 4)
    body = struct.pack("<II", len(chunk), 0x4E4F534A) + chunk
    path = tmp_path / "scan.glb"
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    with pytest.raises(MeshError, match="glTF buffer file .* leads outside"):
        read_mesh(path)


def test_gltf_buffer_inside_its_folder_is_read(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "triangle.bin").write_bytes(np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], "<f4").tobytes())
    path = tmp_path / "scan.gltf"
    path.write_text(json.dumps(_triangle_gltf("sub/triangle.bin")))
    mesh = read_mesh(path)
    assert mesh.n_vertices == 3 and mesh.n_faces == 1


@pytest.mark.parametrize("text", ["[" * 200_000 + "]" * 200_000, '{"asset": ' + "9" * 5000 + "}"],
                         ids=["deep", "5000 digits"])
def test_gltf_json_too_deep_or_with_a_huge_number_is_one_error(tmp_path, text):
    path = tmp_path / "deep.gltf"
    path.write_text(text)
    with pytest.raises(MeshError, match=r"deep.gltf: not a readable glTF file"):
        read_mesh(path)


def test_texture_and_material_library_outside_the_folder_are_not_read(tmp_path):
    from PIL import Image

    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "secret.png")
    (tmp_path / "secret.mtl").write_text("newmtl m\nmap_Kd scan.png\n")
    folder = tmp_path / "scan"
    folder.mkdir()
    (folder / "scan.mtl").write_text("newmtl m\nmap_Kd ../secret.png\n")
    uv = "vt 0 0\nvt 1 0\nvt 1 1\n"
    (folder / "a.obj").write_text(f"mtllib scan.mtl\n{SQUARE}{uv}usemtl m\nf 1/1 2/2 3/3\n")
    (folder / "b.obj").write_text(f"mtllib {tmp_path / 'secret.mtl'}\n{SQUARE}{uv}usemtl m\nf 1/1 2/2 3/3\n")
    for name, what in (("a.obj", "texture image '../secret.png' leads outside"),
                       ("b.obj", "material library .* is an absolute path")):
        mesh = read_mesh(folder / name)
        assert mesh.texture is None and mesh.n_faces == 1
        assert any(__import__("re").search(what, w) for w in mesh.metadata["warnings"]), mesh.metadata["warnings"]


# -- limits on what will be allocated --------------------------------------------------------------------------------


def test_ply_polygons_count_as_their_triangles(tmp_path):
    """max_faces holds for the triangles after fan triangulation: ten 255-gons are 2530 triangles."""
    header = ["format binary_little_endian 1.0", "element vertex 255", "property float x", "property float y",
              "property float z", "element face 10", "property list uchar int vertex_indices"]
    vertices = np.zeros((255, 3), "<f4").tobytes()
    faces = b"".join(struct.pack("<B", 255) + np.arange(255, dtype="<i4").tobytes() for _ in range(10))
    path = _ply(tmp_path / "gons.ply", header, vertices + faces)
    with pytest.raises(MeshError, match=r"gons.ply: 255 vertices / 2530 faces \(triangles\) is over the limit"):
        read_mesh(path, limits=ReadLimits(max_faces=1000))
    assert read_mesh(path, limits=ReadLimits(max_faces=3000)).n_faces == 2530
    ascii_header = [h.replace("binary_little_endian", "ascii") for h in header]
    body = "0 0 0\n" * 255 + ("255 " + " ".join(map(str, range(255))) + "\n") * 10
    path = _ply(tmp_path / "gons_ascii.ply", ascii_header, body.encode())
    with pytest.raises(MeshError, match=r"2530 faces \(triangles\) is over the limit"):
        read_mesh(path, limits=ReadLimits(max_faces=1000))


def test_ascii_stl_count_is_checked_before_parsing(tmp_path):
    facet = "facet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\n"
    path = tmp_path / "many.stl"
    path.write_text("solid many\n" + facet * 50 + "endsolid many\n")
    with pytest.raises(MeshError, match=r"many.stl: 150 vertices / 50 faces \(triangles\) is over the limit"):
        read_mesh(path, limits=ReadLimits(max_faces=10))
    assert read_mesh(path).n_faces == 50


def test_obj_face_line_is_bounded(tmp_path):
    """One huge face line is refused by its length before it is split, and by its triangles before they are stored."""
    path = tmp_path / "line.obj"
    path.write_text(SQUARE + "f " + " ".join(["1", "2", "3", "4"] * 5000) + "\n")
    with pytest.raises(MeshError, match="line.obj: line 5 is longer than 10,000 characters"):
        read_mesh(path, limits=ReadLimits(max_line_bytes=10_000))
    with pytest.raises(MeshError, match=r"line.obj: 4 vertices / 19998 faces \(triangles\) is over the limit"):
        read_mesh(path, limits=ReadLimits(max_faces=1000))


@pytest.mark.parametrize("content, message", [
    ("OFF\n100000000000000000000 1 0\n", "over the limit"),
    ("OFF\n1e20 1 0\n", "OFF vertex count '1e20' is not a whole number"),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 100000000000000000000\n", "OFF vertex index 100000000000000000000 is out of range"),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n100000000000000000000 0 1 2\n", "corner count 100000000000000000000 is out of range"),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 1e20\n", "OFF vertex index '1e20' is not a whole number"),
])
def test_off_huge_counts_and_indices_are_clear_errors(tmp_path, content, message):
    path = tmp_path / "huge.off"
    path.write_text(content)
    with pytest.raises(MeshError, match=message):
        read_mesh(path)


def test_ply_list_count_of_a_float_type_is_refused(tmp_path):
    header = ["format binary_little_endian 1.0", "element vertex 3", "property float x", "property float y",
              "property float z", "element face 1", "property list float int vertex_indices"]
    body = np.zeros(9, "<f4").tobytes() + struct.pack("<f", float("nan")) + np.arange(3, dtype="<i4").tobytes()
    with pytest.raises(MeshError, match="nan.ply: bad PLY header line .*count type must be an integer type"):
        read_mesh(_ply(tmp_path / "nan.ply", header, body))


@pytest.mark.parametrize("index_type, face", [("int", "3 0 1.5 2"), ("float", "3 0 1 2"), ("int", "3 0 1 nan")])
def test_ascii_ply_float_face_indices_are_refused_not_truncated(tmp_path, index_type, face):
    header = ["format ascii 1.0", "element vertex 3", "property float x", "property float y", "property float z",
              "element face 1", f"property list uchar {index_type} vertex_indices"]
    path = _ply(tmp_path / "float.ply", header, f"0 0 0\n1 0 0\n0 1 0\n{face}\n".encode())
    with pytest.raises(MeshError, match="float.ply: .*(not a whole number|float type|not a number)"):
        read_mesh(path)


# -- what is not a regular file --------------------------------------------------------------------------------------


def test_a_fifo_and_a_device_are_refused_at_once(tmp_path):
    fifo = tmp_path / "scan.ply"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.obj"
    zero.symlink_to("/dev/zero")
    started = time.monotonic()
    for path in (fifo, zero):
        with pytest.raises(MeshError, match="not a regular file"):
            read_mesh(path)
    folder = tmp_path / "folder.stl"
    folder.mkdir()
    with pytest.raises(MeshError, match="is a folder"):
        read_mesh(folder)
    assert time.monotonic() - started < 2.0


# -- outputs are atomic ----------------------------------------------------------------------------------------------


def _square_mesh(texture: bool = False):
    from core.mesh import Mesh

    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float) if texture else None
    image = np.zeros((4, 4, 3), np.uint8) if texture else None
    return Mesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], uv=uv, texture=image)


def test_a_killed_write_leaves_no_partial_mesh_and_its_staging_is_removed_later(tmp_path):
    """The writer is killed (SIGKILL) half way through writing the file: nothing is at the target; the next write in
    that folder removes the dead writer's staging file."""
    import subprocess
    import sys

    from core.io import write_mesh

    target = tmp_path / "scan.obj"
    script = (
        "import os, signal, pathlib\n"
        "from core.mesh import Mesh\n"
        "from core.io import write_mesh\n"
        "def half(self, text, *a, **k):\n"
        "    open(self, 'w').write(text[: len(text) // 2])\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
        "pathlib.Path.write_text = half\n"
        f"write_mesh({str(target)!r}, Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]))\n"
    )
    process = subprocess.run([sys.executable, "-c", script], env={**os.environ, "PYTHONPATH": os.getcwd()},
                             capture_output=True, timeout=60)
    assert process.returncode == -9, process.stderr.decode()[-2000:]
    assert not target.exists()
    assert len(list(tmp_path.iterdir())) == 1  # the dead writer's staging file
    write_mesh(tmp_path / "other.ply", _square_mesh())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.ply"]


def test_a_failed_write_leaves_nothing_new_and_the_old_file_as_it_was(tmp_path, monkeypatch):
    from core.io import ply, write_mesh

    old = write_mesh(tmp_path / "scan.ply", _square_mesh())
    before = old.read_bytes()

    def broken(path, texture):
        raise OSError("disk full")

    monkeypatch.setattr(ply, "save_texture", broken)
    for name in ("scan.ply", "new.ply"):
        with pytest.raises(OSError, match="disk full"):
            write_mesh(tmp_path / name, _square_mesh(texture=True))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scan.ply"]
    assert old.read_bytes() == before


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl", ".off", ".vtp", ".vtk"])
def test_write_mesh_leaves_only_its_outputs(tmp_path, suffix):
    from core.io import write_mesh, written_paths

    mesh = _square_mesh(texture=suffix != ".stl" and suffix != ".off")
    path = write_mesh(tmp_path / f"scan{suffix}", mesh)
    assert sorted(tmp_path.iterdir()) == sorted(written_paths(path, mesh.texture is not None))
    assert read_mesh(path).n_faces == 2


# -- noise -----------------------------------------------------------------------------------------------------------


def test_broken_vtk_files_and_bad_numbers_print_nothing_but_the_error(tmp_path):
    """VTK's log of a broken file stays in the reading child and numpy's RuntimeWarnings are not printed: a fresh
    process reading broken files writes nothing on its stderr, and each error is one line."""
    import subprocess
    import sys

    (tmp_path / "broken.vtp").write_text('<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0">\n'
                                         '<PolyData><Piece NumberOfPoints="3" NumberOfPolys="1"><Points>'
                                         '<DataArray type="Float32" NumberOfComponents="3" format="ascii">0 0 0 1'
                                         '</DataArray></Points></Piece></PolyData>\n')
    (tmp_path / "broken.wrl").write_text("#VRML V2.0 utf8\nShape { geometry IndexedFaceSet { coord Coordinate { "
                                         "point [ 0 0 0, 1 0 ] } coordIndex [ 0, 1, 2, -1 ] } }\n")
    header = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n" \
             "property float red\nproperty float green\nproperty float blue\nelement face 1\n" \
             "property list uchar int vertex_indices\nend_header\n"
    (tmp_path / "colours.ply").write_text(header + "0 0 0 nan 1e300 -1e300\n1 0 0 1 1 1\n0 1 0 1 1 1\n3 0 1 2\n")
    script = (
        "import sys\n"
        "from core.errors import MeshError\n"
        "from core.io import read_mesh\n"
        "for name in sys.argv[1:]:\n"
        "    try:\n"
        "        read_mesh(name)\n"
        "        print('read', name)\n"
        "    except MeshError as error:\n"
        "        print('error', error)\n"
    )
    (tmp_path / "broken.gltf").write_text(json.dumps({"asset": {"version": "2.0"}, "scene": 0,
                                                      "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
                                                      "meshes": [{"primitives": [{"attributes": {"POSITION": 5}}]}]}))
    names = [str(tmp_path / n) for n in ("broken.vtp", "broken.wrl", "colours.ply", "broken.gltf")]
    process = subprocess.run([sys.executable, "-W", "default::RuntimeWarning", "-c", script, *names], capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": os.getcwd()}, timeout=120)
    assert process.returncode == 0, process.stderr[-3000:]
    assert process.stderr == ""
    lines = process.stdout.splitlines()
    assert len(lines) == 4 and lines[0].startswith("error") and lines[1].startswith("error"), lines
    assert lines[3].startswith("error"), lines[3]
    assert "(VTK: vtkXMLDataParser: Error parsing XML" in lines[0] and "\x1b" not in lines[0], lines[0]
    assert lines[2].startswith("read"), lines[2]


def test_vtk_polygons_count_as_their_triangles(tmp_path):
    import pyvista as pv

    polygon = np.c_[np.cos(np.linspace(0, 6, 200)), np.sin(np.linspace(0, 6, 200)), np.zeros(200)]
    surface = pv.PolyData(polygon, faces=np.r_[200, np.arange(200)])
    path = tmp_path / "gon.vtp"
    surface.save(str(path))
    with pytest.raises(MeshError, match=r"gon.vtp: 200 vertices / 198 faces \(triangles\) is over the limit"):
        read_mesh(path, limits=ReadLimits(max_faces=100))
    assert read_mesh(path).n_faces == 198


def test_ascii_ply_splits_only_what_its_header_declares(tmp_path):
    """Numbers after the declared data (a few MB of them) are not each made a string."""
    import tracemalloc

    header = ["format ascii 1.0", "element vertex 3", "property float x", "property float y", "property float z",
              "element face 1", "property list uchar int vertex_indices"]
    path = _ply(tmp_path / "tail.ply", header, b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n" + b"12345 " * 1_000_000)
    tracemalloc.start()
    try:
        mesh = read_mesh(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert mesh.n_faces == 1
    assert peak < 30 * 1024**2, peak  # the file twice (6 MB each); a string per number was over 50 MB more


def test_ascii_ply_list_of_negative_length_is_refused(tmp_path):
    """Found by the fuzz campaign: a face list count of -2147483648 gave an IndexError."""
    header = ["format ascii 1.0", "element vertex 1", "property float x", "property float y", "property float z",
              "element face 2", "property list uchar int vertex_indices"]
    path = _ply(tmp_path / "negative.ply", header, b"0 0 0\n-2147483648 0\n0\n")
    with pytest.raises(MeshError, match="negative.ply: PLY element 'face' has a list of negative length"):
        read_mesh(path, allow_point_cloud=True)
