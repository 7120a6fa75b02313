"""Automatic facial landmarks on a 3D scan: MediaPipe's Face Landmarker on rendered views, cast back onto the surface.

:func:`detect_landmarks_job` (a generator yielding Progress, returning a :class:`Detection`; :func:`detect_landmarks`
runs it to the end):

0. **What is seen.** Spikes (samples a scanner threw along its ray: :class:`core.cleanup.RemoveSpikes`'s
   scale-free test) are moved back to their neighbours' centre in the renders and in the surface the points are
   cast onto: a spike in front of the nose or a lip would otherwise hold the point it covers, and confuses
   MediaPipe. Everything else is the scan itself, in its own frame.
1. **Find the face.** The scan is rendered off-screen with VTK (with its texture when it has one, else shaded in a
   skin tone) from candidate directions: the area-weighted mean normal first (a range scan faces its scanner), then
   the scan's principal axes, each with four rolls, until MediaPipe finds a face. The detected eye corners, nose
   tip, chin and forehead, cast onto the surface, give the face's own frame (x to the subject's left, y up, z out
   of the face), whatever the scan's pose.
2. **Detect.** The face is rendered again from the front of that frame, zoomed on it, and from
   :data:`VIEW_YAWS_DEG` (about +/-30 degrees of yaw). MediaPipe's 478 points in each view are cast back onto the
   surface along their pixels' rays (exact ray/triangle intersection, the first crossing). A crossing on a
   back-facing triangle is rejected: a ray through a see-through eye or mouth opening hits the inside of the head.
   In the frontal view MediaPipe also runs on the image mirrored left to right; its points, mapped back
   (:func:`unmirrored`) and cast, are averaged with the direct ones on the surface where both reached it:
   MediaPipe's own left-right lean cancels (the proposal's midline 1.2-1.7 mm to the subject's left before, 0.4 mm
   after, benchmarks/detection_confidence.py). On the 20 held-out simulated scans of the zero-click benchmark
   (seeds 201-220) a first version, which also kept points only the mirrored run placed and averaged the views' 2D
   points, took the key landmarks' error from 5.57 to 4.91 mm as detected and 4.24 to 3.82 mm proposed; in the side
   views, where a mirrored image is a face turned the other way, averaging it in changed nothing on 19 of those
   scans and moved an inner eye corner of test seed 101 3 mm off. Each point is taken from the
   view that sees its surface most frontally (a side view's only at a cosine of at least
   :data:`SIDE_VIEW_MIN_FACING`: a grazing hit is far from where the pixel meant). A point no view puts on the surface
   (over an opening) is placed on its ray at the depth of its found neighbours and snapped to the surface.
3. **Read the face.** :data:`LANDMARK_POINTS` and :data:`LINE_POINTS` (the one table mapping MediaPipe's indices to
   the template's 14 landmarks and 11 feature lines) give the landmarks and the feature-line curves; the outer
   eye-corner distance gives the unit (:func:`unit_from_face`); the inner-lip and eyelid gaps say whether the mouth
   and the eyes are closed (:data:`CLOSED_GAP_MM`). MediaPipe reads the dark cavity of a wide-open mouth as closed
   lips along its upper rim: where the frontal view's depth shows the cavity under its lower lip
   (:func:`mouth_cavity`), the cavity's rim is the mouth's inner-lip contour and its height the mouth's gap.
4. **The mouth's corners** of an untextured scan are where the lips' fissure ends in its relief
   (:func:`core.commissure.mouth_relief`, a close-up of the mouth's depth): on shaded renders MediaPipe's are 3-5 mm
   off, the fissure's ends 1.1-1.2 mm (:attr:`Detection.relief`; where the relief gives none, MediaPipe's stand).
   So is the upper lip's midpoint: its edge above the lip's most protruding point on the midline.
   On a textured render MediaPipe sees the lips and the dark line between them and its corners stand: on the real
   scan in ../shared they lie at the end of that line, and the relief's walk ran on 3-4 mm along a crease that turns
   down into the cheek.

MediaPipe's model bundle is shipped in ``resources/models/face_landmarker.task`` (Apache-2.0, see the NOTICE
there): nothing is downloaded. MediaPipe's native logging goes to file descriptor 2; it is silenced while the
landmarker is created, used and closed (it is closed explicitly, never left to ``__del__`` at interpreter exit).
``mediapipe`` imports OpenCV (``cv2``), whose wheel carries its own Qt plugins: the desktop app runs detection in
its child process (gui/cleanup_process.py), never in the GUI process.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np

from core.commissure import mouth_relief
from core.errors import AnnotationError
from core.io.units import UNIT_SCALES
from core.mesh import Mesh
from core.progress import Progress
from core.resources import resources_dir

MODEL_FILE = "face_landmarker.task"
N_POINTS = 478
VIEW_YAWS_DEG = (0.0, -30.0, 30.0)
SIDE_VIEW_MARGIN = 0.15  # a side view's point replaces the frontal one when it sees it this much more frontally
SIDE_VIEW_AGREEMENT = 0.03  # ... and only when that view's detection agrees with the frontal one
# ... and only when it sees the point's surface at least this frontally (the cosine): a grazing hit lands far from
# where a pixel's error would put it (held-out seed 406: a mouth corner the frontal view saw into the mouth, taken
# from a side view at cosine 0.03, 30 pixels off on the cheek; placed from its neighbours instead, 1 pixel from
# MediaPipe's)
SIDE_VIEW_MIN_FACING = 0.25
STRAY_HIT = 0.1  # of the face's size: a point cast this far from its 2D neighbours' points hit another surface
# the first view turned half round replaces it only when its face is this much more like a face (_face_likeness):
# measured upside down / upright 0.11 / 0.045 (seed 303), while two upright faces' turned views came within 10%
TURN_LIKENESS = 0.75
VIEW_SIZE = 640  # pixels, square, of every rendered view
VIEW_ANGLE_DEG = 20.0
FACE_FILL = 0.4  # the face's height (forehead to chin) as a fraction of the view's height
# (0.8 before: MediaPipe places the key landmarks better on a face that fills less of the view; the README's
# zero-click figures give what each measured. 0.6 measured worse than both)
SKIN_RGB = (0.80, 0.66, 0.58)
BACKGROUND_RGB = (0.0, 0.0, 0.0)

# -- the table: MediaPipe Face Mesh indices -> the template's landmarks and feature lines ------------------------
# MediaPipe's points are anatomical: "left" is the subject's left (on the right of a frontal image), as in Omote.

LANDMARK_POINTS: dict[str, tuple[int, ...]] = {
    "eye_outer_left": (263,),
    "eye_outer_right": (33,),
    "eye_inner_left": (362,),
    "eye_inner_right": (133,),
    "nose_tip": (4,),  # point 1 lies on the columella, below the tip
    "subnasale": (2,),
    "alar_left": (358,),
    "alar_right": (129,),
    "mouth_corner_left": (291,),
    "mouth_corner_right": (61,),
    "upper_lip_mid": (0,),
    "lower_lip_mid": (17,),
    "chin": (152,),
    "glabella": (9,),
}
"""Template landmark -> the MediaPipe point(s) whose mean is it."""
_RELIEF_POINTS = {LANDMARK_POINTS[name][0]: name for name in ("mouth_corner_right", "mouth_corner_left",
                                                                 "upper_lip_mid")}
"""MediaPipe's points that :attr:`Detection.relief`'s landmarks replace."""

_EYE_RIGHT_UPPER = (33, 246, 161, 160, 159, 158, 157, 173, 133)
_EYE_RIGHT_LOWER = (33, 7, 163, 144, 145, 153, 154, 155, 133)
_EYE_LEFT_UPPER = (263, 466, 388, 387, 386, 385, 384, 398, 362)
_EYE_LEFT_LOWER = (263, 249, 390, 373, 374, 380, 381, 382, 362)
_LIP_OUTER_UPPER = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291)
_LIP_OUTER_LOWER = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291)
_LIP_INNER_UPPER = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
_LIP_INNER_LOWER = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308)
_BROW_RIGHT = ((70, 46), (63, 53), (105, 52), (66, 65), (107, 55))  # (upper, lower) pairs, outer to inner
_BROW_LEFT = ((300, 276), (293, 283), (334, 282), (296, 295), (336, 285))
_JAW = (234, 93, 132, 58, 172, 136, 150, 149, 176, 148, 152, 377, 400, 378, 379, 365, 397, 288, 361, 323, 454)
_MIDLINE = (10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 1, 19, 94, 2, 164, 0)
_NOSE_BRIDGE = (168, 6, 197, 195, 5, 4)
_NOSE_BASE = (129, 98, 97, 2, 326, 327, 358)


def _loop(upper: tuple[int, ...], lower: tuple[int, ...]) -> tuple[int, ...]:
    """A closed contour from its upper and lower halves (both from the same corner to the same corner)."""
    return tuple(upper) + tuple(reversed(lower[1:-1]))


LINE_POINTS: dict[str, tuple] = {
    "eye_left": _loop(_EYE_LEFT_UPPER, _EYE_LEFT_LOWER),
    "eye_right": _loop(_EYE_RIGHT_UPPER, _EYE_RIGHT_LOWER),
    "upper_lip": _LIP_OUTER_UPPER,
    "lower_lip": _LIP_OUTER_LOWER,
    # the template's inner lip loop ends at the same mouth corners as the outer lips: 61 / 291, not 78 / 308
    "mouth": _loop((61,) + _LIP_INNER_UPPER[1:-1] + (291,), (61,) + _LIP_INNER_LOWER[1:-1] + (291,)),
    "brow_left": _BROW_LEFT,
    "brow_right": _BROW_RIGHT,
    "nose_bridge": _NOSE_BRIDGE,
    "nose_base": _NOSE_BASE,
    "jaw": _JAW,
    "midline": _MIDLINE,
}
"""Template feature line -> its MediaPipe points in order (an int, or a tuple of ints whose mean is the point)."""

# gaps (in mm) under which the mouth / an eye counts as closed: upper and lower inner-lip / eyelid midpoints
CLOSED_GAP_MM = {"mouth": 1.5, "eye_left": 1.2, "eye_right": 1.2}
_GAP_POINTS = {"mouth": ((82, 13, 312), (87, 14, 317)), "eye_left": ((386, 385, 387), (374, 380, 373)),
               "eye_right": ((159, 158, 160), (145, 153, 144))}

# the unit from the face: an adult's outer eye-corner distance (exocanthion to exocanthion) is about 85-100 mm
EYE_SPAN_MM = (80.0, 110.0)
_TYPICAL_EYE_SPAN_MM = 92.0
SPAN_DEPTH_MM = 3.0  # closed lips / lids: the surface between them lies no deeper than this behind them
# an open mouth's cavity, in the frontal view: pixels inside the lips that see no surface (a scanner's hole) or one
# at least this much deeper than the lips (the teeth, the tongue, the mouth's back wall, the inside of the head)
CAVITY_DEPTH_MM = 8.0
CAVITY_WIDTH = 0.8  # of the eye span: a wider region is not the mouth (it ran out past the face)
# ... and it replaces MediaPipe's mouth only when at least this fraction of the outer lower lip's points (between the
# corners) lies inside it: MediaPipe read the cavity as closed lips. Measured: 0.67 and 0.78 on the wide-open seeds
# 211 / 220, at most 0.11 on seeds 212-219 and ICT faces 1-6, where the cavity of a slit-open mouth does not reach its
# corners, or joins a dropout beside a corner, and MediaPipe's contour is the better one (ICT: 4.47 -> 5.67 mm with
# the cavity's rim taken on every open mouth)
CAVITY_MISREAD = 0.5
# the cavity's morphological opening, in mm at the lips (its pixels from the view's scale): 4 pixels were 1.4 mm in
# a close-up filling 0.8 of the view and 2.8 mm in one filling 0.4. Measured on the cavities of seeds 112, 211, 220,
# 328 and 337 (truth to rim, mean / max mm): 1.5 mm 0.6-0.9 / 2.1-2.8, but seed 112's cavity stayed joined to a
# dropout above a corner (that corner 32 mm off); 2.0 mm 0.6-0.9 / 2.2-4.2; 3.0 mm 0.7-1.1 / 2.8-5.4
CAVITY_OPENING_MM = 2.0
# MediaPipe's points that lie in or on an open mouth (the inner lips, the lower lip, their midpoints): the cavity is
# the region of see-through or deep pixels one of them falls in. Not the upper outer lip: it borders the nostrils.
_CAVITY_SEEDS = _LIP_INNER_UPPER + _LIP_INNER_LOWER + _LIP_OUTER_LOWER
_CAVITY_SEED_PAIRS = ((13, 14), (0, 17), (82, 87), (312, 317))


class DetectionError(AnnotationError):
    """No face was found on the scan (or the detection cannot run)."""


@dataclass(frozen=True, eq=False)
class View:
    """One rendered view: the image (h, w, 3) uint8, its camera and the 2D points (478, 2) in pixels (NaN: none)."""

    image: np.ndarray
    position: np.ndarray
    focal_point: np.ndarray
    up: np.ndarray
    view_angle_deg: float
    pixels: np.ndarray | None = None
    depth: np.ndarray | None = None  # (h, w) float: distance along the view direction to the surface, NaN: none

    def with_pixels(self, pixels: np.ndarray) -> "View":
        return View(self.image, self.position, self.focal_point, self.up, self.view_angle_deg, pixels, self.depth)

    @property
    def forward(self) -> np.ndarray:
        forward = self.focal_point - self.position
        return forward / np.linalg.norm(forward)

    def surface_points(self, pixels: np.ndarray) -> np.ndarray:
        """Where the pixels' rays first meet the rendered surface (k, 3), from the depth buffer (NaN: background)."""
        height, width = self.depth.shape
        columns = np.clip(np.round(pixels[:, 0]).astype(np.int64), 0, width - 1)
        rows = np.clip(np.round(pixels[:, 1]).astype(np.int64), 0, height - 1)
        depth = self.depth[rows, columns]
        directions = self.rays(pixels)
        return self.position + directions * (depth / (directions @ self.forward))[:, None]

    def pixels_of(self, points: np.ndarray) -> np.ndarray:
        """Where points (k, 3) are drawn in this view: pixel positions (k, 2) (x right, y down; :meth:`rays`'
        inverse)."""
        height, width = self.image.shape[:2]
        forward, up, right, half = self._camera_axes()
        relative = np.asarray(points, dtype=np.float64) - self.position
        along = relative @ forward
        x = (relative @ right) / along / (half * width / height)
        y = (relative @ up) / along / half
        return np.column_stack([(x + 1.0) * width / 2.0 - 0.5, (1.0 - y) * height / 2.0 - 0.5])

    def pixel_size(self, depth: float) -> float:
        """The width (scan units) one pixel covers at `depth` along the view direction."""
        return 2.0 * depth * np.tan(np.radians(self.view_angle_deg) / 2.0) / self.image.shape[0]

    def _camera_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(forward, up, right) unit vectors of the camera and the tangent of half its view angle."""
        forward = self.forward
        up = self.up - (self.up @ forward) * forward
        up = up / np.linalg.norm(up)
        return forward, up, np.cross(forward, up), float(np.tan(np.radians(self.view_angle_deg) / 2.0))

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions (k, 3) through pixel positions (k, 2) (x right, y down, in pixels)."""
        height, width = self.image.shape[:2]
        forward, up, right, half = self._camera_axes()
        x = (2.0 * (pixels[:, 0] + 0.5) / width - 1.0) * half * width / height
        y = (1.0 - 2.0 * (pixels[:, 1] + 0.5) / height) * half
        directions = forward + x[:, None] * right + y[:, None] * up
        return directions / np.linalg.norm(directions, axis=1, keepdims=True)


