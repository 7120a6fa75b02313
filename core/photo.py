"""From a photograph to a 3D neutral face (the template's topology), textured from the photograph.

:func:`photo_job` (a generator yielding Progress, returning a :class:`PhotoFit`; :func:`fit_photo` runs it):

1. **Detect.** MediaPipe's Face Landmarker (the shipped model, :class:`core.landmarks.FaceLandmarker`) finds the
   faces; the largest is used (a warning says so when there are several).
2. **Correspond.** The table of :mod:`core.landmarks` (MediaPipe indices of the template's 14 landmarks and 11
   feature lines, brows and face outline included) says which MediaPipe points are used; where on the template
   each lies is measured once per shape model by MediaPipe itself on the model's rendered mean face
   (:func:`correspondence`), as barycentric points of template triangles (the model is linear, so such a point is
   as good as a vertex). On other faces MediaPipe does not put its points where it puts them on the mean face:
   :data:`DETECTOR_FACES` faces sampled from the model are rendered at :data:`DETECTOR_YAWS` and detected, and
   their known truth gives each point's mean displacement per yaw (added to the model's points in the fit, at the
   fitted yaw) and the error left after it (each point's weight). All of that is cached in the user cache, keyed
   by the content hash of what it depends on (:func:`calibration_key`).
3. **Fit.** (MediaPipe's points can be averaged over :data:`AUGMENTATIONS` detections: the photograph, mirrored,
   and slightly turned, scaled and shifted, :func:`averaged_points`; off, it measured no better.) A pinhole camera (focal length in pixels,
   principal point at the image centre, rotation and translation from the model's frame: millimetres, x to the
   subject's left, y up, z out of the face) and the coefficients b of the neutral shape model minimise

       sum_points |project(mean_j + d_j(yaw) + U_j^T b) - u_j|^2 / (sigma_j s)^2
       + prior_weight * sum_k b_k^2 / variance_k
       (+ ((log f - log f0) / FOCAL_LOG_SIGMA)^2 when the focal length is refined),

   d_j the learned displacement, sigma_j the learned error as a fraction of s, the detected outer eye-corner
   distance in pixels. The pose alone is solved first (the mean shape; scipy's least_squares over rotation vector
   and translation, Levenberg-Marquardt), then pose, focal length and coefficients together (a trust-region
   least_squares, restarted up to three times until it stops moving). The focal length comes from EXIF
   (``FocalLengthIn35mmFilm``, :func:`read_photo`) and is kept; without it a :data:`DEFAULT_FOV_DEG` field of view
   (over the image's diagonal) starts and the fit refines it. MediaPipe's relative depth is not used.
4. **Refine by shading** (:func:`refine_with_shading`; off: ``photo_job(shading=False)``, ``omote photo
   --no-shading``). MediaPipe's points keep about 3.4 px of face-specific noise after the learned displacement,
   as much as true faces' differences project to (1.6-4.5 px, ``benchmarks/photo.py --detector-errors``); the
   photograph's shading carries what they lack (analysis by synthesis, as Blanz and Vetter's). From the landmark
   fit, rotation, translation, the focal length (when not from EXIF; under the same prior) and b minimise the
   landmark term and prior above plus

       SHADING_WEIGHT / (3 m) * sum_i sum_c huber(w_i (I_c(project(x_i)) - L_c . Y(R n_i)) / noise)

   over m (at most :data:`SHADING_VERTICES`, evenly spread) face-region vertices the camera sees
   (:func:`visible_vertices`: front-facing, not behind nearer surface in a coarse depth buffer, inside the hull of
   MediaPipe's points) more frontally than :data:`SHADING_MIN_COSINE` (w_i ramps from 0 to 1 over the next 0.3):
   I_c a colour channel of the photograph smoothed by :data:`SHADING_BLUR_PX` and sampled bilinearly, n_i the
   vertex normal, Y the first :data:`SHADING_LIGHT_TERMS` real spherical harmonics, L_c the lighting times a global
   albedo, ESTIMATED from the photograph by linear least squares at every evaluation (a real photograph's light
   is unknown; the renderer's is never read), weighted by the Huber weights too so that dark brows, lashes and lips
   pull it less; noise is :data:`SHADING_NOISE` of the grey range and Huber's threshold :data:`SHADING_HUBER`
   noise levels (the rendered eye and mouth openings and occluded lip vertices are 2% of the residuals, up to 90
   grey levels). Levenberg-Marquardt with an analytic Jacobian (the image gradient through the projection, the
   normals' change through the model, the lighting projected out: Kaufman's variable projection), Huber by
   reweighting, :data:`SHADING_ROUNDS` rounds choosing the vertices again. The settings were chosen on faces of
   another seed (2) than the benchmark's held-out one (1): 4 faces x 4 poses (yaw 0 and 20 at a 20-degree field
   of view, -20 and 0 at 45) with the 187-subject model, the mean face 3.34 mm, the landmark fit 2.77 mm; step by
   step, each against the one before: Huber at 3 noise levels, weight 100 / 300 / 600: 2.03 / 1.84 / 1.90 mm; at
   1 level, weight 300 / 1000 / 2000: 1.87 / 1.76 / 1.87; the lighting robust too: 1.75; the default focal length
   refined too: 1.71 (the landmark fit's is 0.65-1.47 times the true one); 9 lighting terms, twice the vertices,
   more smoothing, coarse-to-fine smoothing, a weaker prior: within 0.05 mm or worse. The same faces painted with
   dark brows, lashes, red lips and skin blotches (an albedo the model does not know): landmark fit 2.79 mm,
   refined 2.45 with the plain lighting, 2.13 with the robust one, 2.26 with the focal length refined too (2 of the
   16 worse than their landmark fit). ICT identities (seed 2, their 40-identity model, untextured as in the
   benchmark): 2.97 -> 1.65. Started from the truth's own coefficients and camera it drifts to 1.5 mm (the truth's
   model projection is 0.39 mm away): what the shading model still gets wrong. The benchmark's figures and times:
   ``benchmarks/photo.py``.
5. **Texture.** :func:`vertex_colours`: each vertex the camera sees (front-facing, not behind nearer surface in a
   coarse depth buffer) takes the photograph's colour, weighted by how frontally it is seen; the hidden side is
   filled from its mirror vertex (the template's ``symmetry``), blended by those weights.

Errors (:class:`PhotoError`): no face; a face turned more than :data:`MAX_YAW_DEG` from the camera.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.progress import Progress, scaled

DEFAULT_FOV_DEG = 50.0  # over the image diagonal, when EXIF gives no focal length
FOCAL_LOG_SIGMA = 0.35  # prior on the refined focal length: log-normal around the default
NOISE_OF_EYE_SPAN = 0.02  # a detected point's error, as a fraction of the outer eye-corner distance
PRIOR_WEIGHT = 6.0  # measured (benchmarks/photo.py): MediaPipe's errors on a face are correlated, not independent
# per-line weights (others 1), on top of each point's learned error. (Before MediaPipe's displacements were learned
# the brows and the face outline were left out: it places them 8-12 px from where it places them on the mean face.)
LINE_WEIGHTS: dict[str, float] = {}
MAX_YAW_DEG = 45.0
DEFAULT_COMPONENTS = 30
FILL_WEIGHT = 0.1  # texture: the mean skin colour's weight where neither a vertex nor its mirror is seen well
FULL_FRAME_DIAGONAL_MM = 43.27  # of a 36 x 24 mm film frame: what FocalLengthIn35mmFilm refers to
# the shading refinement (refine_with_shading)
SHADING_WEIGHT = 1000.0  # the shading term: this times its mean squared residual (in noise levels, after Huber)
SHADING_ROUNDS = 2  # visibility chosen again this many times
SHADING_VERTICES = 3000  # at most this many face-region vertices, evenly spread over the visible ones
SHADING_MIN_COSINE = 0.3  # vertices seen more grazingly than this are left out
SHADING_LIGHT_TERMS = 4  # spherical harmonics of the lighting per colour channel: 4 (ambient + one direction) or 9
SHADING_BLUR_PX = 1.0  # the photograph is smoothed (Gaussian, sigma in pixels) before it is sampled
SHADING_NOISE = 0.02  # of the grey range: the shading residual's expected size
SHADING_ITERATIONS = 15  # Levenberg-Marquardt steps per round
SHADING_ROBUST_LIGHT = True  # the lighting solved with the Huber weights too
SHADING_HUBER = 1.0  # noise levels beyond which a shading residual counts less (Huber)


class PhotoError(OmoteError):
    """A photograph from which no face can be fitted (no face, a face turned too far, an unreadable image)."""


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: ``pixel = focal_px * (x, y) / z + principal`` of ``(x, y, z) = rotation @ p + translation``
    (camera frame: x right, y down, z forward, as OpenCV's; p in the model's frame, millimetres).

    focal_source : 'exif', or 'default' (a DEFAULT_FOV_DEG start refined by the fit)."""

    focal_px: float
    principal: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    focal_source: str = "default"

    def project(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) pixel positions of (n, 3) model-frame points."""
        camera = np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation
        return self.focal_px * camera[:, :2] / camera[:, 2:3] + self.principal

    @property
    def yaw_deg(self) -> float:
        """How far the face (its +z) is turned from the camera about the vertical, degrees (+: to its left)."""
        normal = self.rotation[:, 2]
        return float(np.degrees(np.arctan2(normal[0], -normal[2])))

    def to_json(self) -> dict:
        return {"focal_px": float(self.focal_px), "principal_px": [float(x) for x in self.principal],
                "rotation": self.rotation.tolist(), "translation_mm": [float(x) for x in self.translation],
                "focal_source": self.focal_source, "yaw_deg": self.yaw_deg,
                "convention": "pixel = focal_px * (x, y) / z + principal; (x, y, z) = rotation @ p + translation; "
                              "camera x right, y down, z forward; p in the model frame (mm)"}


@dataclass(frozen=True, eq=False)
class PhotoFit:
    """What :func:`photo_job` returns.

    neutral : (N, 3) float, the fitted neutral face in the template's topology and the model's frame (mm).
    coefficients : (k,) float, the shape model's coefficients.
    camera : the fitted :class:`Camera`.
    reprojection_px : (mean, p95) distance between the fitted face's projected points and the detected ones.
    landmarks_px : (478, 2) float, MediaPipe's points on the photograph (the face used).
    colours : (N, 3) uint8 per-vertex colours from the photograph (None before texturing).
    warnings : sentences for the user (several faces: the largest was used).
    landmark_coefficients : (k,) float, the landmark fit's coefficients before the shading refinement (None when
    it was off).
    """

    neutral: np.ndarray
    coefficients: np.ndarray
    camera: Camera
    reprojection_px: tuple[float, float]
    landmarks_px: np.ndarray
    colours: np.ndarray | None = None
    warnings: tuple[str, ...] = ()
    n_faces: int = 1
    timings: dict = field(default_factory=dict)
    landmark_coefficients: np.ndarray | None = None

    def to_json(self) -> dict:
        return {
            "camera": self.camera.to_json(),
            "coefficients": [float(x) for x in self.coefficients],
            "reprojection_error_px": {"mean": self.reprojection_px[0], "p95": self.reprojection_px[1]},
            "mediapipe_points_px": self.landmarks_px.round(3).tolist(),
            "faces_found": self.n_faces,
            "shading_refined": self.landmark_coefficients is not None,
            "warnings": list(self.warnings),
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
        }


# -- the photograph ------------------------------------------------------------------------------------------------


def read_photo(path: str | Path) -> tuple[np.ndarray, float | None]:
    """The photograph at `path` as (h, w, 3) uint8 RGB (EXIF orientation applied) and its focal length in pixels
    from EXIF ``FocalLengthIn35mmFilm`` (None when absent)."""
    try:
        from PIL import Image, ImageOps, UnidentifiedImageError
    except ImportError:  # pragma: no cover - a declared dependency
        raise PhotoError("reading photographs needs Pillow") from None
    try:
        with Image.open(path) as opened:
            focal_35 = _exif_focal_35mm(opened)
            image = ImageOps.exif_transpose(opened).convert("RGB")
    except (UnidentifiedImageError, OSError, ValueError) as error:
        raise PhotoError(f"{path}: not a readable image ({error})") from None
    pixels = np.asarray(image, dtype=np.uint8)
    focal = None
    if focal_35:
        height, width = pixels.shape[:2]
        focal = float(focal_35) * float(np.hypot(width, height)) / FULL_FRAME_DIAGONAL_MM
    return pixels, focal


def _exif_focal_35mm(image) -> float | None:
    try:
        exif = image.getexif()
        value = exif.get_ifd(0x8769).get(0xA405) or exif.get(0xA405)  # Exif IFD: FocalLengthIn35mmFilm
    except (AttributeError, KeyError, ValueError, TypeError):
        return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if np.isfinite(value) and value > 0 else None


def default_focal_px(width: int, height: int) -> float:
    """The focal length (pixels) of a DEFAULT_FOV_DEG field of view over the image's diagonal."""
    return float(np.hypot(width, height) / 2.0 / np.tan(np.radians(DEFAULT_FOV_DEG) / 2.0))


