"""STL (binary and ASCII; the triangle soup is welded) and OFF / COFF: readers and writers."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from core.errors import MeshError
from core.io.limits import ReadLimits, build_mesh, check_counts, parse_count, read_mesh_bytes
from core.io.polygons import triangulate_corners
from core.io.texture import Staged, as_is
from core.mesh import Mesh


def _weld(soup: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k*3, 3) triangle corners -> unique vertices (n, 3), faces (k, 3) (exactly equal corners are one vertex)."""
    vertices, inverse = np.unique(soup, axis=0, return_inverse=True)
    return vertices, inverse.reshape(-1, 3).astype(np.int64)


def read_stl(path: Path, limits: ReadLimits) -> Mesh:
    raw = read_mesh_bytes(path, limits)
    if len(raw) >= 84:
        n = struct.unpack_from("<I", raw, 80)[0]
        if len(raw) == 84 + 50 * n:
            check_counts(path, limits, 3 * n, n)
            records = np.frombuffer(raw, dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")],
                                    count=n, offset=84)
            soup = records["corners"].reshape(-1, 3).astype(np.float64)
            return _stl_mesh(path, soup)
    if raw[:5].lower() == b"solid":
        return _stl_mesh(path, _ascii_stl_corners(path, raw, limits))
    if len(raw) >= 84:
        n = struct.unpack_from("<I", raw, 80)[0]
        raise MeshError(f"{path}: binary STL file is truncated or padded: it declares {n} triangles "
                        f"({84 + 50 * n} bytes), the file has {len(raw)} bytes")
    raise MeshError(f"{path}: not an STL file (too short for binary STL, no 'solid' keyword)")


_STL_VERTEX = re.compile(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)")
_STL_CHUNK = 65536


