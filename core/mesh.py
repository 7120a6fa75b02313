"""The Mesh value type shared by every part of Omote.

A :class:`Mesh` is a triangle mesh in millimetres unless a caller says otherwise. It is a small immutable value:
functions that change a mesh return a new one and never modify the caller's arrays.

Texture seams: a scan read from a file has one vertex per position (:func:`weld_seams`, applied by
``core.io.read_mesh``); where one position has several texture coordinates (a uv seam) the coordinates live per
triangle corner in ``wedge_uv`` (as MeshLab keeps them), so every filter and statistic sees the surface as one
piece. ``uv`` stays a valid per-vertex array (exact away from seams). Drawing with per-point texture coordinates
(VTK) or writing a format without per-corner uv uses :meth:`Mesh.split_at_seams`, which duplicates the seam
vertices again.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from core.errors import MeshError


def _frozen(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions, stored as float64.
    faces : (m, 3) int
        Triangles as vertex indices, stored as int64. ``m`` may be 0 only with ``allow_point_cloud``-style callers
        that check :attr:`is_point_cloud` themselves.
    uv : (n, 2) float, optional
        Per-vertex texture coordinates in [0, 1] (OpenGL convention: v = 0 at the bottom of the image). With
        ``wedge_uv`` it is derived when not given: the uv of one corner at each vertex, exact away from uv seams.
    colors : (n, 3) or (n, 4) uint8, optional
        Per-vertex colours.
    texture : (h, w, 3) or (h, w, 4) uint8, optional
        The texture image that ``uv`` refers to, rows from the top of the image.
    wedge_uv : (m, 3, 2) float, optional
        Per-corner texture coordinates (corner k of face f: ``wedge_uv[f, k]``); when present they are the texture
        coordinates and ``uv`` is the per-vertex view of them. See :attr:`corner_uv`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None
    texture: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    wedge_uv: np.ndarray | None = None

    def __post_init__(self) -> None:
        vertices = np.array(self.vertices, dtype=np.float64, copy=True)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise MeshError(f"vertices must be an (n, 3) array, got shape {vertices.shape}")
        if not np.isfinite(vertices).all():
            bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
            raise MeshError(f"vertex {bad} has a NaN or infinite coordinate")
        faces = np.array(self.faces, copy=True)
        if faces.size == 0:
            faces = np.zeros((0, 3), dtype=np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise MeshError(f"faces must be an (m, 3) array of triangles, got shape {faces.shape}")
        if not np.issubdtype(faces.dtype, np.integer):
            if not np.all(np.mod(faces, 1) == 0):
                raise MeshError("face indices must be whole numbers")
        faces = faces.astype(np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise MeshError(
                f"face indices must lie in [0, {len(vertices) - 1}], found {int(faces.min())}..{int(faces.max())}"
            )
        object.__setattr__(self, "vertices", _frozen(vertices))
        object.__setattr__(self, "faces", _frozen(faces))
        if self.wedge_uv is not None:
            wedge_uv = np.array(self.wedge_uv, dtype=np.float64, copy=True)
            if wedge_uv.shape != (len(faces), 3, 2):
                raise MeshError(f"wedge_uv must be ({len(faces)}, 3, 2) (uv per triangle corner), got {wedge_uv.shape}")
            if not np.isfinite(wedge_uv).all():
                raise MeshError("texture coordinates contain NaN or infinite values")
            object.__setattr__(self, "wedge_uv", _frozen(wedge_uv))
            if self.uv is None:
                uv = np.zeros((len(vertices), 2))
                uv[faces.reshape(-1)] = wedge_uv.reshape(-1, 2)
                object.__setattr__(self, "uv", uv)
        if self.uv is not None:
            uv = np.array(self.uv, dtype=np.float64, copy=True)
            if uv.shape != (len(vertices), 2):
                raise MeshError(f"uv must be ({len(vertices)}, 2), got {uv.shape}")
            if not np.isfinite(uv).all():
                raise MeshError("texture coordinates contain NaN or infinite values")
            object.__setattr__(self, "uv", _frozen(uv))
        if self.colors is not None:
            colors = np.asarray(self.colors)
            if colors.ndim != 2 or colors.shape[0] != len(vertices) or colors.shape[1] not in (3, 4):
                raise MeshError(f"colors must be ({len(vertices)}, 3) or ({len(vertices)}, 4), got {colors.shape}")
            if colors.dtype != np.uint8:
                colors = np.clip(colors * (255.0 if colors.max(initial=0) <= 1.0 else 1.0), 0, 255).astype(np.uint8)
            object.__setattr__(self, "colors", _frozen(np.array(colors, copy=True)))
        if self.texture is not None:
            texture = np.array(self.texture, dtype=np.uint8, copy=True)
            if texture.ndim != 3 or texture.shape[2] not in (3, 4):
                raise MeshError(f"texture must be an (h, w, 3|4) image, got {texture.shape}")
            object.__setattr__(self, "texture", _frozen(texture))

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertices))

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    @property
    def is_point_cloud(self) -> bool:
        return self.n_faces == 0

    def with_vertices(self, vertices: np.ndarray) -> "Mesh":
        """The same mesh (topology, uv, colours, texture) with new vertex positions."""
        return replace(self, vertices=vertices)

    @property
    def corner_uv(self) -> np.ndarray | None:
        """(m, 3, 2) texture coordinates of each triangle corner (exact at seams), or None without uv. To carry
        texture coordinates to points given as (face id, barycentric): ``einsum("ij,ijk->ik", bary, corner_uv[face])``."""
        if self.wedge_uv is not None:
            return self.wedge_uv
        return None if self.uv is None else self.uv[self.faces]

    @property
    def n_seam_corners(self) -> int:
        """How many triangle corners have a uv other than their vertex's ``uv`` (by more than 1e-6; 0: no seam)."""
        if self.wedge_uv is None:
            return 0
        return int((np.abs(self.wedge_uv - self.uv[self.faces]).max(axis=2, initial=0.0) > 1e-6).sum())

    def split_at_seams(self) -> tuple["Mesh", np.ndarray]:
        """This mesh with per-vertex uv exact everywhere: vertices duplicated along uv seams (for VTK drawing and for
        formats with per-point uv only).

        Returns
        -------
        the split Mesh (no ``wedge_uv``; faces in the same order), and (n',) int: the vertex of this mesh each
        vertex of the split one copies (the first n ids are this mesh's own).
        """
        if self.wedge_uv is None:
            return self, np.arange(self.n_vertices)
        vertices, faces, uv, colors, source = split_corner_uv(self.vertices, self.faces, self.wedge_uv, self.colors)
        return Mesh(vertices, faces, uv=uv, colors=colors, texture=self.texture, metadata=dict(self.metadata)), source

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min corner, max corner) of the axis-aligned bounding box."""
        if self.n_vertices == 0:
            raise MeshError("the mesh has no vertices")
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def face_normals(self) -> np.ndarray:
        """Unit normals of the triangles, (m, 3); zero for degenerate triangles."""
        tri = self.vertices[self.faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals, (n, 3) (see :func:`vertex_normals`)."""
        return vertex_normals(self.vertices, self.faces)

    def area(self) -> float:
        tri = self.vertices[self.faces]
        return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) float64 area-weighted unit vertex normals of a triangle mesh; zero where a vertex has no area (unused,
    or only degenerate triangles). One ``bincount`` per corner and axis: ~0.1 s for 1M faces (``np.add.at`` is
    several times slower). The one implementation: meshes, fitting, shape-model fits and the GUI views use it."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    tri = vertices[faces]
    weighted = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros((len(vertices), 3))
    for corner in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(faces[:, corner], weights=weighted[:, axis], minlength=len(vertices))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def unique_rows(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exactly equal rows of a float table.

    Parameters
    ----------
    table : (n, k) float

    Returns
    -------
    first : (u,) int index of the first occurrence of each distinct row, increasing.
    inverse : (n,) int, row i equals row first[inverse[i]].
    """
    table = np.ascontiguousarray(np.asarray(table, dtype=np.float64) + 0.0)  # + 0.0 makes -0.0 equal to 0.0
    words = table.view(np.uint64)
    key = np.zeros(len(table), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for column in range(words.shape[1]):  # a 64-bit hash of the row (splitmix64 mixing), checked exactly below
            key = (key ^ words[:, column]) + np.uint64(0x9E3779B97F4A7C15)
            key = (key ^ (key >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            key = (key ^ (key >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            key ^= key >> np.uint64(31)
    order = np.argsort(key)
    sorted_key = key[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_key[1:] != sorted_key[:-1]]))
    group = np.empty(len(table), dtype=np.int64)
    group[order] = np.cumsum(np.concatenate([[False], sorted_key[1:] != sorted_key[:-1]]))
    first = np.minimum.reduceat(order, starts) if len(order) else np.zeros(0, np.int64)
    if not np.array_equal(table[first[group]], table):  # a hash collision: fall back to a full sort
        _, first, group = np.unique(table, axis=0, return_index=True, return_inverse=True)
        group = group.reshape(-1)
    by_first = np.argsort(first)
    rank = np.empty_like(by_first)
    rank[by_first] = np.arange(len(by_first))
    return first[by_first], rank[group]


def weld_seams(mesh: Mesh) -> Mesh:
    """`mesh` with one vertex per exactly equal position; texture coordinates that differ at a merged position
    (a uv seam) live per corner in ``wedge_uv`` (and only then: a mesh without seams keeps per-vertex ``uv``).
    Vertex ids keep their order (the first copy of each position keeps its place); colours are the first copy's.
    A mesh with nothing to change comes back as the same object. ``metadata["welded_vertices"]`` counts the merged
    copies."""
    if mesh.n_vertices == 0:
        return mesh
    first, inverse = unique_rows(mesh.vertices)
    merged = len(first) < mesh.n_vertices
    faces = inverse[mesh.faces] if merged else mesh.faces
    uv = None if mesh.uv is None else (mesh.uv[first] if merged else mesh.uv)
    corner_uv = mesh.corner_uv
    wedge_uv = corner_uv if corner_uv is not None and np.any(corner_uv != uv[faces]) else None
    if not merged and (wedge_uv is None) == (mesh.wedge_uv is None):
        return mesh
    metadata = {**mesh.metadata, "welded_vertices": int(mesh.n_vertices - len(first))}
    colors = None if mesh.colors is None else (mesh.colors[first] if merged else mesh.colors)
    return Mesh(mesh.vertices[first] if merged else mesh.vertices, faces, uv=uv, colors=colors, texture=mesh.texture,
                metadata=metadata, wedge_uv=wedge_uv)


def split_corner_uv(positions: np.ndarray, corner_vertex: np.ndarray, corner_uv: np.ndarray,
                    colors: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None,
                                                               np.ndarray]:
    """Turn per-corner texture coordinates into per-vertex ones, duplicating vertices only at uv seams.

    Parameters
    ----------
    positions : (n, 3) float vertex positions.
    corner_vertex : (m, 3) int vertex id of each triangle corner.
    corner_uv : (m, 3, 2) float uv of each triangle corner.
    colors : (n, c) optional per-vertex colours, carried to the new vertices.

    Returns
    -------
    vertices (n', 3), faces (m, 3), uv (n', 2), colors (n', c) or None, source (n',) int: the vertex of
    `positions` each new vertex copies. Unused vertices of `positions` are kept (with uv 0) and the first
    (vertex, uv) pair of each vertex keeps the vertex's id, so seam-free meshes keep their vertex ids.
    """
    n = len(positions)
    flat_vertex = np.asarray(corner_vertex).reshape(-1)
    key = np.concatenate([flat_vertex[:, None].astype(np.float64), np.asarray(corner_uv).reshape(-1, 2)], axis=1)
    first, inverse = unique_rows(key)
    source_vertex = flat_vertex[first]
    order = np.argsort(source_vertex, kind="stable")  # pairs of one vertex together, in order of first use
    is_first = np.ones(len(first), dtype=bool)
    is_first[order[1:]] = source_vertex[order[1:]] != source_vertex[order[:-1]]
    new_id = np.empty(len(first), dtype=np.int64)
    new_id[is_first] = source_vertex[is_first]
    extra = np.flatnonzero(~is_first)
    new_id[extra] = n + np.arange(len(extra))
    vertices = np.concatenate([positions, positions[source_vertex[extra]]])
    uv = np.zeros((len(vertices), 2))
    uv[new_id] = key[first, 1:]
    out_colors = None if colors is None else np.concatenate([colors, colors[source_vertex[extra]]])
    faces = new_id[inverse].reshape(-1, 3)
    source = np.concatenate([np.arange(n), source_vertex[extra]])
    return vertices, faces, uv, out_colors, source
