"""Fitting the generic mesh (the template) to an annotated raw scan (Kuratate's pipeline, step 2).

Stages of :func:`fit_job` (each timed in :attr:`FitResult.timings`):

1. ``align`` -- the scan is brought into the template's frame in millimetres. A similarity (Umeyama, over the
   annotated landmarks) gives the rotation and the scale; the scale is snapped to the scan's unit (mm, cm or m,
   the nearest on a log scale, unless the caller gives the unit), so the fit keeps the subject's real size. The
   remaining size ratio (subject / template) scales the template's starting shape. Scan pieces that carry no
   annotation (neck, hair, stray islands of a raw scan) are ignored (``FitOptions.annotated_pieces_only``).
2. ``warp`` -- a thin-plate warp through the landmarks (:class:`core.alignment.ThinPlateWarp`), then a smooth
   deformation of the template's node graph (stage 3's affines and stiffness, no data term) that puts every
   vertex of every annotated line's chain at its place on the annotated curve (:func:`line_correspondence`: arc
   length, split at the annotated landmarks that lie on the line, e.g. the mouth corners and lip midpoints on the
   lips, so an unevenly stretched lip keeps them where they were annotated; a loop's start and both directions
   are tried). The lines are not put into the thin-plate warp itself: an ambient-space warp cannot separate the
   lips (nearly coincident on the closed-mouth template) to follow an open mouth, the graph (split by the
   openings) can.
3. ``nicp`` -- optimal-step non-rigid ICP (Amberg, Romdhani, Vetter 2007) with a decreasing stiffness schedule.
   Unknowns are 4x3 affine transforms X, one per *node* of a deformation graph over the template (geodesic
   Voronoi cells of a ~``node_spacing_mm`` sampling of its vertices; each template vertex blends the affines of
   its own node and that node's neighbours). Cost ``alpha^2 ||(M (x) G) X||^2 + ||W (D X - U)||^2 +
   beta^2 ||D_L X - U_L||^2`` with M the node graph's edge-node incidence, G = diag(1, 1, 1, gamma), D the
   blended rows ``w_ij [v_i^T 1]`` of every template vertex, U the closest scan points, W the weights with
   rejections (distance, normal angle > ``max_normal_angle_deg``, closest point on the scan's boundary, and the
   rims of the open eye and mouth holes, which follow their feature lines instead so the openings stay open), and
   D_L / U_L the
   landmarks and feature-line vertices with their stage-2 targets (weights ``landmark_weight`` and
   ``line_weight``, against 1 per scan point). The scan's normals are first oriented like the
   template's (scans come wound either way). Why nodes: the
   per-vertex system (4 x 13,160 unknowns) takes 1.5 s per SuperLU factorisation on this machine (there is no
   sparse Cholesky), the node system (about 4 x 2,000) about 0.05 s; the stiffness and incidence matrices are
   built once and only W, U and alpha change between iterations.
4. ``refine`` -- per-vertex detail: a membrane-regularised displacement of every template vertex toward its
   closest scan point, with the same landmark and line targets (one n x n system for x, y and z together), twice.
5. ``project`` -- template vertices with a valid, close closest point (exact, VTK cell locator) are put on the
   scan surface; the scan's texture coordinates at those points carry over to the fit (``FitResult.uv``). The
   rims of the openings are not projected (a closed opening's two rims stay together). Folds this leaves in the
   face region on a coarse or noisy scan (thin slivers beside a nostril, lips crossing at a mouth corner) are
   undone (:func:`_untangle`: around each flipped or collapsed triangle the vertices take the template's own
   Laplacian coordinates, first with the landmarks and rims fixed, then with them free and closed openings held
   shut) and put back on the scan wherever that folds or collapses nothing (:func:`_reproject`). fran_cut
   zero-click: 15 flipped triangles -> 0 (132 before any relaxation); 9 held-out simulated raw scans: 8 of 9 with
   none.
6. ``report`` -- :func:`fit_report`: the QA of :mod:`core.fit_quality` (distances both ways over the skin the fit
   covers, the scan points left out and why, folded / collapsed / stretched triangles, the openings' gaps, the
   verdict ``pass`` / ``check`` / ``fail`` with its reasons), per-line and per-landmark errors. A fit whose
   unreviewed, detected face outline (:data:`core.template.OUTLINE_LINE`) folds the face around it is redone
   without that line (``FitOptions.outline_max_folds``; ``report["lines_set_aside"]`` says so).

Closed openings (``FitOptions.closed_openings``, from ``Annotation.closed_openings``: a scan with closed lips or
eyelids). The template has holes at the eyes and the mouth; for each opening marked closed its two rims are split
at the corners (the loop's extreme x) and every rim vertex is tied to the point of the other rim at the same
arc-length fraction (:meth:`core.fit_quality.OpeningRims.pairs`): rows ``v_i - (1 - w) v_a - w v_b = 0`` with weight
``closed_weight`` join the landmark and line constraints of the warp, the NICP (through the node blend D) and the
refinement. Both rims' line targets become one curve (each the mean of its own and its partner's target), and the
rims of a closed opening take scan data like any vertex (only open ones are excluded). On a closed-mouth scan the
rims meet within 0.02 mm (tests/core/test_fit_quality.py).

Closest points during the iterations come from a KD-tree of the scan's vertices: the exact closest point on the
triangles around the ``k`` nearest vertices (:func:`core.alignment.closest_points_on_triangles`); the final
projection uses the exact :class:`core.alignment.SurfaceIndex`.

The generator yields :class:`core.progress.Progress` at least once per iteration (~0.1-0.3 s) with ``preview``
set to the current template vertices **in the scan's frame and unit** (so a view can draw them over the scan);
closing it cancels the fit. :func:`fit` runs it to the end.

Shape prior (optional, ``fit_job(..., model=...)``; None by default: the behaviour above). With a PCA shape model in
the template's topology (a :class:`core.pca.ShapeModel`, a :class:`core.assist.ShapePrior`, a FaceDatabase, or
"auto" for the cached demo prior, see :func:`resolve_model_job`), stage 1 ends with
:func:`core.alignment.fit_shape_model_job` (similarity pose + coefficients from the landmarks, the feature lines'
targets and the scan surface, Mahalanobis prior, the best of the prior's posture starts; stage ``model``), and the
warp, NICP (schedule ``FitOptions.prior_stiffness``) and refinement start from that model fit instead of the
similarity-placed template: their stiffness holds the model fit's shape, so its tangential layout stays where the
scan and the annotation say nothing. Statues and dolls: use no prior (the default).

What a fit can recover: the data term only sees the surface, so motion *along* a smooth surface (a cheek sliding
up over an almost unchanged surface, skin following an opening jaw) is fixed only by the annotated lines and
landmarks and, between them, by the smoothness of the node graph's deformation. On simulated scans the remaining
correspondence error is almost entirely tangential and grows with the distance from the nearest annotated vertex
(``benchmarks/fitting.py`` prints both splits).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sparse
import scipy.sparse.linalg as sparse_linalg
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from core.alignment import SurfaceIndex, ThinPlateWarp, apply_similarity, closest_points_on_triangles, \
    fit_shape_model_job, similarity_transform
from core.errors import OmoteError
from core.fit_quality import face_triangles, fit_pose, fit_quality, folded_faces, opening_rims, template_openings
from core.io.units import UNIT_SCALES
from core.mesh import Mesh, vertex_normals
from core.meshstats import points_off_surface
from core.progress import Job, Progress, run, scaled
from core.template import (CLOSED_FEATURE_LINES, OUTLINE_LINE, PRIMARY_LANDMARKS, Template, checked_confidence,
                           checked_openings)

PRIOR_LANDMARK_WEIGHT = 25.0  # a landmark's weight in the shape-model fit, in units of one surface sample
# the share of the annotation (by confidence) the prior's residual is measured over: its best-fitting part, so a
# lip MediaPipe read over an open mouth does not set aside a prior the rest of the face agrees with
PRIOR_RESIDUAL_SHARE = 0.8


class FittingError(OmoteError):
    """The inputs of a fit are unusable: missing or unknown landmarks or lines, degenerate annotations, ..."""


@dataclass(frozen=True)
class FitOptions:
    """How a fit runs. Lengths in millimetres (template frame), angles in degrees.

    required_landmarks / required_lines : names that must be annotated (a clear error names the missing ones).
        The defaults suit a human face; for a statue, doll or sculpted head pass ``()`` and give what exists
        (at least 3 landmarks, or landmarks and line points together at least 4 points not on one line).
    unit : the scan's unit ("mm", "cm", "m"), or None to take the one nearest the landmark similarity's scale.
    stiffness : the alpha schedule of the non-rigid ICP; iterations : solves per stiffness value.
    confidence : landmark or feature-line name -> how far its annotation is trusted, a multiplier in (0, 1] of its
        weight (``landmark_weight`` / ``line_weight`` here, and in the shape-model fit); absent names: 1, as placed
        by hand. An unreviewed detected annotation carries the detector's measured accuracy per name
        (``Annotation.confidence``, :data:`core.assist.DETECTED_CONFIDENCE`).
    closed_openings : the template openings ("mouth", "eye_left", "eye_right") the scan shows closed
        (``Annotation.closed_openings``): their two rims are made to meet (``closed_weight`` per rim vertex, in the
        warp, the NICP and the refinement) on the annotated line, and their rims take scan data like any vertex.
    """

    required_landmarks: tuple[str, ...] = PRIMARY_LANDMARKS
    required_lines: tuple[str, ...] = CLOSED_FEATURE_LINES
    unit: str | None = None
    annotated_pieces_only: bool = True
    piece_distance_mm: float = 5.0
    warp_smoothing: float = 1.0
    warp_stiffness: float = 2.0
    node_spacing_mm: float = 5.0
    stiffness: tuple[float, ...] = (50.0, 20.0, 5.0, 2.0, 0.8)
    iterations: int = 2
    gamma: float = 1.0
    landmark_weight: float = 10.0
    line_weight: float = 3.0
    max_distance_mm: tuple[float, float] = (10.0, 3.0)  # data-term distance threshold, first and last stiffness
    max_normal_angle_deg: float = 60.0
    neighbours: int = 1  # nearest scan vertices whose triangles are searched for a closest point
    refine_iterations: int = 2
    refine_membrane: float = 2.0
    project_distance_mm: float = 2.0
    untangle_rounds: int = 20
    # with a shape model (fit_job's `model`): its prior weight, how many of its leading components the model fit
    # uses (more components fit the surface's normal residual with tangential motion the surface cannot check:
    # held-out simulated scans of seeds 21-40, mean / p95 mm: 15: 0.80 / 2.14, 20: 0.77 / 2.21, 25: 0.76 / 2.17,
    # 30: 0.76 / 2.16, 60: 0.84 / 2.55; benchmarks/fitting.py reports on other scans, seeds 1-20),
    # the weight of the feature lines in the model fit (per chain vertex, landmarks weigh 25), and the NICP
    # stiffness schedule that follows it (the model's tangential layout is kept where the scan and the annotation
    # say nothing)
    prior_weight: float = 1.0
    prior_components: int = 30
    # the prior is set aside when its model fit lies farther than this from the annotation, measured over the best
    # fitting PRIOR_RESIDUAL_SHARE of it (:func:`trimmed_rms`). Measured, that RMS: 1.0-2.2 mm on 19 of 20 held-out
    # simulated raw scans' zero-click annotations (seeds 501-520; 3.9 on the 20th), 3.2-3.3 mm on the real scan
    # fran_cut's (the prior folds that face); the full RMS was 1.6-3.6 mm (7.7) / 4.9-5.7 mm, and a 3 mm threshold on
    # it set the prior aside on two of the 19 (3.5 and 3.6 mm), which fitted 3.71 / 4.56 mm without it, 2.61 / 2.96
    # with it
    prior_max_residual_mm: float = 2.7
    prior_max_flipped: int = 100  # a fit with the prior folding more triangles than this (QA fail) is redone without it
    # a fit folding more triangles than this, most of them nearer the face outline (OUTLINE_LINE) than any other
    # line, is redone without that line when it is an unreviewed detection's (confidence < 1), and the redo kept
    # when it folds fewer: a detected outline follows the scan's edge, which cuts across a lost chin (held-out seed
    # 218, mouth 'o': 90 folded triangles under the chin and the outline's vertices 27 mm off, 5.35 mm mean; without
    # the line 0 and 3.02 mm). Never on fewer folds: the outline helps the other 19 of those 20 zero-click fits (2.25
    # -> 3.20 mm on seed 207 without it). Checked before prior_max_flipped: such folds are the line's doing (seed 218
    # folded over 100 with the prior, which was then set aside instead of the line: 6.40 mm)
    outline_max_folds: int = 10
    prior_line_weight: float = 2.0
    # the ICP's stiffness schedule from the prior's fit: it ends stiffer than the prior-less one, so a vertex pulled far
    # from the model's fit (a mouth corner taken from a wide-open mouth's cavity rim) carries its neighbours along
    # (seed 220: 6 folded triangles at the corners ending at 0.8, none at 1.5; with the perfect annotation 20 scans
    # 0.78 / 2.49 mm either way)
    prior_stiffness: tuple[float, ...] = (50.0, 20.0, 5.0, 2.0, 1.5)
    # with the prior's fit accepted, a landmark or line sample of confidence below 1 (an unreviewed detection's) is
    # weighed down further by that fit's gap to it, times cauchy_weight(gap, unsure_gap_mm) (0: not): the model
    # reaching a point is evidence the detection read it right. Zero-click fits, mean / pooled p95 mm: seeds 201-220
    # 2.80 / 8.16 without, 2.71 / 7.93 at 2 mm, 2.66 / 7.81 at 1 mm; held-out 401-420 2.85 / 8.23, 2.68 / 7.62,
    # 2.62 / 7.43 (and no fold left, 409 had 1); six ICT faces 2.36 / 6.69, 2.29 / 6.80, 2.34 / 7.39 (ICT face 3,
    # posture u: 3.19, 3.46, 4.09 mm, where the ICT prior misses lips the detection read right): 2 mm, the safer one
    # on faces not from Omote's generator. The perfect annotation (all confidence 1) is unchanged by construction.
    unsure_gap_mm: float = 2.0
    closed_openings: tuple[str, ...] = ()
    closed_weight: float = 30.0
    confidence: dict[str, float] | None = None  # None or {}: every name trusted fully

    def __post_init__(self) -> None:
        object.__setattr__(self, "confidence", checked_confidence(self.confidence, FittingError))
        object.__setattr__(self, "closed_openings", checked_openings(self.closed_openings, FittingError))
        if not (np.isfinite(self.closed_weight) and self.closed_weight > 0):
            raise FittingError(f"closed_weight must be > 0, got {self.closed_weight}")
        if self.unit is not None and self.unit not in UNIT_SCALES:
            raise FittingError(f"unknown scan unit {self.unit!r}; use one of {', '.join(UNIT_SCALES)}")
        for name in ("stiffness", "prior_stiffness"):
            value = getattr(self, name)
            if not value or any(not np.isfinite(a) or a <= 0 for a in value):
                raise FittingError(f"{name} must be a non-empty list of positive numbers, got {value!r}")
        if not (np.isfinite(self.prior_weight) and self.prior_weight > 0 and np.isfinite(self.prior_line_weight)
                and self.prior_line_weight >= 0):
            raise FittingError("prior_weight must be > 0 and prior_line_weight >= 0")
        if self.prior_components < 1:
            raise FittingError(f"prior_components must be >= 1, got {self.prior_components}")
        if self.iterations < 1 or self.node_spacing_mm <= 0:
            raise FittingError("iterations must be >= 1 and node_spacing_mm > 0")


@dataclass(frozen=True, eq=False)
class FitResult:
    """A fitted face.

    vertices : (N, 3) float, the template topology in the template's frame, millimetres (the scan's pose removed).
    scan_to_template : (4, 4) float similarity, ``[x_template_mm, 1] = scan_to_template @ [x_scan, 1]``.
    unit : the scan's unit used; relative_size : subject size / template size from the landmarks.
    on_scan : (N,) bool, vertices put on the scan's surface by the final projection.
    uv : (N, 2) float or None, the scan's texture coordinates at each vertex's surface point; texture : the scan's.
    report : surface distances, per-line and per-landmark errors (see :func:`fit_report`).
    timings : stage name -> seconds.
    """

    template: Template
    vertices: np.ndarray
    scan_to_template: np.ndarray
    unit: str
    relative_size: float
    on_scan: np.ndarray
    uv: np.ndarray | None
    texture: np.ndarray | None
    report: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    @property
    def template_to_scan(self) -> np.ndarray:
        return np.linalg.inv(self.scan_to_template)

    def vertices_in_scan_frame(self) -> np.ndarray:
        """(N, 3) the fitted vertices in the scan's own frame and unit."""
        inverse = self.template_to_scan
        return self.vertices @ inverse[:3, :3].T + inverse[:3, 3]

    def mesh(self, frame: str = "template") -> Mesh:
        """The fit as a Mesh (with the scan's uv and texture when it had them), in the template's frame (mm) or
        the scan's (``frame="scan"``, the scan's unit)."""
        if frame not in ("template", "scan"):
            raise FittingError(f"frame must be 'template' or 'scan', got {frame!r}")
        vertices = self.vertices if frame == "template" else self.vertices_in_scan_frame()
        texture = self.texture if self.uv is not None else None
        metadata = {"fit_frame": frame, "unit": "mm" if frame == "template" else self.unit}
        return Mesh(vertices, self.template.faces, uv=self.uv, texture=texture, metadata=metadata)