@dataclass(frozen=True, eq=False)
class Detection:
    """What :func:`detect_landmarks_job` found on a scan (everything in the scan's own frame and unit).

    points : (478, 3) float, MediaPipe's points on the surface (NaN where none could be placed).
    found : (478,) bool, points placed on the surface directly along a ray (not filled in over an opening).
    view_of : (478,) int, the view each point was taken from (-1: filled in).
    views : the rendered views (frontal first), with the detected 2D points.
    frame : (3, 3) float, rows: the face's x (subject's left), y (up) and z (out of the face) in scan coordinates.
    unit : the unit the detected face implies ('mm', 'cm' or 'm'); eye_span : the outer eye-corner distance
        in scan units; closed : the openings that are closed ('mouth', 'eye_left', 'eye_right').
    openings : name -> the rim of an opening seen in the scan's own geometry (:func:`mouth_cavity`: the open mouth's
        inner lip contour), an ordered loop (k, 3) on the surface; it is the opening's contour, not MediaPipe's.
    in_openings : (478,) bool, MediaPipe's points that the frontal view puts inside one of those openings (lips read
        over the dark cavity); None: no opening seen.
    relief : the landmarks an untextured scan's relief places (:func:`core.commissure.mouth_relief`): the mouth's
        corners (``mouth_corner_right`` / ``_left``, the ends of the lips' fissure) and ``upper_lip_mid`` (the
        upper lip's edge on the midline); they replace MediaPipe's points 61 / 291 / 0 in the landmarks and in every
        line through them (the outer lips, the inner lip loop's corners, the midline's end).
    """

    points: np.ndarray
    found: np.ndarray
    view_of: np.ndarray
    views: tuple[View, ...]
    frame: np.ndarray
    unit: str
    eye_span: float
    closed: tuple[str, ...] = ()
    gaps_mm: dict = field(default_factory=dict)
    openings: dict = field(default_factory=dict)
    in_openings: np.ndarray | None = None
    relief: dict = field(default_factory=dict)

    def point(self, spec) -> np.ndarray:
        """One table entry: an index, or a tuple of indices (their mean); a MediaPipe point that :attr:`relief`
        replaces is the relief's point."""
        ids = np.atleast_1d(np.asarray(spec, dtype=np.int64))
        if len(ids) == 1 and _RELIEF_POINTS.get(int(ids[0])) in self.relief:
            return self.relief[_RELIEF_POINTS[int(ids[0])]]
        return self.points[ids].mean(axis=0)

    def misplaced(self) -> set[str]:
        """The landmarks and lines (other than the openings themselves) with a point inside an opening the geometry
        shows (:attr:`in_openings`): MediaPipe put them on lips that are not there."""
        if self.in_openings is None:
            return set()
        inside = lambda specs: any(self.in_openings[np.atleast_1d(s)].any() for s in specs)  # noqa: E731
        return ({name for name, ids in LANDMARK_POINTS.items() if inside([ids]) and name not in self.relief}
                | {name for name, specs in LINE_POINTS.items() if name not in self.openings and inside(specs)})

    def landmarks(self) -> dict[str, np.ndarray]:
        """The template's 14 landmarks (scan coordinates)."""
        return {name: self.point(ids) for name, ids in LANDMARK_POINTS.items()}

    def lines(self) -> dict[str, np.ndarray]:
        """Each template feature line's detected curve, (k, 3) in order (scan coordinates): an opening's rim seen in
        the geometry (:attr:`openings`) where there is one, else MediaPipe's points."""
        lines = {name: np.stack([self.point(spec) for spec in specs]) for name, specs in LINE_POINTS.items()}
        lines.update(self.openings)
        return lines

    @property
    def mouth_corners_from(self) -> str:
        """Where the landmarks' mouth corners come from: ``"scan relief"`` (:attr:`relief`) or ``"MediaPipe"``."""
        return "scan relief" if "mouth_corner_left" in self.relief else "MediaPipe"

    def to_json(self) -> dict:
        return {
            "landmarks": {name: [float(x) for x in p] for name, p in self.landmarks().items()},
            "unit": self.unit,
            "eye_span": self.eye_span,
            "closed_openings": list(self.closed),
            "gaps_mm": {k: float(v) for k, v in self.gaps_mm.items()},
            "face_frame": self.frame.tolist(),
            "mediapipe_points": [[float(x) for x in p] if np.isfinite(p).all() else None for p in self.points],
            "mediapipe_points_on_surface": [bool(x) for x in self.found],
            "mouth_corners_from": self.mouth_corners_from,
            "source": "MediaPipe Face Landmarker on rendered views (omote landmarks)",
        }


