"""Reading and writing meshes, unit detection, surface reconstruction and a rough face pose.

Entry points
------------
``read_mesh(path) -> Mesh`` and ``write_mesh(path, mesh) -> Path``.

Readable: ``.ply`` (ASCII, binary little/big endian; vertex colours; uv as s,t / u,v / texture_u,texture_v or a
per-face ``texcoord`` list; ``comment TextureFile`` images), ``.obj`` (v/vt/f with negative indices, polygons,
``mtllib`` + ``map_Kd`` texture image, ``v x y z r g b`` colours), ``.stl`` (binary and ASCII; the triangle soup is
welded), ``.off`` / ``.coff``, and through VTK ``.vtk``, ``.vtp``, ``.gltf``, ``.glb``, ``.wrl``/``.vrml``.
Writable: ``.ply`` (binary), ``.obj`` (+ ``.mtl`` + ``.png`` texture), ``.stl`` (binary), ``.off``, ``.vtk``, ``.vtp``.

Polygons are fan-triangulated. Every unusable file gives a :class:`MeshError` naming the file and what is wrong
(empty, truncated, NaN/Inf, out-of-range indices, too large, a point cloud when a surface is needed).

Texture seams: a mesh with texture coordinates is read with one vertex per position (:func:`core.mesh.weld_seams`):
where one position has several uv (a seam: OBJ ``f v/vt``, PLY ``texcoord`` lists, or vertices a file duplicated
along its seams, as VTK and per-vertex PLY files do) the uv live per triangle corner in ``Mesh.wedge_uv``, so the
filters and the statistics see one surface. ``mesh.metadata["uv_seam_vertices"]`` counts the vertices a per-point
uv layout needs in addition (:meth:`Mesh.split_at_seams`). OBJ and PLY are written with per-corner uv (one vertex
per position, the seams in the uv); VTK/VTP are written split at the seams (VTK's uv are per point).

VTK-read formats are read in a child process. VTK's C++ readers can abort the whole process on a broken file
(an uncaught ``std::length_error`` in the XML .vtp reader, a ``nlohmann::json`` type error in the glTF reader: both
found by the reader fuzzer, tests/fuzz), which no Python ``try`` can catch, so a bad file would kill the desktop app.
``.vtk``/``.vtp``/``.gltf``/``.glb``/``.wrl`` are therefore read by :func:`_vtk_child` in a child process
with a wall-time limit (``ReadLimits.vtk_timeout_s``) and an address-space limit
(``ReadLimits.vtk_memory_bytes``, ``resource.setrlimit(RLIMIT_AS)`` in the child). The child writes the arrays
(vertices, faces, uv, colours, texture, metadata) to a temporary ``.npz``; a crash, a timeout or a failed exit becomes
a :class:`MeshError` ("VTK could not read <file>: the reader crashed (signal 6, SIGABRT)"). The children are forked
by a small server, ``python -m core.io_child`` (core/io_child.py), started once on the first VTK read (~1 s): a fresh
interpreter that imports pyvista, so nothing of the caller (Qt, its threads) is inherited and each read costs a
fork, not an interpreter start with VTK imports (``benchmarks/read_vtk_child.py`` measures the overhead). Not
``multiprocessing``: its spawn and forkserver children re-import the caller's ``__main__`` module (the GUI, a
script). Reads are serialised (one server, one child at a time). The numpy readers (PLY,
OBJ, STL, OFF) stay in-process: they are pure Python/numpy and raise ordinary exceptions.

Units and pose: everything inside Omote is millimetres. :func:`guess_unit` guesses the file's unit from the size of
a face, :func:`to_millimetres` converts, :func:`rough_face_pose` brings a face roughly to the template frame.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import select
import signal
import struct
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import MeshError
from core.mesh import Mesh, unique_rows, weld_seams

READ_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".coff", ".vtk", ".vtp", ".gltf", ".glb", ".wrl", ".vrml")
WRITE_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".vtk", ".vtp")
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class ReadLimits:
    """Files larger than this are refused before they are loaded (decimate them in MeshLab first, or raise a limit)."""

    max_bytes: int = 2 * 1024**3
    max_faces: int = 20_000_000
    max_vertices: int = 20_000_000
    vtk_timeout_s: float = 300.0  # wall time of the child process that reads a VTK-read format
    vtk_memory_bytes: int = 16 * 1024**3  # its address-space limit (capped at the physical memory)


DEFAULT_LIMITS = ReadLimits()


# ------------------------------------------------------------------------------------------------------------------
# entry points


def read_mesh(path: str | Path, *, allow_point_cloud: bool = False, limits: ReadLimits = DEFAULT_LIMITS,
              weld: bool = True) -> Mesh:
    """Read a mesh file (units unchanged: see :func:`guess_unit`).

    Parameters
    ----------
    path : a file with one of :data:`READ_SUFFIXES`.
    allow_point_cloud : return a file without faces as a point cloud (``mesh.is_point_cloud``) instead of refusing
        it; :func:`reconstruct_surface` turns it into a surface.
    limits : size guard, checked on the file size and the declared counts before the body is loaded.
    weld : a mesh with texture coordinates gets one vertex per position (:func:`core.mesh.weld_seams`); False
        keeps the file's vertices and their ids (a mesh in a template's topology), the uv per corner as the file
        has them.

    Returns
    -------
    Mesh with ``metadata["source"]`` (the path) and possibly ``metadata["warnings"]`` (list of str).
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in READ_SUFFIXES:
        raise MeshError(f"{path}: unknown mesh format {suffix or '(no suffix)'!r}; readable: {', '.join(READ_SUFFIXES)}")
    size = path.stat().st_size
    if size == 0:
        raise MeshError(f"{path}: the file is empty")
    if size > limits.max_bytes:
        raise MeshError(
            f"{path}: the file is {size / 1024**3:.1f} GB, over the {limits.max_bytes / 1024**3:.1f} GB limit; "
            "decimate it first (e.g. MeshLab's quadric edge collapse) or raise the limit"
        )
    reader = {".ply": _read_ply, ".obj": _read_obj, ".stl": _read_stl, ".off": _read_off, ".coff": _read_off}.get(
        suffix, _read_with_vtk
    )
    mesh = reader(path, limits)
    if mesh.uv is not None and weld:
        mesh = weld_seams(mesh)
        mesh.metadata["uv_seam_vertices"] = (0 if mesh.wedge_uv is None
                                             else mesh.split_at_seams()[0].n_vertices - mesh.n_vertices)
    if mesh.n_vertices == 0:
        raise MeshError(f"{path}: the file has no vertices")
    if mesh.is_point_cloud and not allow_point_cloud:
        raise MeshError(
            f"{path}: the file has {mesh.n_vertices} points and no faces (a point cloud); reconstruct a surface with "
            "read_mesh(path, allow_point_cloud=True) and core.io.reconstruct_surface(), or `omote clean --reconstruct`"
        )
    mesh.metadata["source"] = str(path)  # the mesh is new here: no caller holds its metadata yet
    return mesh


def write_mesh(path: str | Path, mesh: Mesh) -> Path:
    """Write `mesh` in the format its suffix names (see :data:`WRITE_SUFFIXES`); returns the path written.

    OBJ also writes ``<stem>.mtl`` and ``<stem>.png`` beside it when the mesh has a texture (PLY, VTK and VTP the
    ``.png``): :func:`written_paths`.
    """
    path = Path(path)
    check_output_path(path)
    writers = {".ply": _write_ply, ".obj": _write_obj, ".stl": _write_stl, ".off": _write_off,
               ".vtk": _write_with_vtk, ".vtp": _write_with_vtk}
    writers[path.suffix.lower()](path, mesh)
    return path


