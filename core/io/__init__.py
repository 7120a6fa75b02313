"""Reading and writing meshes, unit detection, surface reconstruction and a rough face pose.

Entry points
------------
``read_mesh(path) -> Mesh`` and ``write_mesh(path, mesh) -> Path``.

One module per format family: :mod:`core.io.ply`, :mod:`core.io.obj`, :mod:`core.io.stl_off`, :mod:`core.io.vtk`
(with its reading server :mod:`core.io.vtk_server`) and :mod:`core.io.gltf` (the checks before VTK's glTF reader);
shared :mod:`core.io.limits` (the size limits and the checks every reader makes before it allocates),
:mod:`core.io.polygons` (fan triangulation), :mod:`core.io.texture`; and :mod:`core.io.units`, :mod:`core.io.pose`,
:mod:`core.io.reconstruct`. Everything public is importable from ``core.io``.

Hostile files: only regular files are read (a FIFO, /dev/zero or a folder is refused before a byte is read); every
count a file declares is checked against :class:`ReadLimits` before anything is allocated from it (faces counted as
the triangles they become); counts and indices must be whole numbers in range; a file names other files (a glTF
buffer, an OBJ material library, a texture image) only inside its own folder. Outputs are written beside their
targets and renamed into place (:func:`write_mesh`).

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
``.vtk``/``.vtp``/``.gltf``/``.glb``/``.wrl`` are therefore read by :func:`core.io.vtk.vtk_child` in a child process
with a wall-time limit (``ReadLimits.vtk_timeout_s``) and an address-space limit
(``ReadLimits.vtk_memory_bytes``, ``resource.setrlimit(RLIMIT_AS)`` in the child). The child writes the arrays
(vertices, faces, uv, colours, texture, metadata) to a temporary ``.npz``; a crash, a timeout or a failed exit becomes
a :class:`MeshError` ("VTK could not read <file>: the reader crashed (signal 6, SIGABRT)"). The children are forked
by a small server, ``python -m core.io.vtk_server``, started once on the first VTK read (~1 s,
:class:`core.child_process.LazyChild`): a fresh interpreter that imports pyvista, so nothing of the caller (Qt, its
threads) is inherited and each read costs a fork, not an interpreter start with VTK imports
(``benchmarks/read_vtk_child.py`` measures the overhead). Not ``multiprocessing``: its spawn and forkserver children
re-import the caller's ``__main__`` module (the GUI, a script). Reads are serialised (one server, one child at a
time). VTK's log lines go to a file, not the terminal; the error line ends with VTK's first complaint. The numpy
readers (PLY, OBJ, STL, OFF) stay in-process: they are pure Python/numpy and raise ordinary exceptions.

Units and pose: everything inside Omote is millimetres. :func:`guess_unit` guesses the file's unit from the size of
a face, :func:`to_millimetres` converts, :func:`rough_face_pose` brings a face roughly to the template frame.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from core.errors import MeshError
from core.io.limits import DEFAULT_LIMITS, ReadLimits, check_counts, check_mesh_file
from core.io.obj import read_obj, read_obj_polygons, read_obj_positions, write_obj
from core.io.ply import read_ply, write_ply
from core.io.polygons import triangulate_corners, triangulate_polygon_list, triangulate_polygons
from core.io.pose import nose_tip_estimate, rough_face_pose, transform_mesh
from core.io.reconstruct import reconstruct_surface
from core.io.stl_off import read_off, read_stl, write_off, write_stl
from core.io.units import FACE_SIZE_MM, UNIT_SCALES, UnitGuess, guess_unit, to_millimetres
from core.io.vtk import read_with_vtk, write_with_vtk
from core.mesh import Mesh, weld_seams
from core.safefile import atomic_file, remove_stale_staging

__all__ = [
    "DEFAULT_LIMITS", "FACE_SIZE_MM", "READ_SUFFIXES", "UNIT_SCALES", "WRITE_SUFFIXES", "ReadLimits", "UnitGuess",
    "check_counts", "check_output_path", "guess_unit", "nose_tip_estimate", "read_mesh", "read_obj_polygons",
    "read_obj_positions", "read_scan_in_mm", "reconstruct_surface", "rough_face_pose", "to_millimetres", "transform_mesh",
    "triangulate_corners", "triangulate_polygon_list", "triangulate_polygons", "write_mesh", "written_paths",
]

READ_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".coff", ".vtk", ".vtp", ".gltf", ".glb", ".wrl", ".vrml")
WRITE_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".vtk", ".vtp")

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
    suffix = path.suffix.lower()
    if suffix not in READ_SUFFIXES:
        if not path.exists():
            raise MeshError(f"{path}: no such file")
        raise MeshError(f"{path}: unknown mesh format {suffix or '(no suffix)'!r}; readable: {', '.join(READ_SUFFIXES)}")
    check_mesh_file(path, limits)
    reader = {".ply": read_ply, ".obj": read_obj, ".stl": read_stl, ".off": read_off, ".coff": read_off}.get(
        suffix, read_with_vtk
    )
    with np.errstate(all="ignore"):  # a broken file's NaN or overflow is checked, not printed as a warning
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
    ``.png``): :func:`written_paths`. Every file is written beside its target under a hidden staging name and
    renamed into place when all are complete (:func:`core.safefile.atomic_file`): a failed or killed write leaves
    no new, empty or truncated file at the targets (a killed one's staging is removed by the next write there).
    """
    path = Path(path)
    check_output_path(path)
    writers = {".ply": write_ply, ".obj": write_obj, ".stl": write_stl, ".off": write_off,
               ".vtk": write_with_vtk, ".vtp": write_with_vtk}
    folder = path.parent.resolve()
    if folder not in _CLEANED_FOLDERS:  # once per folder and process: an export writes thousands of meshes there
        remove_stale_staging(folder)
        _CLEANED_FOLDERS.add(folder)
    with contextlib.ExitStack() as outputs:
        staging: dict[Path, Path] = {}

        def staged(target: Path) -> Path:
            if target not in staging:
                staging[target] = outputs.enter_context(atomic_file(target))
            return staging[target]

        staged(path)  # staged first, so renamed into place last: after its texture and material files
        writers[path.suffix.lower()](path, mesh, staged)
    return path


_CLEANED_FOLDERS: set[Path] = set()


def read_scan_in_mm(path: str | Path, unit: str = "auto", reconstruct: bool = False):
    """(mesh in mm, the unit used, the :class:`UnitGuess`) for a scan file: `unit` "auto" takes the unit the file
    records, else the guess from its size; a point cloud is reconstructed into a surface when `reconstruct`."""
    mesh = read_mesh(path, allow_point_cloud=reconstruct)
    if mesh.is_point_cloud:
        mesh = reconstruct_surface(mesh)
    guess = guess_unit(mesh)
    used = guess.unit if unit == "auto" else unit
    return to_millimetres(mesh, used), used, guess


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