def detect_faces(image: np.ndarray, max_faces: int = 4) -> list[np.ndarray]:
    """MediaPipe's faces in an (h, w, 3) uint8 RGB image: (478, 3) arrays (pixels; z MediaPipe's), largest first."""
    from core.landmarks import FaceLandmarker, _largest

    with FaceLandmarker(num_faces=max_faces) as landmarker:
        faces = landmarker.detect(image)
    ordered = []
    while faces:
        largest = _largest(faces)
        ordered.append(largest)
        faces = [f for f in faces if f is not largest]
    return ordered


def averaged_points(landmarker, image: np.ndarray, points: np.ndarray, mirror: np.ndarray | None,
                    count: int | None = None) -> np.ndarray:
    """(478, 3) MediaPipe's points of one face averaged over `count` (:data:`AUGMENTATIONS`) detections: `points`
    (the face as detected in `image`), the image mirrored (points mapped back through `mirror`, MediaPipe's
    left-right pairing) and, from the third on, turned (up to 6 degrees), scaled (0.9-1.1) and shifted (up to 1.5%
    of the image) about its centre, mirrored every other time (seeded: the same photograph gives the same points).
    In each, the face nearest `points` is used; a detection that finds none is left out. z is MediaPipe's, averaged."""
    from PIL import Image

    from core.landmarks import unmirrored

    count = AUGMENTATIONS if count is None else int(count)
    points = np.asarray(points, dtype=np.float64)
    if count <= 1 or mirror is None:
        return points.copy()
    height, width = image.shape[:2]
    centre = np.array([width / 2.0, height / 2.0])
    rng = np.random.default_rng(12345)
    picture = Image.fromarray(np.ascontiguousarray(image[..., :3]))
    found = [points]
    for index in range(1, count):
        mirrored = index % 2 == 1
        if index < 2:
            zoom, turn, shift = 1.0, 0.0, np.zeros(2)
        else:
            zoom, turn = rng.uniform(0.9, 1.1), np.radians(rng.uniform(-6.0, 6.0))
            shift = rng.uniform(-0.015, 0.015, 2) * np.array([width, height])
        rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        inverse = rotation.T / zoom  # output pixel q -> input pixel inverse @ (q - centre - shift) + centre
        offset = centre - inverse @ (centre + shift)
        warped = picture.transform((width, height), Image.AFFINE, (inverse[0, 0], inverse[0, 1], offset[0],
                                                                     inverse[1, 0], inverse[1, 1], offset[1]),
                                   Image.BILINEAR)
        pixels = np.asarray(warped)
        if mirrored:
            pixels = pixels[:, ::-1]
        faces = landmarker.detect(np.ascontiguousarray(pixels))
        if not faces:
            continue
        back = []
        for face in faces:
            face = unmirrored(face, width, mirror) if mirrored else face.copy()
            face[:, :2] = (face[:, :2] - centre - shift) @ (rotation / zoom) + centre  # q -> p: R^T (q-c-s)/z + c
            back.append(face)
        nearest = min(back, key=lambda face: float(np.abs(face[:, :2] - points[:, :2]).mean()))
        if np.abs(nearest[:, :2] - points[:, :2]).mean() < 0.1 * _eye_span(points[:, :2]):
            found.append(nearest)
    return np.mean(found, axis=0)


# -- MediaPipe points -> template points ---------------------------------------------------------------------------


def table_points() -> np.ndarray:
    """The MediaPipe indices the fit uses: every point of the table in :mod:`core.landmarks` (the 14 landmarks'
    points and every feature line's contour points, brows' upper and lower rows both), sorted."""
    from core.landmarks import LANDMARK_POINTS, LINE_POINTS

    ids = {i for spec in LANDMARK_POINTS.values() for i in spec}
    for specs in LINE_POINTS.values():
        for spec in specs:
            ids.update(int(i) for i in np.atleast_1d(spec))
    return np.array(sorted(ids), dtype=np.int64)


def _line_of_point() -> dict[int, str]:
    from core.landmarks import LANDMARK_POINTS, LINE_POINTS

    names = {}
    for name, specs in LINE_POINTS.items():
        for spec in specs:
            for i in np.atleast_1d(spec):
                names.setdefault(int(i), name)
    for name, spec in LANDMARK_POINTS.items():
        for i in spec:
            names[int(i)] = name
    return names


