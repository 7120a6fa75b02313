"""Landmarks and feature lines annotated on a scan, stored as (face id, barycentric) points on the scan surface.

Model
-----
- :class:`SurfacePoint` -- one point on a scan: the triangle, its barycentric coordinates, and the position they
  give (scan coordinates and unit). The (face, barycentric) pair is the truth; the position is a cache written to
  files so that other tools can read them without the scan.
- :class:`FeatureLineAnnotation` -- the control points of one template feature line, in the template's direction
  (the first control point is where the template's chain starts; the guide view shows it). Closed lines (eyes,
  mouth) are loops: the first control point is not repeated at the end.
- :class:`Annotation` -- every landmark and line of one scan, for one template. Immutable: the edit methods
  (``with_landmark``, ``add_point``, ``insert_point``, ``move_point``, ``delete_point``, ...) return a new value, so
  the desktop app's undo commands simply keep the value before and after.

Status: a landmark is ``complete`` once placed, else ``missing``. A line is ``missing`` with no control point,
``partial`` with fewer than :data:`MIN_CONTROL_POINTS` (2 for an open line, 3 for a closed one), else ``complete``.
A scan is ready to fit when every *required* line and landmark is complete (:meth:`Annotation.ready_to_fit`);
callers choose what is required (for a face whose template lacks some lines, only those that exist).

The curve of a line (:func:`curve`)
-----------------------------------
A centripetal Catmull-Rom spline through the control points (periodic for closed lines) is sampled densely and
projected onto the scan surface (exact closest point, :mod:`core.alignment`), then resampled by arc length to the
number of points the template asks for (``FeatureLine.samples``) and projected again. Where the closest surface
point lies on the rim of a hole (a triangle touching a boundary edge) and is not on the spline itself, the spline
point is kept: over a hole -- scanners lose the brows and the area under the nose -- the curve bridges the gap
instead of running along the hole's edge. Chosen over a geodesic (Dijkstra on the edge graph) because it is smooth
where an edge path zig-zags, costs a few milliseconds per line on a 100k-vertex scan (an edit re-evaluates it
live), and does not need the surface to be connected between the control points.

Files
-----
- Omote JSON (:func:`save_annotation` / :func:`load_annotation`): format ``omote-annotation``, version 1,
  validated on reading (template names, face ids within the scan's face count, barycentric coordinates
  non-negative and summing to 1) with a clear :class:`AnnotationError` otherwise.
- MeshLab picked points ``.pp`` (:func:`export_pp` / :func:`import_pp`): points only. Landmarks by name; line
  control points are named ``<line>:<index>`` (e.g. ``brow_left:3``).
- 3D Slicer markups ``.mrk.json`` (:func:`export_slicer` / :func:`import_slicer`): landmarks as one ``Fiducial``
  markup, each line as a ``Curve`` (or ``ClosedCurve``) markup named after it. Coordinates: Slicer reads a mesh
  file's coordinates as LPS (the default for model files since Slicer 4.11), so Omote writes
  ``coordinateSystem: "LPS"`` with the scan's own coordinates unchanged -- the points land on the scan when both
  are loaded into Slicer. On reading, ``LPS`` positions are taken as they are, ``RAS`` positions are converted
  (x, y negated) to LPS. Slicer's ``coordinateUnits`` is written as ``mm``; positions are in the scan's unit.
Importing positions (``.pp``, ``.mrk.json``, or a landmarks JSON) snaps them to the scan surface.
"""

from __future__ import annotations

import hashlib
import json
import re
import threading
import weakref
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from core.alignment import SurfaceIndex, closest_points_on_mesh
from core.errors import AnnotationError, OmoteError
from core.jsonfile import read_json
from core.mesh import Mesh
from core.safefile import read_text, write_text_atomic
from core.template import (
    CLOSED_FEATURE_LINES,
    FEATURE_LINE_NAMES,
    LANDMARK_NAMES,
    Template,
    checked_confidence,
    checked_openings,
)

ANNOTATION_FORMAT = "omote-annotation"
ANNOTATION_VERSION = 1
STATUSES = ("missing", "partial", "complete")
MIN_CONTROL_POINTS = {False: 2, True: 3}  # open, closed
OPENING_NAMES = CLOSED_FEATURE_LINES  # the template's holes an annotation can mark closed ("mouth", "eye_left", ...)
SLICER_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                 "Schema/markups-schema-v1.0.3.json#")
_BARYCENTRIC_TOLERANCE = 1e-6


# -- values ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SurfacePoint:
    """A point on a scan's surface.

    face : the triangle's index in the scan.
    barycentric : (3,) float, non-negative, summing to 1.
    position : (3,) float, ``sum_j barycentric_j * vertices[faces[face, j]]`` in scan coordinates.
    """

    face: int
    barycentric: np.ndarray
    position: np.ndarray

    def __post_init__(self) -> None:
        bary = np.array(self.barycentric, dtype=np.float64).reshape(-1)
        position = np.array(self.position, dtype=np.float64).reshape(-1)
        if bary.shape != (3,) or position.shape != (3,):
            raise AnnotationError(f"a surface point needs 3 barycentric coordinates and a 3D position, got "
                                  f"{bary.shape} and {position.shape}")
        if not (np.isfinite(bary).all() and np.isfinite(position).all()):
            raise AnnotationError("a surface point has NaN or infinite coordinates")
        if (bary < -_BARYCENTRIC_TOLERANCE).any() or abs(bary.sum() - 1.0) > _BARYCENTRIC_TOLERANCE:
            raise AnnotationError(f"barycentric coordinates must be non-negative and sum to 1, got {bary.tolist()}")
        if int(self.face) != self.face or self.face < 0:
            raise AnnotationError(f"a face id must be a whole number >= 0, got {self.face!r}")
        bary.flags.writeable = False
        position.flags.writeable = False
        object.__setattr__(self, "face", int(self.face))
        object.__setattr__(self, "barycentric", bary)
        object.__setattr__(self, "position", position)

    def __eq__(self, other) -> bool:
        return (isinstance(other, SurfacePoint) and self.face == other.face
                and np.array_equal(self.barycentric, other.barycentric) and np.array_equal(self.position, other.position))

    def __hash__(self) -> int:
        return hash((self.face, self.barycentric.tobytes()))

    @classmethod
    def on(cls, mesh: Mesh, face: int, barycentric) -> "SurfacePoint":
        """The point of `mesh` at (face, barycentric), its position computed from the mesh (the one way positions
        are computed, so a file read back against its scan gives identical values)."""
        if not 0 <= int(face) < mesh.n_faces:
            raise AnnotationError(f"face {face} is outside the scan's {mesh.n_faces} faces")
        bary = np.asarray(barycentric, dtype=np.float64)
        return cls(int(face), bary, bary @ mesh.vertices[mesh.faces[int(face)]])

    def to_json(self) -> dict:
        return {"face": self.face, "barycentric": self.barycentric.tolist(), "position": self.position.tolist()}