# -- inputs ----------------------------------------------------------------------------------------------------------


_ANNOTATE_HINT = ("; `omote annotate SCAN --out ANNOTATION.json` proposes every landmark and line (or annotate in the "
                  "app), or fit with --partial to use only what is annotated")


def _check_inputs(scan: Mesh, template: Template, landmarks: dict, lines: dict, options: FitOptions):
    if not isinstance(scan, Mesh) or scan.n_faces == 0:
        raise FittingError("the scan must be a triangle mesh (a point cloud needs surface reconstruction first)")
    unknown = sorted(set(landmarks) - set(template.landmarks))
    if unknown:
        raise FittingError(f"landmark(s) {', '.join(unknown)} not in template {template.name!r} "
                           f"(it has {', '.join(template.landmarks)})")
    unknown = sorted(set(lines) - set(template.feature_lines))
    if unknown:
        raise FittingError(f"feature line(s) {', '.join(unknown)} not in template {template.name!r} "
                           f"(it has {', '.join(template.feature_lines)})")
    missing = [name for name in options.required_landmarks if name not in landmarks]
    if missing:
        raise FittingError(f"the annotation is missing required landmark(s): {', '.join(missing)}{_ANNOTATE_HINT}")
    missing = [name for name in options.required_lines if name not in lines]
    if missing:
        raise FittingError(f"the annotation is missing required feature line(s): {', '.join(missing)}{_ANNOTATE_HINT}")
    checked_landmarks = {}
    for name, position in landmarks.items():
        position = _coordinates(position, f"landmark {name!r}", "3 finite coordinates")
        if position.shape != (3,):
            raise FittingError(f"landmark {name!r} must be 3 finite coordinates, got shape {position.shape}")
        checked_landmarks[name] = position
    checked_lines = {}
    for name, points in lines.items():
        points = _coordinates(points, f"feature line {name!r}", "at least 2 finite (x, y, z) points")
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise FittingError(f"feature line {name!r} must be at least 2 finite (x, y, z) points, got shape "
                               f"{points.shape}")
        checked_lines[name] = points
    if len(checked_landmarks) < 3:
        raise FittingError(f"a fit needs at least 3 landmarks to fix pose and scale, got {len(checked_landmarks)}"
                           + (f" ({', '.join(checked_landmarks)})" if checked_landmarks else ""))
    ids = np.array([template.landmarks[name] for name in checked_landmarks])
    source = template.vertices[ids]
    if np.linalg.matrix_rank(source - source.mean(axis=0), tol=1.0) < 2:
        raise FittingError(f"landmarks {', '.join(checked_landmarks)} lie on one line: pose is not fixed")
    from core.io import guess_unit

    off = points_off_surface(scan, checked_landmarks, options.unit or guess_unit(scan).unit)
    if off:
        raise FittingError(f"the landmarks do not belong on this scan: {off}")
    _check_spread(checked_landmarks, checked_lines)  # what the surface check above does not see: one point far
    _check_near_scan(scan, checked_landmarks, checked_lines)  # off, a line far off or of no length, collinear marks
    return checked_landmarks, checked_lines


