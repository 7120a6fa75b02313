"""What the panels draw for a scan: one display copy per mesh, made once off the UI thread and shared.

Level of detail: software OpenGL (llvmpipe) takes ~1.5 s to draw one frame of a 1M-face mesh, so a mesh of more than
:data:`DISPLAY_FACES` faces without a texture is drawn as a decimated copy (vertex clustering to about 5/6 of
DISPLAY_FACES faces; vertex colours and the mesh's vertex normals averaged per cluster; the few faces clustering
folds over turned round). Smaller meshes, and textured ones (clustering would break their texture coordinates), are
drawn in full with float32 area-weighted vertex normals. With it goes where the mesh's face is
(core.facing.face_view), which gui.views.scan_view.ScanView frames.

One place: :func:`display_of` computes that :class:`DisplayMesh` once per Mesh object (meshes are immutable) and keeps
it as long as the mesh lives; a second caller (another worker, or the UI thread) waits for the first instead of
computing it again. Call it in a worker -- the Scan panel's describe jobs and the Annotate panel's prepare job do --
so the UI thread only finds it; every panel that draws a scan (Scan, Annotate, Fit) draws ``display_of(mesh)``
through :func:`scan_polydata`.

The copy is for display only: statistics, cleanup, picking (the Annotate panel projects a pick on the copy along the
view ray onto the full surface), fitting, residuals and saving all use the full mesh. ``vertex_map`` takes
per-vertex values of the full mesh (a fit's residuals) to the copy (:meth:`DisplayMesh.vertex_values`).
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, replace

import numpy as np

from core.facing import FaceView, face_view
from core.mesh import vertex_normals as mesh_vertex_normals

DISPLAY_FACES = 300_000  # untextured meshes with more faces are drawn decimated


@dataclass(frozen=True, eq=False)
class DisplayMesh:
    """What to draw for one mesh.

    vertices : (k, 3) float.  faces : (f, 3) int64.  normals : (k, 3) float32 unit vertex normals.
    colors : (k, 3|4) uint8 or None.  uv, texture : the mesh's own texture (never on a decimated copy), or None.
    vertex_map : (n,) int64, the copy's vertex of each vertex of the mesh (-1: on no face of the copy); None when
        this is the mesh itself (k == n, the same vertex order) or the mesh split at its uv seams.
    source_vertex : (k,) int64, for a mesh with per-corner uv drawn split at its seams (VTK's texture coordinates
        are per point, :meth:`core.mesh.Mesh.split_at_seams`): the mesh vertex each drawn vertex copies (the first n
        are the mesh's own, the faces are the mesh's faces); None otherwise.
    n_source_faces : faces of the mesh it stands for.  bounds : (2, 3) float, the mesh's (minimum, maximum) corner.
    face : where the mesh's face is (core.facing.face_view), for the camera of gui.views.scan_view.ScanView.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_map: np.ndarray | None = None
    n_source_faces: int = 0
    bounds: np.ndarray | None = None
    source_vertex: np.ndarray | None = None
    face: FaceView | None = None

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def decimated(self) -> bool:
        """Whether this is a decimated copy (fewer faces than the mesh), not the mesh itself."""
        return self.vertex_map is not None

    def vertex_values(self, values: np.ndarray) -> np.ndarray:
        """(k,) float: per-vertex `values` of the mesh ((n,) float, NaN = none) on this copy's vertices, the mean of
        the finite values of the vertices clustered into each (NaN where there is none). The values themselves (as
        float) when this is the mesh itself."""
        values = np.asarray(values, dtype=np.float64)
        if self.source_vertex is not None:
            return values[self.source_vertex]
        if self.vertex_map is None:
            return values
        if values.shape != self.vertex_map.shape:
            raise ValueError(f"expected {len(self.vertex_map)} values, one per vertex of the mesh, got {values.shape}")
        keep = (self.vertex_map >= 0) & np.isfinite(values)
        n = len(self.vertices)
        sums = np.bincount(self.vertex_map[keep], weights=values[keep], minlength=n)
        counts = np.bincount(self.vertex_map[keep], minlength=n)
        return np.divide(sums, counts, out=np.full(n, np.nan), where=counts > 0)