@dataclass(frozen=True, eq=False)
class FeatureLineAnnotation:
    """The control points of one feature line, in the template's direction."""

    name: str
    control_points: tuple[SurfacePoint, ...] = ()
    closed: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "control_points", tuple(self.control_points))
        for point in self.control_points:
            if not isinstance(point, SurfacePoint):
                raise AnnotationError(f"line {self.name!r}: control points must be SurfacePoints")

    def __eq__(self, other) -> bool:
        return (isinstance(other, FeatureLineAnnotation) and self.name == other.name and self.closed == other.closed
                and self.control_points == other.control_points)

    def __len__(self) -> int:
        return len(self.control_points)

    @property
    def positions(self) -> np.ndarray:
        """(k, 3) control point positions."""
        if not self.control_points:
            return np.zeros((0, 3))
        return np.array([p.position for p in self.control_points])

    @property
    def status(self) -> str:
        if not self.control_points:
            return "missing"
        return "complete" if len(self.control_points) >= MIN_CONTROL_POINTS[self.closed] else "partial"

    def _check(self, index: int, allow_end: bool = False) -> int:
        n = len(self.control_points)
        if not (0 <= index < n or (allow_end and index == n)):
            raise AnnotationError(f"line {self.name!r} has no control point {index} (it has {n})")
        return index

    def add(self, point: SurfacePoint) -> "FeatureLineAnnotation":
        return replace(self, control_points=self.control_points + (point,))

    def insert(self, index: int, point: SurfacePoint) -> "FeatureLineAnnotation":
        """A copy with `point` before control point `index` (``index == len`` appends)."""
        index = self._check(index, allow_end=True)
        points = list(self.control_points)
        points.insert(index, point)
        return replace(self, control_points=tuple(points))

    def move(self, index: int, point: SurfacePoint) -> "FeatureLineAnnotation":
        index = self._check(index)
        points = list(self.control_points)
        points[index] = point
        return replace(self, control_points=tuple(points))

    def delete(self, index: int) -> "FeatureLineAnnotation":
        index = self._check(index)
        return replace(self, control_points=self.control_points[:index] + self.control_points[index + 1:])

    def insertion_index(self, position: np.ndarray) -> int:
        """Where a new point at `position` belongs: after the nearest segment's start (between two points), or at
        an end of an open line when it is beyond that end."""
        pts = self.positions
        n = len(pts)
        if n < 2:
            return n
        segments = list(range(n if self.closed else n - 1))
        best, best_distance = n, np.inf
        for k in segments:
            a, b = pts[k], pts[(k + 1) % n]
            ab = b - a
            t = float(np.clip(np.dot(position - a, ab) / max(np.dot(ab, ab), 1e-30), 0.0, 1.0))
            distance = float(np.linalg.norm(a + t * ab - position))
            if distance < best_distance:
                best_distance = distance
                best = 0 if (not self.closed and k == 0 and t == 0.0) else (n if (not self.closed and k == n - 2
                                                                                  and t == 1.0) else k + 1)
        return best