def check_output_path(path: str | Path) -> None:
    """Raise MeshError unless :func:`write_mesh` can write `path`: a writable format and an existing folder."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_SUFFIXES:
        raise MeshError(f"{path}: cannot write format {suffix or '(no suffix)'!r}; writable: {', '.join(WRITE_SUFFIXES)}")
    if not path.parent.is_dir():
        raise MeshError(f"{path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise MeshError(f"{path}: is a folder")
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise MeshError(f"{path}: not writable")


def written_paths(path: str | Path, textured: bool) -> list[Path]:
    """The files :func:`write_mesh` writes for `path`: the mesh, and for a textured mesh its image (and OBJ's .mtl)."""
    path = Path(path)
    paths = [path]
    if textured and path.suffix.lower() in (".obj", ".ply", ".vtk", ".vtp"):
        paths.append(path.with_suffix(".png"))
        if path.suffix.lower() == ".obj":
            paths.append(path.with_suffix(".mtl"))
    return paths


# ------------------------------------------------------------------------------------------------------------------
# shared helpers


def _build(path: Path, vertices, faces, **attributes) -> Mesh:
    """A Mesh from parsed arrays; Mesh's own validation errors get the file name."""
    try:
        return Mesh(vertices, faces, **attributes)
    except MeshError as error:
        raise MeshError(f"{path}: {error}") from None


def _check_counts(path: Path, limits: ReadLimits, n_vertices: int, n_faces: int) -> None:
    if n_vertices < 0 or n_faces < 0:
        raise MeshError(f"{path}: negative element count in the header")
    if n_faces > limits.max_faces or n_vertices > limits.max_vertices:
        raise MeshError(
            f"{path}: {n_vertices} vertices / {n_faces} faces is over the limit "
            f"({limits.max_vertices} / {limits.max_faces}); decimate the scan first or raise the limit"
        )


def triangulate_polygons(polygons: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons.

    Parameters
    ----------
    polygons : (m, k) int for m polygons of k corners, or a list of such blocks (one per corner count).

    Returns
    -------
    (sum of m * (k - 2), 3) int64 triangles, the triangles of one polygon consecutive, polygon order kept
    within each block.
    """
    blocks = [polygons] if isinstance(polygons, np.ndarray) else polygons
    triangles = []
    for block in blocks:
        block = np.asarray(block, dtype=np.int64)
        if block.size == 0:
            continue
        k = block.shape[1]
        if k < 3:
            raise MeshError(f"a face has {k} corners; a face needs at least 3")
        fan = np.stack([np.stack([block[:, 0], block[:, i], block[:, i + 1]], axis=1) for i in range(1, k - 1)], axis=1)
        triangles.append(fan.reshape(-1, 3))
    return np.concatenate(triangles) if triangles else np.zeros((0, 3), np.int64)


def _load_texture(path: Path, image_path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(image_path) as image:
            image = image.convert("RGBA" if image.mode in ("RGBA", "LA", "P") and "A" in image.getbands() else "RGB")
            return np.asarray(image, dtype=np.uint8)
    except (OSError, UnidentifiedImageError) as error:
        raise MeshError(f"{path}: texture image {image_path} is not readable ({error})") from None


def _texture_or_warning(path: Path, image_path: Path, warnings: list[str]) -> np.ndarray | None:
    if image_path.is_file():
        return _load_texture(path, image_path)
    warnings.append(f"texture image {image_path} not found; the mesh is read without its texture")
    return None


# ------------------------------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_UV_NAMES = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))
_COLOR_NAMES = (("red", "green", "blue", "alpha"), ("diffuse_red", "diffuse_green", "diffuse_blue", "diffuse_alpha"),
                ("r", "g", "b", "a"))


@dataclass
class _PlyProperty:
    name: str
    type: str  # numpy type code without byte order
    count_type: str | None = None  # set for list properties


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[_PlyProperty] = field(default_factory=list)


def _parse_ply_header(path: Path, head: bytes) -> tuple[str, list[_PlyElement], list[str], int]:
    """(format, elements, comments, body offset) from the start of a PLY file."""
    if not (head.startswith(b"ply\n") or head.startswith(b"ply\r\n")):
        raise MeshError(f"{path}: not a PLY file (it does not start with 'ply')")
    match = re.search(rb"end_header[ \t]*\r?\n", head)
    if match is None:
        raise MeshError(f"{path}: PLY header has no end_header line (truncated or not a PLY file)")
    lines = head[: match.start()].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[_PlyElement] = []
    comments: list[str] = []
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] == "obj_info":
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "comment":
                comments.append(line.strip()[len("comment"):].strip())
            elif words[0] == "element":
                elements.append(_PlyElement(words[1], int(words[2])))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    elements[-1].properties.append(_PlyProperty(words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
                else:
                    elements[-1].properties.append(_PlyProperty(words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError) as error:
            raise MeshError(f"{path}: bad PLY header line {number} {line.strip()!r} ({error})") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(f"{path}: unknown PLY format {fmt!r} (expected ascii, binary_little_endian or binary_big_endian)")
    return fmt, elements, comments, match.end()


def _read_ply(path: Path, limits: ReadLimits) -> Mesh:
    with open(path, "rb") as stream:
        head = stream.read(65536)
    fmt, elements, comments, body_start = _parse_ply_header(path, head)
    counts = {element.name: element.count for element in elements}
    _check_counts(path, limits, counts.get("vertex", 0), counts.get("face", 0))
    file_size = path.stat().st_size
    for element in elements:
        if element.count < 0:
            raise MeshError(f"{path}: PLY element {element.name!r} has a negative count")
    if fmt != "ascii":
        # Each record takes at least its scalar sizes plus one count per list: refuse counts the file cannot hold
        # before allocating anything from them.
        needed = sum(
            element.count * sum(np.dtype(p.count_type or p.type).itemsize for p in element.properties)
            for element in elements
        )
        if body_start + needed > file_size:
            raise MeshError(f"{path}: PLY file is truncated: the header declares {needed} bytes of data, "
                            f"the file holds {file_size - body_start}")
    raw = path.read_bytes()
    if fmt == "ascii":
        blocks = _read_ply_ascii_body(path, raw[body_start:], elements)
    else:
        blocks = _read_ply_binary_body(path, raw, body_start, elements, ">" if fmt == "binary_big_endian" else "<")
    return _ply_mesh(path, elements, blocks, comments)


def _fixed_layout(element: _PlyElement, list_lengths: list[int], order: str) -> np.dtype:
    fields = []
    lists = iter(list_lengths)
    for i, p in enumerate(element.properties):
        if p.count_type is None:
            fields.append((f"{i}", order + p.type))
        else:
            fields.append((f"{i}#count", order + p.count_type))
            fields.append((f"{i}", order + p.type, (next(lists),)))
    return np.dtype(fields)


def _read_ply_binary_body(path: Path, raw: bytes, offset: int, elements: list[_PlyElement], order: str) -> dict:
    """element name -> {property name: (count,) scalars, or list of (count, k) blocks + record ids for lists}."""
    blocks = {}
    for element in elements:
        has_lists = any(p.count_type for p in element.properties)
        if not has_lists:
            dtype = _fixed_layout(element, [], order)
            end = offset + dtype.itemsize * element.count
            if end > len(raw):
                raise MeshError(f"{path}: PLY file is truncated in element {element.name!r}")
            records = np.frombuffer(raw, dtype=dtype, count=element.count, offset=offset)
            blocks[element.name] = {p.name: records[f"{i}"] for i, p in enumerate(element.properties)}
            offset = end
            continue
        if element.count == 0:
            blocks[element.name] = {p.name: np.zeros((0, 3) if p.count_type else 0, dtype=p.type)
                                    for p in element.properties}
            continue
        # Guess a fixed layout from the first record (all triangles, all quads, ...), check it, else walk records.
        lengths, position = [], offset
        for p in element.properties:
            size = np.dtype(p.count_type or p.type).itemsize
            if position + size > len(raw):
                raise MeshError(f"{path}: PLY file is truncated in element {element.name!r}")
            if p.count_type:
                k = int(np.frombuffer(raw, dtype=order + p.count_type, count=1, offset=position)[0])
                lengths.append(k)
                position += size + k * np.dtype(p.type).itemsize
                if k < 0 or position > len(raw):
                    raise MeshError(f"{path}: PLY file is truncated in element {element.name!r} (a list of {k} "
                                    "values runs past the end of the file)")
            else:
                position += size
        dtype = _fixed_layout(element, lengths, order)
        end = offset + dtype.itemsize * element.count
        records = None
        if end <= len(raw):
            records = np.frombuffer(raw, dtype=dtype, count=element.count, offset=offset)
            names = [f"{i}#count" for i, p in enumerate(element.properties) if p.count_type]
            if not all(np.all(records[name] == k) for name, k in zip(names, lengths)):
                records = None
        if records is not None:
            blocks[element.name] = {p.name: records[f"{i}"] for i, p in enumerate(element.properties)}
            offset = end
        else:
            blocks[element.name], offset = _walk_binary_records(path, raw, offset, element, order)
    if offset < len(raw) and raw[offset:].strip(b"\0\r\n \t"):
        pass  # trailing bytes after the declared data are ignored (some writers pad)
    return blocks


def _walk_binary_records(path: Path, raw: bytes, offset: int, element: _PlyElement, order: str) -> tuple[dict, int]:
    """Record-by-record reader for elements whose lists change length (mixed triangles and quads)."""
    values: dict[str, list] = {p.name: [] for p in element.properties}
    types = {p.name: (np.dtype(order + (p.count_type or p.type)), np.dtype(order + p.type)) for p in element.properties}
    size = len(raw)
    for _ in range(element.count):
        for p in element.properties:
            head, item = types[p.name]
            if offset + head.itemsize > size:
                raise MeshError(f"{path}: PLY file is truncated in element {element.name!r}")
            value = np.frombuffer(raw, dtype=head, count=1, offset=offset)[0]
            offset += head.itemsize
            if p.count_type is None:
                values[p.name].append(value)
                continue
            k = int(value)
            if k < 0 or offset + k * item.itemsize > size:
                raise MeshError(f"{path}: PLY file is truncated in element {element.name!r}")
            values[p.name].append(np.frombuffer(raw, dtype=item, count=k, offset=offset))
            offset += k * item.itemsize
    return {p.name: (values[p.name] if p.count_type else np.asarray(values[p.name])) for p in element.properties}, offset


def _read_ply_ascii_body(path: Path, body: bytes, elements: list[_PlyElement]) -> dict:
    tokens = body.split()
    available = len(tokens)
    for element in elements:
        minimum = element.count * len(element.properties)
        if minimum > available:
            raise MeshError(f"{path}: PLY file is truncated: element {element.name!r} declares {element.count} "
                            f"records but the file has only {available} numbers left")
        available -= minimum
    blocks, start = {}, 0
    for element in elements:
        if element.count == 0:
            blocks[element.name] = {p.name: np.zeros((0, 3) if p.count_type else 0, dtype=p.type)
                                    for p in element.properties}
            continue
        # Fixed layout from the first record, checked on every record; else walk the records one by one.
        lengths, position = [], start
        try:
            for p in element.properties:
                if p.count_type:
                    lengths.append(int(tokens[position]))
                    position += 1 + lengths[-1]
                else:
                    position += 1
        except (IndexError, ValueError):
            raise MeshError(f"{path}: PLY file is truncated or malformed in element {element.name!r}") from None
        width = position - start
        end = start + width * element.count
        table = None
        if end <= len(tokens):
            try:
                table = np.array(tokens[start:end], dtype=np.float64).reshape(element.count, width)
            except ValueError:
                raise MeshError(f"{path}: PLY element {element.name!r} holds text that is not a number") from None
            column, columns, list_index = 0, {}, 0
            for p in element.properties:
                if p.count_type:
                    k = lengths[list_index]
                    list_index += 1
                    if not np.all(table[:, column] == k):
                        table = None
                        break
                    columns[p.name] = table[:, column + 1: column + 1 + k]
                    column += 1 + k
                else:
                    columns[p.name] = table[:, column]
                    column += 1
        if table is not None:
            blocks[element.name] = {name: values.astype(np.dtype(_prop(element, name).type)) for name, values in columns.items()}
            start = end
            continue
        values: dict[str, list] = {p.name: [] for p in element.properties}
        try:
            for _ in range(element.count):
                for p in element.properties:
                    if p.count_type:
                        k = int(tokens[start])
                        if k < 0 or start + 1 + k > len(tokens):
                            raise IndexError
                        values[p.name].append(np.array(tokens[start + 1: start + 1 + k], dtype=p.type))
                        start += 1 + k
                    else:
                        values[p.name].append(float(tokens[start]))
                        start += 1
        except IndexError:
            raise MeshError(f"{path}: PLY file is truncated in element {element.name!r}") from None
        except ValueError:
            raise MeshError(f"{path}: PLY element {element.name!r} holds text that is not a number") from None
        except OverflowError:
            raise MeshError(f"{path}: PLY element {element.name!r} holds a number out of its type's range") from None
        blocks[element.name] = {p.name: (values[p.name] if p.count_type else np.asarray(values[p.name])) for p in element.properties}
    return blocks


def _prop(element: _PlyElement, name: str) -> _PlyProperty:
    return next(p for p in element.properties if p.name == name)


def _list_to_blocks(values) -> list[tuple[np.ndarray, np.ndarray]]:
    """A list property as [(record ids (r,), values (r, k))] grouped by length k; accepts a fixed (count, k) array."""
    if isinstance(values, np.ndarray):
        return [(np.arange(len(values)), values)]
    lengths = np.array([len(v) for v in values], dtype=np.int64)
    groups = []
    for k in np.unique(lengths):
        ids = np.flatnonzero(lengths == k)
        groups.append((ids, np.stack([values[i] for i in ids]) if len(ids) else np.zeros((0, int(k)))))
    return groups


def _ply_mesh(path: Path, elements: list[_PlyElement], blocks: dict, comments: list[str]) -> Mesh:
    if "vertex" not in blocks:
        raise MeshError(f"{path}: PLY file has no vertex element")
    vertex = blocks["vertex"]
    if not all(axis in vertex for axis in "xyz"):
        raise MeshError(f"{path}: PLY vertex element lacks x, y or z")
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    uv = next((np.stack([vertex[a], vertex[b]], axis=1).astype(np.float64) for a, b in _UV_NAMES
               if a in vertex and b in vertex), None)
    colors = None
    for names in _COLOR_NAMES:
        present = [c for c in names if c in vertex]
        if len(present) >= 3 and present[:3] == list(names[:3]):
            colors = np.stack([vertex[c] for c in present], axis=1)
            if colors.dtype.kind == "f":
                colors = np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)
            else:
                colors = np.clip(colors, 0, 255).astype(np.uint8)
            break
    faces = np.zeros((0, 3), np.int64)
    corner_uv = None
    face = blocks.get("face")
    if face is not None:
        index_name = next((n for n in ("vertex_indices", "vertex_index") if n in face), None)
        if index_name is None:
            raise MeshError(f"{path}: PLY face element has no vertex_indices list")
        groups = _list_to_blocks(face[index_name])
        for _, polygon in groups:
            if polygon.shape[1] < 3:
                raise MeshError(f"{path}: a PLY face has {polygon.shape[1]} vertices; a face needs at least 3")
        order = np.concatenate([ids for ids, _ in groups]) if groups else np.zeros(0, np.int64)
        if len(groups) > 1:  # keep the file's face order for polygons of mixed sizes
            fan_counts = np.concatenate([np.full(len(ids), b.shape[1] - 2) for ids, b in groups])
            faces_by_group = triangulate_polygons([b for _, b in groups])
            rank = np.argsort(np.repeat(order, fan_counts), kind="stable")
            faces = faces_by_group[rank]
        else:
            faces = triangulate_polygons([b for _, b in groups])
        if "texcoord" in face:
            tex_groups = _list_to_blocks(face["texcoord"])
            if len(groups) == 1 and len(tex_groups) == 1 and tex_groups[0][1].shape[1] == 2 * groups[0][1].shape[1]:
                k = groups[0][1].shape[1]
                corners = triangulate_polygons(np.arange(k)[None, :])  # (k-2, 3) corner ids of one polygon's fan
                per_corner = tex_groups[0][1].reshape(-1, k, 2).astype(np.float64)
                corner_uv = per_corner[:, corners].reshape(-1, 3, 2)
            else:
                raise MeshError(f"{path}: PLY texcoord lists do not match the faces' corner counts")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        bad = int(faces.max()) if faces.max() >= len(vertices) else int(faces.min())
        raise MeshError(f"{path}: a face refers to vertex {bad}, outside [0, {len(vertices) - 1}]")
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise MeshError(f"{path}: vertex {bad} has a NaN or infinite coordinate")
    metadata: dict = {}
    warnings: list[str] = []
    if corner_uv is not None:
        if not np.isfinite(corner_uv).all():
            raise MeshError(f"{path}: texture coordinates contain NaN or infinite values")
        uv = None  # the per-corner uv are the texture coordinates; read_mesh welds the positions
    texture = None
    texture_name = next((c.split(None, 1)[1] for c in comments if c.lower().startswith("texturefile") and len(c.split()) > 1), None)
    if texture_name and (uv is not None or corner_uv is not None):
        texture = _texture_or_warning(path, path.parent / texture_name, warnings)
        metadata["texture_file"] = texture_name
    if warnings:
        metadata["warnings"] = warnings
    return _build(path, vertices, faces, uv=uv, colors=colors, texture=texture, metadata=metadata, wedge_uv=corner_uv)


def _write_ply(path: Path, mesh: Mesh) -> None:
    n, m = mesh.n_vertices, mesh.n_faces
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    header = ["ply", "format binary_little_endian 1.0", "comment written by Omote"]
    texture_path = None
    if mesh.texture is not None and mesh.uv is not None:
        texture_path = path.with_suffix(".png")
        header.append(f"comment TextureFile {texture_path.name}")
    header += [f"element vertex {n}", "property double x", "property double y", "property double z"]
    if mesh.uv is not None:
        fields += [("s", "<f8"), ("t", "<f8")]
        header += ["property double s", "property double t"]
    if mesh.colors is not None:
        names = "red green blue alpha".split()[: mesh.colors.shape[1]]
        fields += [(c, "u1") for c in names]
        header += [f"property uchar {c}" for c in names]
    header += [f"element face {m}", "property list uchar int vertex_indices"]
    if mesh.wedge_uv is not None:  # per-corner uv (MeshLab's layout): the seams without duplicated vertices
        header.append("property list uchar float texcoord")
    header.append("end_header")
    vertex_block = np.empty(n, dtype=fields)
    vertex_block["x"], vertex_block["y"], vertex_block["z"] = mesh.vertices.T
    if mesh.uv is not None:
        vertex_block["s"], vertex_block["t"] = mesh.uv.T
    if mesh.colors is not None:
        for i, c in enumerate("red green blue alpha".split()[: mesh.colors.shape[1]]):
            vertex_block[c] = mesh.colors[:, i]
    face_fields = [("count", "u1"), ("v", "<i4", (3,))]
    if mesh.wedge_uv is not None:
        face_fields += [("uv_count", "u1"), ("uv", "<f4", (6,))]
    face_block = np.empty(m, dtype=face_fields)
    face_block["count"] = 3
    face_block["v"] = mesh.faces
    if mesh.wedge_uv is not None:
        face_block["uv_count"] = 6
        face_block["uv"] = mesh.wedge_uv.reshape(m, 6)
    with open(path, "wb") as stream:
        stream.write(("\n".join(header) + "\n").encode("ascii"))
        stream.write(vertex_block.tobytes())
        stream.write(face_block.tobytes())
    if texture_path is not None:
        _save_texture(texture_path, mesh.texture)


def _save_texture(path: Path, texture: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(texture).save(path)


# ------------------------------------------------------------------------------------------------------------------
# OBJ


def _read_obj(path: Path, limits: ReadLimits) -> Mesh:
    text = path.read_bytes().decode("utf-8", errors="replace")
    positions: list[list[str]] = []
    texcoords: list[list[str]] = []
    corner_v: list[int] = []
    corner_t: list[int] = []
    polygon_sizes: list[int] = []
    materials: list[str] = []
    mtllibs: list[str] = []
    n_v = n_vt = 0
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        key = words[0]
        try:
            if key == "v":
                if len(words) < 4:
                    raise ValueError("a vertex needs x y z")
                positions.append(words[1:7] if len(words) >= 7 else words[1:4])
                n_v += 1
            elif key == "vt":
                if len(words) < 3:
                    raise ValueError("a texture coordinate needs u v")
                texcoords.append(words[1:3])
                n_vt += 1
            elif key == "f":
                corners = words[1:]
                if len(corners) < 3:
                    raise ValueError(f"a face needs at least 3 corners, this one has {len(corners)}")
                for corner in corners:
                    parts = corner.split("/")
                    v = int(parts[0])
                    v = v - 1 if v > 0 else n_v + v if v < 0 else None
                    if v is None or not 0 <= v < n_v:
                        raise ValueError(f"vertex index {parts[0]} refers to no vertex defined so far ({n_v})")
                    corner_v.append(v)
                    if len(parts) > 1 and parts[1]:
                        t = int(parts[1])
                        t = t - 1 if t > 0 else n_vt + t if t < 0 else None
                        if t is None or not 0 <= t < n_vt:
                            raise ValueError(f"texture index {parts[1]} refers to no vt defined so far ({n_vt})")
                        corner_t.append(t)
                    else:
                        corner_t.append(-1)
                polygon_sizes.append(len(corners))
                if len(polygon_sizes) > limits.max_faces:
                    _check_counts(path, limits, n_v, len(polygon_sizes))
            elif key == "mtllib":
                mtllibs.append(line.split(None, 1)[1].strip())
            elif key == "usemtl":
                materials.append(words[1] if len(words) > 1 else "")
        except ValueError as error:
            raise MeshError(f"{path}: line {number} {line.strip()[:60]!r}: {error}") from None
    _check_counts(path, limits, n_v, len(polygon_sizes))
    if n_v == 0:
        raise MeshError(f"{path}: the file has no vertices (no 'v' lines)")
    try:
        widths = {len(p) for p in positions}
        if widths <= {3} or widths <= {6}:
            table = np.array(positions, dtype=np.float64).reshape(n_v, -1)
        else:
            table = np.array([p[:3] for p in positions], dtype=np.float64).reshape(n_v, 3)
        uv_table = np.array(texcoords, dtype=np.float64).reshape(n_vt, 2)
    except ValueError as error:
        raise MeshError(f"{path}: a vertex or texture coordinate is not a number ({error})") from None
    vertices = table[:, :3]
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise MeshError(f"{path}: vertex {bad + 1} has a NaN or infinite coordinate")
    colors = table[:, 3:6] if table.shape[1] == 6 else None
    sizes = np.asarray(polygon_sizes, dtype=np.int64)
    corner_v_array = np.asarray(corner_v, dtype=np.int64)
    corner_t_array = np.asarray(corner_t, dtype=np.int64)
    faces, corner_texcoord = _triangulate_corners(sizes, corner_v_array, corner_t_array)
    metadata: dict = {}
    warnings: list[str] = []
    wedge_uv = None
    if len(corner_texcoord) and (corner_texcoord >= 0).all():
        wedge_uv = uv_table[corner_texcoord]  # read_mesh welds the positions
    elif len(corner_texcoord) and (corner_texcoord >= 0).any():
        warnings.append("some faces have texture coordinates and some do not; texture coordinates were dropped")
    texture = None
    if wedge_uv is not None and mtllibs:
        texture = _obj_texture(path, mtllibs, materials, warnings)
    if warnings:
        metadata["warnings"] = warnings
    return _build(path, vertices, faces, colors=colors, texture=texture, metadata=metadata, wedge_uv=wedge_uv)


def _triangulate_corners(sizes: np.ndarray, corner_v: np.ndarray, corner_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangles (m, 3) of vertex ids and of texcoord ids from flat polygon corners, in file order."""
    if sizes.size == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    fans = sizes - 2
    polygon = np.repeat(np.arange(len(sizes)), fans)
    within = np.arange(fans.sum()) - np.repeat(np.cumsum(fans) - fans, fans)  # 0..k-3 inside each polygon
    base = starts[polygon]
    corners = np.stack([base, base + within + 1, base + within + 2], axis=1)
    return corner_v[corners], corner_t[corners]


def _obj_texture(path: Path, mtllibs: list[str], materials: list[str], warnings: list[str]) -> np.ndarray | None:
    maps: dict[str, str] = {}
    for library in mtllibs:
        library_path = path.parent / library
        if not library_path.is_file():
            warnings.append(f"material library {library_path} not found; the mesh is read without its texture")
            continue
        current = ""
        for line in library_path.read_text(errors="replace").splitlines():
            words = line.split()
            if not words:
                continue
            if words[0] == "newmtl":
                current = words[1] if len(words) > 1 else ""
            elif words[0] == "map_Kd" and len(words) > 1:
                maps[current] = words[-1]  # options such as -s 1 1 1 come before the file name
    used = [m for m in dict.fromkeys(materials) if m in maps] or list(maps)
    if not used:
        return None
    if len({maps[m] for m in used}) > 1:
        warnings.append(f"the materials use {len(used)} texture images; only {maps[used[0]]} is kept")
    return _texture_or_warning(path, path.parent / maps[used[0]], warnings)


def _write_obj(path: Path, mesh: Mesh) -> None:
    lines = ["# written by Omote"]
    if mesh.texture is not None and mesh.uv is not None:
        mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
        mtl_path.write_text(f"newmtl scan\nKa 1 1 1\nKd 1 1 1\nmap_Kd {png_path.name}\n")
        _save_texture(png_path, mesh.texture)
        lines += [f"mtllib {mtl_path.name}", "usemtl scan"]
    if mesh.colors is not None:
        table = np.concatenate([mesh.vertices, mesh.colors[:, :3] / 255.0], axis=1)
        lines += ["v " + " ".join(f"{x:.17g}" if i < 3 else f"{x:.6g}" for i, x in enumerate(row)) for row in table.tolist()]
    else:
        lines += [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in mesh.vertices.tolist()]
    one = mesh.faces + 1
    if mesh.wedge_uv is not None:  # one vt per distinct corner uv: the seams without duplicated vertices
        first, inverse = unique_rows(mesh.wedge_uv.reshape(-1, 2))
        lines += [f"vt {u:.17g} {v:.17g}" for u, v in mesh.wedge_uv.reshape(-1, 2)[first].tolist()]
        texcoord = inverse.reshape(-1, 3) + 1
        lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(one.tolist(), texcoord.tolist())]
    elif mesh.uv is not None:
        lines += [f"vt {u:.17g} {v:.17g}" for u, v in mesh.uv.tolist()]
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in one.tolist()]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in one.tolist()]
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------------------------------------------------
# STL