@dataclass(frozen=True, eq=False)
class Correspondence:
    """Where MediaPipe's points lie on the template: point j of :attr:`ids` is the template point
    ``sum_c barycentric[j, c] * x[vertices[j, c]]`` of any shape x in the template's topology.

    ids : (p,) int MediaPipe indices; vertices : (p, 3) int template vertices; barycentric : (p, 3) float;
    weights : (p,) float, each point's weight in the fit; names : the line or landmark each point belongs to.
    offsets : (y, p, 3) float mm, MediaPipe's mean displacement from the template point at each of `offset_yaws`
    (y,) camera yaws, increasing (see :meth:`offset`); sigma : (p,) float, each point's error left after that
    correction, as a fraction of the outer eye-corner distance (per image axis). None: not learned.
    mirror : (478,) int, each MediaPipe point's mirror point (for :func:`averaged_points`).
    """

    ids: np.ndarray
    vertices: np.ndarray
    barycentric: np.ndarray
    weights: np.ndarray
    names: tuple[str, ...]
    offsets: np.ndarray | None = None
    offset_yaws: np.ndarray | None = None
    sigma: np.ndarray | None = None
    mirror: np.ndarray | None = None

    def offset(self, yaw_deg: float) -> np.ndarray:
        """(p, 3) mm: where MediaPipe puts each point on a face seen at camera yaw `yaw_deg` (:attr:`Camera.yaw_deg`),
        relative to the template point, learned on rendered faces of the model (:func:`correspondence`):
        linear between the learned yaws, the nearest beyond them; zeros when not learned."""
        if self.offsets is None:
            return np.zeros((len(self.ids), 3))
        yaws = np.asarray(self.offset_yaws, dtype=np.float64)
        yaw = float(np.clip(yaw_deg, yaws[0], yaws[-1]))
        upper = int(np.clip(np.searchsorted(yaws, yaw), 1, len(yaws) - 1))
        share = (yaw - yaws[upper - 1]) / (yaws[upper] - yaws[upper - 1])
        return (1.0 - share) * self.offsets[upper - 1] + share * self.offsets[upper]

    def points(self, shape: np.ndarray) -> np.ndarray:
        """(..., p, 3) the template points of `shape` (..., N, 3) (a shape, or components (k, N, 3))."""
        corners = np.take(shape, self.vertices.reshape(-1), axis=-2)
        corners = corners.reshape(corners.shape[:-2] + self.vertices.shape + (3,))
        return np.einsum("...pcj,pc->...pj", corners, self.barycentric)


_CALIBRATIONS: dict = {}
CALIBRATION_VERSION = 2  # bump when what the calibration measures changes (its cache files are then rebuilt)
DETECTOR_FACES = 24  # faces sampled from the model (seeded), rendered to learn MediaPipe's displacements
DETECTOR_YAWS = (-20.0, 0.0, 20.0)  # camera yaws (Camera.yaw_deg) they are rendered at
DETECTOR_VIEW_ANGLE = 30.0  # degrees, vertical field of view of those renders
DETECTOR_SEED = 0
# MediaPipe runs per photograph, averaged (itself, mirrored, then small turns, scalings and shifts). Off: measured on
# 12 database subjects x 3 yaws (learned and fitted both ways), 6 runs gave 2.42 mm against 2.46 with one (within
# the spread between yaws) and tripled the calibration's time; MediaPipe's points move by 1.4-2.4 px between runs,
# less than their 3 px error left after the learned displacement.
AUGMENTATIONS = 1