def model_path():
    """The shipped Face Landmarker model bundle."""
    return resources_dir() / "models" / MODEL_FILE


def unit_from_face(eye_span: float) -> str:
    """The unit ('mm', 'cm' or 'm') in which an outer eye-corner distance of `eye_span` file units is an adult's."""
    if not np.isfinite(eye_span) or eye_span <= 0:
        raise DetectionError("the detected eye corners coincide; cannot tell the scan's unit")
    return min(UNIT_SCALES, key=lambda u: abs(np.log(eye_span * UNIT_SCALES[u] / _TYPICAL_EYE_SPAN_MM)))


def check_unit(detection: "Detection", guessed: str) -> str | None:
    """None when the face's unit agrees with the size guess `guessed`; else one sentence saying they disagree."""
    if detection.unit == guessed:
        return None
    span_mm = detection.eye_span * UNIT_SCALES[detection.unit]
    return (f"the detected face says the scan is in {detection.unit} (outer eye corners {span_mm:.0f} mm apart in "
            f"{detection.unit}), its size says {guessed}; give the unit explicitly (--unit)")


# -- MediaPipe --------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def quiet_native_stderr():
    """Silence what native code (MediaPipe's LiteRT/XNNPACK INFO lines, VTK's X warnings) writes to fd 2."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 at all
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


class FaceLandmarker:
    """MediaPipe's Face Landmarker (Tasks API, image mode) over the shipped model; a context manager that closes it."""

    def __init__(self, num_faces: int = 1) -> None:
        os.environ.setdefault("GLOG_minloglevel", "2")
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
        path = model_path()
        if not path.is_file():
            raise DetectionError(f"the face landmark model is missing ({path}); reinstall Omote")
        try:
            with quiet_native_stderr():
                import mediapipe  # noqa: F401 - imports cv2 too
                from mediapipe.tasks.python import BaseOptions, vision
        except ImportError as error:  # pragma: no cover - a declared dependency
            raise DetectionError(f"landmark detection needs the mediapipe package ({error})") from None
        self._mediapipe = mediapipe
        options = vision.FaceLandmarkerOptions(base_options=BaseOptions(model_asset_buffer=path.read_bytes()),
                                               num_faces=num_faces)
        with quiet_native_stderr():
            self._landmarker = vision.FaceLandmarker.create_from_options(options)

    def detect(self, image: np.ndarray) -> list[np.ndarray]:
        """Faces found in an (h, w, 3) uint8 RGB image: a list of (478, 3) arrays (x, y in pixels; z MediaPipe's)."""
        height, width = image.shape[:2]
        frame = self._mediapipe.Image(image_format=self._mediapipe.ImageFormat.SRGB,
                                      data=np.ascontiguousarray(image[:, :, :3]))
        with quiet_native_stderr():
            result = self._landmarker.detect(frame)
        faces = []
        for points in result.face_landmarks:
            faces.append(np.array([[p.x * width, p.y * height, p.z * width] for p in points], dtype=np.float64))
        return faces

    def close(self) -> None:
        landmarker, self._landmarker = getattr(self, "_landmarker", None), None
        if landmarker is not None:
            with quiet_native_stderr():
                landmarker.close()

    def __enter__(self) -> "FaceLandmarker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- rendering ----------------------------------------------------------------------------------------------------