def _weld(soup: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k*3, 3) triangle corners -> unique vertices (n, 3), faces (k, 3) (exactly equal corners are one vertex)."""
    vertices, inverse = np.unique(soup, axis=0, return_inverse=True)
    return vertices, inverse.reshape(-1, 3).astype(np.int64)


def _read_stl(path: Path, limits: ReadLimits) -> Mesh:
    raw = path.read_bytes()
    if len(raw) >= 84:
        n = struct.unpack_from("<I", raw, 80)[0]
        if len(raw) == 84 + 50 * n:
            _check_counts(path, limits, 3 * n, n)
            records = np.frombuffer(raw, dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")],
                                    count=n, offset=84)
            soup = records["corners"].reshape(-1, 3).astype(np.float64)
            return _stl_mesh(path, soup)
    head = raw[:5].lower()
    if head == b"solid":
        text = raw.decode("ascii", errors="replace")
        numbers = re.findall(r"vertex\s+(\S+)\s+(\S+)\s+(\S+)", text)
        if not numbers:
            raise MeshError(f"{path}: ASCII STL file has no vertices")
        if len(numbers) % 3:
            raise MeshError(f"{path}: ASCII STL file is truncated ({len(numbers)} vertices is not a multiple of 3)")
        try:
            soup = np.array(numbers, dtype=np.float64)
        except ValueError:
            raise MeshError(f"{path}: ASCII STL file holds a vertex that is not a number") from None
        return _stl_mesh(path, soup)
    if len(raw) >= 84:
        n = struct.unpack_from("<I", raw, 80)[0]
        raise MeshError(f"{path}: binary STL file is truncated or padded: it declares {n} triangles "
                        f"({84 + 50 * n} bytes), the file has {len(raw)} bytes")
    raise MeshError(f"{path}: not an STL file (too short for binary STL, no 'solid' keyword)")


def _stl_mesh(path: Path, soup: np.ndarray) -> Mesh:
    if not np.isfinite(soup).all():
        bad = int(np.flatnonzero(~np.isfinite(soup).all(axis=1))[0]) // 3
        raise MeshError(f"{path}: triangle {bad} has a NaN or infinite coordinate")
    vertices, faces = _weld(soup)
    return _build(path, vertices, faces)


def _write_stl(path: Path, mesh: Mesh) -> None:
    records = np.zeros(mesh.n_faces, dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
    records["normal"] = mesh.face_normals()
    records["corners"] = mesh.vertices[mesh.faces]
    with open(path, "wb") as stream:
        stream.write(b"binary STL written by Omote".ljust(80, b" "))
        stream.write(struct.pack("<I", mesh.n_faces))
        stream.write(records.tobytes())


# ------------------------------------------------------------------------------------------------------------------
# OFF


def _read_off(path: Path, limits: ReadLimits) -> Mesh:
    text = path.read_bytes().decode("ascii", errors="replace")
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    if not lines or not lines[0].upper().endswith("OFF") or len(lines[0]) > 5:
        raise MeshError(f"{path}: not an OFF file (the first line must be OFF or COFF)")
    keyword = lines[0].upper()
    if keyword not in ("OFF", "COFF"):
        raise MeshError(f"{path}: OFF variant {lines[0]!r} is not readable (OFF and COFF are)")
    try:
        n_v, n_f = (int(w) for w in lines[1].split()[:2])
    except (IndexError, ValueError):
        raise MeshError(f"{path}: OFF counts line must hold the vertex and face counts") from None
    _check_counts(path, limits, n_v, n_f)
    if 2 + n_v + n_f > len(lines):
        raise MeshError(f"{path}: OFF file is truncated: it declares {n_v} vertices and {n_f} faces "
                        f"but has only {len(lines) - 2} data lines")
    width = 7 if keyword == "COFF" else 3
    try:
        table = np.array([line.split()[:width] for line in lines[2: 2 + n_v]], dtype=np.float64)
        if table.shape != (n_v, width):
            raise ValueError(f"each vertex line needs {width} numbers")
        polygons = [line.split() for line in lines[2 + n_v: 2 + n_v + n_f]]
        sizes = np.array([int(words[0]) for words in polygons], dtype=np.int64)
        if np.any(sizes < 3):
            raise ValueError(f"face {int(np.flatnonzero(sizes < 3)[0])} has fewer than 3 corners")
        if any(len(words) < 1 + k for words, k in zip(polygons, sizes)):
            raise ValueError("a face line has fewer indices than its corner count")
        corner_v = np.array([int(i) for words, k in zip(polygons, sizes) for i in words[1: 1 + k]], dtype=np.int64)
    except ValueError as error:
        raise MeshError(f"{path}: malformed OFF data ({error})") from None
    vertices = table[:, :3]
    colors = None
    if keyword == "COFF":
        colors = table[:, 3:7]
        colors = np.clip(np.round(colors * (255.0 if colors.max(initial=0) <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
    faces, _ = _triangulate_corners(sizes, corner_v, corner_v)
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise MeshError(f"{path}: vertex {bad} has a NaN or infinite coordinate")
    if faces.size and (faces.min() < 0 or faces.max() >= n_v):
        raise MeshError(f"{path}: a face refers to vertex {int(faces.max() if faces.max() >= n_v else faces.min())}, "
                        f"outside [0, {n_v - 1}]")
    return _build(path, vertices, faces, colors=colors)


def _write_off(path: Path, mesh: Mesh) -> None:
    lines = ["COFF" if mesh.colors is not None else "OFF", f"{mesh.n_vertices} {mesh.n_faces} 0"]
    if mesh.colors is not None:
        rgba = mesh.colors if mesh.colors.shape[1] == 4 else np.c_[mesh.colors, np.full(mesh.n_vertices, 255, np.uint8)]
        lines += [f"{x:.17g} {y:.17g} {z:.17g} {r} {g} {b} {a}"
                  for (x, y, z), (r, g, b, a) in zip(mesh.vertices.tolist(), rgba.tolist())]
    else:
        lines += [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces.tolist()]
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------------------------------------------------
# VTK-read formats: .vtk .vtp .gltf .glb .wrl


class _VtkServer:
    """The process that forks one VTK reading child per file (core/io_child.py), started on first use."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._process: subprocess.Popen | None = None
        self._replies = None

    def _start(self) -> None:
        read_fd, write_fd = os.pipe()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            self._process = subprocess.Popen([sys.executable, "-m", "core.io_child", str(write_fd)],
                                             stdin=subprocess.PIPE, pass_fds=(write_fd,), env=env,
                                             stdout=subprocess.DEVNULL, text=True)
        finally:
            os.close(write_fd)
        self._replies = os.fdopen(read_fd, "r")
        if self._reply(120.0) != {"ready": True}:
            self._stop()
            raise MeshError("VTK formats cannot be read: the VTK reading process did not start "
                            "(is pyvista installed?)")

    def _reply(self, timeout_s: float) -> dict | None:
        ready, _, _ = select.select([self._replies], [], [], timeout_s)
        line = self._replies.readline() if ready else ""
        return json.loads(line) if line else None

    def _stop(self) -> None:
        if self._process is not None:
            self._process.kill()
            self._process.wait()
            self._replies.close()
        self._process = self._replies = None

    def read(self, path: Path, limits: ReadLimits, out: str) -> dict:
        """{"exit": code} | {"signal": n} | {"timeout": True} of the child that read `path` into `out`."""
        request = json.dumps({"path": str(path), "out": out, "limits": dataclasses.asdict(limits)}) + "\n"
        with self._lock:
            for attempt in (0, 1):  # a server that died (killed from outside) is started again once
                if self._process is None or self._process.poll() is not None:
                    self._stop()
                    self._start()
                try:
                    self._process.stdin.write(request)
                    self._process.stdin.flush()
                except (BrokenPipeError, OSError):
                    self._stop()
                    continue
                reply = self._reply(limits.vtk_timeout_s + 30.0)
                if reply is not None:
                    return reply
                self._stop()
                if attempt:
                    return {"timeout": True}
            return {"timeout": True}


