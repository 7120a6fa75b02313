"""Size limits of the mesh readers and the checks every reader makes before it allocates (no Qt).

Every reader opens its file through :func:`read_mesh_bytes` (a regular file within ``ReadLimits.max_bytes``, never a
FIFO or a device; text lines of at most ``ReadLimits.max_line_bytes``, :func:`check_line_length`), checks the counts
it will allocate with :func:`check_counts` (triangles after fan triangulation, not polygons) and turns the numbers
it parses into ints with :func:`parse_count` / :func:`integral_indices` (no OverflowError, no silent truncation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import MeshError
from core.mesh import Mesh
from core.safefile import check_regular_file


@dataclass(frozen=True)
class ReadLimits:
    """Files larger than this are refused before they are loaded (decimate them in MeshLab first, or raise a limit)."""

    max_bytes: int = 2 * 1024**3
    max_faces: int = 20_000_000
    max_vertices: int = 20_000_000
    vtk_timeout_s: float = 300.0  # wall time of the child process that reads a VTK-read format
    vtk_memory_bytes: int = 16 * 1024**3  # its address-space limit (capped at the physical memory)
    max_line_bytes: int = 16 * 1024**2  # the longest line of a text format (an OBJ face of ~2 million corners)


DEFAULT_LIMITS = ReadLimits()


def check_mesh_file(path: Path, limits: ReadLimits) -> int:
    """The size of the mesh file at `path`; MeshError unless it is a non-empty regular file within the limit."""
    size = check_regular_file(path, "mesh file", None, MeshError)
    if size == 0:
        raise MeshError(f"{path}: the file is empty")
    if size > limits.max_bytes:
        raise MeshError(
            f"{path}: the file is {size / 1024**3:.1f} GB, over the {limits.max_bytes / 1024**3:.1f} GB limit; "
            "decimate it first (e.g. MeshLab's quadric edge collapse) or raise the limit"
        )
    return size


def read_mesh_bytes(path: Path, limits: ReadLimits) -> bytes:
    """The whole mesh file (a regular file of at most ``limits.max_bytes``)."""
    size = check_mesh_file(path, limits)
    try:
        with open(path, "rb") as stream:
            # read what the file holds (not a buffer of max_bytes), and at most one byte over the limit
            data = stream.read(min(size, limits.max_bytes) + 1)
    except OSError as problem:
        raise MeshError(f"{path}: not a readable mesh file ({problem.strerror or problem})") from None
    if len(data) > size:
        raise MeshError(f"{path}: the file grew while it was read; read it again when it is complete")
    return data


def read_head(path: Path, limits: ReadLimits, size: int) -> bytes:
    """The first `size` bytes of the mesh file (a regular file, checked first)."""
    check_mesh_file(path, limits)
    with open(path, "rb") as stream:
        return stream.read(size)


def check_line_length(path: Path, number: int, length: int, limits: ReadLimits) -> None:
    """MeshError if line `number` of a text mesh file, `length` characters long, is over ``limits.max_line_bytes``
    (checked before the line is split into words: one 100 MB face line would be millions of strings)."""
    if length > limits.max_line_bytes:
        raise MeshError(f"{path}: line {number} is longer than {limits.max_line_bytes:,} characters (the limit "
                        "ReadLimits.max_line_bytes); the file is broken or not a text mesh file")


def parse_count(path: Path, text: str | bytes, what: str) -> int:
    """A non-negative integer count or index written as `text`; MeshError for anything else (1e20, 1.5, nan, -3)."""
    try:
        value = int(text)
    except (ValueError, TypeError):
        raise MeshError(f"{path}: {what} {text[:40]!r} is not a whole number") from None
    if value < 0:
        raise MeshError(f"{path}: {what} {value} is negative")
    return value


_INDEX_LIMIT = 2**62


def integral_indices(path: Path, values: np.ndarray, what: str) -> np.ndarray:
    """`values` (float, as parsed from text) as int64 when every one is a whole number in range; else MeshError
    (a float index such as 2.5 is refused, never truncated)."""
    values = np.asarray(values)
    if values.dtype.kind in "iu":
        return values.astype(np.int64)
    with np.errstate(invalid="ignore"):
        whole = np.isfinite(values) & (np.abs(values) < _INDEX_LIMIT)
        whole &= values == np.round(values)
    if not whole.all():
        bad = float(values.reshape(-1)[int(np.flatnonzero(~whole.reshape(-1))[0])])
        raise MeshError(f"{path}: {what} {bad:.17g} is not a whole number in range")
    return values.astype(np.int64)


def build_mesh(path: Path, vertices, faces, **attributes) -> Mesh:
    """A Mesh from parsed arrays; Mesh's own validation errors get the file name."""
    try:
        return Mesh(vertices, faces, **attributes)
    except MeshError as error:
        raise MeshError(f"{path}: {error}") from None


def check_counts(path: Path, limits: ReadLimits, n_vertices: int, n_faces: int) -> None:
    """MeshError unless `n_vertices` and `n_faces` (triangles, after fan triangulation) are within the limits."""
    if n_vertices < 0 or n_faces < 0:
        raise MeshError(f"{path}: negative element count in the header")
    if n_faces > limits.max_faces or n_vertices > limits.max_vertices:
        raise MeshError(
            f"{path}: {n_vertices} vertices / {n_faces} faces (triangles) is over the limit "
            f"({limits.max_vertices} / {limits.max_faces}); decimate the scan first or raise the limit"
        )

