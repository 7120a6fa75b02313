"""Which way a scan's face looks: the camera axes that show it from the front (no Qt; the scan views use them)."""

from __future__ import annotations

import numpy as np

from core.errors import OmoteError
from core.io import rough_face_pose


def view_axes(mesh, n_pieces: int = 1) -> tuple | None:
    """(toward the viewer, up) unit vectors for looking at a scan: the depth axis of core.io.rough_face_pose with
    the file's +y made perpendicular to it as up (scanners mostly write y up; the pose's own up can be 90 degrees
    off on a face cropped wider than tall), or +z / +y (Omote's frame) when the scan already nearly faces +z.
    None (the caller uses +z / +y) for a point cloud, a raw scan of several pieces (neck, shoulders and hair
    mislead the pose) or when the pose cannot be estimated."""
    if mesh.is_point_cloud or n_pieces > 2:
        return None
    try:
        rotation = rough_face_pose(mesh)[:3, :3]
    except (OmoteError, ValueError, np.linalg.LinAlgError):
        return None
    toward = rotation.T @ np.array([0.0, 0.0, 1.0])
    if toward[2] > 0.7:  # facing +z already
        return np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    up = np.array([0.0, 1.0, 0.0]) - toward[1] * toward
    if np.linalg.norm(up) < 0.3:  # looking along y: keep the pose's up
        up = rotation.T @ np.array([0.0, 1.0, 0.0])
    return toward, up / np.linalg.norm(up)