_VTK_SERVER = _VtkServer()


def _physical_memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _read_with_vtk(path: Path, limits: ReadLimits) -> Mesh:
    """Read a VTK-read format in a child process (see the module docstring): a VTK crash becomes a MeshError."""
    suffix = path.suffix.lower()
    if suffix in (".gltf", ".glb"):
        _check_gltf_buffers(path)
    if suffix == ".vtk":
        _check_legacy_vtk_header(path)
    handle, out = tempfile.mkstemp(prefix="omote_vtk_", suffix=".npz")
    os.close(handle)
    try:
        status = _VTK_SERVER.read(path.resolve(), limits, out)
        if status.get("timeout"):
            raise MeshError(f"VTK could not read {path}: the reader took over {limits.vtk_timeout_s:g} s and was "
                            "stopped (a broken file, or raise ReadLimits.vtk_timeout_s)")
        if status.get("signal") or status.get("exit"):
            if status.get("signal"):
                number = int(status["signal"])
                try:
                    name = f", {signal.Signals(number).name}"
                except ValueError:
                    name = ""
                what = f"the reader crashed (signal {number}{name})"
            else:
                what = f"the reader process failed (exit status {status['exit']})"
            raise MeshError(f"VTK could not read {path}: {what}; the file is broken, truncated, too large for the "
                            f"{limits.vtk_memory_bytes / 1024**3:.0f} GB memory limit or not a {suffix} file")
        try:
            with np.load(out, allow_pickle=False) as stored:
                arrays = {name: stored[name] for name in stored.files}
        except (OSError, ValueError, EOFError) as error:
            raise MeshError(f"VTK could not read {path}: the reader process gave no result ({error})") from None
    finally:
        try:
            os.unlink(out)
        except OSError:
            pass
    if "error" in arrays:
        raise MeshError(str(arrays["error"]))
    if "bug" in arrays:  # not the file's fault: keep it visible as a bug, with the child's traceback
        raise RuntimeError(f"reading {path} with VTK failed in the reader process:\n{arrays['bug']}")
    return Mesh(arrays["vertices"], arrays["faces"], uv=arrays.get("uv"), colors=arrays.get("colors"),
                texture=arrays.get("texture"), metadata=json.loads(str(arrays["metadata"])))


