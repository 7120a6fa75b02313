"""Wavefront OBJ: reader (v/vt/f, negative indices, polygons, mtllib + map_Kd texture, vertex colours), writer, and
the geometry-only readers of model files that share one topology."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import MeshError
from core.io.limits import DEFAULT_LIMITS, ReadLimits, build_mesh, check_counts, check_line_length, read_mesh_bytes
from core.io.polygons import triangulate_corners
from core.io.texture import Staged, as_is, save_texture, texture_or_warning
from core.mesh import Mesh, unique_rows
from core.safefile import TEXT_FILE_LIMIT, read_bytes, resolve_inside


def read_obj(path: Path, limits: ReadLimits) -> Mesh:
    positions: list[list[str]] = []
    texcoords: list[list[str]] = []
    corner_v: list[int] = []
    corner_t: list[int] = []
    polygon_sizes: list[int] = []
    materials: list[str] = []
    mtllibs: list[str] = []
    n_v = n_vt = n_triangles = 0
    text = read_mesh_bytes(path, limits).decode("utf-8", errors="replace")
    for number, line in enumerate(text.splitlines(), start=1):
        if len(line) > limits.max_line_bytes:  # before the line is split into words
            check_line_length(path, number, len(line), limits)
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
                if n_v > limits.max_vertices:
                    check_counts(path, limits, n_v, n_triangles)
            elif key == "vt":
                if len(words) < 3:
                    raise ValueError("a texture coordinate needs u v")
                texcoords.append(words[1:3])
                n_vt += 1
                if n_vt > limits.max_vertices:
                    raise MeshError(f"{path}: more than {limits.max_vertices} texture coordinates (over the "
                                    "vertex limit); decimate the scan first or raise the limit")
            elif key == "f":
                corners = words[1:]
                if len(corners) < 3:
                    raise ValueError(f"a face needs at least 3 corners, this one has {len(corners)}")
                n_triangles += len(corners) - 2  # checked before the corners are stored
                if n_triangles > limits.max_faces:
                    check_counts(path, limits, n_v, n_triangles)
                for corner in corners:
                    parts = corner.split("/")
                    v = int(parts[0])
                    v = v - 1 if v > 0 else n_v + v if v < 0 else None
                    if v is None or not 0 <= v < n_v:
                        raise ValueError(f"vertex index {parts[0][:40]} refers to no vertex defined so far ({n_v})")
                    corner_v.append(v)
                    if len(parts) > 1 and parts[1]:
                        t = int(parts[1])
                        t = t - 1 if t > 0 else n_vt + t if t < 0 else None
                        if t is None or not 0 <= t < n_vt:
                            raise ValueError(f"texture index {parts[1][:40]} refers to no vt defined so far ({n_vt})")
                        corner_t.append(t)
                    else:
                        corner_t.append(-1)
                polygon_sizes.append(len(corners))
            elif key == "mtllib":
                mtllibs.append(line.split(None, 1)[1].strip())
            elif key == "usemtl":
                materials.append(words[1] if len(words) > 1 else "")
        except ValueError as error:
            raise MeshError(f"{path}: line {number} {line.strip()[:60]!r}: {error}") from None
    check_counts(path, limits, n_v, n_triangles)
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
    faces, corner_texcoord = triangulate_corners(sizes, corner_v_array, corner_t_array)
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
    return build_mesh(path, vertices, faces, colors=colors, texture=texture, metadata=metadata, wedge_uv=wedge_uv)



def _obj_texture(path: Path, mtllibs: list[str], materials: list[str], warnings: list[str]) -> np.ndarray | None:
    maps: dict[str, str] = {}
    for library in mtllibs:
        try:
            library_path = resolve_inside(path.parent, library, "material library", MeshError)
            if not library_path.is_file():
                raise MeshError(f"material library {library_path} not found")
            text = read_bytes(library_path, "material library", TEXT_FILE_LIMIT, MeshError).decode("utf-8", "replace")
        except MeshError as refused:
            warnings.append(f"{refused}; the mesh is read without its texture")
            continue
        current = ""
        for line in text.splitlines():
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
    return texture_or_warning(path, maps[used[0]], warnings)


def write_obj(path: Path, mesh: Mesh, staged: Staged = as_is) -> None:
    lines = ["# written by Omote"]
    if mesh.texture is not None and mesh.uv is not None:
        mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
        staged(mtl_path).write_text(f"newmtl scan\nKa 1 1 1\nKd 1 1 1\nmap_Kd {png_path.name}\n")
        save_texture(staged(png_path), mesh.texture)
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
    staged(path).write_text("\n".join(lines) + "\n")



# -- OBJ geometry only (model files that share one topology, e.g. ICT-FaceKit's shapes) -----------------------------


def _obj_text_lines(path: Path) -> list[str]:
    try:
        return read_mesh_bytes(path, DEFAULT_LIMITS).decode("utf-8", errors="strict").splitlines()
    except UnicodeDecodeError as error:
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


