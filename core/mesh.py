"""The Mesh value type shared by every part of Omote.

A :class:`Mesh` is a triangle mesh in millimetres unless a caller says otherwise. It is a small immutable value:
functions that change a mesh return a new one and never modify the caller's arrays.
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
        Per-vertex texture coordinates in [0, 1] (OpenGL convention: v = 0 at the bottom of the image).
    colors : (n, 3) or (n, 4) uint8, optional
        Per-vertex colours.
    texture : (h, w, 3) or (h, w, 4) uint8, optional
        The texture image that ``uv`` refers to, rows from the top of the image.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None
    texture: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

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