def _vtk_child(path: str, limits: ReadLimits, out: str) -> None:
    """Body of the VTK reading child: limits its time and address space, reads, writes the result to `out` (.npz)."""
    import resource
    import traceback

    memory = limits.vtk_memory_bytes
    physical = _physical_memory_bytes()
    if physical:
        memory = min(memory, physical)
    for kind, value in ((resource.RLIMIT_AS, memory), (resource.RLIMIT_CPU, math.ceil(limits.vtk_timeout_s) + 1)):
        soft, hard = resource.getrlimit(kind)
        if hard != resource.RLIM_INFINITY:
            value = min(value, hard)
        if soft == resource.RLIM_INFINITY or value < soft:
            try:
                resource.setrlimit(kind, (value, hard))
            except (ValueError, OSError):
                pass
    try:
        mesh = _read_with_vtk_here(Path(path), limits)
        arrays = {"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.faces),
                  "metadata": np.array(json.dumps(mesh.metadata))}
        for name in ("uv", "colors", "texture"):
            if getattr(mesh, name) is not None:
                arrays[name] = np.asarray(getattr(mesh, name))
    except MeshError as error:
        arrays = {"error": np.array(str(error))}
    except MemoryError:
        arrays = {"error": np.array(f"VTK could not read {path}: the reader ran out of memory (limit "
                                    f"{memory / 1024**3:.1f} GB); the file is broken or too large")}
    except Exception:  # noqa: BLE001 - handed to the parent, which raises it as a bug
        arrays = {"bug": np.array(traceback.format_exc()[-4000:])}
    np.savez(out, **arrays)


