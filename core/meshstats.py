"""Statistics of a scan mesh: counts, pieces, holes, non-manifold edges, size and area.

Used by ``omote clean`` / ``omote mesh info`` and the Scan panel. Topology (pieces, boundary loops, non-manifold
edges) is computed on the mesh as stored: the mesh the cleanup filters see. (Files are read with one vertex per
position and uv seams per corner, see :mod:`core.mesh`, so seams are no holes for either.)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.mesh import Mesh


@dataclass(frozen=True)
class MeshStats:
    """bbox_min / bbox_max : (3,) mm; area_mm2 : total triangle area."""

    n_vertices: int
    n_faces: int
    n_unreferenced_vertices: int
    n_pieces: int
    n_boundary_loops: int
    n_non_manifold_edges: int
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    area_mm2: float

    @property
    def size_mm(self) -> tuple[float, float, float]:
        return tuple(float(b - a) for a, b in zip(self.bbox_min, self.bbox_max))

    def as_dict(self) -> dict:
        return {**asdict(self), "size_mm": self.size_mm}


def edge_face_counts(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (e, 2) (smaller id first) and how many faces use each, (e,)."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges.sort(axis=1)
    keys = edges[:, 0] * np.int64(n_vertices) + edges[:, 1]
    unique_keys, counts = np.unique(keys, return_counts=True)
    return np.stack([unique_keys // n_vertices, unique_keys % n_vertices], axis=1), counts


def face_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Connected pieces of a triangle mesh (faces sharing a vertex are connected).

    Returns
    -------
    number of pieces, (m,) int piece label of each face.
    """
    if len(faces) == 0:
        return 0, np.zeros(0, np.int64)
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    _, vertex_label = connected_components(graph, directed=False)
    used_labels, face_label = np.unique(vertex_label[faces[:, 0]], return_inverse=True)
    return int(len(used_labels)), face_label.reshape(-1)


