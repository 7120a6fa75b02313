"""What each cleanup step changed: the area it removed and added, and how far it moved the surface.

:func:`measure_change` compares a step's input and output meshes; :func:`run_pipeline_measured` runs a pipeline
step by step and measures every step (``omote clean`` prints the table, the Scan panel draws the change map). The
measures are geometric, so they hold for every step, whatever it does to the vertex ids:

* displacement of an output vertex: its distance from the step's input surface (exactly its motion for a step that
  keeps the topology, such as smoothing); 0 for a vertex the step kept in place;
* area removed: the input triangles that are gone (for a step that keeps vertex positions, the triangles not in the
  output; otherwise the input triangles whose centre lies farther than a quarter of the median edge from the output
  surface); area added likewise the other way round (hole patches).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.mesh import Mesh, unique_rows
from core.progress import Job


@dataclass(frozen=True, eq=False)
class StepChange:
    """What one step did.

    displacement_mm : (n_vertices_after,) float32, each output vertex's distance from the input surface.
    removed_faces : (k,) int, the input faces the step removed (ids in its input mesh).
    removed_triangles : (k, 3, 3) float32, their corners (to draw what was removed over the result).
    """

    kind: str
    label: str
    n_vertices_before: int
    n_vertices_after: int
    n_faces_before: int
    n_faces_after: int
    area_removed_mm2: float
    area_added_mm2: float
    max_displacement_mm: float
    mean_displacement_mm: float
    displacement_mm: np.ndarray
    removed_faces: np.ndarray
    removed_triangles: np.ndarray

    def as_dict(self) -> dict:
        """The numbers (no per-vertex arrays), for JSON."""
        return {name: getattr(self, name) for name in (
            "kind", "label", "n_vertices_before", "n_vertices_after", "n_faces_before", "n_faces_after",
            "area_removed_mm2", "area_added_mm2", "max_displacement_mm", "mean_displacement_mm")}


def _face_areas(mesh: Mesh, faces: np.ndarray | None = None) -> np.ndarray:
    """Areas of the faces `faces` (ids; all when None) of `mesh`."""
    tri = mesh.vertices[mesh.faces if faces is None else mesh.faces[faces]]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _surface_distance(points: np.ndarray, mesh: Mesh, upper: np.ndarray, above: float) -> np.ndarray:
    """Distances (k,) of `points` from the surface of `mesh`, given an upper bound `upper` (k,) for each (the
    distance to the nearest vertex); only points whose bound exceeds `above` are measured exactly."""
    distance = np.array(upper, dtype=np.float64)
    rest = np.flatnonzero(distance > above)
    if len(rest) and mesh.n_faces:
        from core.alignment import SurfaceIndex

        distance[rest] = np.minimum(distance[rest], SurfaceIndex(mesh).query(points[rest])[3])
    return distance


def _member(codes: np.ndarray, among: np.ndarray) -> np.ndarray:
    """(k,) bool: which of `codes` occur in `among` (int64; a sort and a binary search, faster than np.isin)."""
    if len(among) == 0:
        return np.zeros(len(codes), dtype=bool)
    ordered = np.sort(among)
    position = np.minimum(np.searchsorted(ordered, codes), len(ordered) - 1)
    return ordered[position] == codes


def _same_faces(keys_a: np.ndarray, keys_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For two (k, 3) int tables of sorted vertex triples: which rows of each also occur in the other."""
    size = int(max(keys_a.max(initial=0), keys_b.max(initial=0))) + 1
    if size < 2**21:  # one int64 per triple
        code_a = (keys_a[:, 0] * size + keys_a[:, 1]) * size + keys_a[:, 2]
        code_b = (keys_b[:, 0] * size + keys_b[:, 1]) * size + keys_b[:, 2]
        return _member(code_a, code_b), _member(code_b, code_a)
    _, group = unique_rows(np.concatenate([keys_a, keys_b]).astype(np.float64))
    group_a, group_b = group[: len(keys_a)], group[len(keys_a):]
    in_b = np.zeros(group.max() + 1 if len(group) else 0, dtype=bool)
    in_b[group_b] = True
    in_a = np.zeros_like(in_b)
    in_a[group_a] = True
    return in_b[group_a], in_a[group_b]


def _vertex_groups(before: Mesh, after: Mesh) -> tuple[np.ndarray, np.ndarray] | None:
    """Ids such that equal positions share one id, for the vertices of `before` and of `after`; None when some
    vertex of `after` is at no position of `before` (the step moved or made vertices)."""
    if after.n_vertices == before.n_vertices and np.array_equal(after.vertices, before.vertices):
        ids = np.arange(before.n_vertices)
        return ids, ids
    _, group = unique_rows(np.concatenate([before.vertices, after.vertices]))  # a hash: ~0.2 s per million
    group_before, group_after = group[: before.n_vertices], group[before.n_vertices:]
    in_before = np.zeros(group.max() + 1, dtype=bool)
    in_before[group_before] = True
    return (group_before, group_after) if in_before[group_after].all() else None


