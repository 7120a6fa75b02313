"""The default generic mesh: Omote's template, built deterministically from the procedural mean face.

Frame: millimetres, x to the subject's left, y up, z out of the face; origin on the midsagittal plane at the height
of the inner eye corners, on the vertical line through the ear canals (see :mod:`core.synth.face`).

Coverage: the front of the head from the hairline to just under the chin and mandible, and from in front of one ear
to the other; one manifold piece with four boundary loops: the outer boundary and three holes, the two palpebral
fissures (eyelid margins) and the mouth (the inner lip contour, a thin lens with the lips relaxed and slightly
parted, ~1.6 mm at the midline).

Construction:
1. Every feature curve is laid out in *frontal coordinates* (X = arc length around the base head, Y = height) on
   the mean identity's anatomy, for the left half and the midline, then mirrored.
2. A meshing chart (X, c) uses c = the vertical arc length of the mean face surface in each column (so the steep
   underside of the nose and the turn under the chin get room), plus a local opening of the thin mouth lens.
3. Curves are sampled every ``spacing`` mm of 3D arc length; a jittered hexagonal lattice fills the chart, kept
   0.6 spacing away (in 3D) from the curves; the point set is mirror-symmetric by construction.
4. scipy Delaunay in the chart; triangles outside the outline or inside the three holes are dropped.
5. Free vertices are relaxed tangentially (3D umbrella step pulled back to frontal coordinates).
6. Feature lines are the curve samples, joined by graph shortest paths where two samples share no edge.

Feature lines: as in :data:`core.template.FEATURE_LINE_NAMES`. ``midline`` runs from the hairline (trichion) down
the forehead, nose bridge, columella and philtrum to the upper inner lip (stomion superius) where the mouth hole
interrupts it; the midline below the mouth is not a feature line. ``nose_bridge`` runs from the glabella to the
nose tip along the same vertices; ``upper_lip_mid`` / ``lower_lip_mid`` are labrale superius / inferius (the outer
vermilion midpoints); ``chin`` is gnathion.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from matplotlib.path import Path as PolygonPath
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import Delaunay, cKDTree

from core.errors import TemplateError
from core.synth import face
from core.template import FeatureLine, Template

DEFAULT_SPACING = 1.85
DEFAULT_SEED = 0
FRONTAL_FILE = "frontal.npy"


@dataclass(frozen=True, eq=False)
class GenericMesh:
    """The template plus the reference frontal coordinates of its vertices.

    frontal : (n, 2) float, (X arc mm, Y mm) of every template vertex on the mean face.
    measurement_vertices : anthropometric point name (face.REFERENCE_POINTS, with _left/_right for bilateral ones)
        -> vertex id; used to measure generated faces.
    """

    template: Template
    frontal: np.ndarray
    measurement_vertices: dict[str, int]


# -- curve layout ------------------------------------------------------------------------------------------------


def _resample(polyline_3d: np.ndarray, spacing: float) -> np.ndarray:
    """Arc-length parameters (fractions of the dense polyline index) that split a 3D polyline into equal steps."""
    steps = np.linalg.norm(np.diff(polyline_3d, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(steps)])
    count = max(int(round(arc[-1] / spacing)), 1)
    return np.interp(np.linspace(0, arc[-1], count + 1), arc, np.arange(len(arc)))


def _sample_curve(frontal_dense: np.ndarray, anatomy: face.Anatomy, spacing: float) -> np.ndarray:
    """Resample a dense frontal polyline (k, 2) so consecutive 3D points are ~spacing apart; keeps both ends."""
    index = _resample(face.surface(frontal_dense, anatomy), spacing)
    return np.column_stack([np.interp(index, np.arange(len(frontal_dense)), frontal_dense[:, i]) for i in (0, 1)])


def _segment(points: np.ndarray, dense: int = 400) -> np.ndarray:
    """Densify a polyline through control points, (k, 2) -> (dense, 2)."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(steps)])
    t = np.linspace(0, arc[-1], dense)
    return np.column_stack([np.interp(t, arc, points[:, 0]), np.interp(t, arc, points[:, 1])])


