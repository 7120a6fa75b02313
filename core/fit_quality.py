"""Fit QA: which scan points a fit covers, the distances both ways, the fit's triangles and openings, a verdict.

What is measured (:func:`fit_quality`, called by :func:`core.fitting.fit_report`; the template's frame, mm):

- **scan to fit** (:func:`scan_distances`): each scan point's distance to the fit's surface, measured only over the
  skin the fit covers. The closest point is searched on the fit *with its openings spanned* (:func:`opening_fill`:
  a strip of triangles from the upper to the lower rim of each eye and the mouth). A point is left out, with one
  reason each: ``inside_opening`` (its closest point is on a span: a closed lip or eyelid under an open slot of the
  fit, the inside of a mouth or an eye socket), ``outside_face_region`` (the closest triangle leaves the template's
  ``face`` region: neck, ears, hair), ``hole_boundary`` (the closest point is on a triangle touching the fit's
  boundary, so the offset is not along the normal), ``facing_away`` (the scan's surface there faces away from the
  fit's: the back of a thin shell or a surface closed behind the face, the inner walls of a cavity; it would be
  measured from behind) and ``beyond_gate`` (farther than the gate: spikes, stray pieces).
  Why the spans: most points under an open slot already had their closest point on a rim triangle; the spans name
  them and also catch those whose closest point falls on the inner triangles of the lips or lids, a row or two in
  from the rim. Why the facing test: a scan closed behind the face (a thin shell, a watertight reconstruction)
  puts a second surface a few millimetres behind the skin, whose points find their closest point on the face from
  behind, inside the face region and off the rims, and were measured (a 3 mm shell: mean 0.02 -> 1.5 mm).
  Left-out points are counted, not measured.
- **fit to scan** (:func:`fit_to_scan_distances`): each vertex of the fit's face region to the scan surface, for
  the vertices with scan data within the gate whose closest scan point is not on the scan's boundary (a fit vertex
  over a scan hole has nothing to be measured against).
- **triangles** (:func:`triangle_quality`, the face region): ``flipped`` -- the triangle's normal points against
  its template triangle's normal after the best rotation of the fit onto the template (a fold);
  ``degenerate`` -- area under :data:`DEGENERATE_AREA_RATIO` of its template area (scaled to the subject) or a
  smallest angle under :data:`DEGENERATE_ANGLE_DEG`; ``max_stretch`` -- the largest ratio of the two singular values
  of a triangle's deformation gradient (template triangle to fit triangle, in their planes: 1 for a similarity).
- **openings** (:func:`opening_gaps`): per eye and mouth, the gap between the upper and lower rims (each rim vertex
  to the other rim at the same arc-length fraction between the corners), and ``scan_across``: the fraction of the
  span's points (midpoints of the pairs more than :data:`SLOT_MM` apart) that have scan surface within
  :data:`ACROSS_MM` and a quarter of the gap (the scan shows skin across the opening: closed lips or lids).

The verdict (:func:`verdict`): ``fail`` when a reason of :data:`FAIL` holds, else ``check`` when one of
:data:`CHECK` holds, else ``pass``; the reasons list says which, with the numbers. Thresholds are in
:class:`QaThresholds`, chosen on measured fits (README, "Fit report").
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from core.alignment import SurfaceIndex, similarity_transform
from core.mesh import Mesh, vertex_normals
from core.template import CLOSED_FEATURE_LINES, Template

OPENINGS = CLOSED_FEATURE_LINES  # the eye and mouth holes: each bounded by its closed feature line
EXCLUSION_REASONS = ("outside_face_region", "inside_opening", "hole_boundary", "facing_away", "beyond_gate")
MEASURED = 0  # scan_distances' reason code of a measured point; reason k + 1 is EXCLUSION_REASONS[k]
DEGENERATE_AREA_RATIO = 0.02
DEGENERATE_ANGLE_DEG = 1.0
SLOT_MM = 1.0
ACROSS_MM = 1.5


@dataclass(frozen=True)
class QaThresholds:
    """Where a fit stops being ``pass`` (-> ``check``) and becomes ``fail``. Millimetres, counts, ratios.

    Measured (README, "Fit report"): good fits (clean and raw simulated scans, fran_cut) have 0 flipped and 0
    degenerate triangles, max stretch under ~3, surface p95 under 0.6 mm; bad fits (shuffled landmarks, a prior
    forced onto a face it cannot reach) have tens to thousands of flipped triangles.
    """

    check_flipped: int = 10
    fail_flipped: int = 100
    check_degenerate: int = 1
    fail_degenerate: int = 20
    check_stretch_p99: float = 3.0
    fail_stretch_p99: float = 6.0
    check_surface_p95_mm: float = 1.0
    fail_surface_p95_mm: float = 3.0
    check_fit_to_scan_p95_mm: float = 1.5
    fail_fit_to_scan_p95_mm: float = 4.0
    check_landmark_mm: float = 3.0
    fail_landmark_mm: float = 8.0
    check_measured_fraction: float = 0.5
    closed_gap_mm: float = 0.5  # an opening annotated closed must close to this (largest rim gap)
    open_slot_mm: float = 2.0  # mean rim gap of an opening over scan skin (scan_across) that fails (mouth)
    scan_across_fraction: float = 0.5


# -- openings ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class OpeningRims:
    """The two rims of one opening of the template, corner to corner.

    upper, lower : (u,), (l,) template vertex ids from the right corner (smaller x) to the left corner, both
        corners included (shared); upper is the rim with the larger mean y.
    upper_t, lower_t : their arc-length fractions in [0, 1] along the template's own rim.
    """

    name: str
    upper: np.ndarray
    lower: np.ndarray
    upper_t: np.ndarray
    lower_t: np.ndarray

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ids, a, b, w), each (p,): every non-corner rim vertex ``ids`` and the point of the other rim at the same
        arc fraction, ``(1 - w) * v[a] + w * v[b]``. Both rims' vertices are listed (the pairing is symmetric)."""
        rows = []
        for ids, t, other, other_t in ((self.upper, self.upper_t, self.lower, self.lower_t),
                                       (self.lower, self.lower_t, self.upper, self.upper_t)):
            inner, fractions = ids[1:-1], t[1:-1]
            k = np.clip(np.searchsorted(other_t, fractions, side="right") - 1, 0, len(other) - 2)
            w = (fractions - other_t[k]) / np.maximum(other_t[k + 1] - other_t[k], 1e-12)
            rows.append((inner, other[k], other[k + 1], np.clip(w, 0.0, 1.0)))
        return tuple(np.concatenate(parts) for parts in zip(*rows))

    def fill_faces(self) -> np.ndarray:
        """(f, 3) triangles spanning the opening (a strip zipped from the two rims by arc fraction)."""
        faces, i, j = [], 0, 0
        upper, lower, tu, tl = self.upper, self.lower, self.upper_t, self.lower_t
        while i < len(upper) - 1 or j < len(lower) - 1:
            if j >= len(lower) - 1 or (i < len(upper) - 1 and tu[i + 1] <= tl[j + 1]):
                faces.append((upper[i], upper[i + 1], lower[j]))
                i += 1
            else:
                faces.append((upper[i], lower[j + 1], lower[j]))
                j += 1
        faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
        return faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]


