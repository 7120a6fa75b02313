"""The VTK-read formats (.vtk .vtp .gltf .glb .wrl), read in a child process; the VTK writers (.vtk .vtp).

See :mod:`core.io` for why the reads happen in a child; the child's server is :mod:`core.io.vtk_server`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import select
import signal
import subprocess
import tempfile
from pathlib import Path
from typing import TextIO

import numpy as np

from core.child_process import LazyChild, fresh_interpreter
from core.errors import MeshError
from core.io.gltf import check_gltf_file
from core.io.limits import ReadLimits, build_mesh, check_counts
from core.io.texture import IMAGE_SUFFIXES, Staged, as_is, load_texture, save_texture
from core.mesh import Mesh


class _VtkServer:
    """The process that forks one VTK reading child per file (core/io/vtk_server.py), started on first use
    (:class:`core.child_process.LazyChild`)."""

    def __init__(self) -> None:
        self._child = LazyChild(self._start, self._stop, alive=lambda handle: handle[0].poll() is None)

    @property
    def pid(self) -> int | None:
        """The server's process id while it runs."""
        return None if self._child.handle is None else self._child.handle[0].pid

    @staticmethod
    def _start() -> tuple[subprocess.Popen, TextIO]:
        read_fd, write_fd = os.pipe()
        try:
            process = fresh_interpreter("core.io.vtk_server", str(write_fd), stdin=subprocess.PIPE, pass_fds=(write_fd,),
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)
        except BaseException:
            os.close(read_fd)
            raise
        finally:
            os.close(write_fd)
        handle = (process, os.fdopen(read_fd, "r"))
        if _reply(handle[1], 120.0) != {"ready": True}:
            _VtkServer._stop(handle)
            raise MeshError("VTK formats cannot be read: the VTK reading process did not start "
                            "(is pyvista installed?)")
        return handle

    @staticmethod
    def _stop(handle: tuple[subprocess.Popen, TextIO]) -> None:
        process, replies = handle
        process.kill()
        process.wait()
        for stream in (process.stdin, replies):
            try:
                stream.close()
            except OSError:
                pass

    def read(self, path: Path, limits: ReadLimits, out: str) -> dict:
        """{"exit": code} | {"signal": n} | {"timeout": True} of the child that read `path` into `out`."""
        request = json.dumps({"path": str(path), "out": out, "limits": dataclasses.asdict(limits)}) + "\n"
        with self._child.lock:
            for attempt in (0, 1):  # a server that died (killed from outside) is started again once
                process, replies = self._child.get()
                try:
                    process.stdin.write(request)
                    process.stdin.flush()
                except (BrokenPipeError, OSError):
                    self._child.stop()
                    continue
                reply = _reply(replies, limits.vtk_timeout_s + 30.0)
                if reply is not None:
                    return reply
                self._child.stop()
                if attempt:
                    return {"timeout": True}
            return {"timeout": True}


def _reply(replies: TextIO, timeout_s: float) -> dict | None:
    ready, _, _ = select.select([replies], [], [], timeout_s)
    line = replies.readline() if ready else ""
    return json.loads(line) if line else None


_VTK_SERVER = _VtkServer()


def _physical_memory_bytes() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def read_with_vtk(path: Path, limits: ReadLimits) -> Mesh:
    """Read a VTK-read format in a child process (see the module docstring): a VTK crash becomes a MeshError."""
    suffix = path.suffix.lower()
    if suffix in (".gltf", ".glb"):
        check_gltf_file(path, limits)
    if suffix == ".vtk":
        _check_legacy_vtk_header(path)
    handle, out = tempfile.mkstemp(prefix="omote_vtk_", suffix=".npz")
    os.close(handle)
    try:
        status = _VTK_SERVER.read(path.resolve(), limits, out)
        said = _vtk_said(out + ".log")
        if status.get("timeout"):
            raise MeshError(f"VTK could not read {path}: the reader took over {limits.vtk_timeout_s:g} s and was "
                            f"stopped (a broken file, or raise ReadLimits.vtk_timeout_s){said}")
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
                            f"{limits.vtk_memory_bytes / 1024**3:.0f} GB memory limit or not a {suffix} file{said}")
        try:
            with np.load(out, allow_pickle=False) as stored:
                arrays = {name: stored[name] for name in stored.files}
        except (OSError, ValueError, EOFError) as error:
            raise MeshError(f"VTK could not read {path}: the reader process gave no result ({error})") from None
    finally:
        for name in (out, out + ".log"):
            try:
                os.unlink(name)
            except OSError:
                pass
    if "error" in arrays:
        raise MeshError(str(arrays["error"]) + said)
    if "bug" in arrays:  # not the file's fault: keep it visible as a bug, with the child's traceback
        raise RuntimeError(f"reading {path} with VTK failed in the reader process:\n{arrays['bug']}")
    return Mesh(arrays["vertices"], arrays["faces"], uv=arrays.get("uv"), colors=arrays.get("colors"),
                texture=arrays.get("texture"), metadata=json.loads(str(arrays["metadata"])))


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_LOG_TAIL_BYTES = 8192


