"""PLY: ASCII and binary reader (vertex colours, uv, per-corner texcoord lists, TextureFile comments), binary writer."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import MeshError
from core.io.limits import ReadLimits, build_mesh, check_counts, integral_indices, read_head, read_mesh_bytes
from core.io.polygons import triangulate_polygons
from core.io.texture import Staged, as_is, save_texture, texture_or_warning
from core.mesh import Mesh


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
                    if _PLY_TYPES[words[2]][0] == "f":
                        raise ValueError(f"a list's count type must be an integer type, not {words[2]}")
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


def read_ply(path: Path, limits: ReadLimits) -> Mesh:
    head = read_head(path, limits, 65536)
    fmt, elements, comments, body_start = _parse_ply_header(path, head)
    counts = {element.name: element.count for element in elements}
    for element in elements:
        for p in element.properties:
            if element.name == "face" and p.name in ("vertex_indices", "vertex_index") and p.type[0] == "f":
                raise MeshError(f"{path}: PLY face property {p.name!r} is of a float type; vertex indices must be "
                                "integers")
    check_counts(path, limits, counts.get("vertex", 0), counts.get("face", 0))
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
    raw = read_mesh_bytes(path, limits)
    if fmt == "ascii":
        blocks = _read_ply_ascii_body(path, raw[body_start:], elements)
    else:
        blocks = _read_ply_binary_body(path, raw, body_start, elements, ">" if fmt == "binary_big_endian" else "<")
    return _ply_mesh(path, limits, blocks, comments)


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


def _most_ascii_tokens(elements: list[_PlyElement]) -> int:
    """The most numbers the declared elements can take (each list at its count type's largest length)."""
    return sum(element.count * sum(1 if p.count_type is None else 1 + int(np.iinfo(p.count_type).max)
                                   for p in element.properties) for element in elements)


def _read_ply_ascii_body(path: Path, body: bytes, elements: list[_PlyElement]) -> dict:
    # split no further than the declared data can reach: what follows stays one string, not a token per number
    most = _most_ascii_tokens(elements)
    tokens = body.split(None, most) if most < len(body) else body.split()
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
                    if lengths[-1] < 0:
                        raise MeshError(f"{path}: PLY element {element.name!r} has a list of negative length "
                                        f"{lengths[-1]}")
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
            blocks[element.name] = {name: _typed(path, element, _prop(element, name), values)
                                    for name, values in columns.items()}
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


def _typed(path: Path, element: _PlyElement, prop: _PlyProperty, values: np.ndarray) -> np.ndarray:
    """ASCII values (parsed as float64) in the property's type: integers must be whole and in range (never
    truncated or wrapped)."""
    kind = np.dtype(prop.type)
    if kind.kind not in "iu":
        return values.astype(kind)
    whole = integral_indices(path, values, f"PLY element {element.name!r} property {prop.name!r} value")
    info = np.iinfo(kind)
    if whole.size and (whole.min() < info.min or whole.max() > info.max):
        raise MeshError(f"{path}: PLY element {element.name!r} property {prop.name!r} holds a value out of the "
                        f"range of its type {kind.name}")
    return whole.astype(kind)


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


def _ply_mesh(path: Path, limits: ReadLimits, blocks: dict, comments: list[str]) -> Mesh:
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
        # max_faces holds for the triangles the polygons become (a 255-gon is 253 of them), checked before
        # triangulating
        check_counts(path, limits, len(vertices), sum(len(ids) * (b.shape[1] - 2) for ids, b in groups))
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
        texture = texture_or_warning(path, texture_name, warnings)
        metadata["texture_file"] = texture_name
    unit = next((c.split()[1] for c in comments if len(c.split()) == 2 and c.split()[0].lower() == "unit"), None)
    if unit in ("mm", "cm", "m"):
        metadata["unit"] = unit  # the unit the writer recorded (Omote writes it)
    if warnings:
        metadata["warnings"] = warnings
    return build_mesh(path, vertices, faces, uv=uv, colors=colors, texture=texture, metadata=metadata, wedge_uv=corner_uv)


def write_ply(path: Path, mesh: Mesh, staged: Staged = as_is) -> None:
    n, m = mesh.n_vertices, mesh.n_faces
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    header = ["ply", "format binary_little_endian 1.0", "comment written by Omote"]
    if mesh.metadata.get("unit") in ("mm", "cm", "m"):  # read back by read_ply, used by guess_unit
        header.append(f"comment unit {mesh.metadata['unit']}")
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
    with open(staged(path), "wb") as stream:
        stream.write(("\n".join(header) + "\n").encode("ascii"))
        stream.write(vertex_block.tobytes())
        stream.write(face_block.tobytes())
    if texture_path is not None:
        save_texture(staged(texture_path), mesh.texture)


