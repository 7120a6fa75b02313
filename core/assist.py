"""Assisted annotation: from five landmarks on a scan, propose every other feature line and landmark.

:func:`propose_annotation` (a generator yielding Progress, returning an :class:`~core.annotation.Annotation`;
:func:`propose` runs it to the end):

1. Similarity (Umeyama) from the template's landmark vertices to the given scan landmarks (at least the five
   :data:`~core.template.PRIMARY_LANDMARKS`; any other given landmark is used too). All further work happens in
   the template's millimetre frame: the scan is mapped into it by the inverse similarity, so thresholds and the
   warp's smoothing do not depend on the scan's unit or pose.
2. A few iterations of a surface-guided thin-plate warp: the warped template samples (face-region vertices, every
   feature-line vertex) are projected onto the scan (exact closest point); a correspondence is kept when it is
   near (a distance that shrinks each iteration), not on the rim of a hole, and the scan normal agrees with the
   template normal; its weight falls off with its distance (Geman-McClure). A thin-plate spline is refit from the
   template samples to the kept correspondences with the given landmarks as exact constraints, and with the
   smoothing decreasing over the iterations (stiff first, then closer to the surface).
3. Each feature line's chain, warped and projected onto the scan, gives its control points: 6 to 14 per line,
   evenly spaced by arc length, avoiding positions over holes. Every landmark not given is the projection of its
   warped template vertex; given landmarks are kept (snapped to the surface).

Shape prior (optional, before step 2). The five landmarks do not pin what moves independently of them -- above
all the chin of an open mouth, which nearest-surface matching cannot slide down. With a :class:`ShapePrior` (a PCA
:class:`~core.pca.ShapeModel` of faces in all nine postures plus each posture's mean coefficients as starting
points), :func:`core.alignment.fit_shape_model` first fits similarity pose + coefficients to the landmarks and the
scan surface (robust point-to-plane, Mahalanobis prior, the best of the posture starts); the warp of step 2 then
starts from that fitted face instead of the template. ``model="auto"`` uses the demo database's
prior for the default template when the demo database is already in the user cache (it is never generated here):
building it once costs about 20 s (a Gram matrix of 1683 shapes) and it is then cached as
``cache_dir()/models/assist-prior-default-v1-k60.npz`` (19 MB, loads in well under a second); the fit itself costs
1-3 s per scan. Any other template gets no prior unless one is passed (:func:`shape_prior_from_database` with a
FaceDatabase in its topology). ``model=None`` is the behaviour without a prior.
"""

from __future__ import annotations

import os
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.alignment import ThinPlateWarp, apply_similarity, fit_shape_model, similarity_transform
from core.annotation import (
    Annotation, FeatureLineAnnotation, SurfacePoint, surface_of,
)
from core.errors import AnnotationError, ModelError
from core.mesh import Mesh
from core.pca import ShapeModel
from core.progress import Progress
from core.template import PRIMARY_LANDMARKS, Template

# distance gates (mm, template frame) and smoothing per iteration
GATES_MM = (12.0, 8.0, 5.0, 4.0, 3.0)
SMOOTHING = (300.0, 100.0, 30.0, 10.0, 3.0)
CONTROL_SPACING_MM = 8.0
RIM_TOLERANCE_MM = 1.5  # a chain point over a hole rim (the mouth opening) still counts this close
CONTROL_RANGE = (6, 24)
N_SURFACE_SAMPLES = 900
# after a shape-prior fit the warp starts close: fewer, tighter rounds
PRIOR_GATES_MM = (5.0, 4.0, 3.0)
PRIOR_SMOOTHING = (30.0, 10.0, 3.0)
PRIOR_COMPONENTS = 60
PRIOR_FORMAT = "omote-assist-prior"


@dataclass(frozen=True, eq=False)
class ShapePrior:
    """What assisted placement needs of a face database: its PCA model and starting coefficients.

    model : a ShapeModel in the template's topology (template frame, mm).
    starts : (j, k) float, starting coefficients for the fit (each posture's mean coefficients).
    source : a short description (database folder, subjects, postures) for reports.
    """

    model: ShapeModel
    starts: np.ndarray
    source: str = ""

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        np.savez(path, format=np.array(PRIOR_FORMAT), mean=self.model.mean, components=self.model.components,
                 variances=self.model.variances, total_variance=np.array(self.model.total_variance),
                 n_samples=np.array(self.model.n_samples), starts=self.starts, source=np.array(self.source))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "ShapePrior":
        from core.npzfile import read_npz

        archive = read_npz(path, "prior file", ModelError)
        try:
            if str(archive["format"]) != PRIOR_FORMAT:
                raise ModelError(f"{path}: not an Omote assisted-placement prior")
            model = ShapeModel(archive["mean"], archive["components"], archive["variances"],
                               float(archive["total_variance"]), int(archive["n_samples"]))
            return cls(model, np.array(archive["starts"]), str(archive["source"]))
        except (ValueError, KeyError, TypeError) as error:
            raise ModelError(f"{path}: unreadable prior file ({type(error).__name__}: {error})") from None