def boundary_loop_labels(boundary_edges: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Boundary loops: connected groups of boundary edges (edges used by one face), (b, 2) int.

    Returns
    -------
    number of loops, (b,) int loop label of each edge (0 .. loops - 1).
    """
    if len(boundary_edges) == 0:
        return 0, np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(boundary_edges), np.int8), (boundary_edges[:, 0], boundary_edges[:, 1])),
                       shape=(n_vertices, n_vertices))
    _, label = connected_components(graph, directed=False)
    used, edge_label = np.unique(label[boundary_edges[:, 0]], return_inverse=True)
    return int(len(used)), edge_label.reshape(-1)


def boundary_loop_count(boundary_edges: np.ndarray, n_vertices: int) -> int:
    """Number of boundary loops (see :func:`boundary_loop_labels`)."""
    return boundary_loop_labels(boundary_edges, n_vertices)[0]


def mesh_stats(mesh: Mesh) -> MeshStats:
    """Counts, pieces, boundary loops (holes plus outer borders), non-manifold edges, bounding box and area."""
    faces, n_topology = np.asarray(mesh.faces), mesh.n_vertices
    referenced = np.zeros(mesh.n_vertices, dtype=bool)
    referenced[np.asarray(mesh.faces).reshape(-1)] = True
    if len(faces):
        edges, counts = edge_face_counts(faces, n_topology)
        n_pieces, _ = face_components(faces, n_topology)
        n_loops = boundary_loop_count(edges[counts == 1], n_topology)
        n_non_manifold = int((counts > 2).sum())
    else:
        n_pieces = n_loops = n_non_manifold = 0
    low, high = mesh.bounds() if mesh.n_vertices else (np.zeros(3), np.zeros(3))
    return MeshStats(
        n_vertices=mesh.n_vertices,
        n_faces=mesh.n_faces,
        n_unreferenced_vertices=int((~referenced).sum()),
        n_pieces=n_pieces,
        n_boundary_loops=n_loops,
        n_non_manifold_edges=n_non_manifold,
        bbox_min=tuple(float(x) for x in low),
        bbox_max=tuple(float(x) for x in high),
        area_mm2=mesh.area(),
    )


def format_stats(columns: dict[str, MeshStats]) -> str:
    """A text table of statistics, one column per entry (e.g. {"before": ..., "after": ...})."""
    rows = [
        ("vertices", lambda s: f"{s.n_vertices}"),
        ("faces", lambda s: f"{s.n_faces}"),
        ("unreferenced vertices", lambda s: f"{s.n_unreferenced_vertices}"),
        ("pieces", lambda s: f"{s.n_pieces}"),
        ("boundary loops (holes)", lambda s: f"{s.n_boundary_loops}"),
        ("non-manifold edges", lambda s: f"{s.n_non_manifold_edges}"),
        ("size x y z (mm)", lambda s: " x ".join(f"{v:.1f}" for v in s.size_mm)),
        ("bbox min (mm)", lambda s: " ".join(f"{v:.1f}" for v in s.bbox_min)),
        ("bbox max (mm)", lambda s: " ".join(f"{v:.1f}" for v in s.bbox_max)),
        ("area (mm^2)", lambda s: f"{s.area_mm2:.1f}"),
    ]
    names = list(columns)
    table = [[""] + names] + [[label] + [render(columns[n]) for n in names] for label, render in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return "\n".join("  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
                     for row in table)


def points_off_surface(mesh: Mesh, points: dict, unit: str | None = None) -> str | None:
    """Why named points (landmarks, in the mesh's frame and unit) do not belong on this surface, or None.

    A user's landmarks lie on the scan (a few millimetres off at most) and several of them span a face (the outer
    eye corners alone are ~90 mm apart). When most of them lie more than 10 mm from the surface, or three or more
    lie within 10 mm, or within 5% of the scan's size, of one another, they are in another unit, pose or scan: fitting them anyway gives a collapsed
    or absurd fit. Tried first: the points scaled by a power of ten (a truth file in cm given with a scan in mm);
    the message then names the units. `unit` is the mesh's (mm, cm or m; default: mm).

    points : name -> (3,) float.
    """
    names = list(points)
    if len(names) == 0 or mesh.n_vertices == 0:
        return None
    from scipy.spatial import cKDTree

    from core.io.units import UNIT_SCALES

    unit = unit if unit in UNIT_SCALES else "mm"
    mm = UNIT_SCALES[unit]  # millimetres per scan unit
    xyz = np.asarray([points[n] for n in names], dtype=np.float64)
    tree = cKDTree(mesh.vertices)
    low, high = np.percentile(mesh.vertices, [2, 98], axis=0)
    least_spread = max(10.0, 0.05 * float(np.linalg.norm(high - low)) * mm)  # mm

    def problem(candidate: np.ndarray) -> tuple[float, float]:
        gap = float(np.median(tree.query(candidate)[0])) * mm
        spread = float(np.linalg.norm(np.ptp(candidate, axis=0))) * mm if len(candidate) >= 3 else np.inf
        return gap, spread

    def fits(gap: float, spread: float) -> bool:
        return gap <= 10.0 and spread >= least_spread

    gap, spread = problem(xyz)
    if fits(gap, spread):
        return None
    listed = f"{len(names)} points ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''})"
    if spread < least_spread:
        where = f"{listed} lie within {spread / mm:.3g} {unit} of one another, not across a face"
    else:
        where = f"{listed} lie {gap / mm:.3g} {unit} from the scan's surface (median)"
    for factor in (10.0, 0.1, 100.0, 0.01, 1000.0, 0.001):
        if fits(*problem(xyz * factor)):
            theirs = [u for u, per in UNIT_SCALES.items() if np.isclose(per, mm * factor)]
            if theirs:
                return (f"{where}: they look like {theirs[0]} while the scan is in {unit} (times {factor:g} they lie "
                        "on it); give them in the scan's unit")
            return f"{where}: times {factor:g} they would lie on it (another unit?); give them in the scan's unit"
    return f"{where}: they are not in this scan's frame and unit (another scan, pose or unit?)"