def _read_with_vtk_here(path: Path, limits: ReadLimits) -> Mesh:
    """Read a VTK-read format in this process (only ever called in the child: VTK may abort the process)."""
    import pyvista as pv

    suffix = path.suffix.lower()
    try:
        if suffix in (".wrl", ".vrml"):
            dataset = _read_vrml(path)
        else:
            dataset = pv.read(str(path))
    except MeshError:
        raise
    except Exception as error:  # VTK readers raise many types, or print and return empty data
        raise MeshError(f"{path}: VTK could not read the file: empty, truncated or not a {suffix} file "
                        f"({type(error).__name__}: {error})") from None
    if isinstance(dataset, pv.MultiBlock):
        pieces = [block for block in dataset.recursive_iterator() if block is not None and block.n_points]
        if not pieces:
            raise MeshError(f"{path}: the file holds no mesh data")
        dataset = pieces[0] if len(pieces) == 1 else pv.merge(pieces)
    if dataset is None or dataset.n_points == 0:
        raise MeshError(f"{path}: the file has no vertices (empty, truncated or not a {suffix} file)")
    if not isinstance(dataset, pv.PolyData):
        dataset = dataset.extract_surface()
    _check_counts(path, limits, dataset.n_points, dataset.n_cells)
    surface = dataset.triangulate() if dataset.n_cells and not dataset.is_all_triangles else dataset
    vertices = np.asarray(surface.points, dtype=np.float64)
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise MeshError(f"{path}: vertex {bad} has a NaN or infinite coordinate")
    try:
        faces = np.asarray(surface.regular_faces, dtype=np.int64) if surface.n_cells else np.zeros((0, 3), np.int64)
    except ValueError as error:  # cell sizes VTK could not triangulate (broken offsets)
        raise MeshError(f"{path}: the file's cells are malformed ({error})") from None
    uv = surface.active_texture_coordinates
    if uv is None:
        uv = next((surface.point_data[name] for name in ("TEXCOORD_0", "textureCoords", "TCoords")
                   if name in surface.point_data), None)
    uv = None if uv is None else np.asarray(uv, dtype=np.float64)[:, :2]
    colors = next((np.asarray(surface.point_data[name]) for name in ("RGB", "RGBA", "Colors", "COLOR_0")
                   if name in surface.point_data and np.asarray(surface.point_data[name]).ndim == 2
                   and np.asarray(surface.point_data[name]).shape[1] in (3, 4)), None)
    metadata: dict = {}
    texture = None
    if uv is not None and suffix in (".vtk", ".vtp"):
        # VTK files cannot name a texture image; by convention it sits beside the file with the same stem.
        image = next((path.with_suffix(s) for s in _IMAGE_SUFFIXES if path.with_suffix(s).is_file()), None)
        if image is not None:
            texture = _load_texture(path, image)
            metadata["texture_file"] = image.name
    return _build(path, vertices, faces, uv=uv, colors=colors, texture=texture, metadata=metadata)