def _curves(a: face.Anatomy, spacing: float) -> dict[str, np.ndarray]:
    """Sampled frontal curves of the left half and midline, each (k, 2), ordered as documented inline."""
    sample = lambda dense: _sample_curve(dense, a, spacing)  # noqa: E731
    pts = face.anatomical_points(a)
    curves = {}
    # midline, hairline -> upper inner lip, through the key points (each key point is a sample)
    keys = ["trichion", "glabella", "nasion", "pronasale", "subnasale", "labrale_superius", "stomion_superius"]
    pieces = [sample(_segment(np.array([pts[p], pts[q]]))) for p, q in zip(keys[:-1], keys[1:])]
    curves["midline"] = np.concatenate([pieces[0]] + [piece[1:] for piece in pieces[1:]])
    jaw = face.jaw_curve(a, 200)
    lower_keys = ["stomion_inferius", "labrale_inferius", "pogonion", "gnathion"]
    pieces = [sample(_segment(np.array([pts[p], pts[q]]))) for p, q in zip(lower_keys[:-1], lower_keys[1:])]
    bottom = _outline_bottom(a, jaw)
    pieces.append(sample(_segment(np.array([pts["gnathion"], bottom[0]]))))
    curves["midline_lower"] = np.concatenate([pieces[0]] + [piece[1:] for piece in pieces[1:]])
    # eye: upper lid en -> ex, lower lid ex -> en (closed; the last sample is not repeated)
    t = np.linspace(0, 1, 300)
    upper = sample(face.eye_contour(a, t, True))
    lower = sample(face.eye_contour(a, t[::-1], False))
    curves["eye"] = np.concatenate([upper, lower[1:-1]])
    curves["brow"] = sample(_segment(face.brow_curve(a)))
    # lips, midline -> corner
    x = np.linspace(0, a.x_ch, 300)
    curves["upper_lip"] = sample(np.column_stack([x, face.upper_lip_contour(a, x)]))
    curves["lower_lip"] = sample(np.column_stack([x, face.lower_lip_contour(a, x)]))
    curves["mouth_upper"] = sample(np.column_stack([x, a.y_sto + face.mouth_gap(a, x)]))
    curves["mouth_lower"] = sample(np.column_stack([x, a.y_sto - face.mouth_gap(a, x)]))
    # nose base: subnasale -> around the alar base -> alare
    curves["nose_base"] = sample(_segment(np.array([
        pts["subnasale"], [0.4 * a.x_al, a.y_sn + 0.4], [a.x_al - 3.0, a.y_sn + 0.9], [a.x_al - 0.8, a.y_sn + 2.2],
        pts["alare"]])))
    # jaw: chin -> lobe (the end lies on the outline)
    curves["jaw"] = sample(jaw)
    # outline: top midline -> hairline -> side -> lobe, then under the jaw back to the bottom midline
    xs = np.linspace(0, face.X_SIDE, 300)
    hairline = np.column_stack([xs, _hairline(a, xs)])
    side = _segment(np.array([hairline[-1], jaw[-1]]))
    curves["outline_top"] = sample(np.concatenate([hairline, side[1:]]))
    curves["outline_bottom"] = sample(bottom[::-1])  # lobe -> bottom midline
    return curves


def _hairline(a: face.Anatomy, x: np.ndarray) -> np.ndarray:
    return a.y_tr - 16.0 * (x / face.X_SIDE) ** 2 - 12.0 * np.clip((x - 70) / 42, 0, 1) ** 2


def _outline_bottom(a: face.Anatomy, jaw: np.ndarray) -> np.ndarray:
    """The outer boundary under the mandible: the jaw curve pushed outward, chin (X=0) -> lobe, (k, 2)."""
    tangent = np.gradient(jaw, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    outward = np.column_stack([tangent[:, 1], -tangent[:, 0]])  # right of the walking direction
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(jaw, axis=0), axis=1))]) / 1.0
    fraction = arc / arc[-1]
    offset = 7.0 * (1 - face._smoothstep((fraction - 0.55) / 0.45))
    bottom = jaw + outward * offset[:, None]
    bottom[0, 0] = 0.0
    return bottom


# -- meshing chart -----------------------------------------------------------------------------------------------