def _arc_fraction(points: np.ndarray) -> np.ndarray:
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return arc / max(arc[-1], 1e-12)


@functools.lru_cache(maxsize=16)
def opening_rims(template: Template, name: str) -> OpeningRims:
    """The upper and lower rims of the template's opening `name` (a closed feature line: ``mouth``, ``eye_left``,
    ``eye_right``), split at its corners (the loop's smallest and largest x)."""
    loop = template.feature_lines[name].vertex_array()
    x = template.vertices[loop, 0]
    right, left = int(np.argmin(x)), int(np.argmax(x))
    n = len(loop)
    forward = loop[(right + np.arange((left - right) % n + 1)) % n]
    backward = loop[(right - np.arange((right - left) % n + 1)) % n]
    upper, lower = (forward, backward) if template.vertices[forward, 1].mean() >= \
        template.vertices[backward, 1].mean() else (backward, forward)
    upper.flags.writeable = lower.flags.writeable = False
    return OpeningRims(name, upper, lower, _arc_fraction(template.vertices[upper]),
                       _arc_fraction(template.vertices[lower]))


def template_openings(template: Template) -> tuple[str, ...]:
    return tuple(name for name in OPENINGS if name in template.feature_lines
                 and template.feature_lines[name].closed)


@functools.lru_cache(maxsize=4)
def opening_fill(template: Template) -> np.ndarray:
    """(f, 3) the triangles spanning every opening of the template (:meth:`OpeningRims.fill_faces`)."""
    parts = [opening_rims(template, name).fill_faces() for name in template_openings(template)]
    return np.concatenate(parts) if parts else np.zeros((0, 3), dtype=np.int64)