def offscreen_plotter(size: int):
    """A pyvista Plotter rendering off-screen into a `size` x `size` window, with no lights (the caller adds its
    own). Without a display on Linux it is VTK's OSMesa window, so it runs in tests, CI and batch workers."""
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkOSOpenGLRenderWindow")
    import pyvista as pv

    with quiet_native_stderr():
        return pv.Plotter(off_screen=True, window_size=(size, size), lighting="none")


def window_image(window) -> np.ndarray:
    """(h, w, 3) uint8 RGB, top row first: the frame last rendered in a VTK render `window`, read straight from it
    (pyvista's screenshot() runs a window-to-image filter and may hand back an older frame)."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    width, height = window.GetSize()
    colours = vtk.vtkUnsignedCharArray()
    window.GetPixelData(0, 0, width - 1, height - 1, 1, colours, 0)
    return vtk_to_numpy(colours).reshape(height, width, -1)[::-1, :, :3].copy()


class ScanRenderer:
    """One off-screen VTK render window showing the scan (:func:`offscreen_plotter`); renders it from any camera
    into a :class:`View` (image and depth). Landmark detection and the photo calibration (core.photo) use it."""

    def __init__(self, mesh: Mesh) -> None:
        self.plotter = offscreen_plotter(VIEW_SIZE)
        import pyvista as pv

        faces = np.column_stack([np.full(mesh.n_faces, 3), mesh.faces]).ravel()
        poly = pv.PolyData(mesh.vertices, faces)
        self.plotter.set_background(BACKGROUND_RGB)
        textured = mesh.uv is not None and mesh.texture is not None
        if textured:
            split, _ = mesh.split_at_seams()  # VTK's uv are per point: the seams drawn as the file has them
            poly = pv.PolyData(split.vertices, np.column_stack([np.full(split.n_faces, 3), split.faces]).ravel())
            poly.active_texture_coordinates = np.asarray(split.uv, dtype=np.float32)
            texture = pv.Texture(np.ascontiguousarray(np.asarray(mesh.texture)[..., :3]))
            texture.interpolate = True
            self.plotter.add_mesh(poly, texture=texture, ambient=0.45, diffuse=0.6, specular=0.0)
        else:
            poly.point_data["Normals"] = mesh.vertex_normals()
            self.plotter.add_mesh(poly, color=SKIN_RGB, smooth_shading=True, ambient=0.2, diffuse=0.8,
                                  specular=0.05)
        light = pv.Light(light_type="headlight")
        self.plotter.add_light(light)
        self.textured = textured

    def render(self, position, focal_point, up, view_angle_deg: float = VIEW_ANGLE_DEG) -> View:
        camera = self.plotter.camera
        camera.position = tuple(position)
        camera.focal_point = tuple(focal_point)
        camera.up = tuple(up)
        camera.view_angle = view_angle_deg
        self.plotter.renderer.ResetCameraClippingRange()
        window = self.plotter.render_window
        with quiet_native_stderr():
            window.Render()
        import vtk
        from vtk.util.numpy_support import vtk_to_numpy

        image = window_image(window)
        width, height = window.GetSize()
        zbuffer = vtk.vtkFloatArray()
        window.GetZbufferData(0, 0, width - 1, height - 1, zbuffer)
        z = vtk_to_numpy(zbuffer).reshape(height, width)[::-1].astype(np.float64)
        near, far = camera.clipping_range
        ndc = 2.0 * z - 1.0
        depth = 2.0 * near * far / ((far + near) - ndc * (far - near))
        depth[z >= 1.0] = np.nan
        return View(np.asarray(image)[..., :3].copy(), np.asarray(position, float), np.asarray(focal_point, float),
                    np.asarray(up, float), view_angle_deg, None, depth)

    def close(self) -> None:
        with quiet_native_stderr():
            self.plotter.close()


# -- detection ----------------------------------------------------------------------------------------------------


def _candidate_cameras(mesh: Mesh):
    """(direction towards the camera, up) pairs to look for the face from, most plausible first."""
    vertices = mesh.vertices
    centred = vertices - vertices.mean(axis=0)
    _, _, axes = np.linalg.svd(centred[:: max(len(centred) // 20000, 1)], full_matrices=False)
    triangles = vertices[mesh.faces]
    area_normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    mean_normal = area_normals.sum(axis=0)
    strength = np.linalg.norm(mean_normal) / max(np.linalg.norm(area_normals, axis=1).sum(), 1e-12)
    # the least-variance axis first (a face, a range scan, a head and shoulders are flattest front to back), both
    # ways; then the mean normal (a range scan faces its scanner; its triangles may be wound either way); then the rest
    directions = [axes[2], -axes[2]]
    if strength > 0.2:
        unit_normal = mean_normal / np.linalg.norm(mean_normal)
        directions += [unit_normal, -unit_normal]
    directions += [axes[0], -axes[0], axes[1], -axes[1]]
    unique = []
    for d in directions:
        if all(d @ e < 0.95 for e in unique):
            unique.append(d)
    cameras = []
    for d in unique:
        # the up candidates: the most elongated axis across the view first (faces are taller than wide)
        across = [a - (a @ d) * d for a in axes]
        across = [a / np.linalg.norm(a) for a in across if np.linalg.norm(a) > 0.3]
        first = across[0]
        second = np.cross(d, first)
        for up in (first, -first, second, -second):
            cameras.append((d, up))
    return cameras


def _frame_from_points(points: np.ndarray) -> np.ndarray | None:
    """The face's frame (rows x, y, z) from detected points on the surface, or None when they cannot give one.

    x runs from the right eye's outer corner to the left's, y from the mouth to the eyes, z = x cross y (out of the
    face). On a face seen from behind (the hollow inside of a mask looks like a face, mirrored) z points away from
    the nose: callers check ``frame[2]`` against the view.
    """
    needed = [263, 33, 61, 291, 4]
    if not np.isfinite(points[needed]).all():
        return None
    x = points[263] - points[33]
    y = (points[263] + points[33]) / 2.0 - (points[61] + points[291]) / 2.0
    y = y - (y @ x) / max(x @ x, 1e-300) * x
    if np.linalg.norm(x) == 0 or np.linalg.norm(y) == 0:
        return None
    x, y = x / np.linalg.norm(x), y / np.linalg.norm(y)
    z = np.cross(x, y)
    eyes_mouth = (points[263] + points[33] + points[61] + points[291]) / 4.0
    if (points[4] - eyes_mouth) @ z <= 0:  # the nose points the other way: a mirrored (hollow) face
        return -np.stack([x, y, z]) * np.array([[1.0], [-1.0], [1.0]])  # z towards the nose; mirrored x
    return np.stack([x, y, z])


class _Surface:
    """The scan's closest-point index and face normals, for putting depth-buffer points exactly on the surface."""

    def __init__(self, mesh: Mesh) -> None:
        from core.annotation import surface_of

        self.surface = surface_of(mesh)
        self.size = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
        self.tolerance = 3.0 * self.surface.edge_length + 1e-4 * self.size  # depth-buffer precision and facets


