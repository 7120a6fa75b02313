"""Fan triangulation of polygons, as the mesh readers need it."""

from __future__ import annotations

import numpy as np

from core.errors import MeshError


def triangulate_polygons(polygons: list[np.ndarray] | np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons.

    Parameters
    ----------
    polygons : (m, k) int for m polygons of k corners, or a list of such blocks (one per corner count).

    Returns
    -------
    (sum of m * (k - 2), 3) int64 triangles, the triangles of one polygon consecutive, polygon order kept
    within each block.
    """
    blocks = [polygons] if isinstance(polygons, np.ndarray) else polygons
    triangles = []
    for block in blocks:
        block = np.asarray(block, dtype=np.int64)
        if block.size == 0:
            continue
        k = block.shape[1]
        if k < 3:
            raise MeshError(f"a face has {k} corners; a face needs at least 3")
        fan = np.stack([np.stack([block[:, 0], block[:, i], block[:, i + 1]], axis=1) for i in range(1, k - 1)], axis=1)
        triangles.append(fan.reshape(-1, 3))
    return np.concatenate(triangles) if triangles else np.zeros((0, 3), np.int64)



def triangulate_corners(sizes: np.ndarray, corner_v: np.ndarray, corner_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangles (m, 3) of vertex ids and of texcoord ids from flat polygon corners, in file order."""
    if sizes.size == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    fans = sizes - 2
    polygon = np.repeat(np.arange(len(sizes)), fans)
    within = np.arange(fans.sum()) - np.repeat(np.cumsum(fans) - fans, fans)  # 0..k-3 inside each polygon
    base = starts[polygon]
    corners = np.stack([base, base + within + 1, base + within + 2], axis=1)
    return corner_v[corners], corner_t[corners]



def triangulate_polygon_list(polygons: list[list[int]]) -> np.ndarray:
    """Fan triangles (m, 3) int64 of polygons given as vertex-id lists, in order (quads -> 2 triangles)."""
    if not polygons:
        return np.zeros((0, 3), np.int64)
    sizes = np.array([len(p) for p in polygons], dtype=np.int64)
    corners = np.fromiter((v for p in polygons for v in p), dtype=np.int64, count=int(sizes.sum()))
    return triangulate_corners(sizes, corners, corners)[0]