def opening_gaps(template: Template, vertices: np.ndarray) -> dict[str, np.ndarray]:
    """name -> (p,) distance (mm) of each non-corner rim vertex to the other rim at the same arc fraction."""
    gaps = {}
    for name in template_openings(template):
        ids, a, b, w = opening_rims(template, name).pairs()
        other = (1 - w)[:, None] * vertices[a] + w[:, None] * vertices[b]
        gaps[name] = np.linalg.norm(vertices[ids] - other, axis=1)
    return gaps


# -- distances -----------------------------------------------------------------------------------------------------


def _region_mask(template: Template) -> np.ndarray:
    mask = np.zeros(template.n_vertices, dtype=bool)
    mask[template.region("face")] = True
    return mask


def scan_distances(template: Template, vertices: np.ndarray, points: np.ndarray, gate_mm: float = 10.0,
                   normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each scan point's distance to the fit where the fit covers it (see the module docstring).

    vertices : (N, 3) the fit (template topology); points : (n, 3) scan points, same frame; normals : (n, 3) the
    scan's normals at them (either winding), for the ``facing_away`` test (skipped when None).
    Returns (distances (n,) float, the distance to the fit with its openings spanned; reasons (n,) int8,
    :data:`MEASURED` or ``1 + EXCLUSION_REASONS.index(reason)``).
    """
    from core.fitting import boundary_vertices

    fill = opening_fill(template)
    faces = np.concatenate([template.faces, fill])
    _, face_ids, bary, distances = SurfaceIndex(Mesh(vertices, faces)).query(points)
    corners = faces[face_ids]
    boundary = boundary_vertices(template.faces, template.n_vertices)
    reasons = np.zeros(len(points), dtype=np.int8)
    code = {name: k + 1 for k, name in enumerate(EXCLUSION_REASONS)}
    on_fill = face_ids >= len(template.faces)
    outside = ~np.all(_region_mask(template)[corners], axis=1)
    on_boundary = np.any((bary > 1e-6) & boundary[corners], axis=1)
    beyond = distances >= gate_mm
    facing_away = np.zeros(len(points), dtype=bool)
    if normals is not None:
        fit_normals = np.einsum("ij,ijk->ik", bary, vertex_normals(vertices, faces)[corners])
        agreement = np.einsum("ij,ij->i", fit_normals, normals)
        kept = ~(on_fill | outside | on_boundary | beyond)
        nearest = kept & (distances <= np.median(distances[kept])) if kept.any() else kept
        if nearest.any() and np.median(agreement[nearest]) < 0:  # the scan is wound the other way (judged on the
            agreement = -agreement  # nearer half: a surface behind the skin may hold as many points as the skin)
        facing_away = agreement < 0
    for mask, name in ((beyond, "beyond_gate"), (on_boundary, "hole_boundary"), (facing_away, "facing_away"),
                       (outside, "outside_face_region"), (on_fill, "inside_opening")):  # the last that holds wins
        reasons[mask] = code[name]
    return distances, reasons


def fit_to_scan_distances(template: Template, vertices: np.ndarray, scan: SurfaceIndex, scan_boundary: np.ndarray,
                          gate_mm: float = 10.0) -> np.ndarray:
    """(N,) float mm: each fit vertex of the face region to the scan surface; NaN outside the face region, beyond
    the gate, or where the closest scan point is on the scan's boundary (no data there).

    scan : a SurfaceIndex of the scan in the fit's frame; scan_boundary : (n_scan_vertices,) bool."""
    ids = template.region("face")
    _, face_ids, bary, distances = scan.query(vertices[ids])
    corners = scan.faces[face_ids]
    support = bary > 1e-6
    on_boundary = np.all(~support | scan_boundary[corners], axis=1) & (support.sum(axis=1) < 3)
    result = np.full(template.n_vertices, np.nan)
    result[ids] = np.where(on_boundary | (distances >= gate_mm), np.nan, distances)
    return result


# -- triangles -----------------------------------------------------------------------------------------------------


def face_triangles(template: Template) -> np.ndarray:
    """(k,) ids of the template's triangles with all three corners in its ``face`` region (where QA counts)."""
    return np.flatnonzero(np.all(_region_mask(template)[template.faces], axis=1))


def _planar_edges(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((m, 2, 2) edge matrices in each triangle's own plane, (m, 3) unit normals) for (m, 3, 3) corners."""
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    normal = np.cross(e1, e2)
    area2 = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(area2, 1e-300)[:, None]
    u = e1 / np.maximum(np.linalg.norm(e1, axis=1), 1e-300)[:, None]
    v = np.cross(normal, u)
    edges = np.stack([np.stack([np.einsum("ij,ij->i", e, u), np.einsum("ij,ij->i", e, v)], axis=1)
                      for e in (e1, e2)], axis=2)  # columns: e1, e2
    return edges, normal


def fit_pose(template: Template, vertices: np.ndarray) -> tuple[float, np.ndarray]:
    """(scale, rotation) of the best similarity from the fit's face region onto the template's: the frame in which
    a fit's triangles are compared with the template's."""
    ids = template.region("face")
    scale, rotation, _ = similarity_transform(vertices[ids], template.vertices[ids])
    return scale, rotation


def _folds(template: Template, vertices: np.ndarray, faces: np.ndarray | None, pose) -> tuple[np.ndarray, np.ndarray]:
    """(flipped, degenerate), (k,) bool each, over the template triangles `faces` (ids; None: all)."""
    scale, rotation = fit_pose(template, vertices) if pose is None else pose
    triangles = template.faces if faces is None else template.faces[faces]
    rest_edges, rest_normal = _planar_edges(template.vertices[triangles])
    corners = vertices[triangles] @ rotation.T
    fit_edges, fit_normal = _planar_edges(corners)
    flipped = np.einsum("ij,ij->i", fit_normal, rest_normal) < 0
    rest_area = 0.5 * np.abs(np.linalg.det(rest_edges))
    fit_area = 0.5 * np.abs(np.linalg.det(fit_edges))
    smallest_angle = np.full(len(corners), 180.0)
    for k in range(3):
        a = corners[:, (k + 1) % 3] - corners[:, k]
        b = corners[:, (k + 2) % 3] - corners[:, k]
        cosine = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        smallest_angle = np.minimum(smallest_angle, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
    degenerate = (fit_area * scale ** 2 < DEGENERATE_AREA_RATIO * rest_area) | (smallest_angle < DEGENERATE_ANGLE_DEG)
    return flipped, degenerate


def flipped_faces(template: Template, vertices: np.ndarray) -> np.ndarray:
    """(m,) bool over the template's triangles: the fit's triangle normal points against the template's after the
    best rotation of the fit's face region onto the template's (a fold)."""
    return _folds(template, vertices, None, None)[0]


def degenerate_faces(template: Template, vertices: np.ndarray) -> np.ndarray:
    """(m,) bool over the template's triangles: collapsed in the fit (area under DEGENERATE_AREA_RATIO of the
    template's, after the face region's scale, or an angle under DEGENERATE_ANGLE_DEG)."""
    return _folds(template, vertices, None, None)[1]


def folded_faces(template: Template, vertices: np.ndarray, faces: np.ndarray | None = None,
                 pose: tuple[float, np.ndarray] | None = None) -> np.ndarray:
    """(k,) bool over the template triangles `faces` (ids; None: all): flipped or degenerate in the fit (what QA
    counts against it). `pose`: the fit's :func:`fit_pose` when the caller already has it (a loop that moves a few
    vertices at a time)."""
    flipped, degenerate = _folds(template, vertices, faces, pose)
    return flipped | degenerate


def triangle_quality(template: Template, vertices: np.ndarray) -> dict:
    """Flipped, degenerate and stretched triangles of the fit's face region against the template (module docs).

    Returns {"flipped_triangles", "degenerate_triangles", "max_stretch", "stretch_p99", "flipped_ids" (list of
    template face ids, at most 100)}."""
    inside = face_triangles(template)
    faces = template.faces[inside]
    ids = np.unique(faces)
    _, rotation, _ = similarity_transform(vertices[ids], template.vertices[ids])
    rest_edges, _ = _planar_edges(template.vertices[faces])
    fit_edges, _ = _planar_edges(vertices[faces] @ rotation.T)
    flipped, degenerate = _folds(template, vertices, inside, None)
    good = np.abs(np.linalg.det(rest_edges)) > 1e-12
    gradient = fit_edges[good] @ np.linalg.inv(rest_edges[good])
    singular = np.linalg.svd(gradient, compute_uv=False)
    stretch = singular[:, 0] / np.maximum(singular[:, 1], 1e-12)
    stretch = np.minimum(stretch, 1e6)
    return {"flipped_triangles": int(flipped.sum()), "degenerate_triangles": int(degenerate.sum()),
            "max_stretch": float(stretch.max()) if len(stretch) else 1.0,
            "stretch_p99": float(np.percentile(stretch, 99)) if len(stretch) else 1.0,
            "flipped_ids": inside[flipped][:100].tolist()}


# -- the whole QA ----------------------------------------------------------------------------------------------------


def _stats(values: np.ndarray) -> tuple[float, float, float]:
    if not len(values):
        return float("nan"), float("nan"), float("nan")
    return float(values.mean()), float(np.percentile(values, 95)), float(values.max())


def fit_quality(template: Template, vertices: np.ndarray, scan_vertices: np.ndarray, scan_faces: np.ndarray,
                landmark_errors: dict | None = None, closed: tuple[str, ...] = (), gate_mm: float = 10.0,
                max_points: int = 30_000, thresholds: QaThresholds | None = None) -> dict:
    """The QA part of a fit report (module docstring): surface distances both ways, the left-out scan points by
    reason, the triangles, the openings, and the verdict with its reasons. All in the fit's frame, mm.

    vertices : (N, 3) the fit; scan_vertices (n, 3), scan_faces (m, 3) : the scan (only the vertices its faces use
    count); landmark_errors : name -> mm (for the verdict); closed : the openings annotated closed."""
    from core.fitting import boundary_vertices

    used = np.unique(np.asarray(scan_faces).ravel())
    population = len(used)
    sample = used[:: max(population // max_points, 1)]  # an even subsample keeps the report fast on dense scans
    normals = vertex_normals(scan_vertices, scan_faces)[sample]
    distances, reasons = scan_distances(template, vertices, scan_vertices[sample], gate_mm, normals)
    measured = distances[reasons == MEASURED]
    mean, p95, worst = _stats(measured)
    excluded = {name: int((reasons == k + 1).sum()) for k, name in enumerate(EXCLUSION_REASONS)}
    index = SurfaceIndex(Mesh(scan_vertices, scan_faces))
    back = fit_to_scan_distances(template, vertices, index, boundary_vertices(scan_faces, len(scan_vertices)),
                                 gate_mm)
    back = back[np.isfinite(back)]
    back_mean, back_p95, back_max = _stats(back)
    openings = {}
    for name, gaps in opening_gaps(template, vertices).items():
        ids, a, b, w = opening_rims(template, name).pairs()
        other = (1 - w)[:, None] * vertices[a] + w[:, None] * vertices[b]
        slot = gaps > SLOT_MM
        across = 0.0
        if slot.any():
            _, _, _, span_distance = index.query(0.5 * (vertices[ids[slot]] + other[slot]))
            # skin across the slot, not the rims' own skin (half the gap away from the midpoint)
            across = float((span_distance < np.minimum(ACROSS_MM, gaps[slot] / 4)).mean())
        openings[name] = {"closed": name in closed, "gap_mean_mm": float(gaps.mean()),
                          "gap_max_mm": float(gaps.max()), "scan_across": across}
    qa = {
        "surface_distance_mean_mm": mean, "surface_distance_p95_mm": p95, "surface_distance_max_mm": worst,
        "surface_points_measured": int(len(measured)), "surface_points_sampled": int(len(sample)),
        "surface_points_total": int(population), "surface_points_excluded": excluded,
        "fit_to_scan_mean_mm": back_mean, "fit_to_scan_p95_mm": back_p95, "fit_to_scan_max_mm": back_max,
        "fit_to_scan_vertices": int(len(back)), "surface_gate_mm": float(gate_mm),
    }
    triangles = triangle_quality(template, vertices)
    qa_block = {**{k: v for k, v in triangles.items()}, "openings": openings}
    qa_block["verdict"], qa_block["reasons"] = verdict({**qa, **qa_block}, landmark_errors or {}, thresholds)
    qa_block["thresholds"] = asdict(thresholds or QaThresholds())
    return {**qa, "qa": qa_block}


def verdict(measures: dict, landmark_errors: dict, thresholds: QaThresholds | None = None) -> tuple[str, list[str]]:
    """("pass" | "check" | "fail", reasons) from a report's measures (the keys :func:`fit_quality` writes)."""
    t = thresholds or QaThresholds()
    fail, check = [], []

    def grade(value, check_at, fail_at, text):
        if value is None or not np.isfinite(value):
            return
        if value >= fail_at:
            fail.append(text)
        elif value >= check_at:
            check.append(text)

    flipped, degenerate = measures["flipped_triangles"], measures["degenerate_triangles"]
    grade(flipped, t.check_flipped, t.fail_flipped, f"{flipped} flipped triangle(s) in the face region (folds)")
    grade(degenerate, t.check_degenerate, t.fail_degenerate,
          f"{degenerate} degenerate triangle(s) in the face region (collapsed)")
    stretch = measures["stretch_p99"]
    grade(stretch, t.check_stretch_p99, t.fail_stretch_p99,
          f"1% of the face's triangles stretched over {stretch:.1f}x against the template")
    p95 = measures["surface_distance_p95_mm"]
    if not np.isfinite(p95):
        fail.append("no scan point lies on the skin the fit covers")
    grade(p95, t.check_surface_p95_mm, t.fail_surface_p95_mm, f"scan to fit p95 {p95:.2f} mm")
    back = measures["fit_to_scan_p95_mm"]
    grade(back, t.check_fit_to_scan_p95_mm, t.fail_fit_to_scan_p95_mm, f"fit to scan p95 {back:.2f} mm")
    if landmark_errors:
        name = max(landmark_errors, key=landmark_errors.get)
        grade(landmark_errors[name], t.check_landmark_mm, t.fail_landmark_mm,
              f"landmark {name} {landmark_errors[name]:.1f} mm from its annotation")
    sampled = measures["surface_points_sampled"]
    if sampled and measures["surface_points_measured"] / sampled < t.check_measured_fraction:
        check.append(f"only {measures['surface_points_measured']:,} of {sampled:,} scan points lie on the skin the "
                     "fit covers")
    for name, opening in measures["openings"].items():
        label = name.replace("_", " ")
        if opening["closed"] and opening["gap_max_mm"] > t.closed_gap_mm:
            fail.append(f"{label} annotated closed but open up to {opening['gap_max_mm']:.2f} mm")
        elif not opening["closed"] and opening["gap_mean_mm"] > t.open_slot_mm \
                and opening["scan_across"] >= t.scan_across_fraction:
            text = (f"{label} open {opening['gap_mean_mm']:.1f} mm (mean) where the scan shows a surface across it "
                    f"({opening['scan_across']:.0%}): closed {'lips' if name == 'mouth' else 'lids'}? "
                    "mark it closed in the annotation")
            (fail if name == "mouth" else check).append(text)
    if fail:
        return "fail", fail + check
    return ("check", check) if check else ("pass", [])