def _cast(view: View, pixels: np.ndarray, surface: _Surface, orientation: float):
    """Surface points of `pixels` in `view`: (positions, facing cosine), NaN / -inf where there is no surface or
    where the first surface along the ray faces away from the camera (the inside of the head, seen through an
    opening)."""
    estimates = view.surface_points(pixels)
    positions = np.full((len(pixels), 3), np.nan)
    facing = np.full(len(pixels), -np.inf)
    hit = np.isfinite(estimates).all(axis=1)
    if not hit.any():
        return positions, facing
    closest, faces, _, distances, _ = surface.surface.project(estimates[hit])
    directions = view.rays(pixels[hit])
    cosines = -orientation * np.einsum("ij,ij->i", surface.surface.face_normals[faces], directions)
    good = (distances < surface.tolerance) & (cosines > 0.0)
    good &= ~_behind_neighbours(view, pixels[hit], estimates[hit])
    rows = np.flatnonzero(hit)[good]
    positions[rows] = closest[good]
    facing[rows] = cosines[good]
    return positions, facing


def _behind_neighbours(view: View, pixels: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(k,) bool: points whose ray passed the face's outline and hit something far behind it (the neck under the
    chin, a shoulder beside the cheek): deeper than their 2D neighbours by more than a fifth of the face's size; or
    that lie more than :data:`STRAY_HIT` of the points' extent (between their 5th and 95th percentiles, which strays do
    not stretch) from their neighbours' points (a side view's ray through an eye opening onto another surface: on an
    ICT-FaceKit face an upper-lid point 97 mm from the eye, its eye contour then 38 mm off; rejecting those took the
    6 ICT faces' zero-click fits from 3.49 to 3.08 mm, the 20 simulated scans unchanged at 4.28 mm; the full extent,
    at FACE_FILL 0.4, let that point through: strays in the whole view stretched it to ~300 mm)."""
    if len(pixels) < 8:
        return np.zeros(len(pixels), dtype=bool)
    from scipy.spatial import cKDTree

    depths = (positions - view.position) @ view.forward
    _, neighbours = cKDTree(pixels).query(pixels, k=8)
    reference = np.median(depths[neighbours[:, 1:]], axis=1)
    size = float(np.linalg.norm(np.ptp(positions, axis=0)))
    # or through an eye or mouth opening, seen from the side, onto a surface far from the lids and lips around it
    around = np.median(positions[neighbours[:, 1:]], axis=1)
    extent = float(np.linalg.norm(np.subtract(*np.percentile(positions, [95, 5], axis=0))))  # strays aside
    deeper = depths - reference
    offset = positions - around
    across = offset - np.outer(offset @ view.forward, view.forward)  # the part of it across the view
    far = STRAY_HIT * extent
    # a point in front of its neighbours along its ray is the surface standing out, not a ray through an opening:
    # the nose tip, 2.1 cm from its 2D neighbours' points on the nose's sides (1.96 of it nearer the camera) on a
    # held-out wide-open mouth (seed 220), was rejected and filled in 20 mm behind the tip
    return ((deeper > 0.2 * size) | (np.linalg.norm(across, axis=1) > far)
            | ((deeper > 0.0) & (np.linalg.norm(offset, axis=1) > far)))


def _orientation(view: View, pixels: np.ndarray, surface: _Surface) -> float:
    """+1 when the scan's triangles are wound with normals towards the camera of a frontal `view`, else -1."""
    estimates = view.surface_points(pixels)
    hit = np.isfinite(estimates).all(axis=1)
    if not hit.any():
        return 1.0
    _, faces, _, _, _ = surface.surface.project(estimates[hit])
    cosines = -np.einsum("ij,ij->i", surface.surface.face_normals[faces], view.rays(pixels[hit]))
    return 1.0 if np.median(cosines) >= 0 else -1.0


def _face_camera(frame: np.ndarray, centre: np.ndarray, height: float, yaw_deg: float):
    """Camera (position, focal point, up) looking at the face from the front, turned by `yaw_deg` about its y."""
    yaw = np.radians(yaw_deg)
    x, y, z = frame
    towards = np.cos(yaw) * z + np.sin(yaw) * x
    distance = height / FACE_FILL / (2.0 * np.tan(np.radians(VIEW_ANGLE_DEG) / 2.0))
    return centre + distance * towards, centre, y


def without_spikes(mesh: Mesh) -> Mesh:
    """`mesh` with its spikes (:class:`core.cleanup.RemoveSpikes`'s test) moved back to their neighbours' centre:
    the same vertices and faces, no new holes."""
    from core.cleanup import RemoveSpikes

    return RemoveSpikes().flattened(mesh)


def detect_landmarks_job(mesh: Mesh, yaws_deg=VIEW_YAWS_DEG) -> Generator[Progress, None, Detection]:
    """Detect MediaPipe's 478 facial points on `mesh` (any unit and pose). See the module docstring.

    Raises DetectionError when no face is found (place the five landmarks by hand then).
    """
    if mesh.n_faces == 0:
        raise DetectionError("landmark detection needs a surface; this is a point cloud")
    yield Progress(0.0, "preparing the scan for landmark detection")
    mesh = without_spikes(mesh)
    renderer = ScanRenderer(mesh)
    try:
        surface = _Surface(mesh)
        with FaceLandmarker() as landmarker:
            yield Progress(0.1, "looking for the face")
            first = None
            tried = 0
            for towards, up in _candidate_cameras(mesh):
                for side in (1.0, -1.0):  # a mirrored face is the hollow back of the surface: look from the front
                    view = renderer.render(*_whole_camera(mesh, surface.size, side * towards, up))
                    tried += 1
                    yield Progress(min(0.1 + 0.01 * tried, 0.3), "looking for the face")
                    found = _face_in(view, landmarker, surface)
                    if found is None or found[0] is not None:
                        break
                if found is not None and found[0] is not None:
                    # MediaPipe also "finds" an upright face on an upside-down one (eyes on the mouth and nose):
                    # the same view turned half round; the face is the one shaped more like a face
                    turned = _face_in(renderer.render(*_whole_camera(mesh, surface.size, side * towards, -up)),
                                      landmarker, surface)
                    if turned is not None and turned[0] is not None and (
                            _face_likeness(turned[2]) < TURN_LIKENESS * _face_likeness(found[2])):
                        found = turned
                    first = found
                    break
            if first is None:
                raise DetectionError("no face was found on the scan (rendered from its front, sides, top and "
                                     "bottom); place the five landmarks by hand (eye corners, nose tip, mouth "
                                     "corners)")
            frame, view, points, orientation = first
            # the face's size and centre from eyes and mouth (a cut scan may lack the forehead or the chin)
            eyes, mouth = (points[263] + points[33]) / 2.0, (points[61] + points[291]) / 2.0
            height = 2.6 * float(np.linalg.norm(eyes - mouth))  # forehead to chin: ~2.6 x eyes to mouth
            face_centre = (eyes + mouth) / 2.0 + 0.1 * height * frame[1]
            best = np.full((N_POINTS, 3), np.nan)
            best_facing = np.full(N_POINTS, -np.inf)
            view_of = np.full(N_POINTS, -1)
            views = []
            for k, yaw in enumerate(yaws_deg):
                yield Progress(0.3 + 0.6 * k / len(yaws_deg), f"detecting landmarks (view {k + 1}/{len(yaws_deg)})")
                view = renderer.render(*_face_camera(frame, face_centre, height, yaw))
                pixels = _detect_anywhere(view.image, landmarker)
                if pixels is None and k == 0:  # the close-up lost the face: keep the view it was found in
                    view, pixels = first[1], first[1].pixels
                if pixels is None:
                    views.append(view)
                    continue
                mirrored = _mirrored_points(view.image, pixels, landmarker) if k == 0 else None
                positions, facing = _cast(view, pixels, surface, orientation)
                if mirrored is not None:
                    positions, facing = _averaged_casts((positions, facing),
                                                        _cast(view, mirrored, surface, orientation))
                view = view.with_pixels(pixels)
                views.append(view)
                if k > 0 and not _agrees(positions, facing, best, best_facing, points):
                    continue  # a side view whose detection slid off the face the frontal view saw
                better = _replaces(facing, best_facing, side=k > 0)
                best[better] = positions[better]
                best_facing[better] = facing[better]
                view_of[better] = k
        yield Progress(0.92, "placing the points over openings")
        found = np.isfinite(best).all(axis=1)
        points = _fill_openings(best, views[0], surface)
        refined = _frame_from_points(points)
        frame = refined if refined is not None else frame
        eye_span = float(np.linalg.norm(points[263] - points[33]))
        unit = unit_from_face(eye_span)
        scale = UNIT_SCALES[unit]
        gaps, closed, openings, in_openings = {}, [], {}, None
        cavity = mouth_cavity(views[0], points, found, surface, frame, CAVITY_DEPTH_MM / scale,
                              CAVITY_OPENING_MM / scale)
        if cavity is not None:
            openings["mouth"], in_openings = cavity
        for name, (upper, lower) in _GAP_POINTS.items():
            if name in openings:  # the opening's own rim: its height at the middle
                gaps[name] = _opening_height(openings[name], frame) * scale
                spans = False
            else:
                gaps[name] = float(np.median(np.linalg.norm(points[list(upper)] - points[list(lower)], axis=1))
                                   * scale)
                spans = _surface_spans(views[0], upper, lower, surface, orientation, points, SPAN_DEPTH_MM / scale)
            if gaps[name] < CLOSED_GAP_MM[name] or spans:
                closed.append(name)
                if openings.pop(name, None) is not None:
                    in_openings = None
        relief = {}
        if not renderer.textured:  # on a textured render MediaPipe reads the lips themselves
            yield Progress(0.96, "finding the mouth's corners and the upper lip in the scan's relief")
            relief = mouth_relief(renderer, points, frame, surface, scale)
    finally:
        renderer.close()
    yield Progress(1.0, "landmarks detected")
    return Detection(points, found, view_of, tuple(views), frame, unit, eye_span, tuple(closed), gaps, openings,
                     in_openings, relief)


