"""Which way a scan's face looks and where the face is: the camera axes and the framing that show it from the front
(no Qt; gui.views.scan_view uses them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import OmoteError
from core.io import rough_face_pose
from core.io.pose import upper_half_is_wider
from core.mesh import Mesh
from core.meshstats import face_components


FACE_HEIGHT_MM = 240.0  # crown to chin of a large head: a bust's face lies in this band below its top
FACE_DEPTH_MM = 110.0  # nose tip to the ears: what of the head's front is the face
SNAP_COS = 0.97  # a scan whose estimated facing is within ~14 degrees of +z is taken to face +z exactly (at 0.7,
# 45 degrees, a scan turned 25-40 degrees was seen that far off its front)


def view_axes(mesh, n_pieces: int = 1) -> tuple | None:
    """(toward the viewer, up) unit vectors for looking at a scan: the depth axis of core.io.rough_face_pose (+z,
    Omote's frame, when the scan already nearly faces +z) and the face's own up (:func:`face_up`: its mirror
    symmetry, signed by the file's +y, or where +y says nothing, by the wider half). None (the caller uses
    +z / +y) for a point cloud, a raw scan of several pieces (neck, shoulders and hair mislead the pose) or when
    the pose cannot be estimated."""
    if mesh.is_point_cloud or n_pieces > 2:
        return None
    try:
        rotation = rough_face_pose(mesh)[:3, :3]
    except (OmoteError, ValueError, np.linalg.LinAlgError):
        return None
    toward = rotation.T @ np.array([0.0, 0.0, 1.0])
    if toward[2] > SNAP_COS:  # facing +z already
        toward = np.array([0.0, 0.0, 1.0])
    up = face_up(np.asarray(mesh.vertices, dtype=np.float64), toward)
    if up is None:  # no clear symmetry: the file's +y across the view (scanners mostly write y up)
        up = np.array([0.0, 1.0, 0.0]) - toward[1] * toward
        if np.linalg.norm(up) < 0.3:  # looking along y: keep the pose's up
            up = rotation.T @ np.array([0.0, 1.0, 0.0])
    return toward, up / np.linalg.norm(up)


SYMMETRY_SAMPLE = 2000  # face points mirrored per candidate plane
SYMMETRY_CLEAR = 0.6  # the best plane's mirror distance against the median plane's: below this, a clear symmetry


def face_up(points: np.ndarray, toward: np.ndarray, seed: int = 0) -> np.ndarray | None:
    """The up of a face seen along `toward` (unit), from its mirror symmetry: of the planes containing `toward`,
    the one that best maps the face (its front FACE_DEPTH_MM) onto itself (mean distance of the mirrored points to
    the face, capped at 10 mm; scipy's cKDTree) is its midsagittal plane, and up lies in it across the view. Signed
    by the file's +y where +y lies within 60 degrees of that axis (scanners mostly write y up), else so that the
    upper half is the wider (forehead and cheekbones against the chin). None when no plane is clearly best.

    Measured on simulated raw scans turned uniformly at random (any up): the axis within 3.2 degrees of the truth
    in 30 of 30 poses and the wider-half sign right in 40 of 40, where the file's +y alone was a median 66 degrees
    off; on the real scan (y up) the axis is y."""
    from scipy.spatial import cKDTree

    toward = np.asarray(toward, dtype=np.float64) / np.linalg.norm(toward)
    depth = points @ toward
    front = points[depth >= np.quantile(depth, 0.998) - FACE_DEPTH_MM]
    if len(front) < 50:
        return None
    if len(front) > SYMMETRY_SAMPLE:
        front = front[np.random.default_rng(seed).choice(len(front), SYMMETRY_SAMPLE, replace=False)]
    tree = cKDTree(front)
    centre = front.mean(axis=0)
    e1 = np.cross(toward, [1.0, 0.0, 0.0] if abs(toward[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(toward, e1)

    def mirror_distance(angle: float, offset: float = 0.0) -> float:
        normal = np.cos(angle) * e1 + np.sin(angle) * e2
        mirrored = front - 2.0 * ((front - centre) @ normal - offset)[:, None] * normal
        return float(np.minimum(tree.query(mirrored)[0], 10.0).mean())

    angles = np.radians(np.arange(0.0, 180.0, 6.0))
    distances = np.array([mirror_distance(a) for a in angles])
    if distances.min() > SYMMETRY_CLEAR * np.median(distances):
        return None
    best = angles[np.argmin(distances)]
    offsets = np.arange(-12.0, 12.1, 3.0)
    offset = offsets[np.argmin([mirror_distance(best, o) for o in offsets])]
    finer = best + np.radians(np.arange(-5.0, 5.1, 1.0))
    best = finer[np.argmin([mirror_distance(a, offset) for a in finer])]
    normal = np.cos(best) * e1 + np.sin(best) * e2
    up = np.cross(normal, toward)
    up /= np.linalg.norm(up)
    if abs(up[1]) > 0.5:  # within 60 degrees of the file's y
        return up if up[1] > 0 else -up
    height, across = front @ up, front @ normal
    return up if upper_half_is_wider(height - np.median(height), across - np.median(across)) else -up




@dataclass(frozen=True, eq=False)
class FaceView:
    """Where a scan's face is, for a camera looking at it from the front.

    centre : (3,) float, the middle of the face.  toward : (3,) unit vector from the face toward the viewer.
    up : (3,) unit vector perpendicular to `toward`.  size : the face's extent across the view (mm), its height or
    width, whichever is larger.
    """

    centre: np.ndarray
    toward: np.ndarray
    up: np.ndarray
    size: float


def _largest_pieces(mesh, share: float = 0.3):
    """The mesh's pieces of at least `share` of the largest's faces (a scanner's cameras each give one piece of the
    face; the neck, hair cap and islands are smaller)."""
    faces = np.asarray(mesh.faces)
    _, label = face_components(faces, mesh.n_vertices)
    counts = np.bincount(label)
    kept = faces[counts[label] >= share * counts.max()]
    used, compact = np.unique(kept, return_inverse=True)
    return Mesh(np.asarray(mesh.vertices)[used], compact.reshape(kept.shape))


def face_view(mesh, n_pieces: int | None = None, axes: tuple | None = None) -> FaceView:
    """The face of a scan in any pose (a cropped face, or a bust with neck, shoulders and hair): seen along `axes`
    (view_axes of its face pieces when None; +z / +y when that is None too), the face is the front FACE_DEPTH_MM of
    the band FACE_HEIGHT_MM below the top of its face pieces (robust quantiles: a few stray points do not move it).
    The face pieces of a raw scan of more than two pieces (`n_pieces`, counted when None) are its largest; a cropped
    face scan is all face. A point cloud is framed as one piece."""
    if n_pieces is None:
        n_pieces = face_components(np.asarray(mesh.faces), mesh.n_vertices)[0] if not mesh.is_point_cloud else 1
    raw = n_pieces > 2 and not mesh.is_point_cloud
    face_pieces = _largest_pieces(mesh) if raw else mesh  # a raw scan: neck, hair cap and islands aside
    if axes is None:
        axes = view_axes(face_pieces, min(n_pieces, 2))
    toward, up = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])) if axes is None else axes
    toward = np.asarray(toward, dtype=float) / np.linalg.norm(toward)
    up = np.asarray(up, dtype=float) - (np.asarray(up, dtype=float) @ toward) * toward
    up /= np.linalg.norm(up)
    right = np.cross(up, toward)
    points = np.asarray(face_pieces.vertices, dtype=float)
    height, depth, across = points @ up, points @ toward, points @ right
    band = height >= np.quantile(height, 0.998) - FACE_HEIGHT_MM
    face = band & (depth >= np.quantile(depth[band], 0.998) - FACE_DEPTH_MM)
    if face.sum() < 4:
        face = np.ones(len(points), dtype=bool)
    low = np.array([np.quantile(v[face], 0.005) for v in (across, height)])
    high = np.array([np.quantile(v[face], 0.995) for v in (across, height)])
    middle = (low + high) / 2
    centre = middle[0] * right + middle[1] * up + float(np.median(depth[face])) * toward
    return FaceView(centre, toward, up, float(max(high - low)))