@dataclass(frozen=True, eq=False)
class Annotation:
    """The landmarks and feature lines of one scan.

    template_name : the template whose names are used.
    scan_id : the scan's id in a workspace (or None); scan_path : its file (or None); scan_hash : sha256 of the
        scan's vertices and faces (:func:`scan_hash`), "" when unknown; n_scan_faces : the scan's face count (0 when
        unknown), against which face ids are checked.
    landmarks : name -> SurfacePoint. lines : name -> FeatureLineAnnotation (a line may be present and empty).
    closed_openings : the openings shown closed on the scan, among :data:`OPENING_NAMES` ("mouth", "eye_left",
        "eye_right"): the fit closes the template's hole there (its two rims meet). Kept in template order.
    confidence : landmark or line name -> how far the fit is to trust it, in (0, 1]: set for the names a detection
        placed (:data:`core.assist.DETECTED_CONFIDENCE`, the detector's measured accuracy per name) and dropped
        as soon as a person places or edits that name (then it is trusted fully, as is every name not listed).
        :class:`core.fitting.FitOptions` ``confidence``.
    """

    template_name: str = "default"
    landmarks: dict[str, SurfacePoint] = field(default_factory=dict)
    lines: dict[str, FeatureLineAnnotation] = field(default_factory=dict)
    scan_id: int | None = None
    scan_path: str | None = None
    scan_hash: str = ""
    n_scan_faces: int = 0
    version: int = ANNOTATION_VERSION
    closed_openings: tuple[str, ...] = ()
    confidence: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "landmarks", dict(self.landmarks))
        object.__setattr__(self, "confidence", checked_confidence(self.confidence, AnnotationError))
        object.__setattr__(self, "closed_openings", checked_openings(self.closed_openings, AnnotationError))
        object.__setattr__(self, "lines", {k: v for k, v in self.lines.items()})
        if self.n_scan_faces:
            for what, point in self._points():
                if point.face >= self.n_scan_faces:
                    raise AnnotationError(f"{what}: face {point.face} is outside the scan's {self.n_scan_faces} faces")

    def _points(self):
        for name, point in self.landmarks.items():
            yield f"landmark {name!r}", point
        for name, line in self.lines.items():
            for k, point in enumerate(line.control_points):
                yield f"line {name!r} point {k}", point

    def __eq__(self, other) -> bool:
        if not isinstance(other, Annotation):
            return False
        lines_a = {k: v for k, v in self.lines.items() if len(v)}
        lines_b = {k: v for k, v in other.lines.items() if len(v)}
        return (self.template_name == other.template_name and self.landmarks == other.landmarks and lines_a == lines_b
                and self.scan_hash == other.scan_hash and self.n_scan_faces == other.n_scan_faces
                and self.closed_openings == other.closed_openings and self.confidence == other.confidence)

    @classmethod
    def for_scan(cls, mesh: Mesh, template: Template | str = "default", scan_id: int | None = None,
                 scan_path: str | Path | None = None) -> "Annotation":
        """An empty annotation of `mesh` with every line of the template present (and empty)."""
        name = template if isinstance(template, str) else template.name
        lines = {}
        if not isinstance(template, str):
            lines = {n: FeatureLineAnnotation(n, (), line.closed) for n, line in template.feature_lines.items()}
        return cls(name, {}, lines, scan_id, None if scan_path is None else str(scan_path), scan_hash(mesh),
                   mesh.n_faces)

    # -- queries -----------------------------------------------------------------------------------------------

    def line(self, name: str) -> FeatureLineAnnotation:
        if name in self.lines:
            return self.lines[name]
        return FeatureLineAnnotation(name, (), name in CLOSED_FEATURE_LINES)

    def status(self, name: str) -> str:
        """"missing", "partial" or "complete" for a line or a landmark name."""
        if name in self.lines or name in FEATURE_LINE_NAMES:
            return self.line(name).status
        return "complete" if name in self.landmarks else "missing"

    def required(self, template: Template) -> tuple[str, ...]:
        """Every line and landmark `template` defines (the default requirement)."""
        return tuple(template.feature_lines) + tuple(template.landmarks)

    def missing(self, template: Template, required=None) -> tuple[str, ...]:
        names = self.required(template) if required is None else tuple(required)
        return tuple(n for n in names if self.status(n) != "complete")

    def ready_to_fit(self, template: Template, required=None) -> bool:
        """Whether every required line and landmark is complete (default: all the template defines)."""
        return not self.missing(template, required)

    # -- edits (each returns a new Annotation) -----------------------------------------------------------------

    def with_landmark(self, name: str, point: SurfacePoint | None) -> "Annotation":
        """A copy with landmark `name` placed at `point` (None: removed), by a person: fully trusted."""
        landmarks = dict(self.landmarks)
        if point is None:
            landmarks.pop(name, None)
        else:
            landmarks[name] = point
        return replace(self, landmarks=landmarks, confidence=self._without_confidence(name))

    def with_line(self, line: FeatureLineAnnotation) -> "Annotation":
        """A copy with `line` in place of the line of its name, placed by a person: fully trusted."""
        return replace(self, lines={**self.lines, line.name: line}, confidence=self._without_confidence(line.name))

    def with_confidence(self, confidence: dict[str, float]) -> "Annotation":
        """A copy whose `confidence` (see the class) is `confidence` for the names it gives (a detection's)."""
        return replace(self, confidence={**self.confidence, **confidence})

    def _without_confidence(self, name: str) -> dict[str, float]:
        return {n: value for n, value in self.confidence.items() if n != name}

    def with_closed(self, name: str, closed: bool = True) -> "Annotation":
        """A copy with opening `name` (``mouth``, ``eye_left``, ``eye_right``) marked closed or open."""
        others = tuple(n for n in self.closed_openings if n != name)
        return replace(self, closed_openings=others + ((name,) if closed else ()))

    def add_point(self, name: str, point: SurfacePoint) -> "Annotation":
        return self.with_line(self.line(name).add(point))

    def insert_point(self, name: str, index: int, point: SurfacePoint) -> "Annotation":
        return self.with_line(self.line(name).insert(index, point))

    def move_point(self, name: str, index: int, point: SurfacePoint) -> "Annotation":
        return self.with_line(self.line(name).move(index, point))

    def delete_point(self, name: str, index: int) -> "Annotation":
        return self.with_line(self.line(name).delete(index))

    # -- persistence -------------------------------------------------------------------------------------------

    def to_json(self) -> dict:
        return {
            "format": ANNOTATION_FORMAT,
            "version": ANNOTATION_VERSION,
            "template": self.template_name,
            "scan": {"id": self.scan_id, "path": self.scan_path, "sha256": self.scan_hash,
                     "n_faces": self.n_scan_faces},
            "landmarks": {name: point.to_json() for name, point in self.landmarks.items()},
            "lines": {name: {"closed": line.closed, "control_points": [p.to_json() for p in line.control_points]}
                      for name, line in self.lines.items()},
            "closed_openings": list(self.closed_openings),
            "confidence": dict(self.confidence),
        }

    @classmethod
    def from_json(cls, spec, template: Template | None = None, mesh: Mesh | None = None,
                  where: str = "annotation") -> "Annotation":
        """Validate and read :meth:`to_json` output. With `template`, names must be its; with `mesh`, face ids
        must be within its faces and positions are recomputed from the mesh."""
        if not isinstance(spec, dict) or spec.get("format") != ANNOTATION_FORMAT:
            raise AnnotationError(f"{where}: not an Omote annotation (format must be {ANNOTATION_FORMAT!r})")
        if spec.get("version") != ANNOTATION_VERSION:
            raise AnnotationError(f"{where}: annotation version {spec.get('version')!r} is not supported "
                                  f"(this Omote reads version {ANNOTATION_VERSION})")
        try:
            scan = spec.get("scan") or {}
            n_faces = int(scan.get("n_faces") or 0)
            if mesh is not None:
                if n_faces and n_faces != mesh.n_faces:
                    raise AnnotationError(f"{where}: made for a scan with {n_faces} faces, this scan has "
                                          f"{mesh.n_faces}")
                n_faces = mesh.n_faces

            def point(entry, what):
                if not isinstance(entry, dict):
                    raise AnnotationError(f"{where}: {what} must be an object with face, barycentric, position")
                face = entry["face"]
                if isinstance(face, bool) or not isinstance(face, int):
                    raise AnnotationError(f"{where}: {what} has a face id that is not a whole number ({face!r})")
                if face < 0 or (n_faces and face >= n_faces):
                    raise AnnotationError(f"{where}: {what} is on face {face}, outside the scan's {n_faces} faces")
                bary = np.asarray(entry["barycentric"], dtype=np.float64)
                if bary.shape != (3,) or (bary < -_BARYCENTRIC_TOLERANCE).any() or \
                        abs(bary.sum() - 1.0) > _BARYCENTRIC_TOLERANCE:
                    raise AnnotationError(f"{where}: {what} has barycentric coordinates {entry['barycentric']!r} "
                                          "(they must be 3 non-negative numbers summing to 1)")
                if mesh is not None:
                    return SurfacePoint.on(mesh, face, bary)
                return SurfacePoint(face, bary, entry["position"])

            landmark_names = set(template.landmarks) if template is not None else set(LANDMARK_NAMES)
            line_specs = template.feature_lines if template is not None else None
            landmarks = {}
            for name, entry in (spec.get("landmarks") or {}).items():
                if name not in landmark_names:
                    raise AnnotationError(f"{where}: {name!r} is not a landmark of template "
                                          f"{spec.get('template')!r}")
                landmarks[name] = point(entry, f"landmark {name!r}")
            lines = {}
            for name, entry in (spec.get("lines") or {}).items():
                known = name in line_specs if line_specs is not None else name in FEATURE_LINE_NAMES
                if not known:
                    raise AnnotationError(f"{where}: {name!r} is not a feature line of template "
                                          f"{spec.get('template')!r}")
                closed = bool(entry.get("closed", False))
                if line_specs is not None:
                    closed = line_specs[name].closed
                points = tuple(point(p, f"line {name!r} point {k}")
                               for k, p in enumerate(entry.get("control_points") or []))
                lines[name] = FeatureLineAnnotation(name, points, closed)
            if template is not None:
                for name, line in template.feature_lines.items():
                    lines.setdefault(name, FeatureLineAnnotation(name, (), line.closed))
            scan_id = scan.get("id")
            closed = spec.get("closed_openings") or []  # absent in older files: nothing closed
            if not isinstance(closed, list) or not all(isinstance(name, str) for name in closed):
                raise AnnotationError(f"{where}: closed_openings must be a list of opening names "
                                      f"({', '.join(OPENING_NAMES)}), got {closed!r}")
            confidence = spec.get("confidence") or {}  # absent in older files: every name placed by hand
            known = landmark_names | set(line_specs if line_specs is not None else FEATURE_LINE_NAMES)
            if not isinstance(confidence, dict) or not all(name in known for name in confidence):
                raise AnnotationError(f"{where}: confidence must map the template's landmark and line names to "
                                      f"numbers in (0, 1], got {str(confidence)[:200]}")
            return cls(str(spec.get("template", "default")), landmarks, lines,
                       None if scan_id is None else int(scan_id), scan.get("path"), str(scan.get("sha256") or ""),
                       n_faces, closed_openings=tuple(closed), confidence=confidence)
        except AnnotationError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError, OmoteError) as error:
            raise AnnotationError(f"{where}: malformed annotation ({str(error)[:200]})") from None