def _replaces(facing: np.ndarray, best_facing: np.ndarray, side: bool) -> np.ndarray:
    """(k,) bool: the points a view's cast (`facing`: the cosine at each hit, -inf none) takes over from the best so
    far: the frontal view's wherever it placed them; a side view's where it sees them by :data:`SIDE_VIEW_MARGIN`
    more frontally and at least at :data:`SIDE_VIEW_MIN_FACING`."""
    if not side:
        return facing > best_facing
    return (facing > best_facing + SIDE_VIEW_MARGIN) & (facing >= SIDE_VIEW_MIN_FACING)


def _mirrored_points(image: np.ndarray, pixels: np.ndarray, landmarker: FaceLandmarker) -> np.ndarray | None:
    """MediaPipe's points (478, 2) of the face in `image` found in the image mirrored left to right, mapped back
    (x mirrored, each point to its partner). None when it finds no face there, or one elsewhere (its points a tenth
    of the face's width or more from `pixels`, the direct ones, in the median)."""
    flipped = _detect_anywhere(np.ascontiguousarray(image[:, ::-1]), landmarker)
    if flipped is None:
        return None
    back = unmirrored(flipped, image.shape[1], mediapipe_mirror(landmarker))
    if np.median(np.linalg.norm(back - pixels, axis=1)) > 0.1 * np.ptp(pixels[:, 0]):
        return None
    return back


def _averaged_casts(direct, mirrored):
    """The direct detection's cast (positions, facing), each point that both casts put on the surface moved to the
    mean of the two. A point only the mirrored detection placed stays unplaced: the mirrored run corrects where the
    direct one put its points, it does not add points (mixing the two detections' lips where each found only some
    of them opened closed mouths: 0.6 -> 3.2 mm on a held-out neutral face, seed 207)."""
    (positions, facing), (other, other_facing) = direct, mirrored
    both = np.isfinite(positions).all(axis=1) & np.isfinite(other).all(axis=1)
    positions, facing = positions.copy(), facing.copy()
    positions[both] = 0.5 * (positions[both] + other[both])
    facing[both] = 0.5 * (facing[both] + other_facing[both])
    return positions, facing


def unmirrored(points: np.ndarray, width: int, pairing: np.ndarray) -> np.ndarray:
    """MediaPipe's points (478, 2 or 3) found in an image mirrored left to right, in the unmirrored image of `width`
    pixels: x mirrored back, and each point where its partner (`pairing`: :func:`mediapipe_mirror`) was found."""
    back = np.array(points, dtype=np.float64)[pairing]
    back[:, 0] = width - back[:, 0]
    return back


def mirror_points(points: np.ndarray) -> np.ndarray:
    """(478,) int: MediaPipe's left-right pairing of its points, from `points` (478, 2 or 3) detected on a frontal,
    left-right symmetric face: each point's nearest mirrored point, as a one-to-one assignment."""
    from scipy.optimize import linear_sum_assignment

    points = np.asarray(points, dtype=np.float64)
    middle = float(np.median(points[[1, 4, 6, 168, 10, 152], 0]))
    mirrored = points.copy()
    mirrored[:, 0] = 2.0 * middle - mirrored[:, 0]
    rows, columns = linear_sum_assignment(((points[:, None, :] - mirrored[None, :, :]) ** 2).sum(axis=-1))
    pairing = np.empty(len(points), dtype=np.int64)
    pairing[rows] = columns
    return pairing


_MIRROR: list[np.ndarray] = []  # mediapipe_mirror's pairing, once found


def mediapipe_mirror(landmarker: FaceLandmarker) -> np.ndarray:
    """(478,) int: each MediaPipe point's left-right partner (a midline point its own), from MediaPipe's points on
    the default template (a left-right symmetric face) rendered from the front; found once per process."""
    if not _MIRROR:
        from core.template import load_template

        template = load_template()
        centre = template.vertices.mean(axis=0)
        distance = 3.0 * float(np.ptp(template.vertices, axis=0).max())
        renderer = ScanRenderer(Mesh(template.vertices, template.faces))
        try:
            view = renderer.render(centre + np.array([0.0, 0.0, distance]), centre, np.array([0.0, 1.0, 0.0]))
        finally:
            renderer.close()
        faces = landmarker.detect(view.image)
        pairing = mirror_points(faces[0][:, :2]) if faces else None
        if pairing is None or not np.array_equal(pairing[pairing], np.arange(N_POINTS)):
            raise DetectionError("MediaPipe's points on the default template do not pair left with right; the "
                                 "template or the shipped landmark model is damaged")
        _MIRROR.append(pairing)
    return _MIRROR[0]


def _whole_camera(mesh: Mesh, extent: float, towards: np.ndarray, up: np.ndarray):
    """Camera (position, focal point, up) that sees the whole scan from direction `towards`."""
    centre = mesh.vertices.mean(axis=0)
    distance = extent / (2.0 * np.tan(np.radians(VIEW_ANGLE_DEG) / 2.0))
    return centre + distance * towards, centre, up


def _face_in(view: View, landmarker: FaceLandmarker, surface: "_Surface"):
    """A face seen in `view`: None (no face), (None, ...) (a mirrored face: the surface's back), or
    (frame, view with its pixels, surface points, winding orientation)."""
    pixels = _detect_anywhere(view.image, landmarker)
    if pixels is None:
        return None
    view = view.with_pixels(pixels)
    orientation = _orientation(view, view.pixels, surface)
    points, _ = _cast(view, view.pixels, surface, orientation)
    points = _fill_openings(points, view, surface)
    frame = _frame_from_points(points)
    if frame is None:
        return None
    if frame[2] @ view.forward >= 0:  # the face looks away from the camera: seen from behind, mirrored
        return (None, view, points, orientation)
    return (frame, view, points, orientation)


