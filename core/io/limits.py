"""Size limits of the mesh readers and the checks every reader makes before it allocates (no Qt)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core.errors import MeshError
from core.mesh import Mesh


@dataclass(frozen=True)
class ReadLimits:
    """Files larger than this are refused before they are loaded (decimate them in MeshLab first, or raise a limit)."""

    max_bytes: int = 2 * 1024**3
    max_faces: int = 20_000_000
    max_vertices: int = 20_000_000
    vtk_timeout_s: float = 300.0  # wall time of the child process that reads a VTK-read format
    vtk_memory_bytes: int = 16 * 1024**3  # its address-space limit (capped at the physical memory)


DEFAULT_LIMITS = ReadLimits()



def build_mesh(path: Path, vertices, faces, **attributes) -> Mesh:
    """A Mesh from parsed arrays; Mesh's own validation errors get the file name."""
    try:
        return Mesh(vertices, faces, **attributes)
    except MeshError as error:
        raise MeshError(f"{path}: {error}") from None


def check_counts(path: Path, limits: ReadLimits, n_vertices: int, n_faces: int) -> None:
    if n_vertices < 0 or n_faces < 0:
        raise MeshError(f"{path}: negative element count in the header")
    if n_faces > limits.max_faces or n_vertices > limits.max_vertices:
        raise MeshError(
            f"{path}: {n_vertices} vertices / {n_faces} faces is over the limit "
            f"({limits.max_vertices} / {limits.max_faces}); decimate the scan first or raise the limit"
        )