_HASHES: "weakref.WeakKeyDictionary[Mesh, str]" = weakref.WeakKeyDictionary()


def scan_hash(mesh: Mesh) -> str:
    """sha256 of a mesh's vertex and face arrays (identifies the scan an annotation belongs to).

    Remembered per Mesh object (a Mesh and its arrays are immutable): ~40 ms for 1M faces the first time, free after
    (the desktop app hashes a new scan in a worker and asks again on the UI thread)."""
    try:
        return _HASHES[mesh]
    except (KeyError, TypeError):  # TypeError: not weak-referenceable (not a Mesh); hashed every time
        pass
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    value = digest.hexdigest()
    try:
        _HASHES[mesh] = value
    except TypeError:
        pass
    return value


def save_annotation(path: str | Path, annotation: Annotation) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(annotation.to_json()))
    return path


def load_annotation(path: str | Path, template: Template | None = None, mesh: Mesh | None = None) -> Annotation:
    spec = read_json(path, "annotation file", AnnotationError)
    return Annotation.from_json(spec, template, mesh, where=str(path))


# -- the scan surface ------------------------------------------------------------------------------------------------


class ScanSurface:
    """What annotation needs of a scan, computed once: the closest-point index, the triangles on hole rims, the
    face normals and a length scale. :func:`surface_of` caches one per Mesh."""

    def __init__(self, mesh: Mesh) -> None:
        if mesh.n_faces == 0:
            raise AnnotationError("annotation needs a scan with triangles, got a point cloud")
        self.mesh = mesh
        self.index = SurfaceIndex(mesh)
        faces = mesh.faces
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        # one int64 key per edge: a 1-D unique is ~10x faster than unique(axis=0), which also holds the GIL
        # throughout (2 s for 1M faces: a worker building this froze the desktop app's UI thread)
        keys = edges[:, 0] * np.int64(max(mesh.n_vertices, 1)) + edges[:, 1]
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        on_boundary = (counts == 1)[inverse.ravel()]
        boundary_edge = on_boundary.reshape(3, -1)
        boundary_vertex = np.zeros(mesh.n_vertices, dtype=bool)
        boundary_vertex[edges[on_boundary].ravel()] = True
        self.rim = boundary_vertex[faces].any(axis=1) | boundary_edge.any(axis=0)
        self.face_normals = mesh.face_normals()
        lengths = np.linalg.norm(mesh.vertices[faces[:, 1]] - mesh.vertices[faces[:, 0]], axis=1)
        self.edge_length = float(np.median(lengths)) if len(lengths) else 1.0

    def project(self, points: np.ndarray):
        """Closest surface points: (positions, faces, barycentric, distances, on_rim)."""
        positions, faces, bary, distances = closest_points_on_mesh(self.index, points)
        return positions, faces, bary, distances, self.rim[faces]

    def along_ray(self, origin, direction, near) -> SurfacePoint:
        """Where the ray from `origin` along `direction` first crosses this surface around the point `near` (a point
        on or close to the ray: a pick on a decimated display copy of this scan), as a point of this surface.

        Candidate triangles: those closest to points along the ray within 6 median edge lengths of `near`, and those
        of a few Newton-like steps (the plane of the triangle closest to the estimate, the ray's crossing of it,
        again). The ray is intersected with each exactly; the crossing nearest the ray's origin wins. It is the
        first crossing near `near`, not necessarily the ray's first (a spike the display copy smoothed away is not
        what the user clicked on). When the ray crosses none of them (a silhouette, a hole): the closest surface
        point to `near`."""
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        direction = np.asarray(direction, dtype=np.float64).reshape(3)
        direction = direction / np.linalg.norm(direction)
        near = np.asarray(near, dtype=np.float64).reshape(3)
        along = float((near - origin) @ direction)
        steps = np.linspace(-6.0, 6.0, 25) * self.edge_length
        _, candidates, _, _, _ = self.project(origin + (along + steps)[:, None] * direction)
        candidates = list(candidates)
        estimate = near
        for _ in range(3):
            _, faces, _, _, _ = self.project(estimate[None])
            candidates.append(int(faces[0]))
            hit = self._ray_hits(origin, direction, faces[:1])
            if hit is None or len(hit[0]) == 0 or np.linalg.norm(hit[1][0] - near) > 6.0 * self.edge_length:
                break
            estimate = hit[1][0]
        faces, positions, bary = self._ray_hits(origin, direction, np.unique(candidates))
        inside = (bary.min(axis=1) >= -1e-9) & (np.abs((positions - origin) @ direction - along)
                                                <= 6.0 * self.edge_length)
        if not inside.any():
            return self.snap(near)
        k = np.flatnonzero(inside)[np.argmin((positions[inside] - origin) @ direction)]
        return SurfacePoint.on(self.mesh, int(faces[k]), _clean_barycentric(bary[k]))

    def _ray_hits(self, origin, direction, faces):
        """Where the ray meets the planes of `faces` ((k,) int): (faces (j,), positions (j, 3), barycentric (j, 3))
        for the j of them it does not graze; barycentric coordinates are all >= 0 when the crossing is inside."""
        faces = np.asarray(faces, dtype=np.int64)
        a, b, c = (self.mesh.vertices[self.mesh.faces[faces, j]] for j in range(3))
        normal = np.cross(b - a, c - a)
        denominator = normal @ direction
        squared = np.einsum("ij,ij->i", normal, normal)
        keep = np.abs(denominator) > 1e-12 * np.sqrt(squared)
        faces, a, b, c, normal, denominator, squared = (x[keep] for x in (faces, a, b, c, normal, denominator,
                                                                          squared))
        hit = origin + (np.einsum("ij,ij->i", normal, a - origin) / denominator)[:, None] * direction
        bary = np.stack([np.einsum("ij,ij->i", np.cross(c - b, hit - b), normal),
                         np.einsum("ij,ij->i", np.cross(a - c, hit - c), normal),
                         np.einsum("ij,ij->i", np.cross(b - a, hit - a), normal)], axis=1) / squared[:, None]
        return faces, hit, bary

    def snap(self, position) -> SurfacePoint:
        return self.snap_many(np.asarray(position, dtype=np.float64).reshape(1, 3))[0]

    def snap_many(self, positions) -> list[SurfacePoint]:
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        _, faces, bary, _, _ = self.project(positions)
        return [SurfacePoint.on(self.mesh, int(f), _clean_barycentric(b)) for f, b in zip(faces, bary)]