# -- computation (numpy only: runs in workers) ------------------------------------------------------------------------


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) float32 area-weighted unit vertex normals (:func:`core.mesh.vertex_normals`, as VTK wants them)."""
    return mesh_vertex_normals(vertices, faces).astype(np.float32)


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float, colors: np.ndarray | None = None):
    """Vertex clustering on a grid of `cell` mm: each occupied cell becomes one vertex (the mean of its vertices,
    colours averaged); collapsed and duplicate faces are dropped.

    Returns (vertices, faces, colors or None, vertex_map): vertex_map (n,) int64 is the new vertex of each input
    vertex, -1 where its cell is on no remaining face."""
    cells = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
    size = cells.max(axis=0) + 1
    keys = (cells[:, 0] * size[1] + cells[:, 1]) * size[2] + cells[:, 2]  # one int64 per cell (1-D unique: fast)
    _, cluster, counts = np.unique(keys, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    n = len(counts)
    new_vertices = np.stack([np.bincount(cluster, weights=vertices[:, a], minlength=n) for a in range(3)], axis=1)
    new_vertices /= counts[:, None]
    new_colors = None
    if colors is not None:
        new_colors = np.stack([np.bincount(cluster, weights=colors[:, c], minlength=n) for c in range(colors.shape[1])],
                              axis=1) / counts[:, None]
        new_colors = np.clip(np.rint(new_colors), 0, 255).astype(np.uint8)
    tri = cluster[faces]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    ordered = np.sort(tri, axis=1)
    if n < 2**21:  # three 21-bit indices in one int64
        _, first = np.unique((ordered[:, 0] << 42) | (ordered[:, 1] << 21) | ordered[:, 2], return_index=True)
    else:
        _, first = np.unique(ordered, axis=0, return_index=True)
    tri = tri[np.sort(first)]
    used = np.zeros(n, dtype=bool)
    used[tri.ravel()] = True
    remap = np.where(used, np.cumsum(used) - 1, -1)
    return (new_vertices[used], remap[tri].astype(np.int64), None if new_colors is None else new_colors[used],
            remap[cluster].astype(np.int64))


def decimated_copy(mesh, target: int) -> DisplayMesh:
    """A copy of `mesh` decimated by vertex clustering to at most about `target` faces, shaded with the mesh's
    normals (see the module docstring)."""
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    colors = None if mesh.colors is None else np.asarray(mesh.colors)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    cell = np.sqrt(2.0 * max(area, 1e-12) / target)  # a regular grid of h x h squares has 2 A / h² triangles
    result = None
    for _ in range(6):
        result = cluster_vertices(vertices, faces, cell, colors)
        ratio = len(result[1]) / target
        if ratio <= 1.1:
            break
        cell *= np.sqrt(ratio) * 1.02
    new_vertices, new_faces, new_colors, vertex_map = result
    # Shade with the mesh's own normals, averaged per cluster (truer than the copy's), and turn the copy's fold-overs
    # round: clustering flips a few faces (~0.3 %), which two-sided lighting would draw as dark specks (dropping them
    # instead leaves pinholes).
    normals = _cluster_sums(vertex_normals(vertices, faces), vertex_map, len(new_vertices))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    own = vertex_normals(new_vertices, new_faces)
    normals = np.where(length > 1e-6, normals / np.maximum(length, 1e-12), own).astype(np.float32)
    tri = new_vertices[new_faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flipped = np.einsum("ij,ij->i", face_normals, normals[new_faces].sum(axis=1)) < 0
    new_faces[flipped] = new_faces[flipped][:, ::-1]
    return DisplayMesh(new_vertices, new_faces, normals, new_colors, vertex_map=vertex_map,
                       n_source_faces=mesh.n_faces, bounds=_bounds(vertices))


def _cluster_sums(values: np.ndarray, vertex_map: np.ndarray, n: int) -> np.ndarray:
    """(n, d) sums of (m, d) `values` over the mesh vertices mapped to each copy vertex (-1: none) -- the mean's
    direction, which is all normals need."""
    mapped = vertex_map >= 0
    return np.stack([np.bincount(vertex_map[mapped], weights=values[mapped, a], minlength=n)
                     for a in range(values.shape[1])], axis=1)


def _bounds(vertices: np.ndarray) -> np.ndarray:
    return np.stack([vertices.min(axis=0), vertices.max(axis=0)])


def _make_display(mesh) -> DisplayMesh:
    return replace(_make_copy(mesh), face=face_view(mesh))


def _make_copy(mesh) -> DisplayMesh:
    textured = mesh.uv is not None and mesh.texture is not None
    if mesh.n_faces > DISPLAY_FACES and not textured:
        copy = decimated_copy(mesh, DISPLAY_FACES * 5 // 6)
        if 0 < copy.n_faces < mesh.n_faces:
            return copy
    normals = vertex_normals(mesh.vertices, mesh.faces)
    if textured and mesh.wedge_uv is not None:  # drawn split at the seams; normals of the welded mesh (no seam line)
        split, source = mesh.split_at_seams()
        return DisplayMesh(split.vertices, split.faces, normals[source].astype(np.float32), split.colors, split.uv,
                           mesh.texture, n_source_faces=mesh.n_faces, bounds=_bounds(np.asarray(mesh.vertices)),
                           source_vertex=source)
    return DisplayMesh(mesh.vertices, mesh.faces, normals, mesh.colors,
                       mesh.uv if textured else None, mesh.texture if textured else None,
                       n_source_faces=mesh.n_faces, bounds=_bounds(np.asarray(mesh.vertices)))


_DISPLAYS: "weakref.WeakKeyDictionary[object, DisplayMesh]" = weakref.WeakKeyDictionary()
_BUILDING: "weakref.WeakKeyDictionary[object, threading.Lock]" = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def cached_display(mesh) -> DisplayMesh | None:
    """The DisplayMesh of `mesh` if one was made already (never computes)."""
    with _LOCK:
        return _DISPLAYS.get(mesh)


def display_of(mesh) -> DisplayMesh | None:
    """What to draw for `mesh` (a core.mesh.Mesh): its decimated copy above DISPLAY_FACES faces (untextured), else the
    mesh itself with vertex normals; None for a point cloud. Made once per mesh object and cached while it lives; if
    another thread is making it, waits for that one. Call it in a worker for big meshes (~0.5 s for 1M faces)."""
    if mesh.is_point_cloud:
        return None
    with _LOCK:
        display = _DISPLAYS.get(mesh)
        if display is not None:
            return display
        building = _BUILDING.setdefault(mesh, threading.Lock())
    with building:
        with _LOCK:
            display = _DISPLAYS.get(mesh)
        if display is None:
            display = _make_display(mesh)
            with _LOCK:
                _DISPLAYS[mesh] = display
                _BUILDING.pop(mesh, None)
    return display


# -- drawing (UI thread) --------------------------------------------------------------------------------------------


def scan_polydata(display: DisplayMesh):
    """A pyvista PolyData of `display` with its own copies of the arrays (what VTK renders never depends on the life
    of a Mesh; ~40 ms for 1M faces, ~10 ms for a display copy), the worker's normals as the active normals and the
    texture coordinates when there are. Draw it with ``actor.prop.interpolation = "phong"`` (smooth shading from
    these normals; ``smooth_shading=True`` would make VTK compute normals again on the UI thread)."""
    import pyvista as pv

    poly = pv.PolyData.from_regular_faces(np.array(display.vertices, dtype=np.float64), display.faces, deep=True)
    poly.point_data["Normals"] = np.array(display.normals)
    poly.point_data.active_normals_name = "Normals"
    if display.uv is not None:
        poly.active_texture_coordinates = np.asarray(display.uv, dtype=np.float32)
    return poly