def shape_prior_job(database, n_components: int = PRIOR_COMPONENTS, exclude_subjects=(),
                    source: str = "") -> Generator[Progress, None, ShapePrior]:
    """Build a :class:`ShapePrior` from a FaceDatabase (all its postures), yielding progress.

    The PCA is exact (the SVD through the M x M Gram matrix, as :class:`core.pca.ShapeSet`), computed in column
    blocks so the generator yields often. exclude_subjects : subject ids left out of the model (held-out tests).
    n_components : clamped to the number of shapes - 1.
    """
    excluded = set(exclude_subjects)
    rows = np.array([i for i, s in enumerate(database.subjects) if s not in excluded], dtype=np.int64)
    if len(rows) < 3:
        raise ModelError(f"a shape prior needs at least 3 shapes, got {len(rows)}")
    shapes = database.shapes
    m, n_columns = len(rows), database.n_vertices * 3
    block = max(1, 120_000_000 // (8 * m))  # about 120 MB of float64 per block
    mean = np.zeros(n_columns)
    gram = np.zeros((m, m))
    flat_rows = lambda start, stop: np.asarray(  # noqa: E731
        shapes.reshape(len(shapes), -1)[rows, start:stop], dtype=np.float64)
    for start in range(0, n_columns, block):
        x = flat_rows(start, start + block)
        mean[start:start + block] = x.mean(axis=0)
        x -= mean[start:start + block]
        gram += x @ x.T
        yield Progress(0.8 * min(1.0, (start + block) / n_columns), "shape prior: covariance")
    eigenvalues, eigenvectors = np.linalg.eigh((gram + gram.T) / 2)
    order = np.argsort(eigenvalues)[::-1]
    eigenvalues, eigenvectors = eigenvalues[order], eigenvectors[:, order]
    k = int(min(n_components, m - 1, np.count_nonzero(eigenvalues > eigenvalues[0] * 1e-12)))
    eigenvalues, eigenvectors = eigenvalues[:k], eigenvectors[:, :k]
    weights = eigenvectors / np.sqrt(eigenvalues)
    components = np.zeros((k, n_columns))
    for start in range(0, n_columns, block):
        x = flat_rows(start, start + block) - mean[start:start + block]
        components[:, start:start + block] = weights.T @ x
        yield Progress(0.8 + 0.2 * min(1.0, (start + block) / n_columns), "shape prior: components")
    coefficients = eigenvectors * np.sqrt(eigenvalues)  # (m, k): every training shape's coefficients
    postures = np.array(database.postures)[rows]
    starts = np.array([coefficients[postures == p].mean(axis=0) for p in dict.fromkeys(postures)])
    model = ShapeModel(mean, components, eigenvalues / (m - 1), float(np.trace(gram)) / (m - 1), m)
    return ShapePrior(model, starts, source or f"{len(set(database.subjects[i] for i in rows))} subjects x "
                                               f"{len(starts)} postures, {k} components")


def shape_prior_from_database(database, n_components: int = PRIOR_COMPONENTS, exclude_subjects=()) -> ShapePrior:
    """:func:`shape_prior_job` run to the end."""
    from core.progress import run

    return run(shape_prior_job(database, n_components, exclude_subjects))


def default_prior_path() -> Path:
    from core.resources import cache_dir
    from core.synth.generate import DEFAULT_DATABASE

    return cache_dir() / "models" / f"assist-prior-{DEFAULT_DATABASE}-k{PRIOR_COMPONENTS}.npz"


def default_shape_prior_job(template: Template) -> Generator[Progress, None, ShapePrior | None]:
    """The demo database's prior for the default template, or None (another template, or the demo database is
    not in the user cache: it is never generated here). Built once (about 20 s) and cached beside it."""
    from core.database import FaceDatabase
    from core.synth.generate import default_database_path

    if template.name != "default":
        return None
    path = default_prior_path()
    folder = default_database_path()
    if not (folder / "database.json").is_file():
        return None
    import time

    made = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime((folder / "shapes.npy").stat().st_mtime))
    stamp = f"{folder} (generated {made})"  # names the prior for people, and tells a regenerated database
    if path.is_file():
        try:
            prior = ShapePrior.load(path)
            if prior.source.endswith(stamp) and prior.model.n_vertices == template.n_vertices:
                return prior
        except ModelError:
            pass
    database = FaceDatabase.load(folder)
    if database.n_vertices != template.n_vertices:
        return None
    prior = yield from shape_prior_job(database)
    prior = ShapePrior(prior.model, prior.starts, f"demo database {stamp}")
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(path.stem + ".partial.npz")
    prior.save(staging)
    staging.replace(path)
    return prior