_SURFACES: "weakref.WeakKeyDictionary[Mesh, ScanSurface]" = weakref.WeakKeyDictionary()


def cached_surface(mesh: Mesh) -> ScanSurface | None:
    """The ScanSurface :func:`surface_of` built for `mesh` already, or None (never builds one)."""
    return _SURFACES.get(mesh)


_BUILDING: "weakref.WeakKeyDictionary[Mesh, threading.Lock]" = weakref.WeakKeyDictionary()
_BUILDING_LOCK = threading.Lock()


def surface_of(mesh: Mesh | ScanSurface) -> ScanSurface:
    """The ScanSurface of `mesh`, built once per Mesh object (~1 s for 1M faces) and kept while the mesh lives; a
    second thread asking while one builds it waits for that one."""
    if isinstance(mesh, ScanSurface):
        return mesh
    surface = _SURFACES.get(mesh)
    if surface is not None:
        return surface
    with _BUILDING_LOCK:
        building = _BUILDING.setdefault(mesh, threading.Lock())
    with building:
        surface = _SURFACES.get(mesh)
        if surface is None:
            surface = ScanSurface(mesh)
            _SURFACES[mesh] = surface
            with _BUILDING_LOCK:
                _BUILDING.pop(mesh, None)
    return surface


def _clean_barycentric(bary: np.ndarray) -> np.ndarray:
    bary = np.clip(np.asarray(bary, dtype=np.float64), 0.0, None)
    return bary / bary.sum()


# -- curves ----------------------------------------------------------------------------------------------------------


