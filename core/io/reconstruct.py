"""A surface through a point cloud (screened Poisson reconstruction, pymeshlab)."""

from __future__ import annotations

import os

import numpy as np

from core.errors import MeshError
from core.mesh import Mesh


def reconstruct_surface(mesh: Mesh, depth: int = 8, normals: np.ndarray | None = None) -> Mesh:
    """A surface through a point cloud by screened Poisson reconstruction (pymeshlab).

    Parameters
    ----------
    mesh : point cloud (faces are ignored) with at least 10 points.
    depth : octree depth; 8 gives ~2-3 mm detail on a face, each +1 doubles the resolution.
    normals : (n, 3) float oriented point normals; estimated from 10 neighbours (and oriented) when None.

    Returns
    -------
    Mesh (the Poisson surface, trimmed of faces far from the points is up to the caller's cleanup).
    """
    import pymeshlab

    if mesh.n_vertices < 10:
        raise MeshError(f"surface reconstruction needs at least 10 points, the cloud has {mesh.n_vertices}")
    if not 1 <= depth <= 14:
        raise MeshError(f"reconstruction depth must be in 1..14, got {depth}")
    meshset = pymeshlab.MeshSet()
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != mesh.vertices.shape:
            raise MeshError(f"normals must be {mesh.vertices.shape}, got {normals.shape}")
        meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(mesh.vertices), v_normals_matrix=normals))
    else:
        meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(mesh.vertices)))
        meshset.compute_normal_for_point_clouds(k=10, smoothiter=0)
    # pymeshlab's default of 16 OpenMP threads oversubscribes small machines badly (a 3000-point cloud at depth 5:
    # 18 s with 16 threads, 1 s with one, on a busy 2-core machine)
    threads = max(1, min(8, (os.cpu_count() or 2) // 2))
    meshset.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=True, threads=threads)
    result = meshset.current_mesh()
    return Mesh(result.vertex_matrix(), result.face_matrix(), metadata={**mesh.metadata, "reconstructed": "screened poisson"})