def measure_change(before: Mesh, after: Mesh, kind: str = "", label: str = "") -> StepChange:
    """What turned `before` into `after` (see the module docstring)."""
    from scipy.spatial import cKDTree

    zero = np.zeros(after.n_vertices, dtype=np.float32)
    removed = np.zeros(0, dtype=np.int64)
    area_removed = area_added = 0.0
    same_topology = before.n_vertices == after.n_vertices and np.array_equal(before.faces, after.faces)
    groups = None if same_topology else _vertex_groups(before, after)
    if same_topology:
        displacement = np.linalg.norm(after.vertices - before.vertices, axis=1)
    else:
        if groups is not None:  # every output vertex is an input vertex: triangles removed or added
            group_before, group_after = groups
            displacement = np.zeros(after.n_vertices)
            kept, new = _same_faces(np.sort(group_before[before.faces], axis=1),
                                    np.sort(group_after[after.faces], axis=1))
            removed = np.flatnonzero(~kept)
            area_removed = float(_face_areas(before, removed).sum())
            area_added = float(_face_areas(after, np.flatnonzero(~new)).sum())
        else:
            before_tree = cKDTree(before.vertices)
            nearest = before_tree.query(after.vertices)[0]
            edges = np.concatenate([before.faces[:, [0, 1]], before.faces[:, [1, 2]]])
            tolerance = 0.25 * float(np.median(np.linalg.norm(before.vertices[edges[:, 0]] - before.vertices[edges[:, 1]],
                                                              axis=1))) if before.n_faces else 0.0
            displacement = _surface_distance(after.vertices, before, nearest, 0.0)
            centres = before.vertices[before.faces].mean(axis=1)
            gone = _surface_distance(centres, after, cKDTree(after.vertices).query(centres)[0], tolerance) > tolerance
            removed = np.flatnonzero(gone)
            area_removed = float(_face_areas(before, removed).sum())
            after_centres = after.vertices[after.faces].mean(axis=1)
            upper = before_tree.query(after_centres)[0]
            added = _surface_distance(after_centres, before, upper, tolerance) > tolerance
            area_added = float(_face_areas(after)[added].sum())
    displacement = displacement.astype(np.float32) if len(displacement) else zero
    return StepChange(
        kind=kind, label=label, n_vertices_before=before.n_vertices, n_vertices_after=after.n_vertices,
        n_faces_before=before.n_faces, n_faces_after=after.n_faces, area_removed_mm2=area_removed,
        area_added_mm2=area_added, max_displacement_mm=float(displacement.max(initial=0.0)),
        mean_displacement_mm=float(displacement.mean()) if len(displacement) else 0.0,
        displacement_mm=displacement, removed_faces=removed,
        removed_triangles=before.vertices[before.faces[removed]].astype(np.float32))


@dataclass(frozen=True, eq=False)
class MeasuredCleanup:
    """The cleaned mesh, every step's change, and the change of the whole run (input -> result).

    step_maps : one (n_vertices of mesh,) float32 per step: that step's displacement carried to the result's
        vertices (each result vertex takes the value of the nearest vertex of the step's output), to draw every
        step's change map on the one result.
    """

    mesh: Mesh
    steps: tuple[StepChange, ...]
    total: StepChange
    step_maps: tuple[np.ndarray, ...] = ()


def _on_result(result: Mesh, outputs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, ...]:
    """Each step's per-vertex displacement (step output vertices (k, 3), values (k,)) on the result's vertices."""
    from scipy.spatial import cKDTree

    maps = []
    for vertices, values in outputs:
        if len(vertices) == result.n_vertices and np.array_equal(vertices, result.vertices):
            maps.append(values)
        elif not np.any(values):
            maps.append(np.zeros(result.n_vertices, dtype=np.float32))
        else:
            maps.append(values[cKDTree(vertices).query(result.vertices)[1]])
    return tuple(maps)


def run_pipeline_measured(mesh: Mesh, pipeline, landmarks: dict | None = None,
                          maps: bool = False) -> Job[MeasuredCleanup]:
    """Run `pipeline` (a core.cleanup.Pipeline) step by step on `mesh`, measuring each step; yields Progress.
    maps: also carry each step's change map to the result (:attr:`MeasuredCleanup.step_maps`).

    Slower than :func:`core.cleanup.run_pipeline` (each step's result is made a Mesh and compared with its input),
    the same result."""
    from core.cleanup import run_pipeline

    changes, outputs = [], []

    def measure(step, before: Mesh, after: Mesh) -> None:
        changes.append(measure_change(before, after, step.kind, step.label))
        outputs.append((after.vertices, changes[-1].displacement_mm))

    result = yield from run_pipeline(mesh, pipeline, landmarks, on_step=measure)
    total = measure_change(mesh, result, "pipeline", "whole pipeline")
    return MeasuredCleanup(result, tuple(changes), total, _on_result(result, outputs) if maps else ())


def format_changes(run: MeasuredCleanup) -> str:
    """A text table: one row per step and one for the whole run."""
    header = ("step", "faces", "area removed (mm^2)", "area added (mm^2)", "max moved (mm)", "mean moved (mm)")
    rows = [header]
    for change in run.steps + (run.total,):
        rows.append((change.kind, f"{change.n_faces_before} -> {change.n_faces_after}",
                     f"{change.area_removed_mm2:.1f}", f"{change.area_added_mm2:.1f}",
                     f"{change.max_displacement_mm:.3f}", f"{change.mean_displacement_mm:.4f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
                     for row in rows)
