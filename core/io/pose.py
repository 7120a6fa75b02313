"""A rough face pose: the rigid transform bringing a face scan to the template frame, and a nose-tip guess."""

from __future__ import annotations

import numpy as np

from core.errors import MeshError
from core.mesh import Mesh


def rough_face_pose(mesh: Mesh, up_hint: np.ndarray | None = None) -> np.ndarray:
    """A rigid transform bringing a face scan roughly into the template frame (facing +z, up +y, centred).

    Method: the depth axis is the direction of the area-weighted mean face normal (a face scan's normals average to
    its facing direction even when it wraps round the cheeks; the smallest principal axis for a point cloud). It is
    signed so that the centre of the face (vertices near the depth axis) lies in front of the mean: a face is convex
    towards the viewer, nose and cheeks stand out of the border, whatever the file's winding. "Up" is the principal
    `up_hint` (a vector in the mesh's frame, e.g. (0, 1, 0) for a scanner writing y up) made
    perpendicular to the depth axis; without a hint, the principal axis of largest spread across the depth axis
    (faces are taller than wide), signed so that the upper half is the wider one (forehead and cheekbones wider
    than the chin).

    Limits: meant for a frontal, partial face scan. A whole head (no open front), a scan with much neck or
    shoulders, a face cropped wider than tall (give `up_hint`), or a strongly turned head can be wrong by 90 or 180 degrees; the landmarks
    refine the pose afterwards.

    Returns
    -------
    (4, 4) float homogeneous matrix T with [x', 1] = T @ [x, 1]; a proper rotation (det +1) and a translation.
    """
    points = mesh.vertices
    if len(points) < 4:
        raise MeshError(f"a pose needs at least 4 vertices, the mesh has {len(points)}")
    centre = points.mean(axis=0)
    offsets = points - centre
    tri = points[mesh.faces]
    mean_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(axis=0)
    if np.linalg.norm(mean_normal) > 1e-12 * max(1.0, float(np.abs(offsets).max()) ** 2):
        depth = mean_normal / np.linalg.norm(mean_normal)
    else:
        depth = np.linalg.svd(offsets, full_matrices=False)[2][2]
    d = offsets @ depth
    lateral = np.linalg.norm(offsets - np.outer(d, depth), axis=1)
    central = lateral <= np.quantile(lateral, 0.15)
    if d[central].mean() < d.mean():
        depth = -depth
    if up_hint is not None:
        hint = np.asarray(up_hint, dtype=np.float64).reshape(3)
        up = hint - np.dot(hint, depth) * depth
        if np.linalg.norm(up) < 1e-6 * max(np.linalg.norm(hint), 1e-300):
            raise MeshError("up_hint is parallel to the face direction; give a vector roughly along the face's up")
    else:
        across_depth = offsets - np.outer(offsets @ depth, depth)
        _, _, axes = np.linalg.svd(across_depth, full_matrices=False)
        up, across = axes[0], axes[1]
        if not upper_half_is_wider(offsets @ up, offsets @ across):
            up = -up
    x_axis = np.cross(up, depth)
    up = np.cross(depth, x_axis)
    rotation = np.stack([x_axis / np.linalg.norm(x_axis), up / np.linalg.norm(up), depth / np.linalg.norm(depth)])
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = -rotation @ centre
    return transform


def upper_half_is_wider(height: np.ndarray, across: np.ndarray) -> bool:
    """Whether a face's points above 0 along `height` spread wider across it (|`across`|, 90th percentile) than the
    points below: a face's forehead and cheekbones are wider than its chin, so its up points that way. True when
    either half is empty (nothing to tell)."""
    width = np.abs(across)
    upper, lower = height > 0, height < 0
    return not (upper.any() and lower.any()) or np.quantile(width[upper], 0.9) >= np.quantile(width[lower], 0.9)


def transform_mesh(mesh: Mesh, transform: np.ndarray) -> Mesh:
    """`mesh` with vertices mapped by a (4, 4) homogeneous transform (topology, uv, colours unchanged)."""
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise MeshError(f"a transform must be a (4, 4) matrix, got {transform.shape}")
    return mesh.with_vertices(mesh.vertices @ transform[:3, :3].T + transform[:3, 3])


def nose_tip_estimate(mesh: Mesh) -> np.ndarray:
    """(3,) the vertex standing out most along the face direction of :func:`rough_face_pose` (in mesh coordinates).

    Only a starting guess (e.g. for cropping a sphere around the face); it is fooled by hair, a hand or a chin that
    sticks out further than the nose.
    """
    transform = rough_face_pose(mesh)
    posed = mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    near_axis = np.linalg.norm(posed[:, :2], axis=1) <= 0.35 * np.abs(posed[:, :2]).max()
    candidates = np.flatnonzero(near_axis) if near_axis.any() else np.arange(len(posed))
    return np.array(mesh.vertices[candidates[np.argmax(posed[candidates, 2])]])