def _check_legacy_vtk_header(path: Path) -> None:
    """VTK's legacy reader crashes (segfault) on some broken headers, e.g. an unknown file version: check them first."""
    with open(path, "rb") as stream:
        head = stream.read(1024).split(b"\n", 4)
    match = re.fullmatch(rb"# vtk DataFile Version ([1-5])\.(\d)\s*", head[0]) if head else None
    if match is None:
        raise MeshError(f"{path}: not a .vtk file (the first line must be '# vtk DataFile Version 1.0'..'5.1')")
    if len(head) < 4 or head[2].strip().upper() not in (b"ASCII", b"BINARY"):
        raise MeshError(f"{path}: not a .vtk file: its legacy VTK header is truncated or malformed (line 3 must be "
                        "ASCII or BINARY)")
    if not head[3].strip().upper().startswith(b"DATASET "):
        raise MeshError(f"{path}: not a .vtk file: its legacy VTK header line 4 must be 'DATASET <type>'")


def _check_gltf_buffers(path: Path) -> None:
    """glTF readers crash or print on a missing or short binary buffer; check the JSON part first."""
    raw = path.read_bytes()
    if path.suffix.lower() == ".glb":
        if len(raw) < 20 or raw[:4] != b"glTF":
            raise MeshError(f"{path}: not a GLB file (no glTF magic)")
        length = struct.unpack_from("<I", raw, 8)[0]
        if length > len(raw):
            raise MeshError(f"{path}: GLB file is truncated: it declares {length} bytes, the file has {len(raw)}")
        return
    try:
        spec = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MeshError(f"{path}: not a glTF file (invalid JSON: {error})") from None
    if not isinstance(spec, dict):
        raise MeshError(f"{path}: not a glTF file (its JSON is a {type(spec).__name__}, not an object)")
    buffers = spec.get("buffers", [])
    for buffer in buffers if isinstance(buffers, list) else [None]:
        if not isinstance(buffer, dict):
            raise MeshError(f"{path}: not a glTF file ('buffers' must be a list of objects)")
        uri = buffer.get("uri", "")
        if not isinstance(uri, str):
            raise MeshError(f"{path}: not a glTF file (a buffer 'uri' is not a string)")
        if uri and not uri.startswith("data:") and not (path.parent / uri).is_file():
            raise MeshError(f"{path}: glTF buffer file {uri} not found")


def _read_vrml(path: Path):
    import pyvista as pv
    import vtk

    importer = vtk.vtkVRMLImporter()
    importer.SetFileName(str(path))
    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(True)
    importer.SetRenderWindow(window)
    importer.Update()
    actors = importer.GetRenderer().GetActors()
    actors.InitTraversal()
    pieces = []
    for _ in range(actors.GetNumberOfItems()):
        actor = actors.GetNextActor()
        mapper = actor.GetMapper()
        if mapper is None:
            continue
        mapper.Update()
        polydata = mapper.GetInput()
        if polydata is not None and polydata.GetNumberOfPoints():
            pieces.append(pv.wrap(polydata).copy())
    if not pieces:
        raise MeshError(f"{path}: the VRML file holds no mesh VTK can read (empty, truncated or not VRML 2.0)")
    return pieces[0] if len(pieces) == 1 else pv.merge(pieces)


def _write_with_vtk(path: Path, mesh: Mesh) -> None:
    import pyvista as pv

    mesh, _ = mesh.split_at_seams()  # VTK's texture coordinates are per point
    surface = pv.PolyData.from_regular_faces(np.array(mesh.vertices), np.array(mesh.faces))
    if mesh.uv is not None:
        surface.active_texture_coordinates = np.array(mesh.uv)
    if mesh.colors is not None:
        surface.point_data["RGBA" if mesh.colors.shape[1] == 4 else "RGB"] = np.array(mesh.colors)
    surface.save(str(path), binary=True)
    if mesh.texture is not None and mesh.uv is not None:
        _save_texture(path.with_suffix(".png"), mesh.texture)


# ------------------------------------------------------------------------------------------------------------------
# units

UNIT_SCALES = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
FACE_SIZE_MM = (120.0, 250.0)  # a face / head is this wide or tall
_TYPICAL_FACE_MM = 180.0


@dataclass(frozen=True)
class UnitGuess:
    """unit: 'mm', 'cm' or 'm'; scale_to_mm: multiply coordinates by this; reason: one sentence for the user;
    confident: whether the size in the guessed unit is a plausible face/head size."""

    unit: str
    scale_to_mm: float
    reason: str
    confident: bool


def guess_unit(mesh: Mesh) -> UnitGuess:
    """Guess the unit of `mesh` from its largest bounding-box side, assuming it is a face or a head.

    A face is about 120-250 mm across (a head with shoulders up to ~600 mm); the unit whose reading of the largest
    side is nearest (on a log scale) to 180 mm wins. Not confident when that reading is outside 50-700 mm.
    """
    low, high = mesh.bounds()
    extent = float((high - low).max())
    if extent <= 0:
        return UnitGuess("mm", 1.0, "the mesh has no extent; assuming millimetres", False)
    unit = min(UNIT_SCALES, key=lambda u: abs(np.log(extent * UNIT_SCALES[u] / _TYPICAL_FACE_MM)))
    size_mm = extent * UNIT_SCALES[unit]
    confident = 50.0 <= size_mm <= 700.0
    reason = (f"largest extent {extent:.4g} file units = {size_mm:.0f} mm if the file is in {unit}; a face is about "
              f"{FACE_SIZE_MM[0]:.0f}-{FACE_SIZE_MM[1]:.0f} mm across" + ("" if confident else " (unsure: not face-sized in any unit)"))
    return UnitGuess(unit, UNIT_SCALES[unit], reason, confident)


def to_millimetres(mesh: Mesh, unit: str) -> Mesh:
    """`mesh` with coordinates converted from `unit` ('mm', 'cm' or 'm') to millimetres."""
    if unit not in UNIT_SCALES:
        raise MeshError(f"unknown unit {unit!r}; use one of {', '.join(UNIT_SCALES)}")
    return mesh.with_vertices(mesh.vertices * UNIT_SCALES[unit])


# ------------------------------------------------------------------------------------------------------------------
# point clouds