def resolve_shape_prior_job(model, template: Template, error: type[Exception] = AnnotationError,
                            name: str | None = None) -> Generator[Progress, None, tuple[ShapePrior | None, str]]:
    """The shape prior a caller asked for, checked against `template`, and what reports call it (generator;
    returns (ShapePrior or None, used)). Every way of asking for a prior -- ``--model`` of the command line and the
    batch, the Fit panel's choice, ``model=`` of fit_job and propose_annotation -- is resolved here.

    model : None (no prior), "auto" (the demo database's cached prior, for the default template and only when the
        demo database is already in the user cache; otherwise None), a database folder (a Path: loaded, its prior
        built and named ``database <folder>``), a FaceDatabase in the template's topology (its prior is built from
        all its subjects: hold a measured subject out of it), a ShapePrior, or a :class:`core.pca.ShapeModel` (its
        mean is the only start).
    error : the OmoteError subclass raised for a bad `model` (annotation and fitting each raise their own).
    name : how a database is named in reports: a folder as the user wrote it (default: the Path), or an open
        database's name (its prior's source becomes ``database <name>: <its summary>``).
    used : the prior's source, or why there is none ("none", "none (no cached demo database for this template)").
    """
    from core.database import FaceDatabase

    kinds = "'auto', None, a ShapePrior, ShapeModel or FaceDatabase"

    def check_topology(what: str, n_vertices: int) -> None:
        if n_vertices != template.n_vertices:
            raise error(f"{what} has {n_vertices} vertices but template {template.name!r} has "
                        f"{template.n_vertices}: it is not in the template's topology")

    if model is None:
        return None, "none"
    if isinstance(model, str):
        if model != "auto":
            raise error(f"model must be {kinds}; got {model!r}")
        prior = yield from default_shape_prior_job(template)
        return prior, (prior.source if prior is not None else "none (no cached demo database for this template)")
    if isinstance(model, os.PathLike):
        folder = str(model) if name is None else name
        database = FaceDatabase.load(model)
        check_topology(folder, database.n_vertices)
        prior = yield from shape_prior_job(database, source=f"database {folder}")
        return prior, prior.source
    if isinstance(model, FaceDatabase):
        check_topology("the database", model.n_vertices)
        prior = yield from shape_prior_job(model)
        if name is not None:
            prior = ShapePrior(prior.model, prior.starts, f"database {name}: {prior.source}")
        return prior, prior.source
    if isinstance(model, ShapeModel):
        model = ShapePrior(model, np.zeros((0, model.n_components)), "a shape model")
    if not isinstance(model, ShapePrior):
        raise error(f"model must be {kinds}; got {type(model)}")
    check_topology("the shape model", model.model.n_vertices)
    return model, model.source or "a shape model"


def shape_prior_from_option(option: str, template: Template, error: type[Exception] = AnnotationError):
    """A command line's ``--model none|auto|DB`` resolved by :func:`resolve_shape_prior_job` (generator; returns
    (prior or None, used)); a database folder is named as written."""
    model = None if option == "none" else "auto" if option == "auto" else Path(option)
    return (yield from resolve_shape_prior_job(model, template, error, name=option))