@functools.lru_cache(maxsize=1)
def _landmark_template() -> np.ndarray:
    """(14, 3) the default template's landmarks, in :data:`LANDMARK_POINTS` order (a face's shape, in mm)."""
    from core.template import load_template

    template = load_template()
    return template.vertices[[template.landmarks[name] for name in LANDMARK_POINTS]]


def _face_likeness(points: np.ndarray) -> float:
    """How far detected surface points are from a face's shape: the RMS distance, in eye spans, of their 14
    landmarks (:data:`LANDMARK_POINTS`) from the default template's after the best similarity (rotation, scale,
    shift; no mirror). A face MediaPipe makes up on an upside-down one (its eyes on the mouth and nostrils) sits on
    the surface with the wrong depths: its landmarks are far from any turned and scaled face."""
    from core.alignment import similarity_transform

    template = _landmark_template()
    found = np.stack([points[list(ids)].mean(axis=0) for ids in LANDMARK_POINTS.values()])
    ok = np.isfinite(found).all(axis=1)
    if ok.sum() < 6:
        return np.inf
    scale, rotation, translation = similarity_transform(template[ok], found[ok])
    placed = scale * template[ok] @ rotation.T + translation
    span = float(np.linalg.norm(found[0] - found[1]))  # the outer eye corners: LANDMARK_POINTS' first two
    return float(np.sqrt(np.mean(np.sum((placed - found[ok]) ** 2, axis=1)))) / max(span, 1e-12)


def _detect_anywhere(image: np.ndarray, landmarker: FaceLandmarker) -> np.ndarray | None:
    """MediaPipe's points (478, 2) of a plausible face in `image` (pixels), or None. A face that fills little of
    the view (a head on shoulders, seen whole) is found in enlarged crops: halves, then thirds of the image, each
    where the scan covers enough of it."""
    faces = landmarker.detect(image)
    if faces and _plausible(image, _largest(faces)):
        return _largest(faces)[:, :2]
    from PIL import Image

    height, width = image.shape[:2]
    background = np.asarray(BACKGROUND_RGB) * 255.0
    covered = np.abs(image.astype(np.float64) - background).max(axis=2) > 8
    for parts in (2, 3):
        size = int(round(min(height, width) / parts))
        step = size // 2
        for top in range(0, height - size + 1, step):
            for left in range(0, width - size + 1, step):
                if covered[top:top + size, left:left + size].mean() < 0.25:
                    continue
                crop = np.asarray(Image.fromarray(image[top:top + size, left:left + size]).resize(
                    (width, height), Image.Resampling.BICUBIC))
                faces = landmarker.detect(crop)
                if faces and _plausible(crop, _largest(faces)):
                    points = _largest(faces)[:, :2] * (size / np.array([width, height]))
                    return points + np.array([left, top])
    return None


def _agrees(positions, facing, best, best_facing, first_points) -> bool:
    """Whether a side view's points lie where the frontal view put them (median gap under SIDE_VIEW_AGREEMENT of
    the eye span, over the points both see well)."""
    both = (facing > 0.7) & (best_facing > 0.7)
    if both.sum() < 50:
        return False
    span = float(np.linalg.norm(first_points[263] - first_points[33]))
    return float(np.median(np.linalg.norm(positions[both] - best[both], axis=1))) < SIDE_VIEW_AGREEMENT * span