def calibration_key(model, template) -> str:
    """The content hash of everything the calibration of :func:`correspondence` depends on: the model (mean face,
    components, variances), the template's triangles, the shipped MediaPipe model, the mediapipe package's version,
    the DETECTOR_* settings and :data:`CALIBRATION_VERSION`."""
    import hashlib
    from importlib import metadata

    from core.landmarks import model_path

    digest = hashlib.sha256()
    digest.update(f"omote-photo-calibration-v{CALIBRATION_VERSION}\n".encode())
    digest.update(np.ascontiguousarray(model.mean, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(model.components, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(model.variances, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(template.faces, dtype="<i8").tobytes())
    digest.update(repr((DETECTOR_FACES, DETECTOR_YAWS, DETECTOR_VIEW_ANGLE, DETECTOR_SEED, AUGMENTATIONS)).encode())
    path = model_path()
    digest.update(hashlib.sha256(path.read_bytes()).digest() if path.is_file() else b"no model")
    try:
        digest.update(metadata.version("mediapipe").encode())
    except metadata.PackageNotFoundError:  # pragma: no cover - a declared dependency
        pass
    return digest.hexdigest()


def calibration_path(key: str) -> Path:
    """Where the calibration of key `key` is cached: ``cache_dir()/photo/calibration-<key>.npz``."""
    from core.resources import cache_dir

    return cache_dir() / "photo" / f"calibration-{key[:40]}.npz"


def _read_calibration(path: Path, key: str, n_vertices: int, n_triangles: int) -> dict | None:
    """The cached calibration at `path`, or None when it is missing, unreadable, of another key or inconsistent
    (a corrupt cache file is rebuilt, never trusted)."""
    from core.npzfile import read_npz

    if not path.is_file():
        return None
    try:
        arrays = read_npz(path, "photo calibration", max_bytes=16 * 1024 * 1024)
    except OmoteError:
        return None
    try:
        if str(arrays["key"]) != key:
            return None
        ids = np.asarray(arrays["ids"], dtype=np.int64)
        triangles = np.asarray(arrays["triangles"], dtype=np.int64)
        barycentric = np.asarray(arrays["barycentric"], dtype=np.float64)
        offsets = np.asarray(arrays["offsets"], dtype=np.float64)
        offset_yaws = np.asarray(arrays["offset_yaws"], dtype=np.float64)
        sigma = np.asarray(arrays["sigma"], dtype=np.float64)
        mirror = np.asarray(arrays["mirror"], dtype=np.int64)
    except (KeyError, ValueError, TypeError):
        return None
    from core.landmarks import N_POINTS

    p = len(ids)
    if (offset_yaws.shape != (len(DETECTOR_YAWS),) or offsets.shape != (len(offset_yaws), p, 3)
            or sigma.shape != (p,) or not np.isfinite(offsets).all() or not np.isfinite(sigma).all()
            or sigma.min() <= 0 or np.any(np.diff(offset_yaws) <= 0)):
        return None
    if (mirror.shape != (N_POINTS,) or mirror.min() < 0 or mirror.max() >= N_POINTS
            or not np.array_equal(mirror[mirror], np.arange(N_POINTS))):
        return None
    if (ids.ndim != 1 or triangles.shape != (p,) or barycentric.shape != (p, 3) or p == 0
            or ids.min() < 0 or ids.max() >= N_POINTS or len(np.unique(ids)) != p
            or triangles.min() < 0 or triangles.max() >= n_triangles
            or not np.isfinite(barycentric).all() or barycentric.min() < -1e-9
            or not np.allclose(barycentric.sum(axis=1), 1.0, atol=1e-6)):
        return None
    return {"ids": ids, "triangles": triangles, "barycentric": barycentric, "offsets": offsets,
            "offset_yaws": offset_yaws, "sigma": sigma, "mirror": mirror}


def _write_calibration(path: Path, key: str, calibration: dict) -> None:
    from core.safefile import atomic_file

    try:
        with atomic_file(path) as staging, open(staging, "wb") as handle:
            np.savez(handle, key=np.array(key), **calibration)
    except OSError:  # a read-only or full cache: the calibration is measured again next time
        pass


def _measure_calibration(model, template) -> Generator[Progress, None, dict]:
    """MediaPipe's points on the model's mean face rendered from the front, cast onto its surface: the table's
    points (:func:`table_points`) as (ids, triangles, barycentric); then :func:`_measure_detector` (generator
    form: yields Progress)."""
    from core.alignment import closest_points_on_mesh
    from core.landmarks import DetectionError, detect_landmarks
    from core.mesh import Mesh

    mean = Mesh(model.mean.reshape(-1, 3), template.faces)
    try:
        with _quiet():
            detection = detect_landmarks(mean, yaws_deg=(0.0,))
    except DetectionError as error:
        raise PhotoError(f"MediaPipe finds no face on the shape model's mean face ({error}); the model cannot "
                         "be fitted to photographs") from None
    ids = table_points()
    ids = ids[np.isfinite(detection.points[ids]).all(axis=1)]
    _, triangles, barycentric, _ = closest_points_on_mesh(mean, detection.points[ids])
    calibration = {"ids": ids.astype(np.int64), "triangles": np.asarray(triangles, dtype=np.int64),
                   "barycentric": np.asarray(barycentric, dtype=np.float64)}
    calibration.update((yield from _measure_detector(model, template, calibration)))
    return calibration


def _measure_detector(model, template, calibration: dict) -> Generator[Progress, None, dict]:
    """MediaPipe's systematic displacement of each calibrated point, and the error left after it, learned on
    :data:`DETECTOR_FACES` faces sampled from the model (seeded; never a measured face) and rendered
    (:func:`render_photo_view`) at each of :data:`DETECTOR_YAWS`, whose true points and camera are known.

    offsets : (y, p, 3) mm, per yaw the mean over the faces of (where the detected pixel's ray meets the face) minus
    (the calibrated template point of that face), in the model's frame; sigma : (p,) the root-mean-square distance
    per image axis between the detected pixel and the projection of the corrected true point, over all renders, as
    a fraction of the detected outer eye-corner distance. (On the mean face itself the calibration puts MediaPipe's
    points exactly; on other faces MediaPipe places them 4-7 px from there on average, the same way on every face:
    measured on 40 database subjects, 0.64 of the error before a camera fit is this shared displacement.)
    """
    import contextlib

    from core.landmarks import FaceLandmarker, ScanRenderer, mirror_points
    from core.mesh import Mesh, vertex_normals

    ids = calibration["ids"]
    corners = template.faces[calibration["triangles"]]
    barycentric = calibration["barycentric"]
    rng = np.random.default_rng(DETECTOR_SEED)
    sd = np.sqrt(np.asarray(model.variances, dtype=np.float64))
    yaws = np.asarray(sorted(DETECTOR_YAWS), dtype=np.float64)
    displacement = np.full((len(yaws), DETECTOR_FACES, len(ids), 3), np.nan)
    records = []
    mean = model.mean.reshape(-1, 3)
    renderer = ScanRenderer(Mesh(mean, template.faces))
    with FaceLandmarker(num_faces=1) as landmarker, contextlib.ExitStack() as cleanup:
        cleanup.callback(renderer.close)
        frontal = landmarker.detect(renderer.render(*_photo_view(mean, 0.0, DETECTOR_VIEW_ANGLE, 0.75),
                                                    DETECTOR_VIEW_ANGLE).image)
        if not frontal:
            raise PhotoError("MediaPipe finds no face on the shape model's mean face; the model cannot be fitted "
                             "to photographs")
        mirror = mirror_points(frontal[0])
        for face_index in range(DETECTOR_FACES):
            yield Progress(face_index / DETECTOR_FACES, f"learning MediaPipe's displacements: face {face_index + 1} "
                                                         f"of {DETECTOR_FACES}")
            coefficients = np.clip(rng.standard_normal(len(sd)), -2.5, 2.5) * sd
            shape = model.instance(coefficients)
            truth = np.einsum("pcj,pc->pj", shape[corners], barycentric)
            surface = renderer.plotter.mesh  # one render window for every face (a new one costs more than its renders)
            surface.points = shape
            surface.point_data["Normals"] = vertex_normals(shape, template.faces)
            # render yaw: the side the camera is on, the opposite of Camera.yaw_deg
            views = [renderer.render(*_photo_view(shape, -yaw, DETECTOR_VIEW_ANGLE, 0.75), DETECTOR_VIEW_ANGLE)
                     for yaw in yaws]
            for yaw_index, view in enumerate(views):
                faces = landmarker.detect(view.image)
                if not faces:
                    continue
                detected = averaged_points(landmarker, view.image, faces[0], mirror)[ids, :2]
                surface = view.surface_points(detected - 0.5)  # View pixels: indices, MediaPipe's: edges
                displacement[yaw_index, face_index] = surface - truth
                records.append((yaw_index, view_camera(view), truth, detected, _eye_span(faces[0][:, :2])))
    if not records:
        raise PhotoError("MediaPipe finds no face on faces of the shape model; the model cannot be fitted to "
                         "photographs")
    seen = np.isfinite(displacement).all(axis=-1, keepdims=True)
    offsets = np.where(seen, displacement, 0.0).sum(axis=1) / np.maximum(seen.sum(axis=1), 1)
    errors = np.array([(detected - camera.project(truth + offsets[yaw_index])) / span
                       for yaw_index, camera, truth, detected, span in records])
    sigma = np.sqrt((errors ** 2).mean(axis=(0, 2)))
    return {"offsets": offsets, "offset_yaws": yaws, "sigma": np.maximum(sigma, 1e-3), "mirror": mirror}


def correspondence(model, template) -> Correspondence:
    """:func:`correspondence_job` run to the end."""
    from core.progress import run

    return run(correspondence_job(model, template))


def correspondence_job(model, template) -> Generator[Progress, None, Correspondence]:
    """The template points of the table's MediaPipe points (:func:`table_points`), found once per model.

    The table names which MediaPipe points are which landmark or feature line; where on the template each one lies
    is measured with MediaPipe itself: the model's mean face is rendered from the front
    (:func:`core.landmarks.detect_landmarks`), its detected points cast onto the surface and expressed as
    barycentric points of the template's triangles. (The template's named landmarks differ from MediaPipe's
    definitions of the same points by a few millimetres, and its jaw line is not the face outline MediaPipe
    follows; measured this way every point means what MediaPipe means by it.)

    The measurement (about 30 s: the mean face and :data:`DETECTOR_FACES` learning faces; the job yields
    progress) is cached in memory and in the user cache (:func:`calibration_path`), keyed by
    :func:`calibration_key`; a cache file that is unreadable, of another key or inconsistent is measured again
    and replaced (written atomically).
    """
    key = calibration_key(model, template)
    cached = _CALIBRATIONS.get(key)
    if cached is not None:
        return cached
    path = calibration_path(key)
    calibration = _read_calibration(path, key, template.n_vertices, len(template.faces))
    if calibration is None:
        calibration = yield from _measure_calibration(model, template)
        _write_calibration(path, key, calibration)
    ids = calibration["ids"]
    names_of = _line_of_point()
    names = tuple(names_of[int(i)] for i in ids)
    weights = np.array([LINE_WEIGHTS.get(name, 1.0) for name in names])
    used = weights > 0
    result = Correspondence(ids[used], template.faces[calibration["triangles"]][used],
                            calibration["barycentric"][used], weights[used], tuple(np.array(names)[used]),
                            calibration["offsets"][:, used], calibration["offset_yaws"], calibration["sigma"][used],
                            calibration["mirror"])
    _CALIBRATIONS.clear()
    _CALIBRATIONS[key] = result
    return result


def _quiet():
    from core.landmarks import quiet_native_stderr

    return quiet_native_stderr()


# -- the fit -------------------------------------------------------------------------------------------------------

_FACE_TO_CAMERA = np.diag([1.0, -1.0, -1.0])  # a frontal camera: image x = face x, image y = -face y, forward = -z


def _rotation(vector: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(vector).as_matrix() @ _FACE_TO_CAMERA


def _project(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, focal: float,
             principal: np.ndarray) -> np.ndarray:
    camera = points @ rotation.T + translation
    depth = np.maximum(camera[:, 2:3], 1e-6)
    return focal * camera[:, :2] / depth + principal


def fit_camera_and_shape(model, corr: Correspondence, pixels: np.ndarray, image_size: tuple[int, int],
                         focal_px: float | None = None,
                         n_components: int | None = None, prior_weight: float = PRIOR_WEIGHT,
                         rounds: int = 3):
    """Fit the camera and the shape coefficients to the correspondence's 2D targets (see the module docstring).

    model : a :class:`core.pca.ShapeModel` of neutral faces. image_size : (width, height) in pixels.
    focal_px : a known focal length (kept), or None (a default, refined).
    Returns (coefficients (k,), Camera).
    """
    k = model.n_components if n_components is None else int(min(n_components, model.n_components))
    mean, basis, inverse_sd, targets, scale = _landmark_terms(model, corr, pixels, k)
    span = _eye_span(np.asarray(pixels, dtype=np.float64)[:, :2])
    start = (span, _eye_span(mean, corr.ids))
    if corr.offsets is not None:  # the pose first, to know which of MediaPipe's learned displacements apply
        _, camera = fit_points(mean + corr.offset(0.0), basis, inverse_sd, targets, scale, image_size, focal_px,
                               prior_weight, rounds, start_span=start, pose_only=True)
        mean = mean + corr.offset(camera.yaw_deg)
    return fit_points(mean, basis, inverse_sd, targets, scale, image_size, focal_px,
                      prior_weight, rounds, start_span=start)


def _landmark_terms(model, corr: Correspondence, pixels: np.ndarray, k: int):
    """The landmark term of the fit: (mean (p, 3) the mean shape's points, basis (k, p, 3) their change per
    coefficient, inverse_sd (k,), targets (p, 2) the detected pixels, scale (p,) each point's residual weight)."""
    mean = corr.points(model.mean.reshape(-1, 3))  # (p, 3)
    basis = corr.points(model.components[:k].reshape(k, -1, 3))  # (k, p, 3)
    inverse_sd = 1.0 / np.sqrt(np.asarray(model.variances[:k], dtype=np.float64))
    pixels = np.asarray(pixels, dtype=np.float64)
    span = _eye_span(pixels[:, :2])
    noise = corr.sigma if corr.sigma is not None else np.full(len(corr.ids), NOISE_OF_EYE_SPAN)
    scale = np.sqrt(corr.weights) / (noise * span)
    return mean, basis, inverse_sd, pixels[corr.ids, :2], scale


def fit_points(mean: np.ndarray, basis: np.ndarray, inverse_sd: np.ndarray, targets: np.ndarray,
               scale: np.ndarray, image_size: tuple[int, int], focal_px: float | None = None,
               prior_weight: float = PRIOR_WEIGHT, rounds: int = 3, start_span: tuple[float, float] | None = None,
               pose_only: bool = False):
    """The camera and coefficients b whose projected points ``mean + basis^T b`` best meet `targets`.

    mean : (p, 3) model-frame points of the mean shape; basis : (k, p, 3) their change per coefficient;
    inverse_sd : (k,) one over each coefficient's standard deviation (the Mahalanobis prior);
    targets : (p, 2) pixels; scale : (p,) each point's residual weight (one over its error in pixels);
    start_span : (detected, model) sizes of the same span (pixels, mm) that set the starting distance; else the
    targets' and the mean points' spread.
    Returns (coefficients (k,), Camera).
    """
    from scipy.optimize import least_squares

    width, height = image_size
    principal = np.array([width / 2.0, height / 2.0])
    k = len(inverse_sd)
    targets = np.asarray(targets, dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64)[:, None]
    known = focal_px is not None
    focal0 = float(focal_px) if known else default_focal_px(width, height)
    # start: frontal, at the distance where the model's eye span has the detected size, centred on the targets
    if start_span is None:
        start_span = (float(np.sqrt(((targets - targets.mean(axis=0)) ** 2).sum(axis=1).mean())),
                      float(np.sqrt(((mean[:, :2] - mean[:, :2].mean(axis=0)) ** 2).sum(axis=1).mean())))
    distance = focal0 * start_span[1] / start_span[0]
    centre = mean.mean(axis=0) @ _FACE_TO_CAMERA.T
    translation0 = np.append((targets.mean(axis=0) - principal) * distance / focal0, distance) - centre
    root_prior = np.sqrt(prior_weight)

    def shape_points(b):
        return mean + np.tensordot(b, basis, axes=1)

    def residuals(params, with_shape, with_focal):
        rotation = _rotation(params[:3])
        focal = focal0 * np.exp(params[6]) if with_focal else focal0
        b = params[7:] if with_shape else np.zeros(k)
        out = [((_project(shape_points(b), rotation, params[3:6], focal, principal) - targets) * scale).ravel()]
        if with_shape:
            out.append(root_prior * b * inverse_sd)
        if with_focal:
            out.append(np.array([params[6] / FOCAL_LOG_SIGMA]))
        return np.concatenate(out)

    params = np.concatenate([np.zeros(3), translation0, [0.0], np.zeros(k)])
    pose = least_squares(lambda p: residuals(np.concatenate([p, params[6:]]), False, False), params[:6],
                         x_scale=np.r_[0.1, 0.1, 0.1, 10.0, 10.0, 50.0], method="lm")
    params[:6] = pose.x
    free = ~np.zeros(len(params), dtype=bool)
    free[6] = not known

    def joint(p):
        full = params.copy()
        full[free] = p
        return residuals(full, True, not known)

    for _ in range(0 if pose_only else rounds):
        solution = least_squares(joint, params[free], method="trf", x_scale="jac", max_nfev=200)
        params[free] = solution.x
        if solution.status > 0 and solution.nfev < 5:
            break
    rotation = _rotation(params[:3])
    focal = focal0 * np.exp(params[6]) if not known else focal0
    camera = Camera(float(focal), principal, rotation, params[3:6].copy(), "exif" if known else "default")
    return params[7:].copy(), camera


def _eye_span(points: np.ndarray, ids: np.ndarray | None = None) -> float:
    """The outer eye-corner distance (MediaPipe points 33 and 263) of (478, d) points, or of points `ids`."""
    if ids is not None:
        where = {int(i): k for k, i in enumerate(ids)}
        right, left = points[where[33]], points[where[263]]
    else:
        right, left = points[33], points[263]
    return max(float(np.linalg.norm(left - right)), 1e-6)


# -- the shading refinement ----------------------------------------------------------------------------------------


def refine_with_shading(image: np.ndarray, model, template, corr: Correspondence, pixels: np.ndarray,
                        coefficients: np.ndarray, camera: Camera, prior_weight: float = PRIOR_WEIGHT,
                        weight: float | None = None, rounds: int | None = None):
    """Refine a landmark fit (`coefficients`, `camera`) by the photograph's shading (see the module docstring).

    image : (h, w, 3) uint8 RGB, not modified; pixels : (478, 2+) MediaPipe's points of the face; coefficients :
    (k,) the landmark fit's, camera its :class:`Camera` (an EXIF focal length is kept, a default one refined
    further under the same prior). weight : the shading term's weight (:data:`SHADING_WEIGHT`); rounds :
    :data:`SHADING_ROUNDS` (either 0: the landmark fit, unchanged).
    Returns (coefficients (k,), Camera).
    """
    from scipy import sparse
    from scipy.ndimage import gaussian_filter
    from scipy.spatial.transform import Rotation

    weight = SHADING_WEIGHT if weight is None else float(weight)
    rounds = SHADING_ROUNDS if rounds is None else int(rounds)
    coefficients = np.asarray(coefficients, dtype=np.float64)
    if weight <= 0 or rounds <= 0:
        return coefficients.copy(), camera
    k = len(coefficients)
    height, width = image.shape[:2]
    pixels = np.asarray(pixels, dtype=np.float64)
    mean_points, basis_points, inverse_sd, targets, scale = _landmark_terms(model, corr, pixels, k)
    mean_points = mean_points + corr.offset(camera.yaw_deg)
    basis_points = np.ascontiguousarray(basis_points)
    basis_flat = basis_points.reshape(k, -1)
    root_prior = np.sqrt(prior_weight)
    mean = model.mean.reshape(-1, 3)
    components = model.components[:k].reshape(k, -1, 3)
    faces = template.faces
    region = np.zeros(template.n_vertices, dtype=bool)
    region[template.region("face")] = True
    rgb = image[..., :3].astype(np.float64)
    if SHADING_BLUR_PX > 0:
        rgb = np.stack([gaussian_filter(rgb[..., c], SHADING_BLUR_PX) for c in range(3)], axis=-1)
    gradient_y, gradient_x = np.gradient(rgb, axis=(0, 1))
    principal = camera.principal
    focal_free = camera.focal_source != "exif"
    log_default = np.log(default_focal_px(width, height))
    noise = SHADING_NOISE * 255.0
    n_pose = 7  # rotation vector (a left perturbation), translation, log focal length
    free = np.ones(n_pose + k, dtype=bool)
    free[6] = focal_free

    def projection(points, rotation, translation, focal):
        """(n, 2) pixels, (n, 2, 3) their derivative by the camera-frame point, and the rotated points."""
        camera_points = points @ rotation.T + translation
        depth = np.maximum(camera_points[:, 2], 1e-6)
        uv = focal * camera_points[:, :2] / depth[:, None] + principal
        d_uv = np.zeros((len(points), 2, 3))
        d_uv[:, 0, 0] = d_uv[:, 1, 1] = focal / depth
        d_uv[:, :, 2] = -focal * camera_points[:, :2] / depth[:, None] ** 2
        return uv, d_uv, camera_points - translation

    def jacobian_points(uv, d_uv, rotated, change, rotation):
        """(n, 2, 7 + k): pixels per (rotation vector, translation, log focal length, coefficients) of points
        whose change per coefficient is `change` (k, n, 3)."""
        d_rot = -_skew(rotated)  # d (R x) / d rotation vector
        d_coef = np.einsum("ij,knj->nik", rotation, change)  # (n, 3, k)
        d_point = np.concatenate([d_rot, np.broadcast_to(np.eye(3), d_rot.shape)], axis=2)
        return np.concatenate([np.einsum("nab,nbp->nap", d_uv, d_point), (uv - principal)[:, :, None],
                               np.einsum("nab,nbp->nap", d_uv, d_coef)], axis=2)

    rotation, translation, b = camera.rotation.copy(), camera.translation.copy(), coefficients.copy()
    log_focal = float(np.log(camera.focal_px))
    for _ in range(rounds):
        focal = float(np.exp(log_focal))
        shape = mean + _combine(b, components.reshape(k, -1)).reshape(mean.shape)
        current = Camera(focal, principal, rotation, translation, camera.focal_source)
        visible, cosine = visible_vertices(shape, faces, current, (width, height), pixels[:, :2])
        chosen = np.flatnonzero(visible & region & (cosine > SHADING_MIN_COSINE))
        if len(chosen) < 50:
            break
        if len(chosen) > SHADING_VERTICES:
            chosen = chosen[np.linspace(0, len(chosen) - 1, SHADING_VERTICES).astype(np.int64)]
        around = np.flatnonzero(np.isin(faces, chosen).any(axis=1))
        triangles = faces[around]
        # the chosen vertices' rows of the vertex-triangle incidence: a normal is the sum of its triangles' normals
        lookup = np.full(len(mean), -1)
        lookup[chosen] = np.arange(len(chosen))
        corner_of = lookup[triangles]  # (t, 3): the chosen vertex at each corner, or -1
        rows, cols = corner_of[corner_of >= 0], np.nonzero(corner_of >= 0)[0]
        incidence = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(chosen), len(around)))
        frontal = np.clip((cosine[chosen] - SHADING_MIN_COSINE) / 0.3, 0.0, 1.0)[:, None]  # grazing: less
        root_weight = np.sqrt(weight / (3 * len(chosen)))
        tri_mean = mean[triangles]  # (t, 3, 3)
        tri_basis = np.ascontiguousarray(components[:, triangles])  # (k, t, 3, 3)
        tri_flat = tri_basis.reshape(k, -1)
        edge_a_basis = tri_basis[:, :, 1] - tri_basis[:, :, 0]
        edge_b_basis = tri_basis[:, :, 2] - tri_basis[:, :, 0]
        chosen_mean = mean[chosen]
        chosen_basis = np.ascontiguousarray(components[:, chosen])  # (k, m, 3)
        chosen_flat = chosen_basis.reshape(k, -1)
        light_weight = np.ones((len(chosen), 1))  # the lighting's own robust weights (updated per step)

        def evaluate(rotation, translation, log_focal, b, with_jacobian):
            focal = np.exp(log_focal)
            points = mean_points + _combine(b, basis_flat).reshape(mean_points.shape)
            uv, d_uv, rotated = projection(points, rotation, translation, focal)
            landmark = ((uv - targets) * scale[:, None]).ravel()
            prior = root_prior * b * inverse_sd
            focal_prior = np.array([(log_focal - log_default) / FOCAL_LOG_SIGMA]) if focal_free else np.zeros(0)
            tri = tri_mean + _combine(b, tri_flat).reshape(tri_mean.shape)
            edge_a, edge_b = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            summed = incidence @ np.cross(edge_a, edge_b)  # (m, 3) unnormalised normals
            length = np.maximum(np.linalg.norm(summed, axis=1, keepdims=True), 1e-12)
            normal = summed / length
            normal_camera = normal @ rotation.T
            vertex = chosen_mean + _combine(b, chosen_flat).reshape(chosen_mean.shape)
            uv_v, d_uv_v, rotated_v = projection(vertex, rotation, translation, focal)
            at = uv_v - 0.5  # MediaPipe's pixels (edges at integers) -> the image's (centres at integers)
            sampled = _bilinear(rgb, at)
            design = _sh_basis(normal_camera, SHADING_LIGHT_TERMS)
            weighted = design * (frontal * light_weight)
            gram = np.einsum("mt,ms->ts", weighted, weighted) + 1e-9 * np.eye(weighted.shape[1])
            light = np.linalg.solve(gram, np.einsum("mt,mc->tc", weighted, sampled * (frontal * light_weight)))
            shading = (sampled - design @ light) * frontal / noise  # (m, 3)
            residual = np.concatenate([landmark, prior, focal_prior, root_weight * shading.ravel()])
            if not with_jacobian:
                return residual, shading
            j_landmark = (jacobian_points(uv, d_uv, rotated, basis_points, rotation)
                          * scale[:, None, None]).reshape(-1, n_pose + k)
            j_prior = np.zeros((k, n_pose + k))
            j_prior[:, n_pose:] = np.diag(root_prior * inverse_sd)
            j_focal = np.zeros((len(focal_prior), n_pose + k))
            j_focal[:, 6] = 1.0 / FOCAL_LOG_SIGMA
            # the photograph at the moving projections
            j_pixel = jacobian_points(uv_v, d_uv_v, rotated_v, chosen_basis, rotation)  # (m, 2, 7 + k)
            grad = np.stack([_bilinear(gradient_x, at), _bilinear(gradient_y, at)], axis=2)  # (m, 3, 2)
            j_image = np.einsum("mca,map->mcp", grad, j_pixel)
            # the shading model through the camera-frame normal (lighting held at its optimum)
            d_light = np.einsum("tc,mtj->mcj", light, _sh_gradient(normal_camera, SHADING_LIGHT_TERMS))
            d_normal = np.zeros((len(chosen), 3, n_pose + k))
            d_normal[:, :, :3] = -_skew(normal_camera)
            d_summed = np.cross(edge_a_basis, edge_b[None]) + np.cross(edge_a[None], edge_b_basis)  # (k, t, 3)
            d_summed = (incidence @ d_summed.transpose(1, 2, 0).reshape(len(around), -1)).reshape(-1, 3, k)
            projector = (np.eye(3)[None] - normal[:, :, None] * normal[:, None, :]) / length[:, :, None]
            d_normal[:, :, n_pose:] = np.einsum("ij,mjl,mlk->mik", rotation, projector, d_summed)
            j_shading = (j_image - np.einsum("mcj,mjp->mcp", d_light, d_normal)) * frontal[:, :, None]
            # the lighting is solved again at every step: what it absorbs leaves the residual (Kaufman's
            # variable projection: the Jacobian projected off the weighted lighting design)
            absorbed = np.linalg.solve(gram, np.einsum("mt,mcp->tcp", weighted, j_shading).reshape(len(gram), -1))
            j_shading -= np.einsum("mt,tcp->mcp", weighted, absorbed.reshape(len(gram), 3, -1))
            j_shading = j_shading.reshape(-1, n_pose + k) * (root_weight / noise)
            return residual, shading, np.concatenate([j_landmark, j_prior, j_focal, j_shading])[:, free]

        def moved(step):
            full = np.zeros(n_pose + k)
            full[free] = step
            return (Rotation.from_rotvec(full[:3]).as_matrix() @ rotation, translation + full[3:6],
                    log_focal + full[6], b + full[n_pose:])

        def robust_residual(residual, shading):
            weights = np.ones(len(residual))
            weights[len(residual) - shading.size:] = np.sqrt(_huber_weights(shading, SHADING_HUBER)).ravel()
            return residual * weights, weights

        damping = 1e-3
        _, shading = evaluate(rotation, translation, log_focal, b, False)
        for _ in range(SHADING_ITERATIONS):
            if SHADING_ROBUST_LIGHT:
                light_weight = np.sqrt(_huber_weights(shading, SHADING_HUBER).mean(axis=1, keepdims=True))
            residual, shading, jacobian = evaluate(rotation, translation, log_focal, b, True)
            r, weights = robust_residual(residual, shading)
            j = jacobian * weights[:, None]
            cost = r @ r
            normal_matrix, gradient = np.einsum("ij,ik->jk", j, j), np.einsum("ij,i->j", j, r)
            improved = False
            for _ in range(8):
                try:
                    step = np.linalg.solve(normal_matrix + damping * np.diag(np.diag(normal_matrix) + 1e-9),
                                           -gradient)
                except np.linalg.LinAlgError:  # a degenerate system: keep what was reached
                    break
                trial = moved(step)
                trial_residual, trial_shading = evaluate(*trial, False)
                trial_r, _ = robust_residual(trial_residual, trial_shading)
                if trial_r @ trial_r < cost:
                    rotation, translation, log_focal, b = trial
                    shading = trial_shading
                    damping = max(damping / 3.0, 1e-6)
                    improved = True
                    break
                damping *= 4.0
            if not improved or np.abs(step[-k:] * inverse_sd).max() < 1e-3:
                break
    return b, Camera(float(np.exp(log_focal)), principal, rotation, translation, camera.focal_source)


def _combine(coefficients: np.ndarray, flat_basis: np.ndarray) -> np.ndarray:
    """``coefficients @ flat_basis`` (k,) x (k, n) as numpy's own loop: on a loaded machine a threaded BLAS call
    of this size waits for its threads longer than it computes (measured: 10x slower at a load of 6 on 2 cores)."""
    return np.einsum("k,kn->n", coefficients, flat_basis)


def _skew(vectors: np.ndarray) -> np.ndarray:
    """(n, 3, 3) the cross-product matrices of (n, 3) vectors: ``_skew(a) @ v == cross(a, v)``."""
    out = np.zeros(vectors.shape[:-1] + (3, 3))
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -z, y, -x
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = z, -y, x
    return out


def _huber_weights(residual: np.ndarray, threshold: float) -> np.ndarray:
    """IRLS weights of Huber's loss: 1 within `threshold`, threshold / |r| beyond."""
    size = np.abs(residual)
    return np.where(size > threshold, threshold / np.maximum(size, 1e-12), 1.0)


def _sh_gradient(normals: np.ndarray, terms: int) -> np.ndarray:
    """(n, terms, 3) the derivative of :func:`_sh_basis` with respect to the normal."""
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    out = np.zeros((len(normals), terms, 3))
    out[:, 1, 0] = out[:, 2, 1] = out[:, 3, 2] = 1.0
    if terms > 4:
        out[:, 4, 0], out[:, 4, 1] = y, x
        out[:, 5, 0], out[:, 5, 2] = z, x
        out[:, 6, 1], out[:, 6, 2] = z, y
        out[:, 7, 0], out[:, 7, 1] = 2 * x, -2 * y
        out[:, 8, 2] = 6 * z
    return out


def _sh_basis(normals: np.ndarray, terms: int) -> np.ndarray:
    """(n, terms) the first 4 or 9 real spherical harmonics (unnormalised) of (n, 3) unit normals."""
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    columns = [np.ones_like(x), x, y, z]
    if terms > 4:
        columns += [x * y, x * z, y * z, x * x - y * y, 3.0 * z * z - 1.0]
    return np.stack(columns, axis=1)


def _bilinear(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(n, c) float values of an (h, w, c) image at (n, 2) sub-pixel positions (x right, y down; pixel centres at
    integers), clamped to the image."""
    rgb = np.asarray(image, dtype=np.float64)
    height, width = rgb.shape[:2]
    x = np.clip(pixels[:, 0], 0.0, width - 1.0)
    y = np.clip(pixels[:, 1], 0.0, height - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), height - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * rgb[y0, x0] + fx * (1 - fy) * rgb[y0, x0 + 1]
            + (1 - fx) * fy * rgb[y0 + 1, x0] + fx * fy * rgb[y0 + 1, x0 + 1])


# -- texture -------------------------------------------------------------------------------------------------------


def vertex_colours(image: np.ndarray, vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                   symmetry: np.ndarray | None = None, face_points: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) uint8 per-vertex colours of a fitted face from the photograph.

    A vertex is seen when it faces the camera and no nearer part of the face covers it (a depth buffer of the
    projected vertices at about a fortieth of the face's size) and, with `face_points` ((k, 2) pixels: MediaPipe's
    points of the face), projects inside their convex hull (a fitted cheek wider than the face in the photograph
    would take the background); its weight is its facing cosine (0 below 0.3, 1 above 0.7: grazing views are dark
    and smeared). The colour is the photograph's (bilinear) blended with its mirror vertex's by those weights, so
    the hidden side takes the seen side's colour, and with the mean colour of the seen skin at weight
    :data:`FILL_WEIGHT`, which is what neither side sees well takes.
    """
    height, width = image.shape[:2]
    pixels = camera.project(vertices)
    visible, cosine = visible_vertices(vertices, faces, camera, (width, height), face_points)
    weight = np.where(visible, np.clip((cosine - 0.3) / 0.4, 0.0, 1.0), 0.0)
    sampled = _bilinear(image[..., :3], pixels)
    if symmetry is None:
        symmetry = np.arange(len(vertices))
    mirror_weight = weight[symmetry]
    total = weight + mirror_weight
    seen = weight > 0
    fallback = sampled[seen].mean(axis=0) if seen.any() else np.full(3, 128.0)
    blended = ((weight[:, None] * sampled + mirror_weight[:, None] * sampled[symmetry] + FILL_WEIGHT * fallback)
               / (total + FILL_WEIGHT)[:, None])
    # where a vertex sees itself well, keep its own colour (the mirror only fills what is poorly seen)
    own = np.clip(weight * 2.0, 0.0, 1.0)[:, None]
    colours = own * sampled + (1.0 - own) * blended
    return np.clip(np.round(colours), 0, 255).astype(np.uint8)


def visible_vertices(vertices: np.ndarray, faces: np.ndarray, camera: Camera, image_size: tuple[int, int],
                     face_points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Which vertices of a fitted face the camera sees, and how frontally.

    vertices : (N, 3) float, model frame; faces : (m, 3) int; image_size : (width, height) pixels;
    face_points : (k, 2) pixels (MediaPipe's points of the face), or None.
    Returns (visible (N,) bool, cosine (N,) float): a vertex is visible when it projects inside the image (and inside
    the convex hull of `face_points` when given), faces the camera (cosine, between its normal and the direction to
    the camera, above 0) and no nearer part of the face covers it (a depth buffer of the projected vertices at
    about a fortieth of the face's size, a twentieth of the face's width of tolerance).
    """
    from core.mesh import vertex_normals

    width, height = image_size
    camera_points = np.einsum("ij,nj->ni", camera.rotation, vertices) + camera.translation  # (not BLAS: see _combine)
    pixels = camera.focal_px * camera_points[:, :2] / camera_points[:, 2:3] + camera.principal
    normals = np.einsum("ij,nj->ni", camera.rotation, vertex_normals(vertices, faces))
    towards = -camera_points / np.linalg.norm(camera_points, axis=1, keepdims=True)
    cosine = np.einsum("ij,ij->i", normals, towards)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] <= width - 1) & (pixels[:, 1] >= 0) & (pixels[:, 1] <= height - 1)
    cell = max(float(np.ptp(pixels[:, 0])) / 40.0, 1.0)
    keys = np.floor(pixels / cell).astype(np.int64)
    depth = camera_points[:, 2]
    key = (keys[:, 0] - keys[:, 0].min()) * (keys[:, 1].max() - keys[:, 1].min() + 1) + keys[:, 1] - keys[:, 1].min()
    front = np.full(key.max() + 1, np.inf)
    np.minimum.at(front, key[cosine > 0], depth[cosine > 0])
    tolerance = 0.05 * float(np.ptp(vertices[:, 0]))  # a twentieth of the face's width, in mm
    visible = inside & (cosine > 0) & (depth <= front[key] + tolerance)
    if face_points is not None:  # inside the convex hull: on the inner side of each of its edges' lines
        from scipy.spatial import ConvexHull

        edges = ConvexHull(np.asarray(face_points, dtype=np.float64)[:, :2]).equations  # (e, 3): normal, offset
        visible &= (np.einsum("ej,nj->ne", edges[:, :2], pixels) + edges[:, 2] <= 1e-9).all(axis=1)
    return visible, cosine


# -- the job -------------------------------------------------------------------------------------------------------


def neutral_model(source, n_components: int | float | None = DEFAULT_COMPONENTS):
    """(ShapeModel of neutral faces, template) from a FaceDatabase (PCA of its neutrals) or (ShapeModel, template)."""
    from core.database import FaceDatabase
    from core.pca import ShapeModel

    if isinstance(source, FaceDatabase):
        rows = source.select(postures=("neutral",))
        if len(rows) < 2:
            raise PhotoError("the database needs at least 2 neutral faces to fit a photograph")
        shapes = np.asarray(source.shapes[rows], dtype=np.float64)
        if isinstance(n_components, (int, np.integer)) and not isinstance(n_components, bool):
            n_components = int(min(n_components, len(rows) - 1))  # at most what the neutrals span
        return ShapeModel.from_shapes(shapes, n_components), source.template
    model, template = source
    if not isinstance(model, ShapeModel):
        raise PhotoError("photo_job needs a FaceDatabase or a (ShapeModel, Template) pair")
    return (model if n_components is None else model.truncated(n_components)), template


def photo_job(image: np.ndarray, source, focal_px: float | None = None,
              n_components: int | float | None = DEFAULT_COMPONENTS, texture: bool = True,
              prior_weight: float = PRIOR_WEIGHT, shading: bool = True) -> Generator[Progress, None, PhotoFit]:
    """Fit a neutral face to a photograph (see the module docstring).

    image : (h, w, 3) uint8 RGB, not modified.
    source : a :class:`core.database.FaceDatabase` (its neutrals' PCA is the model) or (ShapeModel, Template).
    focal_px : the focal length in pixels when known (EXIF, :func:`read_photo`); else a default, refined.
    n_components : components of the neutral model (count or variance fraction).
    texture : also compute the per-vertex colours.
    shading : refine the landmark fit by the photograph's shading (:func:`refine_with_shading`).

    Raises PhotoError: no face found; the face turned more than MAX_YAW_DEG.
    """
    import time

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
        raise PhotoError(f"a photograph must be an (h, w, 3) uint8 RGB image, got {image.shape} {image.dtype}")
    timings = {}
    clock = time.perf_counter()
    yield Progress(0.0, "building the neutral shape model")
    model, template = neutral_model(source, n_components)
    timings["model"] = time.perf_counter() - clock
    yield Progress(0.1, "detecting the face")
    clock = time.perf_counter()
    faces = detect_faces(image)
    timings["detect"] = time.perf_counter() - clock
    if not faces:
        raise PhotoError("no face was found in the photograph; use a photograph of one face seen from the front, "
                         "well lit, its eyes and mouth visible")
    warnings = []
    if len(faces) > 1:
        warnings.append(f"{len(faces)} faces were found in the photograph; the largest was used")
    points = faces[0]
    _check_turn(points)
    yield Progress(0.2, "calibrating MediaPipe on the shape model (once per model)")
    clock = time.perf_counter()
    corr = yield from scaled(correspondence_job(model, template), 0.2, 0.3)
    timings["calibration"] = time.perf_counter() - clock
    if AUGMENTATIONS > 1:
        yield Progress(0.3, "detecting the face again, mirrored, turned and scaled")
        clock = time.perf_counter()
        from core.landmarks import FaceLandmarker

        with FaceLandmarker(num_faces=min(len(faces), 4)) as landmarker:
            points = averaged_points(landmarker, image, points, corr.mirror)
        timings["detect"] += time.perf_counter() - clock
    yield Progress(0.3, "fitting the camera and the face")
    clock = time.perf_counter()
    height, width = image.shape[:2]
    coefficients, camera = fit_camera_and_shape(model, corr, points, (width, height), focal_px, None, prior_weight)
    timings["fit"] = time.perf_counter() - clock
    if abs(camera.yaw_deg) > MAX_YAW_DEG:
        raise PhotoError(f"the face is turned {abs(camera.yaw_deg):.0f} degrees from the camera (at most "
                         f"{MAX_YAW_DEG:.0f}); use a photograph taken from the front")
    landmark_coefficients = None
    if shading:
        yield Progress(0.6, "refining the face by the photograph's shading")
        clock = time.perf_counter()
        landmark_coefficients = coefficients
        coefficients, camera = refine_with_shading(image, model, template, corr, points, coefficients, camera,
                                                   prior_weight)
        timings["shading"] = time.perf_counter() - clock
    neutral = model.instance(coefficients)
    fitted = corr.points(neutral) + corr.offset(camera.yaw_deg)  # where MediaPipe would put them
    errors = np.linalg.norm(camera.project(fitted) - points[corr.ids, :2], axis=1)
    colours = None
    if texture:
        yield Progress(0.85, "texturing the face from the photograph")
        clock = time.perf_counter()
        colours = vertex_colours(image, neutral, template.faces, camera, template.symmetry, points[:, :2])
        timings["texture"] = time.perf_counter() - clock
    yield Progress(1.0, "face fitted to the photograph")
    return PhotoFit(neutral, coefficients, camera, (float(errors.mean()), float(np.percentile(errors, 95))),
                    points[:, :2].copy(), colours, tuple(warnings), len(faces), timings, landmark_coefficients)


def _check_turn(points: np.ndarray) -> None:
    """PhotoError when the detected face is turned too far: the nose tip outside the middle of the eye corners."""
    right, left, nose = points[33, :2], points[263, :2], points[4, :2]
    across = left - right
    span = float(np.linalg.norm(across))
    if span <= 0:
        raise PhotoError("the detected eye corners coincide; use a photograph taken from the front")
    where = float((nose - right) @ across) / span ** 2  # 0.5 frontal, towards 0 or 1 as the face turns
    if not 0.12 < where < 0.88:
        raise PhotoError("the face is turned too far from the camera (its nose tip lies beside an eye); use a "
                         "photograph taken from the front (within about 45 degrees)")


def fit_photo(image: np.ndarray, source, **options) -> PhotoFit:
    """:func:`photo_job` run to the end."""
    from core.progress import run

    return run(photo_job(image, source, **options))


def photo_postures(database, fit: PhotoFit, keep_detail: bool = False, n_components: int | float | None = 50):
    """The fitted neutral and its estimated postures (:class:`core.estimate.ExpressionEstimator` over `database`)
    as meshes coloured with the neutral's photograph colours: posture -> Mesh ("neutral" first), and the
    :class:`core.estimate.Estimate` (None when the database has only neutral faces)."""
    from core.estimate import ExpressionEstimator
    from core.mesh import Mesh

    faces = database.faces
    meshes = {"neutral": Mesh(fit.neutral, faces, colors=fit.colours)}
    if not any(p != "neutral" for p in database.posture_names):
        return meshes, None
    estimate = ExpressionEstimator(database, n_components).estimate(fit.neutral, keep_detail=keep_detail)
    for posture in estimate.postures:
        meshes[posture] = Mesh(estimate.shapes[posture], faces, colors=fit.colours)
    return meshes, estimate


def _photo_view(vertices: np.ndarray, yaw_deg: float, view_angle_deg: float, fill: float):
    """(position, focal point, up) of :func:`render_photo`'s camera for a face with these vertices."""
    centre = np.array([0.0, float(np.median(vertices[:, 1])), float(np.percentile(vertices[:, 2], 90))])
    height = float(np.ptp(vertices[:, 1]))
    distance = 0.5 * height / fill / np.tan(np.radians(view_angle_deg) / 2.0)
    yaw = np.radians(yaw_deg)
    position = centre + distance * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    return position, centre, np.array([0.0, 1.0, 0.0])


def render_photo_view(mesh, yaw_deg: float = 0.0, view_angle_deg: float = 30.0, fill: float = 0.75):
    """:func:`render_photo`'s photograph as a :class:`core.landmarks.View` (image, camera and depth buffer)."""
    from core.landmarks import ScanRenderer

    position, centre, up = _photo_view(mesh.vertices, yaw_deg, view_angle_deg, fill)
    renderer = ScanRenderer(mesh)
    try:
        return renderer.render(position, centre, up, view_angle_deg)
    finally:
        renderer.close()


def render_photo(mesh, yaw_deg: float = 0.0, view_angle_deg: float = 30.0, fill: float = 0.75):
    """A synthetic photograph of a face mesh in the template's frame (mm, z out of the face): VTK off-screen,
    skin-shaded (or textured), a square :data:`core.landmarks.VIEW_SIZE` image, the camera turned `yaw_deg` about
    the vertical (+: towards the subject's left) with a vertical field of view `view_angle_deg`; the face's height
    fills `fill` of the image. Returns (image (h, w, 3) uint8, focal length in pixels). For tests and benchmarks."""
    from core.landmarks import VIEW_SIZE

    view = render_photo_view(mesh, yaw_deg, view_angle_deg, fill)
    focal = VIEW_SIZE / 2.0 / np.tan(np.radians(view_angle_deg) / 2.0)
    return view.image, float(focal)


def view_camera(view) -> Camera:
    """The :class:`Camera` of a rendered :class:`core.landmarks.View` in MediaPipe's pixel coordinates (a pixel's
    centre at index + 0.5): the true camera of a synthetic photograph, for measuring and tests."""
    height, width = view.image.shape[:2]
    forward = view.forward
    up = view.up - (view.up @ forward) * forward
    up = up / np.linalg.norm(up)
    right = np.cross(forward, up)
    rotation = np.stack([right, -up, forward])
    focal = height / 2.0 / np.tan(np.radians(view.view_angle_deg) / 2.0)
    return Camera(float(focal), np.array([width / 2.0, height / 2.0]), rotation, -rotation @ view.position, "exif")


# -- omote photo (registered in core.cli.COMMANDS) -----------------------------------------------------------------


def add_photo_command(subparsers) -> None:
    p = subparsers.add_parser("photo", help="a 3D face and its eight expressions from a photograph")
    p.add_argument("image", type=Path, help="photograph (JPEG, PNG, ...) of one face seen from the front")
    p.add_argument("--db", type=Path, help="face database folder (default: the demo database)")
    p.add_argument("--out", type=Path, required=True,
                   help="folder to write (replaced as a whole): neutral.ply, <posture>.ply (coloured from the "
                        "photograph) and photo.json (landmarks, camera, coefficients, errors)")
    p.add_argument("--components", type=int, default=DEFAULT_COMPONENTS,
                   help=f"components of the neutral shape model fitted to the photograph (default {DEFAULT_COMPONENTS})")
    p.add_argument("--keep-detail", action="store_true",
                   help="estimate the postures as the fitted neutral plus the estimated change")
    p.add_argument("--no-shading", action="store_true",
                   help="fit the landmarks alone, without the refinement by the photograph's shading (faster; "
                        "less accurate on rendered faces, see benchmarks/photo.py)")
    p.set_defaults(handler=_photo_command)


def _photo_command(args) -> int:
    import json

    import sys

    from core.cli import _run_job
    from core.database import FaceDatabase
    from core.io import write_mesh
    from core.safefile import atomic_folder

    if args.components < 1:
        raise PhotoError(f"--components must be at least 1, got {args.components}")
    if args.out.exists() and not args.out.is_dir():
        raise PhotoError(f"{args.out}: not a folder")
    image, focal = read_photo(args.image)
    if args.db is None:
        from core.synth.generate import default_database_job

        folder = _run_job(default_database_job())
    else:
        folder = args.db
    database = FaceDatabase.load(folder)
    fit = _run_job(photo_job(image, database, focal_px=focal, n_components=args.components,
                             shading=not args.no_shading))
    meshes, estimate = photo_postures(database, fit, args.keep_detail)
    with atomic_folder(args.out) as staging:
        for posture, mesh in meshes.items():
            write_mesh(staging / f"{posture}.ply", mesh)
        summary = {"image": str(args.image), "database": str(folder), "image_size_px": list(image.shape[1::-1]),
                   "n_components": int(len(fit.coefficients)), **fit.to_json()}
        if estimate is not None:
            summary["estimate"] = estimate.summary()
        (staging / "photo.json").write_text(json.dumps(summary, indent=1))
    for warning in fit.warnings:
        print(f"omote: warning: {warning}", file=sys.stderr)
    print(f"wrote {args.out}: neutral + {len(meshes) - 1} postures; reprojection error "
          f"mean {fit.reprojection_px[0]:.1f} px, p95 {fit.reprojection_px[1]:.1f} px; focal length "
          f"{fit.camera.focal_px:.0f} px ({fit.camera.focal_source}); yaw {fit.camera.yaw_deg:.0f} degrees")
    return 0