def _sample_vertices(template: Template, count: int, seed: int = 0) -> np.ndarray:
    face = template.region("face")
    line_vertices = np.unique(np.concatenate([line.vertex_array() for line in template.feature_lines.values()]))
    rng = np.random.default_rng(seed)
    # an even spread: farthest-point subsampling of the face region, seeded
    points = template.vertices[face]
    chosen = [int(rng.integers(len(face)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(min(count, len(face)) - 1):
        k = int(np.argmax(distance))
        chosen.append(k)
        distance = np.minimum(distance, np.linalg.norm(points - points[k], axis=1))
    return np.unique(np.concatenate([face[chosen], line_vertices]))


class _FacePart:
    """The scan's connected pieces that hold the given landmarks (the face's range sheets), without the neck,
    hair cap and stray islands of a raw scan: closest points on them, with triangle ids of the whole scan."""

    def __init__(self, surface, landmark_faces) -> None:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        from core.alignment import SurfaceIndex

        mesh = surface.mesh
        faces = mesh.faces
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
        graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(mesh.n_vertices,) * 2)
        _, labels = connected_components(graph, directed=False)
        face_labels = labels[faces[:, 0]]
        keep = np.isin(face_labels, face_labels[np.asarray(landmark_faces, dtype=np.int64)])
        self.surface = surface
        self.mesh = mesh
        if keep.all():
            self.index, self.face_ids, self.local_rim = surface.index, np.arange(len(faces)), surface.rim
        else:
            self.face_ids = np.flatnonzero(keep)
            self.index = SurfaceIndex(Mesh(mesh.vertices, faces[keep]))
            self.local_rim = surface.rim[keep]

    def project(self, points: np.ndarray):
        positions, faces, bary, distances = self.index.query(points)
        faces = self.face_ids[faces]
        return positions, faces, bary, distances, self.surface.rim[faces]

    def snap(self, position) -> SurfacePoint:
        _, faces, bary, _, _ = self.project(np.asarray(position, dtype=np.float64).reshape(1, 3))
        bary = np.clip(bary[0], 0.0, None)
        return SurfacePoint.on(self.mesh, int(faces[0]), bary / bary.sum())


def propose_annotation(scan: Mesh, template: Template, landmarks: dict[str, np.ndarray],
                       base: Annotation | None = None, model=None) -> Generator[Progress, None, Annotation]:
    """Propose every line and landmark of `template` on `scan` from landmark positions (scan coordinates).

    scan : the scan mesh (any unit and pose). landmarks : name -> (3,) position; must hold the five primary
    landmarks. base : an annotation to fill (its lines are replaced); default an empty one.
    model : the shape prior (see the module docstring): None (the default: no prior), "auto" (the cached demo
        prior for the default template, else none), a :class:`ShapePrior`, a :class:`~core.pca.ShapeModel` (mean start only) or
        a FaceDatabase in the template's topology (its prior is built, ~0.1 s per shape).
    """
    missing = [n for n in PRIMARY_LANDMARKS if n not in landmarks]
    if missing:
        raise AnnotationError(f"assisted placement needs the five landmarks {', '.join(PRIMARY_LANDMARKS)}; "
                              f"missing: {', '.join(missing)}")
    unknown = [n for n in landmarks if n not in template.landmarks]
    if unknown:
        raise AnnotationError(f"{', '.join(unknown)}: not landmarks of template {template.name!r}")
    yield Progress(0.02, "aligning the template to the landmarks")
    surface = surface_of(scan)
    names = [n for n in template.landmarks if n in landmarks]
    given = {n: surface.snap(landmarks[n]) for n in names}
    target = np.array([given[n].position for n in names])
    source = template.vertices[[template.landmarks[n] for n in names]]
    scale, rotation, translation = similarity_transform(source, target)
    if scale <= 0:
        raise AnnotationError("the landmarks do not fit the template (degenerate similarity)")

    def to_template(points):  # scan coordinates -> template frame mm
        return ((np.asarray(points) - translation) @ rotation) / scale

    def to_scan(points):
        return apply_similarity(points, scale, rotation, translation)

    scan_normals = surface.face_normals @ rotation  # rotated into the template frame
    surface = _FacePart(surface, [given[n].face for n in names])
    prior, _ = yield from resolve_shape_prior_job(model, template)
    start_vertices = template.vertices
    gates, smoothings = GATES_MM, SMOOTHING
    if prior is not None:
        yield Progress(0.05, "fitting the shape prior")
        fit = fit_shape_model(prior.model, surface.index, {n: given[n].position for n in names}, template,
                              rim=surface.local_rim, starts=prior.starts if len(prior.starts) else None)
        start_vertices = to_template(fit.vertices)
        gates, smoothings = PRIOR_GATES_MM, PRIOR_SMOOTHING
    template_normals = Mesh(start_vertices, template.faces).vertex_normals()
    samples = _sample_vertices(template, N_SURFACE_SAMPLES)
    landmark_source = start_vertices[[template.landmarks[n] for n in names]]
    landmark_target = to_template(target)
    base_points = start_vertices[samples]
    warp = None
    orientation = None
    for iteration, (gate, smoothing) in enumerate(zip(gates, smoothings)):
        yield Progress(0.3 + 0.5 * iteration / len(gates), f"warping the template ({iteration + 1}/{len(gates)})")
        current = base_points if warp is None else warp(base_points)
        positions, faces, _, distances, rim = surface.project(to_scan(current))
        found = to_template(positions)
        distances = distances / scale
        agreement = np.einsum("ij,ij->i", scan_normals[faces], template_normals[samples])
        if orientation is None:  # scans may be wound either way
            near = distances < gate
            orientation = 1.0 if (not near.any() or np.median(agreement[near]) >= 0) else -1.0
        agreement = orientation * agreement
        keep = (distances < gate) & ~rim & (agreement > 0.5)
        if keep.sum() < 10:
            continue
        residual = distances[keep]
        sigma = gate / 2.0
        weight = sigma ** 2 / (sigma ** 2 + residual ** 2)
        warp = ThinPlateWarp(
            np.concatenate([landmark_source, base_points[keep]]),
            np.concatenate([landmark_target, found[keep]]),
            smoothing=np.concatenate([np.zeros(len(landmark_source)), smoothing / np.maximum(weight, 1e-3)]),
        )
    yield Progress(0.85, "projecting the feature lines")
    annotation = base if base is not None else Annotation.for_scan(scan, template)
    if warp is None:
        warp = lambda points: np.asarray(points, dtype=np.float64)  # noqa: E731 - identity after the similarity
    for name, line in template.feature_lines.items():
        chain = warp(start_vertices[line.vertex_array()])
        annotation = annotation.with_line(FeatureLineAnnotation(
            name, tuple(_control_points(surface, to_scan, chain, line.closed, scale)), line.closed))
    for name, vertex in template.landmarks.items():
        if name in given:
            annotation = annotation.with_landmark(name, given[name])
        else:
            annotation = annotation.with_landmark(name, surface.snap(to_scan(warp(start_vertices[[vertex]]))[0]))
    yield Progress(1.0, "proposal ready")
    return annotation


# An open line's end that the warp puts off the scan, but within this distance of it, is placed on the scan all the
# same (its projection): dropped, the line would end short and the fit stretch the whole chain over the rest (seed
# 216's jaw, 2.6 mm off the scan's edge: its lower face slid 10-30 mm). Farther, the scan is cut short of it (the
# real scan fran_cut: the jaw's ends 22-34 mm beyond its edge) and the line is annotated as far as the scan goes.
LINE_END_MM = 6.0


def _control_points(surface, to_scan, chain: np.ndarray, closed: bool, scale: float) -> list[SurfacePoint]:
    """Control points along a warped chain (template frame mm): evenly by arc length, skipping hole positions."""
    path = np.concatenate([chain, chain[:1]]) if closed else chain
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    length = arc[-1]
    count = int(np.clip(round(length / CONTROL_SPACING_MM), *CONTROL_RANGE))
    positions, faces, bary, distances, rim = surface.project(to_scan(chain))
    good = ~(rim & (distances / scale > RIM_TOLERANCE_MM)) & (distances / scale < 3.0)
    targets = np.arange(count) * length / count if closed else np.linspace(0.0, length, count)
    vertex_arc = arc[:-1] if closed else arc
    spacing = length / count
    chosen: list[int] = []
    for index, target in enumerate(targets):
        gap = np.abs(vertex_arc - target)
        if closed:
            gap = np.minimum(gap, length - gap)
        candidates = np.flatnonzero(good & (gap < spacing / 2))
        if len(candidates) == 0 and not closed and index in (0, count - 1):
            nearest = int(np.argmin(gap))  # an open line's end just off the scan: its projection (see LINE_END_MM)
            if distances[nearest] / scale < LINE_END_MM:
                candidates = np.array([nearest])
        if len(candidates) == 0:
            continue
        k = int(candidates[np.argmin(gap[candidates])])
        if k not in chosen:
            chosen.append(k)
    if len(chosen) < 2:  # everything over a hole: use the projections anyway
        chosen = sorted({int(round(x)) for x in np.linspace(0, len(chain) - 1, count)})
    return [SurfacePoint.on(surface.mesh, int(faces[k]), np.clip(bary[k], 0, None) / np.clip(bary[k], 0, None).sum())
            for k in chosen]


# what a detection gives the proposal: landmarks held exactly by the warp, and lines taken from the detected contours.
# Measured on simulated raw scans (MediaPipe on shaded renders, frontal view): the eye corners, nose tip, glabella,
# and lip midpoints come within ~1-5 mm; the chin (MediaPipe's lowest outline point, 16 mm from the template's chin),
# the alae and the subnasale are left to the warp.
DETECTED_CONSTRAINTS = PRIMARY_LANDMARKS + ("eye_inner_left", "eye_inner_right", "glabella", "upper_lip_mid",
                                            "lower_lip_mid")
DETECTED_LINES = ("eye_left", "eye_right", "mouth", "upper_lip", "lower_lip")
DETECTED_CONFIDENCE = {
    "lower_lip_mid": 0.45, "mouth_corner_left": 0.64, "mouth_corner_right": 0.64, "subnasale": 0.64,
    "upper_lip_mid": 0.76, "brow_left": 0.6, "brow_right": 0.6, "jaw": 0.5, "lower_lip": 0.61, "mouth": 0.9,
    "upper_lip": 0.56,
}
"""How far the fit trusts each name of an unreviewed detection's proposal (:attr:`Annotation.confidence`; names
absent: 1). ``min(1, 2 mm / median error)`` of :func:`propose_from_detection_job`'s output against the truth, on 20
simulated raw scans of held-out subjects over the nine postures (seeds 301-320, none used by the tests or the
zero-click figures), a left / right pair sharing one value: ``python benchmarks/detection_confidence.py``. Median
errors (the detection with its mirrored frontal run, the mouth cavity, the eye holes reaching past MediaPipe's
corners and no grazing side-view points): the lips' midpoints, corners and lines 2.2-4.4 mm, the jaw line 4.0, the
brows 3.3-3.5, subnasale 3.1; glabella, the eye corners, alar, chin, nose tip and the eye, midline, nose-base and
nose-bridge lines 0.4-2.0 mm (eye corners 0.7-1.2 and glabella 1.8 were 2.3 and 2.5 before). Not re-measured
since the mouth's corners come from the scan's relief (:attr:`core.landmarks.Detection.relief`): the script now
gives the corners 0.6-0.7 mm (confidence 1), the inner lip line 1.5 mm (1), the outer lips' 2.9-3.2 (0.63-0.68);
with that table the zero-click fits of seeds 201-220 were unchanged (2.59 mm) and six ICT faces' worse (2.19 ->
2.26 mm, flips 65 -> 79): on ICT the relief's corners are no better than MediaPipe's. A name a person places
or edits is trusted fully. (The mean offset per name is measured too, but not corrected for: moved back by it, the
zero-click fits of simulated scans improved, 5.9 -> 5.1 mm, but the real scan fran_cut's fit got worse, 0.12 -> 0.31 mm from
its skin with 7 flipped triangles, and so did ICT-FaceKit faces' key landmarks, by 0.5 mm: it is the simulated
scans' offset, not MediaPipe's.)"""


def propose_from_detection_job(scan: Mesh, template: Template, detection, given: dict | None = None,
                               model=None) -> Generator[Progress, None, Annotation]:
    """Propose every line and landmark of `template` on `scan` from a :class:`core.landmarks.Detection`.

    The detected landmarks of :data:`DETECTED_CONSTRAINTS`, with `given` positions (scan coordinates) replacing
    them as hard constraints, drive :func:`propose_annotation`; the lines of :data:`DETECTED_LINES` are then the
    detected contours themselves, projected onto the scan (a closed mouth's inner lip loop runs along the line where
    the lips meet, both halves on it). A landmark or line with a point MediaPipe put inside an opening the scan's
    geometry shows (:meth:`core.landmarks.Detection.misplaced`: the lower lip read over an open mouth's cavity) is
    left to the warp. The annotation's ``closed_openings`` are the detection's, and its
    ``confidence`` :data:`DETECTED_CONFIDENCE` for every name but the `given` ones.
    """
    given = dict(given or {})
    detected = detection.landmarks()
    curves = detection.lines()
    yield Progress(0.0, "matching the scan's openings to the detected eyes and mouth")
    misplaced = detection.misplaced()  # lips MediaPipe read over an open mouth's cavity: left to the warp
    for name, (loop, corners) in scan_openings(scan, detection).items():
        curves[name] = loop
        detected.update(corners)
        misplaced -= set(corners)
        if name == "mouth":
            curves.update(lips_to_corners(curves, corners))
    detected["nose_tip"] = nose_tip_on_scan(scan, detection)
    landmarks = {n: p for n, p in detected.items()
                 if n in DETECTED_CONSTRAINTS and n in template.landmarks and n not in misplaced}
    landmarks.update(given)
    annotation = yield from propose_annotation(scan, template, landmarks, model=model)
    surface = surface_of(scan)
    for name in DETECTED_LINES:
        if name not in template.feature_lines or name in misplaced:
            continue
        curve = curves[name]
        if name in detection.closed and name == "mouth":
            curve = _closed_loop(curve)
        annotation = annotation.with_line(FeatureLineAnnotation(
            name, tuple(surface.snap_many(curve)), template.feature_lines[name].closed))
    for name in given:
        annotation = annotation.with_landmark(name, surface.snap(given[name]))
    for name in detection.closed:
        annotation = annotation.with_closed(name)
    return annotation.with_confidence({name: value for name, value in DETECTED_CONFIDENCE.items()
                                       if name not in given and (name in annotation.landmarks
                                                                 or name in annotation.lines)})


# the outer lip lines, each from the right mouth corner to the left one (MediaPipe's contours and the template's
# chains alike): where the mouth's corners come from the scan's opening, so do the lines' ends (seed 220, a wide-open
# mouth: the corners from the cavity's rim and the lines ending at MediaPipe's corners folded 8 triangles there)
LIP_LINES = ("upper_lip", "lower_lip")
CORNER_REACH = 0.3  # of the detected contour's width: how far past its corners along x a matching rim may run
OPENING_CORNERS = {"eye_left": ("eye_inner_left", "eye_outer_left"), "eye_right": ("eye_outer_right", "eye_inner_right"),
                   "mouth": ("mouth_corner_right", "mouth_corner_left")}
"""Each opening's corner landmarks, at its extremes along the face's x (to the subject's left): (lower x, higher x)."""


def lips_to_corners(curves: dict, corners: dict) -> dict:
    """The outer lip lines of `curves` (:data:`LIP_LINES`, right corner to left) with their ends moved to the mouth's
    `corners` (``mouth_corner_right`` / ``_left``): the template's lip chains and its mouth loop share the corner
    vertices, so an annotation whose corners and lip ends differ pulls one vertex two ways."""
    return {lip: np.concatenate([corners["mouth_corner_right"][None], curves[lip][1:-1],
                                 corners["mouth_corner_left"][None]]) for lip in LIP_LINES if lip in curves}


def scan_openings(scan: Mesh, detection) -> dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]:
    """The scan's own openings that match the detected eyes and mouth: name -> (ordered boundary loop (k, 3),
    corner landmarks).

    A range scan often has a hole where the eye or the open mouth is (and the template's eye and inner-lip lines
    are exactly its hole rims). A boundary loop of the scan matches an opening when its centre lies within half the
    detected contour's width of the contour's centre, its width along the face's x is 0.6-1.6 times the contour's,
    the detected contour lies on average within a fifth of that width of it and no part of the loop lies farther
    than that from the contour or from its continuation past its corners along x, :data:`CORNER_REACH` of its width
    (a rim that runs off into a scan's dropout is another hole; one that runs on past MediaPipe's eye corners, which
    lie short of the lids' on shaded renders, is the eye: 20 held-out simulated scans' eye corners 1.70 -> 1.52 mm,
    6 ICT faces' 2.85 -> 2.79). The matched loop (ordered around its centre in the face's plane) replaces the
    detected contour, its extremes along x the corners: the scan's edge is where the opening is, a detector's points
    are an estimate of it; where the detection found the mouth's corners in the scan's relief
    (:attr:`core.landmarks.Detection.relief`, the ends of the lips' fissure, which runs on closed past the
    opening), the mouth's rim ends there instead. An opening no boundary loop
    matches but whose rim the detection saw in the scan's depth (:attr:`core.landmarks.Detection.openings`: an open
    mouth whose cavity is surface, or whose hole runs into the scan's outer edge) is that rim. Closed openings are
    left alone.
    """
    from scipy.spatial import cKDTree

    from core.landmarks import around_centre
    from core.meshstats import boundary_loop_labels, edge_face_counts

    edges, counts = edge_face_counts(scan.faces, scan.n_vertices)
    boundary = edges[counts == 1]
    n_loops, labels = boundary_loop_labels(boundary, scan.n_vertices)
    loops = []
    for label in range(n_loops):
        members = np.unique(boundary[labels == label])
        if len(members) >= 8:
            loops.append(scan.vertices[members])
    x_axis = detection.frame[0]
    found = {}
    for name, contour in detection.lines().items():
        if name not in OPENING_CORNERS or name in detection.closed:
            continue
        width = float(np.ptp(contour @ x_axis))
        centre = contour.mean(axis=0)
        corners = contour[[np.argmin(contour @ x_axis), np.argmax(contour @ x_axis)]]
        best, best_gap = None, np.inf
        for points in loops:
            loop_width = float(np.ptp(points @ x_axis))
            if np.linalg.norm(points.mean(axis=0) - centre) > 0.5 * width or not 0.6 < loop_width / width < 1.6:
                continue
            gap = float(cKDTree(points).query(contour)[0].mean())
            dense = np.concatenate([np.linspace(a, b, 8) for a, b in zip(contour, np.roll(contour, -1, axis=0))]
                                   + [np.linspace(end, end + side * CORNER_REACH * width * x_axis, 16)
                                      for end, side in zip(corners, (-1.0, 1.0))])
            stray = float(np.percentile(cKDTree(dense).query(points)[0], 98))  # no part of the loop far off it
            if gap < 0.2 * width and stray < 0.2 * width and gap < best_gap:
                near = cKDTree(dense).query(points)[0] < 0.1 * width  # the rim itself, not a stray vertex by it
                best, best_gap = points[near], gap
        if best is None:
            best = detection.openings.get(name)  # the opening's rim seen in the frontal view's depth, if any
        if best is None:
            continue
        ordered = around_centre(best, detection.frame)
        low, high = OPENING_CORNERS[name]
        ends = (int(np.argmin(ordered @ x_axis)), int(np.argmax(ordered @ x_axis)))
        if low in detection.relief and high in detection.relief:  # the fissure's ends: the rim runs on to them
            ordered = ordered.copy()
            ordered[list(ends)] = detection.relief[low], detection.relief[high]
        found[name] = (ordered, {low: ordered[ends[0]], high: ordered[ends[1]]})
    return found


NOSE_SEARCH = 0.15  # of the eye span: the radius around the detected nose tip searched for the pronasale
NOSE_TOP = 25  # scan vertices averaged at the top (a spike is a few vertices)


def nose_tip_on_scan(scan: Mesh, detection) -> np.ndarray:
    """The pronasale: the scan's most protruding point (along the face's z) near the detected nose tip.

    MediaPipe's point 4 lies within a few mm of the tip; the tip itself is a geometric fact of the surface. The
    median of the :data:`NOSE_TOP` highest vertices within :data:`NOSE_SEARCH` eye spans of the detection, so a
    spike or a noisy vertex does not win.
    """
    detected = detection.landmarks()["nose_tip"]
    radius = NOSE_SEARCH * detection.eye_span
    near = scan.vertices[np.linalg.norm(scan.vertices - detected, axis=1) < radius]
    if len(near) < 2 * NOSE_TOP:
        return detected
    heights = (near - detected) @ detection.frame[2]
    top = near[np.argsort(heights)[-NOSE_TOP:]]
    return surface_of(scan).snap(np.median(top, axis=0)).position


def _closed_loop(loop: np.ndarray) -> np.ndarray:
    """A lip (or lid) loop from corner to corner over the top and back underneath, with both halves moved onto the
    line where they meet (their mean): the contour of a closed opening."""
    half = (len(loop) + 2) // 2  # corner, upper points..., corner; then the lower points in reverse
    upper = loop[:half]
    lower = np.concatenate([loop[:1], loop[half:][::-1], loop[half - 1:half]])
    if len(lower) != len(upper):
        return loop
    seam = (upper + lower) / 2.0
    return np.concatenate([seam, seam[1:-1][::-1]])


def propose(scan: Mesh, template: Template, landmarks: dict[str, np.ndarray],
            base: Annotation | None = None, model=None) -> Annotation:
    """:func:`propose_annotation` run to the end."""
    from core.progress import run

    return run(propose_annotation(scan, template, landmarks, base, model))


# -- omote annotate (registered in core.cli.COMMANDS) ---------------------------------------------------------------


def add_annotate_command(subparsers) -> None:
    from pathlib import Path

    p = subparsers.add_parser("annotate", help="propose every feature line and landmark of a scan: detected "
                                               "automatically, or from given landmarks")
    p.add_argument("scan", type=Path, help="scan mesh file (any pose and unit)")
    p.add_argument("--landmarks", type=Path,
                   help='JSON {"landmarks": {name: [x, y, z], ...}} in the scan\'s coordinates (a simulated scan\'s '
                        "truth file, or `omote landmarks` output, is one): hard constraints; the detection fills in "
                        "the rest. Default: none (zero clicks: everything from the detection)")
    p.add_argument("--no-detect", action="store_true",
                   help="do not detect: propose from --landmarks alone (it must hold "
                        + ", ".join(PRIMARY_LANDMARKS) + ")")
    p.add_argument("--out", type=Path, required=True, help="annotation JSON to write (Omote format)")
    p.add_argument("--template", default="default", help="template name or folder (default: default)")
    p.add_argument("--model", default="none", metavar="DB",
                   help="shape prior: 'none' (default, as for `omote fit`), a database folder in the template's "
                        "topology, or 'auto' (the demo database's prior for the default template, if the demo "
                        "database is cached)")
    p.set_defaults(handler=_annotate_command)


def _annotate_command(args) -> int:
    import json
    import sys

    from core.annotation import read_landmarks_json, save_annotation
    from core.cli import _run_job
    from core.io import guess_unit, read_mesh
    from core.template import load_template

    template = load_template(args.template)
    if args.no_detect and args.landmarks is None:
        raise AnnotationError("--no-detect needs --landmarks (the five landmarks at least)")
    scan = read_mesh(args.scan)
    scan_unit = guess_unit(scan).unit  # the unit the scan file records (Omote writes it), else its size's
    landmarks = read_landmarks_json(args.landmarks, scan_unit) if args.landmarks is not None else {}
    unknown = [n for n in landmarks if n not in template.landmarks]
    if unknown:
        raise AnnotationError(f"{args.landmarks}: {', '.join(unknown)}: not landmarks of template {template.name!r}")
    missing = [n for n in PRIMARY_LANDMARKS if n not in landmarks]
    if args.no_detect and missing:
        raise AnnotationError(f"{args.landmarks}: missing the landmarks {', '.join(missing)}")
    if scan.is_point_cloud:
        raise AnnotationError(f"{args.scan}: a point cloud; annotation needs a surface")
    if landmarks:
        from core.meshstats import points_off_surface

        off = points_off_surface(scan, landmarks, scan_unit)
        if off:
            raise AnnotationError(f"{args.landmarks}: the landmarks do not belong on {args.scan}: {off}")
    prior, used = _run_job(shape_prior_from_option(args.model, template))  # named in the summary on stdout
    detection, unit_note = None, None
    if not args.no_detect:
        from core.landmarks import check_unit, detect_landmarks_job

        detection = _run_job(detect_landmarks_job(scan))
        unit_note = check_unit(detection, guess_unit(scan).unit)
        if unit_note:
            print(f"omote: warning: {unit_note}", file=sys.stderr)
        annotation = _run_job(propose_from_detection_job(scan, template, detection, landmarks, model=prior))
    else:
        annotation = _run_job(propose_annotation(scan, template, landmarks, model=prior))
    import dataclasses

    annotation = dataclasses.replace(annotation, scan_id=None, scan_path=str(args.scan))
    save_annotation(args.out, annotation)
    summary = {"out": str(args.out), "lines": {n: len(l) for n, l in annotation.lines.items()},
               "landmarks": len(annotation.landmarks), "ready_to_fit": annotation.ready_to_fit(template),
               "shape_prior": used, "detected": detection is not None}
    if detection is not None:
        summary.update(unit_from_face=detection.unit, unit_from_size=guess_unit(scan).unit,
                       closed_openings=list(detection.closed), mouth_corners_from=detection.mouth_corners_from)
        if unit_note:
            summary["unit_note"] = unit_note
    print(json.dumps(summary))
    return 0