def _plausible(image: np.ndarray, pixels: np.ndarray) -> bool:
    """Whether a detection is a face seen upright on the rendered scan (MediaPipe also 'finds' faces in clutter)."""
    height, width = image.shape[:2]
    xy = np.round(pixels[:, :2]).astype(np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
    if inside.mean() < 0.9:
        return False
    background = np.asarray(BACKGROUND_RGB) * 255.0
    on_scan = np.abs(image[xy[inside, 1], xy[inside, 0]].astype(np.float64) - background).max(axis=1) > 8
    eyes = (pixels[33, :2] + pixels[263, :2]) / 2.0
    mouth = (pixels[61, :2] + pixels[291, :2]) / 2.0
    across = pixels[263, :2] - pixels[33, :2]  # to the subject's left: the image's right when upright
    down = mouth - eyes
    upright = down[1] > abs(down[0]) and across[0] > abs(across[1])
    return bool(on_scan.mean() > 0.75 and upright)  # points over see-through eye and mouth openings are off it


def _surface_spans(view: View, upper, lower, surface: "_Surface", orientation: float, points: np.ndarray,
                   tolerance: float) -> bool:
    """Whether the scan's surface runs unbroken between upper and lower contour points (closed lips or lids).

    Rays through pixels between each upper / lower pair must all cross a front-facing triangle no deeper than
    `tolerance` (scan units) behind the line between the two points: an opening is a miss (a see-through hole), a
    back-facing crossing (the inside of the head) or a deeper surface (teeth, the mouth's back wall, an eyeball).
    """
    if view.pixels is None:
        return False
    fractions = np.linspace(0.2, 0.8, 4)
    for top, bottom in zip(upper, lower):
        if not (np.isfinite(points[top]).all() and np.isfinite(points[bottom]).all()):
            return False
        pixels = view.pixels[top] + fractions[:, None] * (view.pixels[bottom] - view.pixels[top])
        positions, facing = _cast(view, pixels, surface, orientation)
        if not np.isfinite(facing).all():
            return False
        expected = points[top] + fractions[:, None] * (points[bottom] - points[top])
        if np.any((positions - expected) @ view.forward > tolerance):
            return False
    return True


def mouth_cavity(view: View, points: np.ndarray, found: np.ndarray, surface: "_Surface", frame: np.ndarray,
                 depth: float, opening: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The open mouth's inner lip contour from the scan's geometry seen in the frontal `view`, and which of
    MediaPipe's points the view puts inside the cavity ((478,) bool); None: no cavity.

    MediaPipe reads a dark cavity as closed lips at its upper rim; the depth buffer says where the mouth is open.
    The cavity is the connected region of pixels that see no surface or one more than `depth` (scan units) behind
    the lips (the depth of the lip points found on the surface, interpolated between them; of the points found
    within :data:`CAVITY_WIDTH` eye spans of the mouth when fewer than 8 lip points are: lips read over a hole)
    which holds one of MediaPipe's inner- or lower-lip points (:data:`_CAVITY_SEEDS`, and the midpoints of
    :data:`_CAVITY_SEED_PAIRS`) and lies inside the face (it does not reach the view's edge). A morphological
    opening of `opening` (scan units; in pixels at the lips' depth in this view, so a close-up and a whole view cut
    the same channels) cuts off dropouts joined to it by thin channels; its largest piece must be narrower than
    :data:`CAVITY_WIDTH` eye spans and hold most of MediaPipe's outer lower lip (:data:`CAVITY_MISREAD`: the lips
    were read over the cavity; otherwise MediaPipe's contour stands). Its rim (the pixels just outside it, on the
    lips) cast onto the surface is the contour, ordered around its centre in the face's plane.
    """
    from scipy import ndimage
    from scipy.interpolate import LinearNDInterpolator

    if view.pixels is None or view.depth is None:
        return None
    lips = [i for i in set(_LIP_OUTER_UPPER + _LIP_OUTER_LOWER + _LIP_INNER_UPPER + _LIP_INNER_LOWER) if found[i]]
    if len(lips) < 8:  # the lips over a hole: the depth around the mouth from the points found near it
        centre = (view.pixels[61] + view.pixels[291]) / 2.0
        reach = CAVITY_WIDTH * np.linalg.norm(view.pixels[263] - view.pixels[33])
        lips = list(np.flatnonzero(found & (np.linalg.norm(view.pixels - centre, axis=1) < reach)))
    if len(lips) < 8:
        return None
    height, width = view.depth.shape
    # the lips' depth across the mouth, interpolated between the lip points found on the surface (NaN outside them)
    lips_depth = LinearNDInterpolator(view.pixels[lips], (points[lips] - view.position) @ view.forward)
    grid_rows, grid_columns = np.mgrid[0:height, 0:width]
    deep = np.isnan(view.depth) | (view.depth > lips_depth(grid_columns, grid_rows) + depth)  # no surface, or far
    labels, _ = ndimage.label(deep)
    seeds = _pixel_indices(np.concatenate([view.pixels[list(_CAVITY_SEEDS)],
                                           [(view.pixels[a] + view.pixels[b]) / 2.0 for a, b in _CAVITY_SEED_PAIRS]]),
                           deep.shape)
    hit = labels[seeds[:, 1], seeds[:, 0]][seeds[:, 0] >= 0]
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    candidates = [k for k in np.unique(hit) if k > 0 and k not in edge]
    if not candidates:
        return None
    label = max(candidates, key=lambda k: int(np.sum(hit == k)))
    # cut thin channels off it (a dropout by the lips joined to the cavity): an opening, then its largest piece
    lips_distance = float(np.median((points[lips] - view.position) @ view.forward))
    iterations = max(1, int(round(opening / view.pixel_size(lips_distance))))
    pieces, count = ndimage.label(ndimage.binary_opening(labels == label, iterations=iterations))
    if count == 0:
        return None
    cavity = pieces == 1 + int(np.argmax(np.bincount(pieces.ravel())[1:]))
    if np.ptp(np.flatnonzero(cavity.any(axis=0))) > CAVITY_WIDTH * np.linalg.norm(view.pixels[263] - view.pixels[33]):
        return None
    pixels = _pixel_indices(view.pixels, deep.shape)
    inside = (pixels[:, 0] >= 0) & cavity[pixels[:, 1], pixels[:, 0]]
    if inside[list(_LIP_OUTER_LOWER[1:-1])].mean() < CAVITY_MISREAD:
        return None  # MediaPipe's lips lie around the cavity: its contour stands
    rim_rows, rim_columns = np.nonzero(ndimage.binary_dilation(cavity) & ~cavity & ~deep)  # on the lips
    if len(rim_rows) < 8:
        return None
    estimates = view.surface_points(np.column_stack([rim_columns, rim_rows]).astype(np.float64))
    contour = surface.surface.project(estimates[np.isfinite(estimates).all(axis=1)])[0]
    return around_centre(contour, frame), inside


def _pixel_indices(pixels: np.ndarray, shape) -> np.ndarray:
    """(k, 2) int (column, row) of pixel positions (k, 2) in an image of `shape`; (-1, -1) where off it or NaN."""
    indices = np.round(np.nan_to_num(pixels, nan=-1.0)).astype(np.int64)
    off = (indices[:, 0] < 0) | (indices[:, 0] >= shape[1]) | (indices[:, 1] < 0) | (indices[:, 1] >= shape[0])
    indices[off] = -1
    return indices


def around_centre(points: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """An opening's rim points (k, 3) ordered around their centre in the face's plane (`frame`'s x and y)."""
    relative = points - points.mean(axis=0)
    return points[np.argsort(np.arctan2(relative @ frame[1], relative @ frame[0]))]


def _opening_height(loop: np.ndarray, frame: np.ndarray) -> float:
    """An opening's height at its middle (scan units): the rim's extent along the face's y within a tenth of its
    width of the centre line between its extremes along x."""
    x, y = loop @ frame[0], loop @ frame[1]
    middle = np.abs(x - (x.min() + x.max()) / 2.0) < 0.1 * np.ptp(x)
    return float(np.ptp(y[middle])) if middle.sum() >= 2 else 0.0


def _largest(faces: list[np.ndarray]) -> np.ndarray:
    return max(faces, key=lambda f: float(np.ptp(f[:, 0]) * np.ptp(f[:, 1])))


def _fill_openings(points: np.ndarray, view: View, surface: "_Surface") -> np.ndarray:
    """Points no ray put on the surface: on their ray in `view` at the depth of found neighbours, snapped to it."""
    found = np.isfinite(points).all(axis=1)
    if found.all():
        return points
    from scipy.spatial import cKDTree

    pixels = view.pixels
    usable = found & np.isfinite(pixels).all(axis=1)
    if usable.sum() < 10:
        raise DetectionError("too few detected points lie on the scan's surface; place the five landmarks by hand")
    missing = np.flatnonzero(~found & np.isfinite(pixels).all(axis=1))
    depths = (points[usable] - view.position) @ view.forward
    _, neighbours = cKDTree(pixels[usable]).query(pixels[missing], k=min(6, int(usable.sum())))
    directions = view.rays(pixels[missing])
    depth = np.median(depths[neighbours], axis=1)
    estimates = view.position + directions * (depth / (directions @ view.forward))[:, None]
    result = points.copy()
    result[missing] = surface.surface.project(estimates)[0]
    return result


def detect_landmarks(mesh: Mesh, yaws_deg=VIEW_YAWS_DEG) -> Detection:
    """:func:`detect_landmarks_job` run to the end."""
    from core.progress import run

    return run(detect_landmarks_job(mesh, yaws_deg))


def draw_points(view: View, radius: int = 2):
    """The view's image with its detected points drawn (PIL image), for checking a detection by eye."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(view.image)
    if view.pixels is None:
        return image
    draw = ImageDraw.Draw(image)
    for x, y in view.pixels:
        if np.isfinite(x) and np.isfinite(y):
            draw.ellipse([x - radius, y - radius, x + radius, y + radius], fill=(40, 230, 90))
    for name, ids in LANDMARK_POINTS.items():
        x, y = view.pixels[list(ids)].mean(axis=0)
        draw.ellipse([x - 2 * radius, y - 2 * radius, x + 2 * radius, y + 2 * radius], outline=(255, 60, 60),
                     width=2)
    return image


# -- omote landmarks (registered in core.cli.COMMANDS) --------------------------------------------------------------


def add_landmarks_command(subparsers) -> None:
    from pathlib import Path

    p = subparsers.add_parser("landmarks", help="detect facial landmarks on a scan (MediaPipe on rendered views)")
    p.add_argument("scan", type=Path, help="scan mesh file (any pose and unit; textured or not)")
    p.add_argument("--out", type=Path, required=True,
                   help='landmarks JSON to write: {"landmarks": {name: [x, y, z]}} (the template\'s 14 names, the '
                        "scan's own coordinates and unit; what `omote annotate --landmarks` reads) plus the 478 raw "
                        'points under "mediapipe_points"')
    p.add_argument("--views", type=Path, metavar="DIR",
                   help="also write the rendered views with the detected points drawn (view0.png frontal, ...)")
    p.set_defaults(handler=_landmarks_command)


def _landmarks_command(args) -> int:
    import json

    from core.cli import _run_job
    from core.io import guess_unit, read_mesh
    from core.jsonfile import write_json_atomic

    if args.views is not None and args.views.exists() and not args.views.is_dir():
        raise DetectionError(f"{args.views}: not a folder")
    scan = read_mesh(args.scan)
    detection = _run_job(detect_landmarks_job(scan))
    guessed = guess_unit(scan).unit
    note = check_unit(detection, guessed)
    if note:
        print(f"omote: warning: {note}", file=sys.stderr)
    spec = {"scan": str(args.scan), **detection.to_json(), "unit_from_size": guessed}
    if note:
        spec["unit_note"] = note
    write_json_atomic(args.out, spec)
    if args.views is not None:
        args.views.mkdir(parents=True, exist_ok=True)
        for k, view in enumerate(detection.views):
            draw_points(view).save(args.views / f"view{k}.png")
    print(json.dumps({"out": str(args.out), "unit": detection.unit, "unit_from_size": guessed,
                      "closed_openings": list(detection.closed),
                      "points_on_surface": int(detection.found.sum())}))
    return 0