def reconstruct_surface(mesh: Mesh, depth: int = 8, normals: np.ndarray | None = None) -> Mesh:
    """A surface through a point cloud by screened Poisson reconstruction (pymeshlab).

    Parameters
    ----------
    mesh : point cloud (faces are ignored) with at least 10 points.
    depth : octree depth; 8 gives ~2-3 mm detail on a face, each +1 doubles the resolution.
    normals : (n, 3) float oriented point normals; estimated from 10 neighbours (and oriented) when None.

    Returns
    -------
    Mesh (the Poisson surface, trimmed of faces far from the points is up to the caller's cleanup).
    """
    import pymeshlab

    if mesh.n_vertices < 10:
        raise MeshError(f"surface reconstruction needs at least 10 points, the cloud has {mesh.n_vertices}")
    if not 1 <= depth <= 14:
        raise MeshError(f"reconstruction depth must be in 1..14, got {depth}")
    meshset = pymeshlab.MeshSet()
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != mesh.vertices.shape:
            raise MeshError(f"normals must be {mesh.vertices.shape}, got {normals.shape}")
        meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(mesh.vertices), v_normals_matrix=normals))
    else:
        meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(mesh.vertices)))
        meshset.compute_normal_for_point_clouds(k=10, smoothiter=0)
    # pymeshlab's default of 16 OpenMP threads oversubscribes small machines badly (a 3000-point cloud at depth 5:
    # 18 s with 16 threads, 1 s with one, on a busy 2-core machine)
    threads = max(1, min(8, (os.cpu_count() or 2) // 2))
    meshset.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=True, threads=threads)
    result = meshset.current_mesh()
    return Mesh(result.vertex_matrix(), result.face_matrix(), metadata={**mesh.metadata, "reconstructed": "screened poisson"})


# ------------------------------------------------------------------------------------------------------------------
# pose


def rough_face_pose(mesh: Mesh, up_hint: np.ndarray | None = None) -> np.ndarray:
    """A rigid transform bringing a face scan roughly into the template frame (facing +z, up +y, centred).

    Method: the depth axis is the direction of the area-weighted mean face normal (a face scan's normals average to
    its facing direction even when it wraps round the cheeks; the smallest principal axis for a point cloud). It is
    signed so that the centre of the face (vertices near the depth axis) lies in front of the mean: a face is convex
    towards the viewer, nose and cheeks stand out of the border, whatever the file's winding. "Up" is the principal
    `up_hint` (a vector in the mesh's frame, e.g. (0, 1, 0) for a scanner writing y up) made
    perpendicular to the depth axis; without a hint, the principal axis of largest spread across the depth axis
    (faces are taller than wide), signed so that the upper half is the wider one (forehead and cheekbones wider
    than the chin).

    Limits: meant for a frontal, partial face scan. A whole head (no open front), a scan with much neck or
    shoulders, a face cropped wider than tall (give `up_hint`), or a strongly turned head can be wrong by 90 or 180 degrees; the landmarks
    refine the pose afterwards.

    Returns
    -------
    (4, 4) float homogeneous matrix T with [x', 1] = T @ [x, 1]; a proper rotation (det +1) and a translation.
    """
    points = mesh.vertices
    if len(points) < 4:
        raise MeshError(f"a pose needs at least 4 vertices, the mesh has {len(points)}")
    centre = points.mean(axis=0)
    offsets = points - centre
    tri = points[mesh.faces]
    mean_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    if np.linalg.norm(mean_normal) > 1e-12 * max(1.0, float(np.abs(offsets).max()) ** 2):
        depth = mean_normal / np.linalg.norm(mean_normal)
    else:
        depth = np.linalg.svd(offsets, full_matrices=False)[2][2]
    d = offsets @ depth
    lateral = np.linalg.norm(offsets - np.outer(d, depth), axis=1)
    central = lateral <= np.quantile(lateral, 0.15)
    if d[central].mean() < d.mean():
        depth = -depth
    if up_hint is not None:
        hint = np.asarray(up_hint, dtype=np.float64).reshape(3)
        up = hint - np.dot(hint, depth) * depth
        if np.linalg.norm(up) < 1e-6 * max(np.linalg.norm(hint), 1e-300):
            raise MeshError("up_hint is parallel to the face direction; give a vector roughly along the face's up")
    else:
        across_depth = offsets - np.outer(offsets @ depth, depth)
        _, _, axes = np.linalg.svd(across_depth, full_matrices=False)
        up, across = axes[0], axes[1]
        height = offsets @ up
        width = np.abs(offsets @ across)
        upper, lower = height > 0, height < 0
        if upper.any() and lower.any() and np.quantile(width[upper], 0.9) < np.quantile(width[lower], 0.9):
            up = -up
    x_axis = np.cross(up, depth)
    up = np.cross(depth, x_axis)
    rotation = np.stack([x_axis / np.linalg.norm(x_axis), up / np.linalg.norm(up), depth / np.linalg.norm(depth)])
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = -rotation @ centre
    return transform


def transform_mesh(mesh: Mesh, transform: np.ndarray) -> Mesh:
    """`mesh` with vertices mapped by a (4, 4) homogeneous transform (topology, uv, colours unchanged)."""
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise MeshError(f"a transform must be a (4, 4) matrix, got {transform.shape}")
    return mesh.with_vertices(mesh.vertices @ transform[:3, :3].T + transform[:3, 3])


def nose_tip_estimate(mesh: Mesh) -> np.ndarray:
    """(3,) the vertex standing out most along the face direction of :func:`rough_face_pose` (in mesh coordinates).

    Only a starting guess (e.g. for cropping a sphere around the face); it is fooled by hair, a hand or a chin that
    sticks out further than the nose.
    """
    transform = rough_face_pose(mesh)
    posed = mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    near_axis = np.linalg.norm(posed[:, :2], axis=1) <= 0.35 * np.abs(posed[:, :2]).max()
    candidates = np.flatnonzero(near_axis) if near_axis.any() else np.arange(len(posed))
    return np.array(mesh.vertices[candidates[np.argmax(posed[candidates, 2])]])


# -- OBJ geometry only (model files that share one topology, e.g. ICT-FaceKit's shapes) -----------------------------


def _obj_text_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8", errors="strict").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise MeshError(f"{path}: unreadable OBJ file ({error})") from None


def read_obj_positions(path: str | Path, expected: int | None = None) -> np.ndarray:
    """The ``v`` positions of an OBJ file in file order, (n, 3) float; `expected` checks the count.

    Unlike :func:`read_mesh` this never splits vertices at texture seams, so shape files of one morphable model keep
    their vertex correspondence; it is also much faster than a full parse.
    """
    path = Path(path)
    lines = [line[2:] for line in _obj_text_lines(path) if line.startswith("v ")]
    try:
        values = np.array(" ".join(lines).split(), dtype=np.float64)
    except ValueError:
        raise MeshError(f"{path}: garbled vertex line (a 'v' line holds something other than numbers)") from None
    if values.size != 3 * len(lines):
        raise MeshError(f"{path}: garbled vertex lines (each 'v' line must hold exactly x y z)")
    vertices = values.reshape(-1, 3)
    if expected is not None and len(vertices) != expected:
        raise MeshError(f"{path}: {len(vertices)} vertices where {expected} were expected; the file is truncated "
                        "or belongs to another model")
    if not np.isfinite(vertices).all():
        raise MeshError(f"{path}: NaN or infinite vertex coordinates")
    return vertices


def read_obj_polygons(path: str | Path) -> list[list[int]]:
    """The ``f`` polygons of an OBJ file as 0-based vertex ids (texture and normal ids dropped)."""
    path = Path(path)
    polygons = []
    for number, line in enumerate(_obj_text_lines(path), start=1):
        if line.startswith("f "):
            try:
                polygon = [int(corner.split("/")[0]) - 1 for corner in line[2:].split()]
            except ValueError:
                raise MeshError(f"{path}:{number}: garbled face line {line[:60]!r}") from None
            if len(polygon) < 3:
                raise MeshError(f"{path}:{number}: a face needs at least 3 corners")
            polygons.append(polygon)
    return polygons


def triangulate_polygon_list(polygons: list[list[int]]) -> np.ndarray:
    """Fan triangles (m, 3) int64 of polygons given as vertex-id lists, in order (quads -> 2 triangles)."""
    if not polygons:
        return np.zeros((0, 3), np.int64)
    sizes = np.array([len(p) for p in polygons], dtype=np.int64)
    corners = np.fromiter((v for p in polygons for v in p), dtype=np.int64, count=int(sizes.sum()))
    return _triangulate_corners(sizes, corners, corners)[0]