def catmull_rom(points: np.ndarray, closed: bool, per_segment: int = 16) -> np.ndarray:
    """A centripetal Catmull-Rom spline through `points` (k, 3), sampled `per_segment` times per segment.

    Returns (m, 3); for an open curve the first and last points are the ends, for a closed one the loop is not
    closed explicitly (the last sample precedes the first point)."""
    points = np.asarray(points, dtype=np.float64)
    k = len(points)
    if k < 2:
        return points.copy()
    if k == 2 and not closed:
        t = np.linspace(0.0, 1.0, per_segment + 1)[:, None]
        return points[0] + t * (points[1] - points[0])
    if closed:
        padded = np.concatenate([points[-1:], points, points[:2]])
        n_segments = k
    else:
        padded = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
        n_segments = k - 1
    out = []
    s = np.linspace(0.0, 1.0, per_segment, endpoint=False)[:, None]
    for i in range(n_segments):
        p0, p1, p2, p3 = padded[i], padded[i + 1], padded[i + 2], padded[i + 3]
        t0 = 0.0
        t1 = t0 + max(np.linalg.norm(p1 - p0), 1e-9) ** 0.5
        t2 = t1 + max(np.linalg.norm(p2 - p1), 1e-9) ** 0.5
        t3 = t2 + max(np.linalg.norm(p3 - p2), 1e-9) ** 0.5
        t = t1 + s * (t2 - t1)
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    if not closed:
        out.append(points[-1:])
    return np.concatenate(out)


def resample_polyline(points: np.ndarray, n: int, closed: bool) -> np.ndarray:
    """`n` points evenly spaced by arc length along a polyline (k, 3); a closed one wraps around and its first
    point is not repeated at the end."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros((0, 3))
    if len(points) == 1:
        return np.repeat(points, n, axis=0)
    path = np.concatenate([points, points[:1]]) if closed else points
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    if arc[-1] <= 0:
        return np.repeat(points[:1], n, axis=0)
    targets = np.linspace(0.0, arc[-1], n, endpoint=not closed) if not closed else np.arange(n) * arc[-1] / n
    return np.stack([np.interp(targets, arc, path[:, j]) for j in range(3)], axis=1)


def _surface_curve(surface: ScanSurface, positions: np.ndarray, closed: bool, n_points: int) -> np.ndarray:
    dense = catmull_rom(positions, closed, per_segment=24)
    dense = _onto_surface(surface, dense)
    resampled = resample_polyline(dense, n_points, closed)
    return _onto_surface(surface, resampled)


def _onto_surface(surface: ScanSurface, points: np.ndarray) -> np.ndarray:
    projected, _, _, distances, rim = surface.project(points)
    bridge = rim & (distances > 0.25 * surface.edge_length)  # over a hole: keep the spline
    return np.where(bridge[:, None], points, projected)


def curve(scan: Mesh | ScanSurface, line: FeatureLineAnnotation | Annotation, name: str | None = None,
          n_points: int = 0) -> np.ndarray:
    """The surface-following curve of a line, resampled by arc length.

    scan : the scan mesh (or its :class:`ScanSurface`).
    line : a FeatureLineAnnotation, or an Annotation together with the line's `name`.
    n_points : how many points (for closed lines the first is not repeated); default: 4 per control point.

    Returns (n_points, 3) float in scan coordinates; (0, 3) for a line with no control point.
    """
    if isinstance(line, Annotation):
        if name is None:
            raise AnnotationError("curve(scan, annotation, name): which line?")
        line = line.line(name)
    n_points = int(n_points) or max(4 * len(line), 2)
    if len(line) == 0:
        return np.zeros((0, 3))
    if len(line) == 1:
        return np.repeat(line.positions, n_points, axis=0)
    return _surface_curve(surface_of(scan), line.positions, line.closed and len(line) >= 3, n_points)


def curves(scan: Mesh | ScanSurface, annotation: Annotation, template: Template) -> dict[str, np.ndarray]:
    """Every non-empty line's curve with the template's sample count."""
    return {name: curve(scan, annotation.line(name), n_points=template.feature_lines[name].samples)
            for name in template.feature_lines if len(annotation.line(name))}


# -- symmetry and mirroring ------------------------------------------------------------------------------------------


def mirror_name(name: str) -> str | None:
    """brow_left <-> brow_right, eye_outer_left <-> eye_outer_right, ...; None for names without a side."""
    if name.endswith("_left"):
        return name[: -len("_left")] + "_right"
    if name.endswith("_right"):
        return name[: -len("_right")] + "_left"
    return None


MIDLINE_LANDMARKS = ("nose_tip", "subnasale", "upper_lip_mid", "lower_lip_mid", "chin", "glabella")


def symmetry_plane(landmarks: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
    """The face's mirror plane from landmark positions: unit normal n (pointing to the subject's left) and offset d
    with ``n . x = d`` on the plane.

    The normal is the mean direction of the right-to-left vectors of the paired landmarks; the plane passes through
    the mean of their midpoints and of the midline landmarks. Needs at least one pair."""
    pairs = [(np.asarray(landmarks[n], float), np.asarray(landmarks[mirror_name(n)], float))
             for n in landmarks if n.endswith("_left") and mirror_name(n) in landmarks]
    if not pairs:
        raise AnnotationError("the symmetry plane needs at least one left/right landmark pair "
                              "(e.g. eye_outer_left and eye_outer_right)")
    directions = np.array([(left - right) / max(np.linalg.norm(left - right), 1e-12) for left, right in pairs])
    normal = directions.mean(axis=0)
    normal /= np.linalg.norm(normal)
    centres = [(left + right) / 2 for left, right in pairs]
    centres += [np.asarray(landmarks[n], float) for n in MIDLINE_LANDMARKS if n in landmarks]
    return normal, float(np.mean([normal @ c for c in centres]))


def reflect(points: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    return points - 2.0 * (points @ normal - offset)[..., None] * normal


def mirror_line(annotation: Annotation, scan: Mesh | ScanSurface, name: str, template: Template | None = None,
                plane: tuple[np.ndarray, float] | None = None) -> Annotation:
    """The annotation with line (or landmark) `name` reflected across the symmetry plane onto its other side
    (snapped to the surface), replacing what was there. The plane comes from the landmarks unless given. With a
    template whose symmetry map reverses the chain's direction (eyes), the control points are reversed so the
    mirrored line keeps the template's direction."""
    other = mirror_name(name)
    if other is None:
        raise AnnotationError(f"{name!r} has no mirror side (only *_left / *_right lines and landmarks do)")
    if plane is None:
        plane = symmetry_plane({n: p.position for n, p in annotation.landmarks.items()})
    surface = surface_of(scan)
    if name in annotation.landmarks:
        point = surface.snap(reflect(annotation.landmarks[name].position, *plane))
        return annotation.with_landmark(other, point)
    line = annotation.line(name)
    if len(line) == 0:
        raise AnnotationError(f"line {name!r} has no control points to mirror")
    points = surface.snap_many(reflect(line.positions, *plane))
    if template is not None and template.symmetry is not None and name in template.feature_lines \
            and other in template.feature_lines:
        if _symmetry_reverses(template, name, other):
            points = points[::-1]
            if line.closed:
                points = points[-1:] + points[:-1]
    return annotation.with_line(FeatureLineAnnotation(other, tuple(points), annotation.line(other).closed
                                                      or line.closed))