COORDINATE_LIMIT = 1e9
"""The largest annotation coordinate accepted, in the scan's unit: far beyond any scan (a kilometre in mm), far
below where squares and products of coordinates overflow."""


def _coordinates(value, what: str, expected: str) -> np.ndarray:
    """`value` as a new float64 array; FittingError for text, nested objects, NaN, infinities or magnitudes over
    :data:`COORDINATE_LIMIT` (never a numpy ValueError, TypeError or OverflowError)."""
    if isinstance(value, (str, bytes, dict)):
        raise FittingError(f"{what} must be {expected}, got {type(value).__name__} {str(value)[:40]!r}")
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise FittingError(f"{what} must be {expected}, got {str(value)[:60]!r}") from None
    if not np.isfinite(array).all():
        raise FittingError(f"{what} must be {expected}; it has NaN or infinite values")
    if array.size and np.abs(array).max() > COORDINATE_LIMIT:
        raise FittingError(f"{what} has a coordinate of {np.abs(array).max():.3g}, beyond any scan (the limit is "
                           f"{COORDINATE_LIMIT:.0e} in the scan's unit)")
    return array


def _check_spread(landmarks: dict[str, np.ndarray], lines: dict[str, np.ndarray]) -> None:
    """FittingError when the annotated points span nothing (all at one point: no pose or scale can be fixed), or a
    feature line has no length (nothing to follow), relative to the annotation's size."""
    points = [p[None] for p in landmarks.values()] + list(lines.values())
    if not points:
        return
    stacked = np.concatenate(points)
    size = float(np.ptp(stacked, axis=0).max())
    if len(stacked) > 1 and size <= 0.0:
        raise FittingError(f"the {len(stacked)} annotated points all lie at one point; they cannot fix the pose and "
                           "scale of the fit")
    if len(landmarks) >= 3:
        positions = np.array(list(landmarks.values()))
        spread = float(np.ptp(positions, axis=0).max())
        if spread <= 0.0 or np.linalg.matrix_rank(positions - positions.mean(axis=0), tol=1e-6 * spread) < 2:
            raise FittingError(f"the {len(landmarks)} annotated landmarks lie on one line or at one point; they "
                               "cannot fix the pose of the fit")
    for name, line in lines.items():
        length = float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        if length <= 1e-9 * size:
            raise FittingError(f"feature line {name!r} has no length (its {len(line)} points are at one place); "
                               "annotate it along the feature or leave it out")


def _check_near_scan(scan: Mesh, landmarks: dict[str, np.ndarray], lines: dict[str, np.ndarray]) -> None:
    """FittingError when an annotated point lies farther from the scan's bounding box than the box's own diagonal:
    the annotation is not in this scan's coordinates (another scan, or another unit), and fitting to it would
    only stretch the template (or exhaust memory) without meaning."""
    low, high = scan.vertices.min(axis=0), scan.vertices.max(axis=0)
    diagonal = float(np.linalg.norm(high - low))
    for what, points in [(f"landmark {n!r}", p[None]) for n, p in landmarks.items()] + \
            [(f"feature line {n!r}", p) for n, p in lines.items()]:
        gap = np.linalg.norm(np.maximum(low - points, 0.0) + np.maximum(points - high, 0.0), axis=1).max()
        if gap > diagonal:
            raise FittingError(f"{what} lies {gap:.4g} away from the scan (whose size is {diagonal:.4g}): the "
                               "annotation is not in this scan's coordinates (another scan, or another unit?)")


def _refuse_a_degenerate_fit(vertices: np.ndarray, template: Template, relative_size: float) -> None:
    """A fit with NaN coordinates, or shrunk or blown up far from the size its landmarks gave, is an error: it is
    never returned, so never written or approved."""
    if not np.isfinite(vertices).all() or not np.isfinite(relative_size):
        raise FittingError("the fit failed: it has non-finite coordinates (check the landmarks' unit and positions)")
    size = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    expected = float(np.linalg.norm(np.ptp(template.vertices, axis=0))) * relative_size
    if not 0.5 * expected <= size <= 2.0 * expected:
        raise FittingError(f"the fit failed: it is {size:.3g} mm across where its landmarks make the face "
                           f"{expected:.3g} mm (collapsed or torn; check the landmarks' unit and positions)")


def resample_polyline(points: np.ndarray, count: int, closed: bool = False) -> np.ndarray:
    """`count` points evenly spaced by arc length along a polyline (k, 3) (a loop when `closed`; the first point
    is kept, and for a loop the last sample stops one step short of the start)."""
    points = np.asarray(points, dtype=np.float64)
    if closed:
        points = np.concatenate([points, points[:1]])
    segment = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(segment)])
    if arc[-1] <= 0:
        return np.repeat(points[:1], count, axis=0)
    targets = np.linspace(0.0, arc[-1], count, endpoint=not closed)
    return np.stack([np.interp(targets, arc, points[:, k]) for k in range(3)], axis=1)


def _polyline_arc(points: np.ndarray) -> np.ndarray:
    """(k,) cumulative arc length along a polyline (k, 3)."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _point_on_polyline(points: np.ndarray, arc: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Positions at arc lengths `s` along a polyline (k, 3) with cumulative arc `arc`."""
    return np.stack([np.interp(s, arc, points[:, k]) for k in range(3)], axis=1)