def _vtk_said(log: str) -> str:
    """`` (VTK: <its last error line>)`` from the reading child's captured output, or ''.

    VTK's readers print coloured log lines (about 30 for a broken .vtp); the child's stdout and stderr go to `log`,
    never to the terminal, and the error names only VTK's first complaint, on the same line."""
    try:
        with open(log, "rb") as stream:
            stream.seek(0, os.SEEK_END)
            stream.seek(max(0, stream.tell() - _LOG_TAIL_BYTES))
            text = stream.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    lines = [" ".join(_ANSI.sub("", line).split()) for line in text.splitlines()]
    lines = [line for line in lines if line]
    if not lines:
        return ""
    line = next((line.split("ERR| ", 1)[1] for line in lines if "ERR| " in line),
                next((line.split(":", 2)[-1] for line in lines if line.startswith("ERROR:")), lines[-1]))
    line = re.sub(r" \(0x[0-9a-fA-F]+\)", "", line)  # VTK's object addresses say nothing to a user
    return f" (VTK: {line[:200]})"


def vtk_child(path: str, limits: ReadLimits, out: str) -> None:
    """Body of the VTK reading child: limits its time and address space, sends its output (VTK's log) to
    ``<out>.log``, reads, writes the result to `out` (.npz)."""
    import resource
    import traceback

    log = os.open(out + ".log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.close(log)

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
        with np.errstate(all="ignore"):
            mesh = read_with_vtk_here(Path(path), limits)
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


def read_with_vtk_here(path: Path, limits: ReadLimits) -> Mesh:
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
    check_counts(path, limits, dataset.n_points, max(dataset.n_cells, _triangle_count(dataset)))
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
        image = next((path.with_suffix(s) for s in IMAGE_SUFFIXES if path.with_suffix(s).is_file()), None)
        if image is not None:
            texture = load_texture(path, image)
            metadata["texture_file"] = image.name
    return build_mesh(path, vertices, faces, uv=uv, colors=colors, texture=texture, metadata=metadata)


def _triangle_count(surface) -> int:
    """The triangles `surface` (PolyData) becomes once triangulated: k - 2 per polygon or strip of k points, counted
    from the cell offsets before anything is triangulated."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    total = 0
    for cells in (surface.GetPolys(), surface.GetStrips()):
        if cells is None or not cells.GetNumberOfCells():
            continue
        sizes = np.diff(vtk_to_numpy(cells.GetOffsetsArray()).astype(np.int64))
        total += int(np.clip(sizes - 2, 0, None).sum())
    return total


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


def write_with_vtk(path: Path, mesh: Mesh, staged: Staged = as_is) -> None:
    import pyvista as pv

    mesh, _ = mesh.split_at_seams()  # VTK's texture coordinates are per point
    surface = pv.PolyData.from_regular_faces(np.array(mesh.vertices), np.array(mesh.faces))
    if mesh.uv is not None:
        surface.active_texture_coordinates = np.array(mesh.uv)
    if mesh.colors is not None:
        surface.point_data["RGBA" if mesh.colors.shape[1] == 4 else "RGB"] = np.array(mesh.colors)
    out = staged(path)
    if out == path:
        surface.save(str(path), binary=True)
    else:  # VTK chooses the format by the suffix: write beside the staging path under it, then move it there
        named = out.with_name(out.name + path.suffix)
        try:
            surface.save(str(named), binary=True)
            os.replace(named, out)
        finally:
            if named.exists():
                named.unlink()
    if mesh.texture is not None and mesh.uv is not None:
        save_texture(staged(path.with_suffix(".png")), mesh.texture)