def _ascii_stl_corners(path: Path, raw: bytes, limits: ReadLimits) -> np.ndarray:
    """(3k, 3) float corners of an ASCII STL file; the count is checked against the limits before the corners are
    parsed, which happens in chunks into one array (no list of every number)."""
    declared = raw.count(b"vertex")  # at least the number of corners
    check_counts(path, limits, declared, declared // 3)
    soup = np.empty((declared, 3), np.float64)
    count, chunk = 0, []
    try:
        for match in _STL_VERTEX.finditer(raw):
            chunk.append(match.groups())
            if len(chunk) == _STL_CHUNK:
                soup[count: count + len(chunk)] = np.array(chunk, dtype=np.float64)
                count, chunk = count + len(chunk), []
        if chunk:
            soup[count: count + len(chunk)] = np.array(chunk, dtype=np.float64)
            count += len(chunk)
    except ValueError:
        raise MeshError(f"{path}: ASCII STL file holds a vertex that is not a number") from None
    if not count:
        raise MeshError(f"{path}: ASCII STL file has no vertices")
    if count % 3:
        raise MeshError(f"{path}: ASCII STL file is truncated ({count} vertices is not a multiple of 3)")
    return soup[:count]


def _stl_mesh(path: Path, soup: np.ndarray) -> Mesh:
    if not np.isfinite(soup).all():
        bad = int(np.flatnonzero(~np.isfinite(soup).all(axis=1))[0]) // 3
        raise MeshError(f"{path}: triangle {bad} has a NaN or infinite coordinate")
    vertices, faces = _weld(soup)
    return build_mesh(path, vertices, faces)


def write_stl(path: Path, mesh: Mesh, staged: Staged = as_is) -> None:
    records = np.zeros(mesh.n_faces, dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    records["normal"] = mesh.face_normals()
    records["corners"] = mesh.vertices[mesh.faces]
    with open(staged(path), "wb") as stream:
        stream.write(b"binary STL written by Omote".ljust(80, b" "))
        stream.write(struct.pack("<I", mesh.n_faces))
        stream.write(records.tobytes())



def read_off(path: Path, limits: ReadLimits) -> Mesh:
    text = read_mesh_bytes(path, limits).decode("ascii", errors="replace")
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    if not lines or not lines[0].upper().endswith("OFF") or len(lines[0]) > 5:
        raise MeshError(f"{path}: not an OFF file (the first line must be OFF or COFF)")
    keyword = lines[0].upper()
    if keyword not in ("OFF", "COFF"):
        raise MeshError(f"{path}: OFF variant {lines[0]!r} is not readable (OFF and COFF are)")
    words = lines[1].split() if len(lines) > 1 else []
    if len(words) < 2:
        raise MeshError(f"{path}: OFF counts line must hold the vertex and face counts")
    n_v, n_f = parse_count(path, words[0], "OFF vertex count"), parse_count(path, words[1], "OFF face count")
    check_counts(path, limits, n_v, n_f)
    if 2 + n_v + n_f > len(lines):
        raise MeshError(f"{path}: OFF file is truncated: it declares {n_v} vertices and {n_f} faces "
                        f"but has only {len(lines) - 2} data lines")
    width = 7 if keyword == "COFF" else 3
    polygons = [line.split() for line in lines[2 + n_v: 2 + n_v + n_f]]
    sizes = _whole_numbers(path, [words[0] for words in polygons], "OFF face corner count")
    if len(sizes) and sizes.min() < 3:
        raise MeshError(f"{path}: malformed OFF data (face {int(np.flatnonzero(sizes < 3)[0])} has fewer than 3 "
                        "corners)")
    check_counts(path, limits, n_v, int(sizes.sum()) - 2 * len(sizes))  # triangles, before they are made
    try:
        table = np.array([line.split()[:width] for line in lines[2: 2 + n_v]], dtype=np.float64)
        if table.shape != (n_v, width):
            raise ValueError(f"each vertex line needs {width} numbers")
        if any(len(words) < 1 + k for words, k in zip(polygons, sizes.tolist())):
            raise ValueError("a face line has fewer indices than its corner count")
    except ValueError as error:
        raise MeshError(f"{path}: malformed OFF data ({error})") from None
    corner_v = _whole_numbers(path, [i for words, k in zip(polygons, sizes.tolist()) for i in words[1: 1 + k]],
                              "OFF vertex index")
    if corner_v.size and corner_v.max() >= n_v:
        raise MeshError(f"{path}: a face refers to vertex {corner_v.max()}, outside [0, {n_v - 1}]")
    vertices = table[:, :3]
    colors = None
    if keyword == "COFF":
        colors = table[:, 3:7]
        colors = np.clip(np.round(colors * (255.0 if colors.max(initial=0) <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
    faces, _ = triangulate_corners(sizes, corner_v, corner_v)
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise MeshError(f"{path}: vertex {bad} has a NaN or infinite coordinate")
    if faces.size and (faces.min() < 0 or faces.max() >= n_v):
        raise MeshError(f"{path}: a face refers to vertex {int(faces.max() if faces.max() >= n_v else faces.min())}, "
                        f"outside [0, {n_v - 1}]")
    return build_mesh(path, vertices, faces, colors=colors)


_COUNT_LIMIT = 2**62


def _whole_numbers(path: Path, words: list[str], what: str) -> np.ndarray:
    """(n,) int64 of `words`, each a non-negative whole number below 2^62; else the MeshError of :func:`parse_count`
    naming the first bad one (never an OverflowError)."""
    try:
        values = np.array(words, dtype=np.int64)
        if not len(values) or (values.min() >= 0 and values.max() < _COUNT_LIMIT):
            return values
    except (ValueError, OverflowError):
        pass
    for word in words:  # the slow path only to name the bad word
        if parse_count(path, word, what) >= _COUNT_LIMIT:
            raise MeshError(f"{path}: {what} {word[:40]} is out of range")
    raise MeshError(f"{path}: {what}s are not whole numbers")


def write_off(path: Path, mesh: Mesh, staged: Staged = as_is) -> None:
    lines = ["COFF" if mesh.colors is not None else "OFF", f"{mesh.n_vertices} {mesh.n_faces} 0"]
    if mesh.colors is not None:
        rgba = mesh.colors if mesh.colors.shape[1] == 4 else np.c_[mesh.colors, np.full(mesh.n_vertices, 255, np.uint8)]
        lines += [f"{x:.17g} {y:.17g} {z:.17g} {r} {g} {b} {a}"
                  for (x, y, z), (r, g, b, a) in zip(mesh.vertices.tolist(), rgba.tolist())]
    else:
        lines += [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces.tolist()]
    staged(path).write_text("\n".join(lines) + "\n")