def _arc_of_closest(points: np.ndarray, arc: np.ndarray, position: np.ndarray) -> float:
    """Arc length along a polyline (k, 3) of its closest point to `position` (3,)."""
    a, b = points[:-1], points[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", position - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-24), 0, 1)
    gap = np.linalg.norm(a + t[:, None] * ab - position, axis=1)
    k = int(np.argmin(gap))
    return float(arc[k] + t[k] * (arc[k + 1] - arc[k]))


def line_correspondence(chain_points: np.ndarray, curve: np.ndarray, closed: bool,
                        anchors: list[tuple[int, np.ndarray]] = ()) -> np.ndarray:
    """Where each vertex of a template chain belongs on an annotated curve: arc-length correspondence, piecewise
    between the landmarks that lie on the line.

    chain_points : (k, 3) the template chain's vertices (current estimate, same frame as the curve).
    curve : (m, 3) ordered points of the annotated curve (a loop when `closed`; start and direction free).
    anchors : (chain index, (3,) annotated landmark position) for landmarks on the line. Between consecutive
        anchors (and the ends of an open line) the template's arc length fraction is mapped to the curve's, so a
        lip stretched unevenly by an open mouth keeps its corners and midpoints where they were annotated.
        Anchors that would fold the mapping (out of order along the curve) are dropped.

    The curve's direction (and for a loop without anchors its start) is the one whose correspondence lies
    nearest the chain. Returns (k, 3) target positions on the curve.
    """
    chain_path = np.concatenate([chain_points, chain_points[:1]]) if closed else chain_points
    chain_arc = _polyline_arc(chain_path)
    vertex_arc, chain_length = chain_arc[:len(chain_points)], chain_arc[-1]
    best, best_cost = None, np.inf
    for candidate in (curve, curve[::-1]):
        path = np.concatenate([candidate, candidate[:1]]) if closed else candidate
        arc = _polyline_arc(path)
        length = arc[-1]
        knots = sorted((vertex_arc[index], _arc_of_closest(path, arc, position)) for index, position in anchors)
        if closed and knots:
            t0, c0 = knots[0]
            knots = sorted(((t - t0) % chain_length, (c - c0) % length) for t, c in knots)
            offsets = [(t0, c0)]
        elif closed:
            offsets = [(0.0, c0) for c0 in np.linspace(0.0, length, max(len(chain_points), 8), endpoint=False)]
        else:
            offsets = [(0.0, 0.0)]
        kept_t, kept_c = [0.0], [0.0]
        for t, c in knots:
            if t > kept_t[-1] + 1e-9 and c > kept_c[-1] + 1e-9 and t < chain_length and c < length:
                kept_t.append(t)
                kept_c.append(c)
            elif t <= 1e-9 and c <= 1e-9:
                continue
        kept_t.append(chain_length)
        kept_c.append(length)
        for t0, c0 in offsets:
            relative = (vertex_arc - t0) % chain_length if closed else vertex_arc
            s = np.interp(relative, kept_t, kept_c)
            if closed:
                s = (s + c0) % length
            targets = _point_on_polyline(path, arc, s)
            cost = float(np.sum((targets - chain_points) ** 2))
            if cost < best_cost:
                best, best_cost = targets, cost
    return best


# -- the template's deformation graph (cached per template) ----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Graph:
    edges: np.ndarray  # (e, 2) template vertex edges
    nodes: np.ndarray  # (K,) template vertex ids
    node_edges: np.ndarray  # (f, 2) node index pairs
    blend: sparse.csr_matrix  # (N, K) rows sum to 1
    rim: np.ndarray  # (N,) bool: vertices on or next to the eye/mouth openings (the closed feature lines)
    rims: dict  # opening name -> (N,) bool, its part of `rim`
    boundary: np.ndarray  # (N,) bool: template boundary vertices


def _edges(faces: np.ndarray) -> np.ndarray:
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges.sort(axis=1)
    return np.unique(edges, axis=0)


def boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) bool: vertices on an edge used by exactly one triangle."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges.sort(axis=1)
    keys, counts = np.unique(edges[:, 0] * np.int64(n_vertices) + edges[:, 1], return_counts=True)
    single = keys[counts == 1]
    flags = np.zeros(n_vertices, dtype=bool)
    flags[single // n_vertices] = True
    flags[single % n_vertices] = True
    return flags


@functools.lru_cache(maxsize=4)
def _graph(template: Template, spacing: float) -> _Graph:

    vertices, n = template.vertices, template.n_vertices
    edges = _edges(template.faces)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    adjacency = sparse.coo_matrix((np.r_[lengths, lengths], (np.r_[edges[:, 0], edges[:, 1]],
                                                              np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)).tocsr()
    # nodes: the vertex nearest the centre of each occupied voxel of size `spacing`
    cells = np.floor(vertices / spacing).astype(np.int64)
    _, cell_of = np.unique(cells, axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    centres = np.zeros((cell_of.max() + 1, 3))
    np.add.at(centres, cell_of, vertices)
    centres /= np.bincount(cell_of)[:, None]
    distance = np.linalg.norm(vertices - centres[cell_of], axis=1)
    order = np.lexsort((distance, cell_of))
    nodes = order[np.r_[True, cell_of[order][1:] != cell_of[order][:-1]]]
    # geodesic Voronoi cells: each vertex's nearest node along the mesh (so no cell spans an opening)
    _, _, source = dijkstra(adjacency, directed=False, indices=nodes, min_only=True, return_predecessors=True)
    node_index = np.full(n, -1, dtype=np.int64)
    node_index[nodes] = np.arange(len(nodes))
    label = node_index[source]
    if (label < 0).any():  # a piece of the template with no node: give it its nearest node
        lost = np.flatnonzero(label < 0)
        label[lost] = cKDTree(vertices[nodes]).query(vertices[lost])[1]
    pairs = np.stack([label[edges[:, 0]], label[edges[:, 1]]], axis=1)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    pairs.sort(axis=1)
    node_edges = np.unique(pairs, axis=0)
    # each vertex blends its own node and that node's neighbours, weights (1 - d^2 / r^2)^3 by rest distance
    k = len(nodes)
    node_adjacency = sparse.coo_matrix((np.ones(2 * len(node_edges)), (np.r_[node_edges[:, 0], node_edges[:, 1]],
                                        np.r_[node_edges[:, 1], node_edges[:, 0]])), shape=(k, k)).tocsr()
    node_adjacency = (node_adjacency + sparse.identity(k, format="csr")).tocsr()
    counts = np.diff(node_adjacency.indptr)[label]
    rows = np.repeat(np.arange(n), counts)
    starts = node_adjacency.indptr[label]
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    columns = node_adjacency.indices[np.repeat(starts, counts) + local]
    d2 = np.sum((vertices[rows] - vertices[nodes[columns]]) ** 2, axis=1)
    radius2 = (1.6 * spacing) ** 2
    weights = np.clip(1.0 - d2 / radius2, 0.0, None) ** 3
    own = columns == label[rows]
    weights[own] = np.maximum(weights[own], 1e-3)
    order = np.lexsort((-weights, rows))  # keep the 4 strongest nodes of each vertex: a sparser normal matrix
    rank = np.arange(len(order)) - np.repeat(np.cumsum(counts) - counts, counts)
    keep = order[rank < 4]
    rows, columns, weights = rows[keep], columns[keep], weights[keep]
    blend = sparse.csr_matrix((weights, (rows, columns)), shape=(n, k))
    blend = sparse.diags(1.0 / np.asarray(blend.sum(axis=1)).ravel()) @ blend
    rims = {}
    for name in CLOSED_FEATURE_LINES:
        if name in template.feature_lines:
            rim = np.zeros(n, dtype=bool)
            rim[template.feature_lines[name].vertex_array()] = True
            ring = rim.copy()
            ring[edges[rim[edges[:, 0]], 1]] = True
            ring[edges[rim[edges[:, 1]], 0]] = True
            rims[name] = ring
    rim_ring = np.logical_or.reduce(list(rims.values())) if rims else np.zeros(n, dtype=bool)
    return _Graph(edges, nodes, node_edges, blend.tocsr(), rim_ring, rims, boundary_vertices(template.faces, n))


# -- closest points on the scan --------------------------------------------------------------------------------------


class _ScanSurface:
    """Fast approximate-exact closest points on the scan: exact point-to-triangle distance over the triangles
    around the `k` nearest scan vertices (KD-tree). Also the scan's normals and boundary."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.vertices, self.faces = vertices, faces
        self.vertex_normals = vertex_normals(vertices, faces)
        self.boundary = boundary_vertices(faces, len(vertices))
        used = np.zeros(len(vertices), dtype=bool)
        used[faces.ravel()] = True
        self.used = np.flatnonzero(used)
        self.tree = cKDTree(vertices[self.used])
        corner_vertex = faces.ravel()
        order = np.argsort(corner_vertex, kind="stable")
        degree = np.bincount(corner_vertex, minlength=len(vertices))
        width = int(degree.max())
        table = np.full((len(vertices), width), -1, dtype=np.int64)
        starts = np.cumsum(degree) - degree
        slot = np.arange(len(order)) - np.repeat(starts, degree)
        table[corner_vertex[order], slot] = order // 3
        self.vertex_faces = table

    def orient_like(self, points: np.ndarray, normals: np.ndarray, distance: float) -> None:
        """Flip the scan's normals if its triangles are wound the other way than the template's: scans come
        wound either way, and the normal-angle rejection needs them to agree. points/normals : (n, 3)."""
        _, _, _, distances, scan_normals, _ = self.closest(points, 1)
        near = distances < distance
        if near.any() and np.median(np.einsum("ij,ij->i", normals[near], scan_normals[near])) < 0:
            self.vertex_normals = -self.vertex_normals

    def query(self, points: np.ndarray, k: int = 3):
        """(positions, face ids, barycentric, distances): the :meth:`core.alignment.SurfaceIndex.query` interface,
        so :func:`core.alignment.fit_shape_model_job` can use this vectorised search."""
        return self.closest(points, k)[:4]

    def closest(self, points: np.ndarray, k: int = 3):
        """(positions, face ids, barycentric, distances, normals, on_boundary) for (n, 3) points."""
        _, nearest = self.tree.query(points, k=k)
        nearest = self.used[np.asarray(nearest).reshape(len(points), -1)]
        candidates = self.vertex_faces[nearest].reshape(len(points), -1)
        valid = candidates >= 0
        query, slot = np.nonzero(valid)
        faces = candidates[query, slot]
        corners = self.vertices[self.faces[faces]]
        positions, bary = closest_points_on_triangles(points[query], corners[:, 0], corners[:, 1], corners[:, 2])
        distance2 = np.full(candidates.shape, np.inf)
        distance2[query, slot] = np.sum((positions - points[query]) ** 2, axis=1)
        best = np.argmin(distance2, axis=1)
        flat = np.full(candidates.shape, -1, dtype=np.int64)
        flat[query, slot] = np.arange(len(query))
        pick = flat[np.arange(len(points)), best]
        positions, bary, faces = positions[pick], bary[pick], faces[pick]
        distances = np.sqrt(distance2[np.arange(len(points)), best])
        corner_ids = self.faces[faces]
        normals = np.einsum("ij,ijk->ik", bary, self.vertex_normals[corner_ids])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        support = bary > 1e-6
        on_boundary = np.all(~support | self.boundary[corner_ids], axis=1) & (support.sum(axis=1) < 3)
        return positions, faces, bary, distances, normals, on_boundary


def _annotated_pieces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, distance: float) -> np.ndarray:
    """(m,) bool: triangles of the connected pieces that pass within `distance` of an annotated point."""

    n = len(vertices)
    rows = np.r_[faces[:, 0], faces[:, 1]]
    cols = np.r_[faces[:, 1], faces[:, 2]]
    graph = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    near = cKDTree(vertices).query_ball_point(points, distance)
    touched = np.unique(label[np.concatenate([np.asarray(ids, dtype=np.int64) for ids in near])]) \
        if len(points) else np.zeros(0, dtype=np.int64)
    return np.isin(label[faces[:, 0]], touched)


def _factor(matrix: sparse.spmatrix):
    """SuperLU factorisation of a symmetric positive (semi-)definite sparse matrix (a tiny ridge keeps it
    definite), in symmetric mode with a minimum-degree ordering of A + A^T."""
    matrix = (matrix + 1e-8 * sparse.identity(matrix.shape[0])).tocsc()
    return sparse_linalg.splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                              options=dict(SymmetricMode=True))


def _solve(matrix: sparse.spmatrix, rhs: np.ndarray) -> np.ndarray:
    """Solve a symmetric positive (semi-)definite sparse system."""
    return _factor(matrix).solve(rhs)


class _ReusingSolver:
    """Solves a sequence of SPD systems whose matrices change a little between calls (the ICP's weights and
    closest points change, the structure and the stiffness do not): a call with ``reuse=True`` runs conjugate
    gradients on every right-hand side column, preconditioned by the last factorisation, from the last solution;
    only when that does not reach ``rtol`` in ``max_iterations`` is the matrix factorised anew. SuperLU has no
    separate symbolic step to keep, so this is how the factorisation is reused across iterations.
    """

    def __init__(self, rtol: float = 1e-8, max_iterations: int = 25) -> None:
        self.rtol, self.max_iterations = rtol, max_iterations
        self.factor, self.last = None, None
        self.factorisations = self.iterations = 0

    def solve(self, matrix: sparse.spmatrix, rhs: np.ndarray, reuse: bool = False) -> np.ndarray:
        if reuse and self.factor is not None and self.last is not None and self.last.shape == rhs.shape:
            solution = self._conjugate_gradients(matrix.tocsr(), rhs)
            if solution is not None:
                self.last = solution
                return solution
        self.factor = _factor(matrix)
        self.factorisations += 1
        self.last = self.factor.solve(rhs)
        return self.last

    def _conjugate_gradients(self, matrix: sparse.csr_matrix, rhs: np.ndarray) -> np.ndarray | None:
        x = self.last.copy()
        residual = rhs - matrix @ x
        if np.linalg.norm(residual) > np.linalg.norm(rhs):  # the last solution is a worse start than zero
            x, residual = np.zeros_like(rhs), rhs.copy()
        target = self.rtol * np.maximum(np.linalg.norm(rhs, axis=0), 1e-300)
        z = self.factor.solve(residual)
        direction = z.copy()
        rz = np.einsum("ij,ij->j", residual, z)
        for _ in range(self.max_iterations):
            if (np.linalg.norm(residual, axis=0) <= target).all():
                return x
            self.iterations += 1
            product = matrix @ direction
            step = rz / np.maximum(np.einsum("ij,ij->j", direction, product), 1e-300)
            x += step * direction
            residual -= step * product
            z = self.factor.solve(residual)
            rz_next = np.einsum("ij,ij->j", residual, z)
            direction = z + (rz_next / np.maximum(rz, 1e-300)) * direction
            rz = rz_next
        return x if (np.linalg.norm(residual, axis=0) <= target).all() else None


def _line_targets(template: Template, current: np.ndarray, lines: dict, landmarks: dict):
    """(ids (c,), targets (c, 3)): every vertex of every annotated line's chain and its place on the annotated
    curve (:func:`line_correspondence`, split at the annotated landmarks whose template vertex is on the chain)."""
    ids, targets = [np.zeros(0, dtype=np.int64)], [np.zeros((0, 3))]
    for name, curve in lines.items():
        chain = template.feature_lines[name].vertex_array()
        position = {int(v): i for i, v in enumerate(chain)}
        anchors = [(position[template.landmarks[landmark]], point) for landmark, point in landmarks.items()
                   if template.landmarks[landmark] in position]
        ids.append(chain)
        targets.append(line_correspondence(current[chain], curve, template.feature_lines[name].closed, anchors))
    return np.concatenate(ids), np.concatenate(targets)


def cauchy_weight(gaps: np.ndarray, scale: float) -> np.ndarray:
    """``scale / sqrt(scale^2 + gap^2)`` per gap: 1 at no gap, 1/sqrt(2) at `scale`, ~scale/gap far out (a
    constraint's weight factor; its square, the Cauchy M-estimator's weight, multiplies the squared residual)."""
    gaps = np.asarray(gaps, dtype=np.float64)
    return scale / np.sqrt(scale ** 2 + gaps ** 2)


def trimmed_rms(values: np.ndarray, weights: np.ndarray, share: float) -> float:
    """The weighted RMS of the smallest `values` that together hold `share` of the `weights` (at least one)."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order]) / np.sum(weights)
    kept = order[: max(1, int(np.searchsorted(cumulative, share, side="right")))]
    return float(np.sqrt(np.sum(weights[kept] * values[kept] ** 2) / np.sum(weights[kept])))


def _line_sample_confidence(template: Template, lines: dict, confidence: dict | None) -> np.ndarray:
    """(c,) each sample of :func:`_line_targets` (same order): its line's confidence (FitOptions.confidence)."""
    confidence = confidence or {}
    return np.concatenate([np.zeros(0)] + [np.full(len(template.feature_lines[name].vertex_array()),
                                                   float(confidence.get(name, 1.0))) for name in lines])


def _closure_rows(template: Template, closed: tuple[str, ...]) -> sparse.csr_matrix:
    """(p, N) rows ``v_i - ((1 - w) v_a + w v_b)`` for every rim vertex of the `closed` openings and the point of
    the other rim at its arc fraction (:meth:`core.fit_quality.OpeningRims.pairs`); (0, N) when none is closed."""
    rows, cols, values, p = [], [], [], 0
    for name in closed:
        ids, a, b, w = opening_rims(template, name).pairs()
        k = np.arange(p, p + len(ids))
        rows += [k, k, k]
        cols += [ids, a, b]
        values += [np.ones(len(ids)), -(1 - w), -w]
        p += len(ids)
    if not p:
        return sparse.csr_matrix((0, template.n_vertices))
    return sparse.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(p, template.n_vertices))


def _closed_line_targets(template: Template, closed: tuple[str, ...], ids: np.ndarray,
                         targets: np.ndarray) -> np.ndarray:
    """Line targets with each closed opening's two rims sent to one curve: every rim vertex's target becomes the
    mean of its own and its partner's (the other rim's targets at the same arc fraction). A copy."""
    targets = targets.copy()
    for name in closed:
        loop = template.feature_lines[name].vertex_array()
        rows = np.flatnonzero(np.isin(ids, loop))
        if not len(rows):
            continue
        row_of = np.full(template.n_vertices, -1, dtype=np.int64)
        row_of[ids[rows]] = rows
        pair_ids, a, b, w = opening_rims(template, name).pairs()
        partner = (1 - w)[:, None] * targets[row_of[a]] + w[:, None] * targets[row_of[b]]
        targets[row_of[pair_ids]] = 0.5 * (targets[row_of[pair_ids]] + partner)
    return targets


# -- the shape model -------------------------------------------------------------------------------------------------


def resolve_model_job(model, template: Template):
    """The shape prior a fit uses (see :func:`core.assist.resolve_shape_prior_job`), raising FittingError."""
    from core.assist import resolve_shape_prior_job

    prior, _ = yield from resolve_shape_prior_job(model, template, FittingError)
    return prior


# -- the fit ---------------------------------------------------------------------------------------------------------


def fit_job(scan: Mesh, template: Template, landmarks: dict, lines: dict | None = None,
            options: FitOptions | None = None, model=None) -> Job[FitResult]:
    """Fit `template` to an annotated `scan` (generator form; see the module docstring).

    Parameters
    ----------
    scan : the raw or cleaned scan, any rigid pose, unit mm/cm/m (not modified).
    landmarks : template landmark name -> (3,) position on the scan, in the scan's frame and unit.
    lines : template feature-line name -> (k, 3) ordered points of the annotated curve on the scan (a closed
        line's curve is a loop; its start and direction do not matter).
    options : :class:`FitOptions`.
    model : an optional statistical shape prior in the template's topology (see :func:`resolve_model_job`; None:
        none). With one, the fit starts from :func:`core.alignment.fit_shape_model` (pose and coefficients from the
        landmarks, the feature lines and the scan surface, the best of the prior's posture starts) instead of the
        similarity-placed template, and the later stages deform relative to that model fit.

    Yields Progress (preview: current template vertices in the scan's frame); returns a :class:`FitResult`.
    """
    options = options or FitOptions()
    landmarks, lines = _check_inputs(scan, template, landmarks, lines or {}, options)
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    yield Progress(0.0, "aligning the template to the landmarks")

    # 1. align: scan -> template frame (mm), the template scaled to the subject's size
    names = list(landmarks)
    landmark_ids = np.array([template.landmarks[name] for name in names])
    landmark_confidence = np.array([float((options.confidence or {}).get(name, 1.0)) for name in names])
    template_points = template.vertices[landmark_ids]
    scan_points = np.stack([landmarks[name] for name in names])
    scale, rotation, translation = similarity_transform(scan_points, template_points)
    if options.unit is not None:
        unit = options.unit
    else:
        unit = min(UNIT_SCALES, key=lambda u: abs(np.log(scale / UNIT_SCALES[u])))
    unit_scale = UNIT_SCALES[unit]
    relative_size = unit_scale / scale  # subject size / template size
    _, rotation, _ = similarity_transform(scan_points * unit_scale, template_points, allow_scale=False)
    centre_scan = scan_points.mean(axis=0) * unit_scale
    translation = template_points.mean(axis=0) - rotation @ centre_scan
    scan_to_template = np.eye(4)
    scan_to_template[:3, :3] = unit_scale * rotation
    scan_to_template[:3, 3] = translation

    def to_work(points: np.ndarray) -> np.ndarray:
        return np.asarray(points) @ scan_to_template[:3, :3].T + scan_to_template[:3, 3]

    to_scan = np.linalg.inv(scan_to_template)

    def preview(vertices: np.ndarray) -> np.ndarray:
        return vertices @ to_scan[:3, :3].T + to_scan[:3, 3]

    work_landmarks = {name: to_work(p) for name, p in landmarks.items()}
    landmark_points = np.stack([work_landmarks[n] for n in names])  # (len(names), 3), in `names`' order
    work_lines = {name: to_work(p) for name, p in lines.items()}
    annotated = np.concatenate([np.stack(list(work_landmarks.values()))] + list(work_lines.values()))
    scan_vertices = to_work(scan.vertices)
    scan_faces = scan.faces
    scan_corner_uv = scan.corner_uv  # (m, 3, 2): exact on both sides of a uv seam
    if options.annotated_pieces_only:
        keep = _annotated_pieces(scan_vertices, scan_faces, annotated, options.piece_distance_mm)
        scan_faces = scan_faces[keep]
        if scan_corner_uv is not None:
            scan_corner_uv = scan_corner_uv[keep]
    if len(scan_faces) == 0:
        raise FittingError("no part of the scan lies near the annotated points")
    yield Progress(0.01, "indexing the scan")
    surface = _ScanSurface(scan_vertices, scan_faces)
    yield Progress(0.02, "indexing the scan")
    index = SurfaceIndex(Mesh(scan_vertices, scan_faces))
    # the template at the subject's size over the landmarks' centre
    s0, r0, t0 = similarity_transform(template_points, landmark_points)
    current = apply_similarity(template.vertices, s0, r0, t0)
    timings["align"] = time.perf_counter() - clock
    prior = resolved = yield from resolve_model_job(model, template)  # `resolved`: for a redo, not built twice
    prior_residual, prior_note = None, None
    if prior is not None:
        clock = time.perf_counter()
        yield Progress(0.03, "fitting the shape model", preview(current))
        extra = ()
        if options.prior_line_weight > 0 and work_lines:
            ids, targets = _line_targets(template, current, work_lines, work_landmarks)
            extra = ((ids, targets, options.prior_line_weight
                      * _line_sample_confidence(template, work_lines, options.confidence) ** 2),)
        shape_fit = yield from scaled(fit_shape_model_job(
            prior.model, surface, work_landmarks, template, prior_weight=options.prior_weight,
            landmark_weight=PRIOR_LANDMARK_WEIGHT * landmark_confidence ** 2,
            n_components=options.prior_components, extra_targets=extra,
            rim=surface.boundary[scan_faces].any(axis=1),
            starts=prior.starts if len(prior.starts) else None), 0.03, 0.05, preview=preview(current))
        ids, targets = _line_targets(template, shape_fit.vertices, work_lines, work_landmarks)
        gaps = np.concatenate([np.linalg.norm(shape_fit.vertices[ids] - targets, axis=1),
                               np.linalg.norm(shape_fit.vertices[landmark_ids]
                                              - landmark_points, axis=1)])
        # weighted by each name's confidence: a gap to a point the annotation is unsure of counts less
        trust = np.concatenate([_line_sample_confidence(template, work_lines, options.confidence),
                                landmark_confidence]) ** 2
        prior_residual = trimmed_rms(gaps, trust, PRIOR_RESIDUAL_SHARE)
        if prior_residual <= options.prior_max_residual_mm:
            current = shape_fit.vertices
        else:  # the model cannot reach this face's annotation (a statue, a doll, a face unlike its training set)
            prior_note = (f"not used: the model fit lies {prior_residual:.1f} mm (RMS over the closest "
                          f"{PRIOR_RESIDUAL_SHARE:.0%}) from the annotated landmarks and lines, more than "
                          f"{options.prior_max_residual_mm:g} mm")
            yield Progress(0.05, f"shape prior {prior_note}", preview(current))
            prior = None
        timings["model"] = time.perf_counter() - clock
    yield Progress(0.05, "warping along the feature lines", preview(current))

    # 2. warp: a thin-plate warp from the landmarks, then the feature lines (template chains and annotated
    # curves, both resampled by arc length) drive a smooth deformation of the template's node graph. The lines are
    # not put into the thin-plate warp itself: an ambient-space warp cannot separate the lips (nearly coincident on
    # the closed-mouth template) to follow an open mouth, the graph (split by the openings) can.
    # With the prior's fit accepted, the template already stands on the landmarks (weighed by their confidence) and
    # the scan: a thin-plate warp through the landmarks would carry a misplaced detected landmark's error into
    # every vertex around it (zero-click fits of seeds 201-220 3.16 -> 2.80 mm without it, held-out 401-420 3.16 ->
    # 2.85, six ICT faces 2.57 -> 2.36; the perfect annotation 0.81 -> 0.78), so the warp is the prior-less start's.
    clock = time.perf_counter()
    if (prior is None and len(names) >= 4
            and np.linalg.matrix_rank(template_points - template_points.mean(axis=0), tol=1e-3) == 3):
        current = ThinPlateWarp(current[landmark_ids],
                                landmark_points, options.warp_smoothing)(current)
    line_ids, line_targets = _line_targets(template, current, work_lines, work_landmarks)
    closed = tuple(name for name in options.closed_openings if name in template_openings(template))
    line_targets = _closed_line_targets(template, closed, line_ids, line_targets)
    pairs = _closure_rows(template, closed)  # (p, n): upper rim - lower rim at the same arc fraction, and back
    yield Progress(0.06, "warping along the feature lines", preview(current))
    graph = _graph(template, float(options.node_spacing_mm))
    n, k = template.n_vertices, len(graph.nodes)
    # normalised rest coordinates of the (warped) template: the affines act on these
    centre = current.mean(axis=0)
    extent = float(np.abs(current - centre).max())
    rest = (current - centre) / extent
    homogeneous = np.column_stack([rest, np.ones(n)])
    blend = graph.blend.tocoo()
    d_matrix = sparse.csr_matrix(
        (np.repeat(blend.data, 4) * homogeneous[np.repeat(blend.row, 4), np.tile(np.arange(4), blend.nnz)],
         (np.repeat(blend.row, 4), 4 * np.repeat(blend.col, 4) + np.tile(np.arange(4), blend.nnz))),
        shape=(n, 4 * k))
    e = len(graph.node_edges)
    incidence = sparse.coo_matrix((np.r_[-np.ones(e), np.ones(e)], (np.r_[np.arange(e), np.arange(e)],
                                   np.r_[graph.node_edges[:, 0], graph.node_edges[:, 1]])), shape=(e, k))
    g_matrix = sparse.diags([1.0, 1.0, 1.0, options.gamma])
    stiffness = sparse.kron(incidence, g_matrix).tocsr()
    stiffness_normal = (stiffness.T @ stiffness).tocsc()
    landmark_targets = (landmark_points - centre) / extent
    landmark_rows = d_matrix[landmark_ids]
    sample_targets = (line_targets - centre) / extent
    sample_rows = d_matrix[line_ids]
    identity = np.zeros((4 * k, 3))
    identity[0::4, 0] = identity[1::4, 1] = identity[2::4, 2] = 1.0
    line_confidence = _line_sample_confidence(template, work_lines, options.confidence)
    gap_weights = {}
    if prior is not None and options.unsure_gap_mm > 0:
        # an unreviewed detection's point that the accepted model's fit does not reach is more likely misread than
        # the face unusual there: weighed down by that gap (names a person placed keep their full weight)
        landmark_factor = cauchy_weight(np.linalg.norm(
            current[landmark_ids] - landmark_points, axis=1), options.unsure_gap_mm)
        unsure = landmark_confidence < 1.0
        gap_weights = {name: round(float(factor), 3)
                       for name, factor, weighed in zip(names, landmark_factor, unsure) if weighed}
        landmark_confidence = np.where(unsure, landmark_confidence * landmark_factor, landmark_confidence)
        line_confidence = np.where(line_confidence < 1.0, line_confidence * cauchy_weight(
            np.linalg.norm(current[line_ids] - line_targets, axis=1), options.unsure_gap_mm), line_confidence)
    landmark_w2 = sparse.diags((options.landmark_weight * landmark_confidence) ** 2)
    sample_w2 = sparse.diags((options.line_weight * line_confidence) ** 2)
    constraint_normal = landmark_rows.T @ landmark_w2 @ landmark_rows + sample_rows.T @ sample_w2 @ sample_rows
    constraint_rhs = landmark_rows.T @ (landmark_w2 @ landmark_targets) + sample_rows.T @ (sample_w2 @ sample_targets)
    if pairs.shape[0]:  # closed openings: the rims' differences pulled to zero (the rows sum to 0: no target)
        pair_rows = pairs @ d_matrix
        constraint_normal = constraint_normal + options.closed_weight ** 2 * (pair_rows.T @ pair_rows)
    yield Progress(0.07, "warping along the feature lines", preview(current))  # cancel points ~0.2 s apart
    # solve for the change from the identity affines, so the stiffness holds the template's own shape
    change = _solve(options.warp_stiffness ** 2 * stiffness_normal + constraint_normal,
                    constraint_rhs - constraint_normal @ identity)
    x = identity + change
    current = (d_matrix @ x) * extent + centre
    timings["warp"] = time.perf_counter() - clock
    yield Progress(0.1, "non-rigid ICP", preview(current))

    # 3. optimal-step non-rigid ICP on the node graph
    clock = time.perf_counter()
    open_rim = np.zeros(n, dtype=bool)  # the rims of open openings follow their lines, not the scan
    for name, ring in graph.rims.items():
        if name not in closed:
            open_rim |= ring
    data_ok = ~open_rim
    cos_limit = np.cos(np.radians(options.max_normal_angle_deg))
    surface.orient_like(current, vertex_normals(current, template.faces), options.max_distance_mm[0])
    schedule = [alpha for alpha in (options.stiffness if prior is None else options.prior_stiffness)
                for _ in range(options.iterations)]
    far, near = options.max_distance_mm
    steps = len(schedule)
    solver = _ReusingSolver()
    for step, alpha in enumerate(schedule):
        threshold = far + (near - far) * step / max(steps - 1, 1)
        normals = vertex_normals(current, template.faces)
        positions, _, _, distances, scan_normals, on_boundary = surface.closest(current, options.neighbours)
        weights = (data_ok & (distances < threshold) & ~on_boundary
                   & (np.einsum("ij,ij->i", normals, scan_normals) > cos_limit)).astype(np.float64)
        yield Progress(0.1 + 0.6 * (step + 0.5) / steps, f"non-rigid ICP: stiffness {alpha:g}", preview(current))
        weighted = sparse.diags(weights) @ d_matrix
        x = solver.solve(alpha ** 2 * stiffness_normal + d_matrix.T @ weighted + constraint_normal,
                         weighted.T @ ((positions - centre) / extent) + constraint_rhs,
                         reuse=step > 0 and schedule[step - 1] == alpha)
        current = (d_matrix @ x) * extent + centre
        yield Progress(0.1 + 0.6 * (step + 1) / steps,
                       f"non-rigid ICP: stiffness {alpha:g}, {int(weights.sum())} of {n} vertices on the scan",
                       preview(current))
    timings["nicp"] = time.perf_counter() - clock

    # 4. refine: per-vertex displacements toward the scan, membrane-regularised
    clock = time.perf_counter()
    edges = graph.edges
    m = len(edges)
    vertex_incidence = sparse.coo_matrix((np.r_[-np.ones(m), np.ones(m)], (np.r_[np.arange(m), np.arange(m)],
                                          np.r_[edges[:, 0], edges[:, 1]])), shape=(m, n)).tocsr()
    membrane = (vertex_incidence.T @ vertex_incidence).tocsc()
    constrained = np.concatenate([landmark_ids, line_ids])
    constraint_weights = np.r_[(options.landmark_weight * landmark_confidence) ** 2,
                               (options.line_weight * line_confidence) ** 2]
    constraint_positions = np.concatenate([landmark_points, line_targets])
    select = sparse.csr_matrix((np.ones(len(constrained)), (np.arange(len(constrained)), constrained)),
                               shape=(len(constrained), n))
    constraint_normal = select.T @ sparse.diags(constraint_weights) @ select
    if pairs.shape[0]:
        constraint_normal = constraint_normal + options.closed_weight ** 2 * (pairs.T @ pairs).tocsc()
    pair_normal = options.closed_weight ** 2 * (pairs.T @ pairs)
    refine_solver = _ReusingSolver()
    for step in range(options.refine_iterations):
        normals = vertex_normals(current, template.faces)
        positions, _, _, distances, scan_normals, on_boundary = surface.closest(current, options.neighbours)
        weights = (data_ok & (distances < near) & ~on_boundary
                   & (np.einsum("ij,ij->i", normals, scan_normals) > cos_limit)).astype(np.float64)
        yield Progress(0.7 + 0.15 * (step + 0.5) / max(options.refine_iterations, 1), "refining detail",
                       preview(current))
        displacement = refine_solver.solve(
            options.refine_membrane * membrane + sparse.diags(weights) + constraint_normal,
            weights[:, None] * (positions - current)
            + select.T @ (constraint_weights[:, None] * (constraint_positions - current[constrained]))
            - pair_normal @ current,
            reuse=step > 0)
        current = current + displacement
        yield Progress(0.7 + 0.15 * (step + 1) / max(options.refine_iterations, 1), "refining detail",
                       preview(current))
    timings["refine"] = time.perf_counter() - clock

    # 5. project onto the scan where it has data; carry the texture coordinates over
    clock = time.perf_counter()
    yield Progress(0.86, "projecting onto the scan", preview(current))
    positions, face_ids, bary, distances = index.query(current)
    normals = vertex_normals(current, template.faces)
    corner_ids = scan_faces[face_ids]
    scan_normals = np.einsum("ij,ijk->ik", bary, surface.vertex_normals[corner_ids])
    scan_normals /= np.maximum(np.linalg.norm(scan_normals, axis=1, keepdims=True), 1e-12)
    support = bary > 1e-6
    on_boundary = np.all(~support | surface.boundary[corner_ids], axis=1) & (support.sum(axis=1) < 3)
    on_scan = ((distances < options.project_distance_mm) & ~on_boundary & ~graph.rim
               & (np.einsum("ij,ij->i", normals, scan_normals) > cos_limit))
    current = np.where(on_scan[:, None], positions, current)
    relaxed = _untangle(template, graph.edges, current, np.concatenate([landmark_ids, np.flatnonzero(graph.rim)]),
                        options.untangle_rounds)
    # a fold held by a landmark vertex (beside a nostril) or a rim (lips crossing at a mouth corner, a closed
    # mouth's lips folded over): those may move too, a closed opening's rims held together
    relaxed = _untangle(template, graph.edges, relaxed, np.zeros(0, dtype=np.int64), 3 * options.untangle_rounds,
                        closure=pairs, closure_weight=options.closed_weight)
    moved = np.flatnonzero(on_scan & np.any(relaxed != current, axis=1))
    if len(moved):  # back onto the scan, except where that folds or collapses a triangle again
        relaxed = _reproject(template, relaxed, moved, index.query(relaxed[moved])[0])
    current = relaxed
    uv = None
    if scan_corner_uv is not None:
        uv = np.einsum("ij,ijk->ik", bary, scan_corner_uv[face_ids])
    timings["project"] = time.perf_counter() - clock
    yield Progress(0.9, "measuring the fit", preview(current))

    clock = time.perf_counter()
    report = fit_report(template, current, scan_vertices, scan_faces, work_lines, work_landmarks, closed=closed)
    timings["report"] = time.perf_counter() - clock
    report["scan_to_template"] = scan_to_template.tolist()
    report["unit"] = unit
    report["relative_size"] = relative_size
    report["vertices_on_scan"] = int(on_scan.sum())
    report["shape_prior"] = None if prior is None else (prior.source or "a shape model")
    report["shape_prior_residual_mm"] = prior_residual
    report["closed_openings"] = list(closed)
    report["annotation_confidence"] = dict(options.confidence)  # the names weighed as less than placed by hand
    if gap_weights:  # and how much further each unsure landmark was weighed down by the model's gap to it
        report["unsure_gap_weights"] = gap_weights
    if prior_note:
        report["shape_prior_note"] = prior_note
    report["timings_s"] = dict(timings)
    flipped = report.get("qa", {}).get("flipped_triangles", 0)
    # folds beside the detected face outline are that line's doing, whatever the prior: that first
    if (OUTLINE_LINE in lines and (options.confidence or {}).get(OUTLINE_LINE, 1.0) < 1.0
            and flipped > options.outline_max_folds
            and nearest_line_share(template, report["qa"]["flipped_ids"], OUTLINE_LINE) > 0.5):
        yield Progress(0.95, "the detected face outline folds the face: fitting without it", preview(current))
        rest = {name: curve for name, curve in lines.items() if name != OUTLINE_LINE}
        without = yield from _redo(fit_job(scan, template, landmarks, rest, options, resolved),
                                   "without the face outline")
        if without.report["qa"]["flipped_triangles"] < flipped:
            without.report["lines_set_aside"] = {OUTLINE_LINE: (
                f"the detected line folded {flipped} triangles of the face around it; without it "
                f"{without.report['qa']['flipped_triangles']}")}
            return without
    if prior is not None and flipped > options.prior_max_flipped:
        # the prior reached the annotation but folds the face (a masked CG head's mouth corners): without it
        yield Progress(0.95, "the shape prior folds the face: fitting without it", preview(current))
        without = yield from _redo(fit_job(scan, template, landmarks, lines, options, None), "without the prior")
        without.report["shape_prior_note"] = (
            f"not used: with it the fit folded {flipped} triangles of the face (more than "
            f"{options.prior_max_flipped}); this fit is without it")
        without.report["shape_prior_residual_mm"] = prior_residual
        return without
    _refuse_a_degenerate_fit(current, template, relative_size)
    yield Progress(1.0, "fitted", preview(current))
    return FitResult(template, current, scan_to_template, unit, relative_size, on_scan, uv,
                     scan.texture if uv is not None else None, report, timings)


def _redo(job, label: str):
    """Run `job` (a fit_job redoing this fit) to its end, its progress in the last 5% under `label`; returns its
    FitResult."""
    try:
        while True:
            step = next(job)
            yield Progress(0.95 + 0.05 * step.fraction, f"{label}: {step.message}", step.preview)
    except StopIteration as done:
        return done.value


def nearest_line_share(template: Template, face_ids, name: str) -> float:
    """The share of the template triangles `face_ids` whose centre lies nearer feature line `name` than any other
    line (0 when there are none)."""
    face_ids = np.asarray(face_ids, dtype=np.int64)
    if not len(face_ids):
        return 0.0
    centres = template.vertices[template.faces[face_ids]].mean(axis=1)
    names = list(template.feature_lines)
    distances = np.stack([cKDTree(template.vertices[template.feature_lines[n].vertex_array()]).query(centres)[0]
                          for n in names])
    return float(np.mean(np.argmin(distances, axis=0) == names.index(name)))


def _faces_touching(template: Template, vertices: np.ndarray) -> np.ndarray:
    """Ids of the template triangles with a corner among `vertices` (bool (N,) mask)."""
    return np.flatnonzero(vertices[template.faces].any(axis=1))


def _reproject(template: Template, relaxed: np.ndarray, moved: np.ndarray, projected: np.ndarray,
               tries: int = 8) -> np.ndarray:
    """`relaxed` with the `moved` vertices put at `projected` (back on the scan), except those whose triangles
    would fold or collapse again (they stay relaxed)."""
    pose = fit_pose(template, relaxed)
    touched = np.zeros(template.n_vertices, dtype=bool)
    touched[moved] = True
    faces = _faces_touching(template, touched)  # only these triangles can change
    already = folded_faces(template, relaxed, faces, pose)
    stay = np.zeros(template.n_vertices, dtype=bool)
    for _ in range(tries):
        trial = relaxed.copy()
        keep = ~stay[moved]
        trial[moved[keep]] = projected[keep]
        folded = folded_faces(template, trial, faces, pose) & ~already
        if not folded.any():
            return trial
        stay[template.faces[faces[folded]].ravel()] = True
    return relaxed


def _untangle(template: Template, edges: np.ndarray, vertices: np.ndarray, fixed: np.ndarray, rounds: int,
              pull: float = 0.05, closure: sparse.spmatrix | None = None, closure_weight: float = 0.0):
    """The fit with the folds of its face region undone: around every flipped or collapsed triangle the vertices
    take the template's own local shape (its uniform-Laplacian coordinates, turned and scaled like the fit's face
    region), held weakly (`pull`) at their places; a round solves that for the folded triangles' vertices and their
    neighbours (two rings, one more every second round a fold persists), until no triangle is folded or `rounds`
    run out.

    A projection onto a coarse or noisy scan can fold thin slivers of the template (creases at the temples, beside
    a nostril, at a mouth corner): each vertex lies on the scan, yet a triangle between them faces backwards.
    Averaging the neighbours (a membrane) flattens such a patch but cannot turn it back over where its border is
    itself twisted; the template's Laplacian coordinates carry its orientation, so they do. `fixed` vertices (the
    landmarks, the openings' rims) stay; the moved ones leave the scan by a fraction of an edge. `closure` (rows
    that are zero when a closed opening's rims meet, :func:`_closure_rows`) holds those rims together, with
    `closure_weight`."""
    counted = face_triangles(template)  # the face region's triangles, where QA counts folds
    pose = fit_pose(template, vertices)
    folded = counted[folded_faces(template, vertices, counted, pose)]
    if not len(folded) or rounds <= 0:
        return vertices
    n = template.n_vertices
    adjacency = sparse.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]],
                                                             np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n)).tocsr()
    adjacency.data[:] = 1.0
    degree = np.maximum(np.asarray(adjacency.sum(axis=1)).ravel(), 1.0)
    laplacian = (sparse.identity(n, format="csr") - sparse.diags(1.0 / degree) @ adjacency).tocsr()
    scale, rotation = pose
    shape = (laplacian @ template.vertices) @ rotation / scale  # the template's local shape, in the fit's frame
    in_face = np.zeros(len(template.faces), dtype=bool)
    in_face[counted] = True
    keep = np.zeros(n, dtype=bool)
    keep[fixed] = True
    result = vertices.copy()
    for round_ in range(rounds):
        moving = np.zeros(n, dtype=bool)
        moving[template.faces[folded].ravel()] = True
        for _ in range(2 + round_ // 2):
            moving |= (adjacency @ moving.astype(np.float64)) > 0
        moving &= ~keep
        ids = np.flatnonzero(moving)
        if not len(ids):
            break
        rows = np.flatnonzero(moving | ((adjacency @ moving.astype(np.float64)) > 0))
        block = laplacian[rows]
        inside = block[:, ids]
        rhs = shape[rows] - block[:, ~moving] @ result[~moving]
        normal = inside.T @ inside + pull * sparse.identity(len(ids))
        right = inside.T @ rhs + pull * result[ids]
        if closure is not None and closure.shape[0]:
            shut = closure[:, ids]
            normal = normal + closure_weight ** 2 * (shut.T @ shut)
            right = right - closure_weight ** 2 * (shut.T @ (closure[:, ~moving] @ result[~moving]))
        result[ids] = sparse_linalg.spsolve(normal.tocsc(), right).reshape(-1, 3)
        faces = _faces_touching(template, moving)
        faces = faces[in_face[faces]]
        folded = faces[folded_faces(template, result, faces, pose)]
        if not len(folded):
            break
    return result


def fit_report(template: Template, vertices: np.ndarray, scan_vertices: np.ndarray, scan_faces: np.ndarray,
               lines: dict, landmarks: dict, max_distance_mm: float = 10.0, max_points: int = 30_000,
               closed: tuple[str, ...] = ()) -> dict:
    """How well a fit (template frame, mm) matches its scan (same frame).

    Surface distances both ways, the scan points left out and why, the triangles, the openings and the verdict:
    :func:`core.fit_quality.fit_quality` (`max_distance_mm` is its gate: spikes beyond are outliers; at most
    `max_points` scan vertices, evenly subsampled; `closed`: the openings annotated closed). Per line: the
    distance of each annotated curve point to the fitted template chain (mean and max). Per landmark: annotated
    position to the fitted landmark vertex.
    """
    line_errors = {}
    for name, curve in lines.items():
        line = template.feature_lines[name]
        chain = vertices[line.vertex_array()]
        if line.closed:
            chain = np.concatenate([chain, chain[:1]])
        length = float(np.linalg.norm(np.diff(chain, axis=0), axis=1).sum())
        dense = resample_polyline(chain, max(int(length / 0.1) + 2, 2))
        error, _ = cKDTree(dense).query(curve)
        line_errors[name] = {"mean_mm": float(error.mean()), "max_mm": float(error.max())}
    landmark_errors = {name: float(np.linalg.norm(vertices[template.landmarks[name]] - position))
                       for name, position in landmarks.items()}
    quality = fit_quality(template, vertices, scan_vertices, scan_faces, landmark_errors, closed, max_distance_mm,
                          max_points)
    return {**quality, "line_errors_mm": line_errors, "landmark_errors_mm": landmark_errors}


def fit(scan: Mesh, template: Template, landmarks: dict, lines: dict | None = None,
        options: FitOptions | None = None, progress=None, model=None) -> FitResult:
    """Run :func:`fit_job` to the end (for scripts and tests)."""
    return run(fit_job(scan, template, landmarks, lines, options, model), progress)


