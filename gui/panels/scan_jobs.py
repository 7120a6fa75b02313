"""The Scan panel's worker jobs: generators over numpy and core (and the cleanup child process,
gui.cleanup_process) that touch no VTK and no widget. They stay in gui/, not core/jobs.py, because they make the
panels' shared display copy (gui.views.scan_display.display_of) and drive the GUI's pymeshlab child process.

    import_job(path)              -> ImportResult (the file, its unit guess, the scan in mm, its ScanInfo)
    convert_job(raw, unit)        -> (scan in mm, ScanInfo)
    reconstruct_job(cloud, depth) -> (surface, ScanInfo)          screened Poisson in the child process
    cleanup_job(mesh, pipeline)   -> (mesh, ScanInfo)             in the child process
    preview_job(mesh, pipeline)   -> (mesh, ScanInfo, MeasuredCleanup)
    describe_job(mesh)            -> ScanInfo
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core.cleanup import Pipeline
from core.io import guess_unit, read_mesh, to_millimetres
from core.meshstats import MeshStats, mesh_stats
from core.progress import Progress
from gui.cleanup_process import child_clean, child_clean_measured, child_reconstruct, in_child, start_child
from gui.views.scan_display import DisplayMesh, display_of


@dataclass(frozen=True, eq=False)
class ScanInfo:
    """What the UI needs to show one mesh: its statistics and what to draw (gui.views.scan_display.display_of: the
    mesh with its normals, or its decimated copy; None for a point cloud)."""

    stats: MeshStats
    display: DisplayMesh | None


def describe(mesh) -> ScanInfo:
    """Statistics and the display mesh (shared with the other panels through display_of's cache)."""
    return ScanInfo(mesh_stats(mesh), display_of(mesh))


@dataclass(frozen=True, eq=False)
class ImportResult:
    path: Path
    raw: object  # Mesh in the file's unit
    guess: object  # core.io.UnitGuess
    source: object  # Mesh in mm
    info: ScanInfo


def import_job(path: Path):
    # cleanup is likely next: the cleanup process starts now and imports while the file is read -- not on the UI
    # thread (forking holds the GIL for ~50 ms) and not beside the first frame of the scan (its import takes a core
    # for a second or two, and software OpenGL wants both)
    start_child()
    yield Progress(0.05, f"reading {path.name}")
    raw = read_mesh(path, allow_point_cloud=True)
    yield Progress(0.45, f"{path.name}: guessing the unit")
    guess = guess_unit(raw)
    source = to_millimetres(raw, guess.unit)
    yield Progress(0.55, f"{path.name}: statistics, normals and where the face is")
    info = describe(source)
    yield Progress(1.0, f"read {path.name}")
    return ImportResult(path, raw, guess, source, info)


def convert_job(raw, unit: str):
    yield Progress(0.1, f"converting from {unit} to mm")
    source = to_millimetres(raw, unit)
    yield Progress(0.4, "statistics and normals")
    return source, describe(source)


def reconstruct_job(cloud_mm, depth: int):
    message = f"reconstructing a surface through {cloud_mm.n_vertices:,} points (screened Poisson)"
    surface = yield from in_child(child_reconstruct, (cloud_mm, depth), message)
    yield Progress(0.85, "statistics and normals")
    return surface, describe(surface)


def cleanup_job(mesh, pipeline: Pipeline):
    """Run `pipeline` on `mesh` in the cleanup process, then describe the result; returns (mesh, ScanInfo)."""
    result = yield from in_child(child_clean, (mesh, pipeline), f"cleanup: {len(pipeline.steps)} step(s)")
    yield Progress(0.9, "statistics and normals of the result")
    return result, describe(result)


def preview_job(mesh, pipeline: Pipeline):
    """Run `pipeline` on `mesh` in the cleanup process step by step, measuring each step; returns (mesh, ScanInfo,
    core.cleanup_changes.MeasuredCleanup)."""
    measured = yield from in_child(child_clean_measured, (mesh, pipeline),
                                   f"cleanup preview: {len(pipeline.steps)} step(s), each measured")
    yield Progress(0.9, "statistics and normals of the result")
    return measured.mesh, describe(measured.mesh), measured


def describe_job(mesh):
    yield Progress(0.1, "statistics, normals and (above DISPLAY_FACES faces) the display copy")
    return describe(mesh)