class _Chart:
    """(X, Y) frontal <-> (X, c) meshing chart: c = Y plus a local opening of the thin mouth lens."""

    def __init__(self, a: face.Anatomy):
        self.anatomy = a

    def _opening(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        a = self.anatomy
        amplitude = 2.4 * np.sqrt(np.clip(1 - (np.abs(x) / a.x_ch) ** 2, 0, 1))
        d = y - a.y_sto
        return np.sign(d) * amplitude * np.exp(-(d / 7.0) ** 2)

    def forward(self, frontal: np.ndarray) -> np.ndarray:
        x, y = frontal[:, 0], frontal[:, 1]
        return np.column_stack([x, y + self._opening(x, y)])

    def inverse(self, chart: np.ndarray) -> np.ndarray:
        """Frontal coordinates of chart points off the mouth opening (bisection on the monotone c(Y))."""
        x, c = chart[:, 0], chart[:, 1]
        low, high = c - 3.0, c + 3.0
        for _ in range(40):
            middle = 0.5 * (low + high)
            above = middle + self._opening(x, middle) > c
            high = np.where(above, middle, high)
            low = np.where(above, low, middle)
        return np.column_stack([x, 0.5 * (low + high)])


# -- mesh utilities ------------------------------------------------------------------------------------------------


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return e


def boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Boundary loops of a triangle mesh as ordered vertex lists (edges used by exactly one triangle)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    following = {}
    for a, b in boundary:
        if a in following:
            raise TemplateError(f"boundary vertex {a} is not manifold (two outgoing boundary edges)")
        following[int(a)] = int(b)
    loops, seen = [], set()
    for start in following:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = following[v]
        loops.append(loop)
    return loops


def mesh_report(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Topology and triangle-quality numbers: counts, components, boundary loops, edge manifoldness, angles."""
    edges = _edges(faces)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    n = len(vertices)
    adjacency = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    components = connected_components(adjacency, directed=False)[0]
    tri = vertices[faces]
    lengths = np.stack([np.linalg.norm(tri[:, (i + 1) % 3] - tri[:, (i + 2) % 3], axis=1) for i in range(3)], 1)
    cos = []
    for i in range(3):
        a, b, c = lengths[:, i], lengths[:, (i + 1) % 3], lengths[:, (i + 2) % 3]
        cos.append((b * b + c * c - a * a) / (2 * b * c))
    angles = np.degrees(np.arccos(np.clip(np.stack(cos, 1), -1, 1)))
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    aspect = lengths.max(1) ** 2 / (2 * np.sqrt(3) * np.maximum(area, 1e-12)) * (np.sqrt(3) / 2) ** 0
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    return {
        "n_vertices": n, "n_faces": int(len(faces)), "components": int(components),
        "edge_manifold": bool(counts.max() <= 2), "unused_vertices": int((~used).sum()),
        "boundary_loops": len(boundary_loops(faces)),
        "min_angle_deg": float(angles.min()), "min_angle_p1_deg": float(np.percentile(angles.min(1), 1)),
        "mean_min_angle_deg": float(angles.min(1).mean()),
        "max_aspect": float(aspect.max()), "aspect_p99": float(np.percentile(aspect, 99)),
        "edge_length_mean": float(lengths.mean()), "edge_length_p1_p99": [float(np.percentile(lengths, 1)),
                                                                        float(np.percentile(lengths, 99))],
    }


def template_summary(template: Template) -> dict:
    """JSON-ready summary: counts, feature lines (mm, vertex counts), landmarks, regions, holes, bounding box."""
    vertices = template.vertices
    lines = {}
    for name, line in template.feature_lines.items():
        ids = list(line.vertices) + ([line.vertices[0]] if line.closed else [])
        length = float(np.linalg.norm(np.diff(vertices[ids], axis=0), axis=1).sum())
        lines[name] = {"vertices": len(line.vertices), "length_mm": round(length, 2), "closed": line.closed,
                       "samples": line.samples}
    loops = boundary_loops(template.faces)
    low, high = vertices.min(0), vertices.max(0)
    return {
        "name": template.name, "n_vertices": template.n_vertices, "n_faces": int(len(template.faces)),
        "feature_lines": lines,
        "landmarks": {name: {"vertex": v, "position_mm": [round(float(c), 3) for c in vertices[v]]}
                      for name, v in template.landmarks.items()},
        "regions": {name: int(len(ids)) for name, ids in template.regions.items()},
        "boundary_loops": len(loops), "holes": max(len(loops) - 1, 0),
        "bounding_box_mm": {"min": [round(float(c), 3) for c in low], "max": [round(float(c), 3) for c in high]},
        "symmetry": template.symmetry is not None,
    }


# -- the build -----------------------------------------------------------------------------------------------------


class _PointSet:
    """Mirror-symmetric chart point set: points with X > 0 are stored with their mirror, midline points once."""

    def __init__(self):
        self.frontal: list[np.ndarray] = []
        self.mirror: list[int] = []
        self.fixed: list[bool] = []

    def add(self, frontal: np.ndarray, fixed: bool) -> tuple[np.ndarray, np.ndarray]:
        """Add left-half/midline points (k, 2); returns (ids, mirror ids)."""
        ids, mirrors = [], []
        for x, y in frontal:
            if abs(x) < 1e-9:
                i = len(self.frontal)
                self.frontal.append(np.array([0.0, y]))
                self.mirror.append(i)
                self.fixed.append(fixed)
                ids.append(i)
                mirrors.append(i)
            else:
                i = len(self.frontal)
                self.frontal += [np.array([x, y]), np.array([-x, y])]
                self.mirror += [i + 1, i]
                self.fixed += [fixed, fixed]
                ids.append(i)
                mirrors.append(i + 1)
        return np.array(ids), np.array(mirrors)


def _chain_through(samples: list[int], faces: np.ndarray, vertices: np.ndarray, closed: bool) -> list[int]:
    """Join consecutive sample vertices by graph shortest paths where they are not adjacent."""
    edges = np.unique(_edges(faces), axis=0)
    edge_set = set(map(tuple, edges.tolist()))
    n = len(vertices)
    weights = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    graph = coo_matrix((weights, (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    pairs = list(zip(samples[:-1], samples[1:])) + ([(samples[-1], samples[0])] if closed else [])
    chain = [samples[0]]
    for a, b in pairs:
        if (min(a, b), max(a, b)) in edge_set:
            path = [b]
        else:
            _, predecessors = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
            path, v = [], b
            while v != a:
                path.append(v)
                v = predecessors[v]
                if v < 0:
                    raise TemplateError(f"feature curve samples {a} and {b} are not connected in the mesh")
            path = path[::-1]
        chain += path
    if closed:
        chain = chain[:-1]
    return [int(v) for v in chain]


def build_generic_mesh(spacing: float = DEFAULT_SPACING, seed: int = DEFAULT_SEED, relax_iterations: int = 10) -> GenericMesh:
    """Build the default template deterministically (see the module docstring for the construction)."""
    if not 1.0 <= spacing <= 6.0:
        raise TemplateError(f"generic-mesh spacing must be in [1, 6] mm, got {spacing}")
    a = face.reference_anatomy()
    curves = _curves(a, spacing)
    chart = _Chart(a)
    points = _PointSet()
    ids = {name: points.add(curve, fixed=True) for name, curve in curves.items()
           if name not in ("mouth_upper", "mouth_lower", "upper_lip", "lower_lip")}
    # lips and mouth share the corner samples (their last sample) and midline samples
    corner = curves["mouth_upper"][-1:]
    ids["corner"] = points.add(corner, fixed=True)
    for name in ("mouth_upper", "mouth_lower", "upper_lip", "lower_lip"):
        body = curves[name][:-1]
        if name == "upper_lip":
            body = body[1:]  # labrale superius is a midline sample
        new_ids, new_mirrors = points.add(body, fixed=True)
        if name == "upper_lip":
            ls = ids["midline"][0][np.argmin(np.abs(curves["midline"][:, 1] - a.y_ls))]
            new_ids, new_mirrors = np.concatenate([[ls], new_ids]), np.concatenate([[ls], new_mirrors])
        if name == "mouth_upper":
            top = ids["midline"][0][-1]
            new_ids, new_mirrors = np.concatenate([[top], new_ids[1:]]), np.concatenate([[top], new_mirrors[1:]])
        if name == "mouth_lower":
            bottom = ids["midline_lower"][0][0]
            new_ids, new_mirrors = np.concatenate([[bottom], new_ids[1:]]), np.concatenate([[bottom], new_mirrors[1:]])
        if name == "lower_lip":
            li = ids["midline_lower"][0][np.argmin(np.abs(curves["midline_lower"][:, 1] - a.y_li))]
            new_ids, new_mirrors = np.concatenate([[li], new_ids[1:]]), np.concatenate([[li], new_mirrors[1:]])
        ids[name] = (np.concatenate([new_ids, ids["corner"][0]]), np.concatenate([new_mirrors, ids["corner"][1]]))
    # measurement points not on curves: zygion, gonion (left and mirrored)
    named = face.anatomical_points(a)
    ids["extra"] = points.add(np.array([named["zygion"], named["gonion"]]), fixed=True)
    frontal_fixed = np.array(points.frontal)
    # duplicates between curves (shared endpoints, e.g. midline ends) are removed by construction above except for
    # coincident points that two curves both sampled; merge them
    frontal_fixed, remap = _merge_coincident(frontal_fixed, points.mirror)
    mirror_fixed = remap["mirror"]
    ids = {name: (remap["index"][i], remap["index"][m]) for name, (i, m) in ids.items()}
    fixed_xyz = face.surface(frontal_fixed, a)
    # outline and holes as chart polygons
    outline_half = np.concatenate([curves["outline_top"], curves["outline_bottom"][1:]])
    outline = np.concatenate([outline_half, outline_half[::-1][1:-1] * [-1, 1]])
    eye = curves["eye"]
    mouth = np.concatenate([curves["mouth_upper"], curves["mouth_lower"][::-1][1:]])
    mouth = np.concatenate([mouth, mouth[::-1][1:-1] * [-1, 1]])
    polygons = {
        "outline": PolygonPath(chart.forward(outline)),
        "eye_left": PolygonPath(chart.forward(eye)), "eye_right": PolygonPath(chart.forward(eye * [-1, 1])),
        "mouth": PolygonPath(chart.forward(mouth)),
    }
    # lattice in the chart (left half), inverted to frontal
    rng = np.random.default_rng(seed)
    c_min, c_max = chart.forward(outline)[:, 1].min(), chart.forward(outline)[:, 1].max()
    rows = np.arange(c_min, c_max, spacing * np.sqrt(3) / 2)
    lattice = []
    for r, c in enumerate(rows):
        xs = np.arange(0.55 * spacing + (spacing / 2) * (r % 2), face.X_SIDE + spacing, spacing)
        lattice.append(np.column_stack([xs, np.full(len(xs), c)]))
    lattice = np.concatenate(lattice) + rng.uniform(-0.12, 0.12, (sum(map(len, lattice)), 2)) * spacing
    lattice = lattice[lattice[:, 0] > 0.5 * spacing]
    inside = polygons["outline"].contains_points(lattice) & ~polygons["eye_left"].contains_points(lattice) \
        & ~polygons["mouth"].contains_points(lattice)
    lattice = lattice[inside]
    lattice_frontal = chart.inverse(lattice)
    lattice_xyz = face.surface(lattice_frontal, a)
    distance, _ = cKDTree(fixed_xyz).query(lattice_xyz)
    chart_distance, _ = cKDTree(chart.forward(frontal_fixed)).query(chart.forward(lattice_frontal))
    lattice_frontal = lattice_frontal[(distance > 0.62 * spacing) & (chart_distance > 0.62 * spacing)]
    free = _PointSet()
    free.add(lattice_frontal, fixed=False)
    frontal = np.concatenate([frontal_fixed, np.array(free.frontal)])
    mirror = np.concatenate([mirror_fixed, np.array(free.mirror) + len(frontal_fixed)])
    fixed = np.zeros(len(frontal), bool)
    fixed[: len(frontal_fixed)] = True
    frontal, mirror, fixed = _refine(chart, frontal, mirror, fixed, polygons, a, spacing)
    faces = _triangulate(chart, frontal, polygons)
    frontal = _relax(frontal, faces, fixed, mirror, a, spacing, relax_iterations)
    vertices = face.surface(frontal, a)
    return _assemble(vertices, faces, frontal, mirror, ids, curves, a)


def _refine(chart, frontal, mirror, fixed, polygons, a, spacing, rounds: int = 5):
    """Insert points (mirror pairs) at centroids of triangles whose 3D edges are long: steep regions such as the
    nose underside and the turn under the chin are short in the chart and long on the face."""
    for _ in range(rounds):
        faces = _triangulate(chart, frontal, polygons)
        xyz = face.surface(frontal, a)
        tri = xyz[faces]
        longest = np.max([np.linalg.norm(tri[:, i] - tri[:, (i + 1) % 3], axis=1) for i in range(3)], axis=0)
        centroids = frontal[faces[longest > 1.45 * spacing]].mean(1)
        centroids = centroids[centroids[:, 0] > 0.5 * spacing]
        if not len(centroids):
            break
        candidate_xyz = face.surface(centroids, a)
        distance, _ = cKDTree(xyz).query(candidate_xyz)
        chart_distance, _ = cKDTree(chart.forward(frontal[fixed])).query(chart.forward(centroids))
        keep = (distance > 0.6 * spacing) & (chart_distance > 0.3 * spacing)
        centroids, candidate_xyz = centroids[keep], candidate_xyz[keep]
        drop = {max(i, j) for i, j in cKDTree(candidate_xyz).query_pairs(0.6 * spacing)}
        centroids = centroids[[i for i in range(len(centroids)) if i not in drop]]
        if not len(centroids):
            break
        n = len(frontal)
        pairs = np.empty((2 * len(centroids), 2))
        pairs[0::2], pairs[1::2] = centroids, centroids * [-1, 1]
        added_mirror = n + (np.arange(len(pairs)) ^ 1)
        frontal = np.concatenate([frontal, pairs])
        mirror = np.concatenate([mirror, added_mirror])
        fixed = np.concatenate([fixed, np.zeros(len(pairs), bool)])
    return frontal, mirror, fixed


def _merge_coincident(frontal: np.ndarray, mirror: list[int]) -> tuple[np.ndarray, dict]:
    tree = cKDTree(frontal)
    pairs = tree.query_pairs(1e-6)
    index = np.arange(len(frontal))
    for i, j in sorted(pairs):
        index[max(i, j)] = index[min(i, j)]
    keep = np.unique(index)
    compact = np.full(len(frontal), -1)
    compact[keep] = np.arange(len(keep))
    index = compact[index]
    mirror_new = index[np.asarray(mirror)[keep]]
    return frontal[keep], {"index": index, "mirror": mirror_new}


def _triangulate(chart: _Chart, frontal: np.ndarray, polygons: dict) -> np.ndarray:
    coords = chart.forward(frontal)
    triangles = Delaunay(coords, qhull_options="QJ0 Qbb Qc Qz" if False else "Qbb Qc Qz").simplices
    centroids = coords[triangles].mean(1)
    keep = polygons["outline"].contains_points(centroids)
    for hole in ("eye_left", "eye_right", "mouth"):
        keep &= ~polygons[hole].contains_points(centroids)
    faces = triangles[keep]
    # consistent orientation: normals out of the face (counter-clockwise in the frontal chart seen from the front)
    tri = coords[faces]
    signed = (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
    faces[signed < 0] = faces[signed < 0][:, ::-1]
    # degenerate slivers along the outline (Delaunay of collinear-ish boundary samples)
    tri = coords[faces]
    signed = np.abs((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1]))
    return faces[signed > 1e-9].astype(np.int64)


def _relax(frontal: np.ndarray, faces: np.ndarray, fixed: np.ndarray, mirror: np.ndarray, a: face.Anatomy,
           spacing: float, iterations: int) -> np.ndarray:
    """Tangential umbrella smoothing of the free vertices, keeping mirror symmetry and triangle orientation."""
    n = len(frontal)
    edges = np.unique(_edges(faces), axis=0)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adjacency = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    degree = np.asarray(adjacency.sum(1)).ravel()
    left = (~fixed) & (frontal[:, 0] > 0)
    step = 0.5
    eps = 0.05
    for _ in range(iterations):
        xyz = face.surface(frontal, a)
        target = adjacency @ xyz / degree[:, None]
        delta = target - xyz
        moving = frontal[left]
        jx = (face.surface(moving + [eps, 0], a) - face.surface(moving - [eps, 0], a)) / (2 * eps)
        jy = (face.surface(moving + [0, eps], a) - face.surface(moving - [0, eps], a)) / (2 * eps)
        jacobian = np.stack([jx, jy], axis=2)  # (k, 3, 2)
        jtj = np.einsum("kia,kib->kab", jacobian, jacobian)
        jtd = np.einsum("kia,ki->ka", jacobian, delta[left])
        move = np.linalg.solve(jtj, jtd[..., None])[..., 0] * step
        length = np.linalg.norm(move, axis=1, keepdims=True)
        move *= np.minimum(1, 0.25 * spacing / np.maximum(length, 1e-12))
        candidate = frontal.copy()
        candidate[left] += move
        candidate[mirror[left]] = candidate[left] * [-1, 1]
        if _orientation_ok(candidate, faces):
            frontal = candidate
        else:
            step *= 0.5
    return frontal


def _orientation_ok(frontal: np.ndarray, faces: np.ndarray) -> bool:
    tri = frontal[faces]
    signed = (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
    return bool((signed > 0).all())


def _assemble(vertices, faces, frontal, mirror, ids, curves, a) -> GenericMesh:
    """Feature lines, landmarks, regions and symmetry of the triangulated point set."""
    def full(name: str) -> list[int]:
        """A symmetric open curve from its left-half samples: right end -> midline -> left end."""
        left, right = ids[name]
        return [int(v) for v in np.concatenate([right[::-1], left[1:]])]

    midline = [int(v) for v in ids["midline"][0]]
    key_index = {p: int(np.argmin(np.linalg.norm(curves["midline"] - face.anatomical_points(a)[p], axis=1)))
                 for p in ("glabella", "pronasale", "subnasale", "labrale_superius", "trichion", "nasion")}
    lower = [int(v) for v in ids["midline_lower"][0]]
    lower_index = {p: int(np.argmin(np.linalg.norm(curves["midline_lower"] - face.anatomical_points(a)[p], axis=1)))
                   for p in ("labrale_inferius", "pogonion", "gnathion", "stomion_inferius")}
    eye_left, eye_right = ids["eye"]
    mouth_upper_left, mouth_upper_right = ids["mouth_upper"]
    mouth_lower_left, mouth_lower_right = ids["mouth_lower"]
    mouth_loop = ([int(v) for v in mouth_upper_right[::-1]] + [int(v) for v in mouth_upper_left[1:]]
                  + [int(v) for v in mouth_lower_left[::-1][1:]] + [int(v) for v in mouth_lower_right[1:-1]])
    samples = {
        "brow_left": ([int(v) for v in ids["brow"][0]], False),
        "brow_right": ([int(v) for v in ids["brow"][1]], False),
        "eye_left": ([int(v) for v in eye_left], True),
        "eye_right": ([int(v) for v in eye_right[::-1]], True),
        "nose_bridge": (midline[key_index["glabella"]: key_index["pronasale"] + 1], False),
        "nose_base": (full("nose_base"), False),
        "upper_lip": (full("upper_lip"), False),
        "lower_lip": (full("lower_lip"), False),
        "mouth": (mouth_loop, True),
        "jaw": (full("jaw"), False),
        "midline": (midline, False),
    }
    sample_counts = {"brow_left": 12, "brow_right": 12, "eye_left": 24, "eye_right": 24, "nose_bridge": 16,
                     "nose_base": 16, "upper_lip": 24, "lower_lip": 20, "mouth": 32, "jaw": 40, "midline": 40}
    lines = {name: FeatureLine(tuple(_chain_through(chain, faces, vertices, closed)), closed, sample_counts[name])
             for name, (chain, closed) in samples.items()}
    # hole boundaries must be the eye and mouth lines
    loops = boundary_loops(faces)
    loop_sets = [set(loop) for loop in loops]
    for name in ("eye_left", "eye_right", "mouth"):
        if set(lines[name].vertices) not in loop_sets:
            raise TemplateError(f"generic mesh: the {name} feature line is not a hole boundary")
    extra_left, extra_right = ids["extra"]
    ch_left, ch_right = ids["corner"]
    alare_left, alare_right = ids["nose_base"][0][-1], ids["nose_base"][1][-1]
    landmarks = {
        "eye_outer_left": int(eye_left[len(curves["eye"]) // 2 - 0] if False else eye_left[_ex_index(curves)]),
        "eye_outer_right": int(eye_right[_ex_index(curves)]),
        "eye_inner_left": int(eye_left[0]), "eye_inner_right": int(eye_right[0]),
        "nose_tip": midline[key_index["pronasale"]], "subnasale": midline[key_index["subnasale"]],
        "alar_left": int(alare_left), "alar_right": int(alare_right),
        "mouth_corner_left": int(ch_left[0]), "mouth_corner_right": int(ch_right[0]),
        "upper_lip_mid": midline[key_index["labrale_superius"]], "lower_lip_mid": lower[lower_index["labrale_inferius"]],
        "chin": lower[lower_index["gnathion"]], "glabella": midline[key_index["glabella"]],
    }
    measurement = {
        "trichion": midline[key_index["trichion"]], "glabella": landmarks["glabella"],
        "nasion": midline[key_index["nasion"]], "pronasale": landmarks["nose_tip"], "subnasale": landmarks["subnasale"],
        "labrale_superius": landmarks["upper_lip_mid"], "stomion_superius": midline[-1],
        "stomion_inferius": lower[lower_index["stomion_inferius"]], "labrale_inferius": landmarks["lower_lip_mid"],
        "pogonion": lower[lower_index["pogonion"]], "gnathion": landmarks["chin"],
        "endocanthion_left": landmarks["eye_inner_left"], "endocanthion_right": landmarks["eye_inner_right"],
        "exocanthion_left": landmarks["eye_outer_left"], "exocanthion_right": landmarks["eye_outer_right"],
        "alare_left": landmarks["alar_left"], "alare_right": landmarks["alar_right"],
        "cheilion_left": landmarks["mouth_corner_left"], "cheilion_right": landmarks["mouth_corner_right"],
        "zygion_left": int(extra_left[0]), "zygion_right": int(extra_right[0]),
        "gonion_left": int(extra_left[1]), "gonion_right": int(extra_right[1]),
    }
    regions = _regions(frontal, a)
    template = Template(
        name="default", vertices=vertices, faces=faces, feature_lines=lines, landmarks=landmarks, regions=regions,
        symmetry=np.asarray(mirror, dtype=np.int64),
        description=("Omote generic mesh: procedural mean face (core.synth.generic_mesh), mm, x to the subject's "
                     "left, y up, z out of the face; origin mid-sagittal at inner-canthus height on the ear-canal "
                     "line. Holes: eyes (eyelid margins) and mouth (inner lip contour)."),
    )
    return GenericMesh(template, np.asarray(frontal, dtype=np.float64), measurement)


def _ex_index(curves: dict) -> int:
    eye = curves["eye"]
    return int(np.argmax(eye[:, 0]))


def _regions(frontal: np.ndarray, a: face.Anatomy) -> dict[str, np.ndarray]:
    """face, rigid, jaw, lips, left, right, as vertex ids chosen from the reference frontal coordinates."""
    x, y = frontal[:, 0], frontal[:, 1]
    ax = np.abs(x)
    jaw_distance, _ = face.polyline_distance(np.column_stack([ax, y]), face.jaw_curve(a))
    hair = a.y_tr - 16.0 * (ax / face.X_SIDE) ** 2 - 12.0 * np.clip((ax - 70) / 42, 0, 1) ** 2
    face_region = (jaw_distance < 0.5) & (ax < face.X_SIDE - 5) & (y < hair - 3)
    forehead = (y > a.y_g + 2) & (ax < 65)
    bridge = (y > a.y_prn + 10) & (y <= a.y_g + 2) & (ax < 7.0 + 0.15 * (a.y_g - y))
    from core.synth.postures import jaw_weight

    jaw_region = jaw_weight(frontal, a) > 0.5
    upper = face.upper_lip_contour(a, x) + 0.5
    lower = face.lower_lip_contour(a, x) - 0.5
    lips = (ax <= a.x_ch + 0.5) & (y <= upper) & (y >= lower)
    return {
        "face": np.flatnonzero(face_region), "rigid": np.flatnonzero((forehead | bridge) & face_region),
        "jaw": np.flatnonzero(jaw_region), "lips": np.flatnonzero(lips),
        "left": np.flatnonzero(x > 1e-9), "right": np.flatnonzero(x < -1e-9),
    }


# -- the shipped default ---------------------------------------------------------------------------------------------


def save_generic_mesh(generic: GenericMesh, folder: str | Path) -> Path:
    """Template.save plus the reference frontal coordinates (``frontal.npy``) the face generator needs."""
    folder = generic.template.save(folder)
    np.save(folder / FRONTAL_FILE, generic.frontal.astype(np.float64))
    (folder / "measurement_vertices.json").write_text(
        __import__("json").dumps(generic.measurement_vertices, separators=(",", ":")))
    return folder


@lru_cache(maxsize=1)
def default_generic_mesh() -> GenericMesh:
    """The shipped default template with its frontal coordinates (built if the shipped files are missing)."""
    import json

    from core.resources import resources_dir

    folder = resources_dir() / "templates" / "default"
    if (folder / "template.json").is_file() and (folder / FRONTAL_FILE).is_file():
        template = Template.load(folder)
        frontal = np.load(folder / FRONTAL_FILE)
        measurement = json.loads((folder / "measurement_vertices.json").read_text())
        if frontal.shape == (template.n_vertices, 2):
            return GenericMesh(template, frontal, {k: int(v) for k, v in measurement.items()})
    return build_generic_mesh()


def main() -> None:  # python -m core.synth.generic_mesh : regenerate resources/templates/default
    import json

    from core.resources import resources_dir

    generic = build_generic_mesh()
    save_generic_mesh(generic, resources_dir() / "templates" / "default")
    print(json.dumps(mesh_report(generic.template.vertices, generic.template.faces), indent=1))


if __name__ == "__main__":
    main()