def _symmetry_reverses(template: Template, name: str, other: str) -> bool:
    source = template.feature_lines[name].vertex_array()
    target = list(template.feature_lines[other].vertices)
    mapped = [target.index(v) for v in template.symmetry[source] if v in target]
    if len(mapped) < 2:
        return False
    steps = np.diff(mapped)
    n = len(target)
    steps = (steps + n // 2) % n - n // 2 if template.feature_lines[other].closed else steps
    return bool(np.median(steps) < 0)


# -- importing positions ---------------------------------------------------------------------------------------------

_CONTROL_NAME = re.compile(r"^(?P<line>[A-Za-z0-9_]+):(?P<index>\d+)$")


def annotation_from_positions(scan: Mesh, template: Template, landmarks: dict[str, np.ndarray],
                              lines: dict[str, list[np.ndarray]], where: str,
                              base: Annotation | None = None) -> Annotation:
    """An annotation of `scan` from free 3D positions, each snapped to the surface; names checked."""
    surface = surface_of(scan)
    annotation = base if base is not None else Annotation.for_scan(scan, template)
    for name, position in landmarks.items():
        if name not in template.landmarks:
            raise AnnotationError(f"{where}: {name!r} is not a landmark of template {template.name!r} "
                                  f"(landmarks: {', '.join(template.landmarks)})")
        annotation = annotation.with_landmark(name, surface.snap(_position(position, where, name)))
    for name, positions in lines.items():
        if name not in template.feature_lines:
            raise AnnotationError(f"{where}: {name!r} is not a feature line of template {template.name!r}")
        array = np.array([_position(p, where, name) for p in positions]).reshape(-1, 3)
        annotation = annotation.with_line(FeatureLineAnnotation(name, tuple(surface.snap_many(array)),
                                                                template.feature_lines[name].closed))
    return annotation


def _position(value, where: str, name: str) -> np.ndarray:
    try:
        position = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        raise AnnotationError(f"{where}: {name!r} has a position that is not 3 numbers ({value!r})") from None
    if position.shape != (3,) or not np.isfinite(position).all():
        raise AnnotationError(f"{where}: {name!r} has a position that is not 3 finite numbers ({value!r})")
    return position


def _split_names(named: list[tuple[str, np.ndarray]], template: Template, where: str):
    landmarks, lines = {}, {}
    for name, position in named:
        match = _CONTROL_NAME.match(name)
        if match and match["line"] in template.feature_lines:
            lines.setdefault(match["line"], []).append((int(match["index"]), position))
        elif name in template.landmarks:
            landmarks[name] = position
        else:
            raise AnnotationError(f"{where}: point {name!r} is neither a landmark of template {template.name!r} nor "
                                  "a line control point named <line>:<index>")
    return landmarks, {n: [p for _, p in sorted(v, key=lambda item: item[0])] for n, v in lines.items()}


def read_landmarks_json(path: str | Path, unit: str | None = None) -> dict[str, np.ndarray]:
    """``{"landmarks": {name: [x, y, z], ...}}`` (a simulated scan's truth file is one) -> name -> (3,).

    unit : the unit of the scan the landmarks are for (mm, cm or m). When the file records its own ``"unit"`` (a
        truth file does) and it differs, the positions are converted (a truth file of a scan in cm, used with that
        scan cleaned to mm)."""
    path = Path(path)
    spec = read_json(path, "landmarks file", AnnotationError)
    if not isinstance(spec, dict) or not isinstance(spec.get("landmarks"), dict):
        raise AnnotationError(f'{path}: a landmarks file must hold {{"landmarks": {{name: [x, y, z], ...}}}}')
    landmarks = {str(name): _position(value, str(path), name) for name, value in spec["landmarks"].items()}
    from core.io.units import UNIT_SCALES as mm_per  # millimetres per unit

    recorded = spec.get("unit")
    if recorded is not None and recorded not in mm_per:
        raise AnnotationError(f"{path}: unit {recorded!r} is not one of mm, cm, m")
    if recorded is not None and unit in mm_per and recorded != unit:
        factor = mm_per[recorded] / mm_per[unit]
        landmarks = {name: position * factor for name, position in landmarks.items()}
    return landmarks


# -- MeshLab .pp -----------------------------------------------------------------------------------------------------


def _named_positions(annotation: Annotation) -> list[tuple[str, np.ndarray]]:
    named = [(name, point.position) for name, point in annotation.landmarks.items()]
    for name, line in annotation.lines.items():
        named += [(f"{name}:{k}", point.position) for k, point in enumerate(line.control_points)]
    return named


def export_pp(path: str | Path, annotation: Annotation, scan_file: str = "") -> Path:
    """MeshLab picked points: landmarks by name, line control points as ``<line>:<index>``."""
    root = ElementTree.Element("PickedPoints")
    document = ElementTree.SubElement(root, "DocumentData")
    ElementTree.SubElement(document, "DataFileName", name=Path(scan_file or annotation.scan_path or "").name)
    ElementTree.SubElement(document, "templateName", name=annotation.template_name)
    for name, position in _named_positions(annotation):
        x, y, z = (repr(float(v)) for v in position)
        ElementTree.SubElement(root, "point", x=x, y=y, z=z, name=name, active="1")
    ElementTree.indent(root)
    path = Path(path)
    write_text_atomic(path, "<!DOCTYPE PickedPoints>\n" + ElementTree.tostring(root, encoding="unicode") + "\n")
    return path


def import_pp(path: str | Path, scan: Mesh, template: Template, base: Annotation | None = None) -> Annotation:
    """Read a MeshLab ``.pp`` file; inactive points (active="0") are skipped; positions snap to the scan."""
    path = Path(path)
    text = read_text(path, "MeshLab picked-points file", error=AnnotationError)  # a FIFO or device is refused
    try:
        root = ElementTree.fromstring(text)
    except (ElementTree.ParseError, RecursionError, ValueError) as error:
        raise AnnotationError(f"{path}: not a readable MeshLab picked-points file ({str(error)[:200]})") from None
    if root.tag != "PickedPoints":
        raise AnnotationError(f"{path}: not a MeshLab picked-points file (root element is <{root.tag}>)")
    named = []
    for k, element in enumerate(root.iter("point")):
        if element.get("active", "1") == "0":
            continue
        name = element.get("name")
        if not name:
            raise AnnotationError(f"{path}: point {k} has no name")
        try:
            position = [float(element.get(axis)) for axis in "xyz"]
        except (TypeError, ValueError):
            raise AnnotationError(f"{path}: point {name!r} has no valid x, y, z") from None
        named.append((name, np.array(position)))
    landmarks, lines = _split_names(named, template, str(path))
    return annotation_from_positions(scan, template, landmarks, lines, str(path), base)


# -- 3D Slicer .mrk.json ---------------------------------------------------------------------------------------------


def _slicer_point(index: int, label: str, position: np.ndarray) -> dict:
    return {"id": str(index + 1), "label": label, "description": "", "associatedNodeID": "",
            "position": [float(v) for v in position], "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}


def export_slicer(path: str | Path, annotation: Annotation) -> Path:
    """3D Slicer markups: one Fiducial list of the landmarks, one Curve / ClosedCurve per non-empty line, all in
    LPS = the scan's own coordinates (see the module docstring)."""
    markups = [{"type": "Fiducial", "name": "landmarks", "coordinateSystem": "LPS", "coordinateUnits": "mm",
                "controlPoints": [_slicer_point(k, name, point.position)
                                  for k, (name, point) in enumerate(annotation.landmarks.items())]}]
    for name, line in annotation.lines.items():
        if not len(line):
            continue
        markups.append({"type": "ClosedCurve" if line.closed else "Curve", "name": name, "coordinateSystem": "LPS",
                        "coordinateUnits": "mm",
                        "controlPoints": [_slicer_point(k, f"{name}:{k}", p.position)
                                          for k, p in enumerate(line.control_points)]})
    path = Path(path)
    write_text_atomic(path, json.dumps({"@schema": SLICER_SCHEMA, "markups": markups}, indent=1))
    return path


def import_slicer(path: str | Path, scan: Mesh, template: Template, base: Annotation | None = None) -> Annotation:
    """Read Slicer markups: Fiducial points named after landmarks (or ``<line>:<index>``), and Curve/ClosedCurve
    markups named after a line (by their ``name``, or their points' ``<line>:<index>`` labels). RAS positions are
    converted to LPS (x, y negated); positions snap to the scan."""
    path = Path(path)
    where = str(path)
    spec = read_json(path, "Slicer markups file", AnnotationError)
    if not isinstance(spec, dict) or not isinstance(spec.get("markups"), list):
        raise AnnotationError(f"{path}: not a Slicer markups file (no \"markups\" list)")
    named: list[tuple[str, np.ndarray]] = []
    for m, markup in enumerate(spec["markups"]):
        if not isinstance(markup, dict):
            raise AnnotationError(f"{where}: markup {m} is not an object")
        kind = markup.get("type")
        system = str(markup.get("coordinateSystem", "LPS")).upper()
        if system not in ("LPS", "RAS"):
            raise AnnotationError(f"{where}: markup {m} has coordinate system {system!r} (Omote reads LPS and RAS)")
        flip = np.array([-1.0, -1.0, 1.0]) if system == "RAS" else np.ones(3)
        points = markup.get("controlPoints") or []
        if kind in ("Curve", "ClosedCurve", "OpenCurve"):
            line_name = markup.get("name")
            if line_name not in template.feature_lines:
                labels = [_CONTROL_NAME.match(str(p.get("label", ""))) for p in points if isinstance(p, dict)]
                line_name = labels[0]["line"] if labels and labels[0] else line_name
            if line_name not in template.feature_lines:
                raise AnnotationError(f"{where}: curve {m} ({markup.get('name')!r}) is not named after a feature "
                                      f"line of template {template.name!r}")
            for k, point in enumerate(points):
                named.append((f"{line_name}:{k}", flip * _position(_get(point, "position", where), where, line_name)))
        elif kind == "Fiducial":
            for point in points:
                label = str(_get(point, "label", where))
                named.append((label, flip * _position(_get(point, "position", where), where, label)))
        else:
            raise AnnotationError(f"{where}: markup {m} is a {kind!r}; Omote reads Fiducial, Curve and ClosedCurve")
    landmarks, lines = _split_names(named, template, where)
    return annotation_from_positions(scan, template, landmarks, lines, where, base)


def _get(point, key: str, where: str):
    if not isinstance(point, dict) or key not in point:
        raise AnnotationError(f"{where}: a control point has no {key!r}")
    return point[key]
