"""Import the ICT-FaceKit "light" face model as an Omote face database.

The ICT-FaceKit folder, as its authors publish it (github.com/USC-ICT/ICT-FaceKit), holds ``FaceXModel/`` with
``generic_neutral_mesh.obj``, ``identity000.obj`` ... ``identity099.obj`` (100 PCA identity modes),
53 ARKit-named expression shapes (``jawOpen.obj``, ``mouthSmile_L.obj``, ...) and ``vertex_indices.json``
(landmark, rigid and fitting vertex lists). Every OBJ has the same 26719 vertices and 26384 polygons (mostly
quads), in centimetres, x to the subject's left, y up, z out of the face -- Omote's frame, so only the unit changes.

Model conventions (from the authors' ``Scripts/face_model_io.py`` and ``ict_face_model.py``): every identity and
expression OBJ is a *full* mesh, ``generic neutral + mode``; the shape mode is ``mesh - generic_neutral``. A face is
``generic_neutral + sum_k alpha_k identity_mode_k + sum_e w_e expression_mode_e``; identity weights are sampled from
a standard normal (``randomize_identity``: ``np.random.normal(size=K)``), expression weights lie in [0, 1].

What this importer does:

* keeps the face region (vertices 0..9408, polygons 0..9229), splits quads into triangles, converts cm to mm;
* builds the ``ict`` template (:func:`build_ict_template`): eye and mouth lines are the edges of the eye and mouth
  openings as seen from the front (:func:`visible_rim`: the first ring of vertices around each opening's boundary
  loop whose surface faces the front; ICT's lids and lips roll into the openings); brows, nose, lips and jaw
  follow the published 68 Multi-PIE/iBUG landmarks, joined by shortest paths on the mesh graph; the midline runs
  down the sagittal plane from the top of the face region to the upper lip's edge on the mouth line (the opening
  cuts the sagittal line, so a single chain of adjacent vertices cannot continue to the chin: the lower part is left
  out);
* samples identities ``alpha ~ N(0, 1)`` over the identity modes present, and composes the nine postures from
  the expression shapes present with :data:`POSTURE_RECIPES` and a per-subject style (:func:`style_amplitudes`);
* uses whatever identity and expression files are present; the missing ones are listed in the warnings and in
  the database provenance. A recipe term whose expression file is missing is dropped.
"""

from __future__ import annotations

import json
import re
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix, diags
from scipy.sparse.csgraph import dijkstra

from core.database import POSTURES, FaceDatabase
from core.errors import OmoteError
from core.io import read_obj_polygons, read_obj_positions, triangulate_polygon_list
from core.progress import Progress, run, scaled
from core.template import FeatureLine, Template

FACE_VERTEX_COUNT = 9409  # vertices 0..9408 are the face region
FACE_POLYGON_COUNT = 9230  # polygons 0..9229
CM_TO_MM = 10.0
IDENTITY_MODE_COUNT = 100
TEMPLATE_NAME = "ict"

# The 53 expression shapes of ICT-FaceKit (the list in vertex_indices.json), in its order.
ICT_EXPRESSIONS = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
    "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R", "jawForward", "jawLeft",
    "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R", "mouthFrown_L", "mouthFrown_R",
    "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L", "mouthPress_R",
    "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L", "mouthUpperUp_R",
    "noseSneer_L", "noseSneer_R",
)


def _both(name: str, weight: float) -> dict[str, float]:
    return {f"{name}_L": weight, f"{name}_R": weight}


# Expression weights of each posture (before the per-subject style). Each is a reading of the posture in FACS /
# ARKit terms:
#   neutral      : nothing.
#   i            : /i/ spreads the lips (AU20 mouthStretch), corners slightly up (AU12 mouthSmile), jaw almost shut.
#   o            : /o/ rounds the lips (AU22 mouthFunnel) with the jaw half open (AU27 jawOpen).
#   u            : /u/ pushes rounded lips forward (AU18 mouthPucker + mouthFunnel), jaw nearly closed.
#   wide_open    : the jaw dropped as far as the model goes (jawOpen), lips relaxed.
#   clenched     : teeth together, lips drawn apart: upper lip up (mouthUpperUp), lower lip down (mouthLowerDown),
#                  a little lip stretch, the jaw closed (no jawOpen).
#   protrusion   : lips pushed forward: pucker with both lips shrugged out (mouthShrugUpper/Lower) and a little
#                  funnel.
#   open_smile   : lip corners pulled up (mouthSmile) with the cheeks raised (cheekSquint), the upper lip lifted
#                  (mouthUpperUp) and the jaw a third open.
#   closed_smile : lip corners pulled up with the lips kept together (mouthPress), cheeks a little raised.
POSTURE_RECIPES: dict[str, dict[str, float]] = {
    "neutral": {},
    "i": {**_both("mouthStretch", 0.6), **_both("mouthSmile", 0.3), "jawOpen": 0.1},
    "o": {"jawOpen": 0.4, "mouthFunnel": 0.6},
    "u": {"mouthPucker": 0.8, "mouthFunnel": 0.4, "jawOpen": 0.05},
    "wide_open": {"jawOpen": 0.9},
    "clenched": {**_both("mouthUpperUp", 0.6), **_both("mouthLowerDown", 0.6), **_both("mouthStretch", 0.2)},
    "protrusion": {"mouthPucker": 0.7, "mouthShrugUpper": 0.4, "mouthShrugLower": 0.4, "mouthFunnel": 0.2},
    "open_smile": {**_both("mouthSmile", 0.8), **_both("cheekSquint", 0.5), **_both("mouthUpperUp", 0.2),
                   "jawOpen": 0.3},
    "closed_smile": {**_both("mouthSmile", 0.7), **_both("mouthPress", 0.3), **_both("cheekSquint", 0.3)},
}

# Per-subject style: every (posture, expression group) weight is multiplied by exp(STYLE_LOG_SIGMA * z), z ~ N(0,1)
# per subject, and the product clipped to [0, 1] (the range the ICT shapes are modelled for). The identity-driven
# part of z is a fixed random linear map of the identity coefficients; _STYLE_MAP_SEED fixes that map for every
# import, so the same identity always has the same style tendency.
STYLE_LOG_SIGMA = 0.3
_STYLE_MAP_SEED = 20200402
DEFAULT_STYLE_CORRELATION = 0.5


def expression_group(name: str) -> str:
    """The left/right-free name of an expression shape (``mouthSmile_L`` -> ``mouthSmile``)."""
    return re.sub(r"_[LR]$", "", name)


STYLE_GROUPS = tuple(dict.fromkeys(expression_group(name) for name in ICT_EXPRESSIONS))


# -- reading the ICT folder ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class IctModel:
    """The face region of an ICT-FaceKit model, in millimetres.

    neutral : (n, 3) float, the generic neutral face (n = 9409).
    faces : (m, 3) int, the face region's polygons split into triangles.
    identity_modes : (k, n, 3) float, ``identityXXX - neutral`` for the k identity files present.
    identity_indices : (k,) int, which of the 100 modes they are.
    expression_modes : name -> (n, 3) float, ``expression - neutral`` for the expression files present.
    vertex_indices : the parsed ``vertex_indices.json``.
    missing_identity_modes, missing_expressions : what the folder lacks.
    folder : the FaceXModel folder read.
    """

    neutral: np.ndarray
    faces: np.ndarray
    identity_modes: np.ndarray
    identity_indices: np.ndarray
    expression_modes: dict[str, np.ndarray]
    vertex_indices: dict
    missing_identity_modes: tuple[int, ...]
    missing_expressions: tuple[str, ...]
    folder: Path

    def warnings(self) -> list[str]:
        """One line per kind of missing file (empty when the model is complete)."""
        lines = []
        if self.missing_identity_modes:
            lines.append(
                f"ICT-FaceKit at {self.folder}: {len(self.missing_identity_modes)} of {IDENTITY_MODE_COUNT} identity "
                f"modes missing ({_ranges(self.missing_identity_modes)}); sampling from the "
                f"{len(self.identity_indices)} present"
            )
        if self.missing_expressions:
            lines.append(
                f"ICT-FaceKit at {self.folder}: {len(self.missing_expressions)} of {len(ICT_EXPRESSIONS)} expression "
                f"shapes missing ({', '.join(self.missing_expressions)}); recipe terms using them are dropped"
            )
        return lines


def _ranges(numbers: tuple[int, ...]) -> str:
    """'40-99' style listing of sorted integers."""
    parts, start = [], None
    for i, n in enumerate(numbers):
        if start is None:
            start = n
        if i + 1 == len(numbers) or numbers[i + 1] != n + 1:
            parts.append(f"{start:03d}" if start == n else f"{start:03d}-{n:03d}")
            start = None
    return ", ".join(parts)


def find_facex_folder(path: str | Path) -> Path:
    """The ``FaceXModel`` folder, given it or the ICT-FaceKit folder that contains it."""
    path = Path(path)
    if not path.exists():
        raise OmoteError(f"{path}: no such folder (expected an ICT-FaceKit folder or its FaceXModel/)")
    for candidate in (path, path / "FaceXModel"):
        if (candidate / "generic_neutral_mesh.obj").is_file():
            return candidate
    raise OmoteError(f"{path}: not an ICT-FaceKit folder (no generic_neutral_mesh.obj in it or in FaceXModel/)")


def read_ict_model(path: str | Path) -> Generator[Progress, None, IctModel]:
    """Read an ICT-FaceKit folder (generator yielding Progress, returning :class:`IctModel`)."""
    folder = find_facex_folder(path)
    index_path = folder / "vertex_indices.json"
    if not index_path.is_file():
        raise OmoteError(f"{folder}: vertex_indices.json is missing (landmarks are needed for the template)")
    try:
        vertex_indices = json.loads(index_path.read_text(encoding="utf-8"))
        landmarks = vertex_indices["idx_to_landmark_verts"]
        if len(landmarks) != 68:
            raise ValueError(f"{len(landmarks)} landmarks, expected 68")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise OmoteError(f"{index_path}: not a usable ICT vertex_indices.json ({error})") from None
    yield Progress(0.0, "reading generic_neutral_mesh.obj")
    neutral_path = folder / "generic_neutral_mesh.obj"
    neutral_full = read_obj_positions(neutral_path)
    polygons = read_obj_polygons(neutral_path)
    if len(neutral_full) < FACE_VERTEX_COUNT or len(polygons) < FACE_POLYGON_COUNT:
        raise OmoteError(f"{neutral_path}: {len(neutral_full)} vertices and {len(polygons)} faces; the ICT face "
                         f"region needs {FACE_VERTEX_COUNT} and {FACE_POLYGON_COUNT}")
    faces = triangulate_polygon_list(polygons[:FACE_POLYGON_COUNT])
    if faces.max() >= FACE_VERTEX_COUNT:
        raise OmoteError(f"{neutral_path}: the first {FACE_POLYGON_COUNT} faces use vertices beyond the face region")
    neutral = neutral_full[:FACE_VERTEX_COUNT]
    identity_files = [(k, folder / f"identity{k:03d}.obj") for k in range(IDENTITY_MODE_COUNT)]
    present_ids = [(k, p) for k, p in identity_files if p.is_file()]
    present_expressions = [(name, folder / f"{name}.obj") for name in ICT_EXPRESSIONS if (folder / f"{name}.obj").is_file()]
    total = len(present_ids) + len(present_expressions)
    modes = []
    for done, (k, file) in enumerate(present_ids):
        yield Progress(0.05 + 0.95 * done / max(total, 1), f"reading {file.name}")
        modes.append(read_obj_positions(file, len(neutral_full))[:FACE_VERTEX_COUNT] - neutral)
    expressions = {}
    for done, (name, file) in enumerate(present_expressions, start=len(present_ids)):
        yield Progress(0.05 + 0.95 * done / max(total, 1), f"reading {file.name}")
        expressions[name] = (read_obj_positions(file, len(neutral_full))[:FACE_VERTEX_COUNT] - neutral) * CM_TO_MM
    if not modes:
        raise OmoteError(f"{folder}: no identity files (identity000.obj ...); cannot sample faces")
    yield Progress(1.0, "model read")
    present_k = {k for k, _ in present_ids}
    return IctModel(
        neutral=neutral * CM_TO_MM,
        faces=faces,
        identity_modes=np.stack(modes) * CM_TO_MM,
        identity_indices=np.array(sorted(present_k), dtype=np.int64),
        expression_modes=expressions,
        vertex_indices=vertex_indices,
        missing_identity_modes=tuple(k for k in range(IDENTITY_MODE_COUNT) if k not in present_k),
        missing_expressions=tuple(n for n in ICT_EXPRESSIONS if n not in expressions),
        folder=folder,
    )


# -- the template ----------------------------------------------------------------------------------------------------

# Multi-PIE / iBUG 68-point indices (0-based) used below. Point 0 is on the subject's right (ICT x < 0).
_JAW = range(0, 17)
_BROW_RIGHT, _BROW_LEFT = range(17, 22), range(22, 27)
_NOSE_BRIDGE, _NOSE_BASE = range(27, 31), range(31, 36)
_UPPER_LIP = range(48, 55)  # right corner, over the upper lip, to the left corner
_LOWER_LIP = (48, 59, 58, 57, 56, 55, 54)
_LANDMARK_POINTS = {
    "eye_outer_left": 45, "eye_outer_right": 36, "eye_inner_left": 42, "eye_inner_right": 39,
    "nose_tip": 30, "subnasale": 33, "mouth_corner_left": 54, "mouth_corner_right": 48,
    "upper_lip_mid": 51, "lower_lip_mid": 57, "chin": 8,
}


def mesh_graph(vertices: np.ndarray, faces: np.ndarray):
    """Sparse (n, n) matrix of edge lengths of a triangle mesh (symmetric)."""
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    n = len(vertices)
    rows, cols = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    return coo_matrix((np.concatenate([lengths, lengths]), (rows, cols)), shape=(n, n)).tocsr()


def shortest_chain(graph, waypoints: list[int]) -> list[int]:
    """Vertex chain through `waypoints` in order, each leg a shortest path on `graph` (edge-length weights)."""
    chain = [int(waypoints[0])]
    for source, target in zip(waypoints[:-1], waypoints[1:]):
        if source == target:
            continue
        _, predecessors = dijkstra(graph, indices=int(source), return_predecessors=True)
        leg = [int(target)]
        while leg[-1] != source:
            previous = predecessors[leg[-1]]
            if previous < 0:
                raise OmoteError(f"ICT template: no path on the mesh from vertex {source} to {target}")
            leg.append(int(previous))
        chain.extend(reversed(leg[:-1]))
    return chain


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The boundary loops of a manifold triangle mesh, each an ordered (k,) int array of vertex ids."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    neighbours: dict[int, list[int]] = {}
    for a, b in unique[counts == 1].tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    loops, seen = [], set()
    for start in neighbours:
        if start in seen:
            continue
        loop, previous, current = [start], -1, start
        seen.add(start)
        while True:
            ahead = [v for v in neighbours[current] if v != previous and v not in seen]
            if not ahead:
                break
            previous, current = current, ahead[0]
            loop.append(current)
            seen.add(current)
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def visible_rim(graph, normals: np.ndarray, loop: np.ndarray, max_rings: int = 20) -> np.ndarray:
    """The ring of vertices around an opening's boundary `loop` where the surface first faces the front (the
    median of its normals' z, out of the face, is >= 0): the lid's or lip's edge as it is seen, and as a person or a
    landmark detector annotates it on a scan. ICT's eyelids and lips roll into the openings: at the boundary loops
    the normals point back into the head (median z -0.68 at the eyes, -0.82 at the mouth); the rings where they
    turn to the front are the 2nd (eyes) and the 8th (mouth), 2 and 5 mm out from the boundary. The ring comes
    ordered along its own edges; `loop` itself when its surface already faces the front."""
    hops = dijkstra(graph, indices=loop, min_only=True, unweighted=True)
    for k in range(max_rings):
        ring = np.flatnonzero(hops == k)
        if len(ring) >= 3 and np.median(normals[ring, 2]) >= 0.0:
            break
    else:
        raise OmoteError(f"no ring of vertices around an opening of {len(loop)} boundary vertices faces the front")
    if k == 0:
        return np.asarray(loop, dtype=np.int64)
    within = graph[ring][:, ring].tocsr()
    if np.any(np.diff(within.indptr) != 2):
        raise OmoteError(f"the ring {k} vertices around an opening is not a simple loop")
    order, previous = [0], -1
    while len(order) < len(ring):  # walk the loop: each vertex has two neighbours on the ring
        current = order[-1]
        step = next(int(j) for j in within.indices[within.indptr[current]:within.indptr[current + 1]] if j != previous)
        if step == order[0]:
            raise OmoteError(f"the ring {k} vertices around an opening is more than one loop")
        previous = current
        order.append(step)
    return ring[order]


def mirror_map(vertices: np.ndarray, midline_tolerance: float = 1e-3) -> tuple[np.ndarray, float, float]:
    """An involutive vertex map across the sagittal plane x = 0.

    Mutual nearest neighbours of the mirrored positions are paired first; the remaining left (x > tol) and right
    (x < -tol) vertices are paired by a minimum-cost assignment; vertices on the plane, and any left over, map to
    themselves.

    vertices : (n, 3) float. Returns (symmetry (n,) int, mean mirror error, max mirror error) with the error
    ``|mirror(p_i) - p_symmetry(i)|`` in the vertices' unit.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    n = len(vertices)
    mirrored = vertices * np.array([-1.0, 1.0, 1.0])
    _, nearest = cKDTree(vertices).query(mirrored)
    symmetry = np.arange(n)
    on_plane = np.abs(vertices[:, 0]) <= midline_tolerance
    mutual = (nearest[nearest] == np.arange(n)) & ~on_plane & ~on_plane[nearest] & (nearest != np.arange(n))
    symmetry[mutual] = nearest[mutual]
    unpaired = ~mutual & ~on_plane
    left = np.flatnonzero(unpaired & (vertices[:, 0] > 0))
    right = np.flatnonzero(unpaired & (vertices[:, 0] < 0))
    if len(left) and len(right):
        cost = np.linalg.norm(mirrored[left][:, None, :] - vertices[right][None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)
        symmetry[left[rows]] = right[cols]
        symmetry[right[cols]] = left[rows]
    error = np.linalg.norm(mirrored - vertices[symmetry], axis=1)
    return symmetry, float(error.mean()), float(error.max())


def _inside_polygon(points_xy: np.ndarray, polygon_xy: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as PolygonPath

    return PolygonPath(polygon_xy).contains_points(points_xy)


def _alar_vertex(vertices: np.ndarray, normals: np.ndarray, nostril_base: int, nose_tip: int, side: float) -> int:
    """The alare on one side: in a thin horizontal slice just above the nostril base, the vertex of the nose wing
    whose normal points most sideways (the lateral face of the ala, just medial of the alar crease)."""
    y0 = vertices[nostril_base, 1] + 0.25 * (vertices[nose_tip, 1] - vertices[nostril_base, 1])
    x = side * vertices[:, 0]
    candidates = np.flatnonzero((np.abs(vertices[:, 1] - y0) < 2.0) & (x > abs(vertices[nostril_base, 0]))
                                & (x < 3.0 * abs(vertices[nostril_base, 0]))
                                & (vertices[:, 2] > vertices[nostril_base, 2] - 25.0))
    if candidates.size == 0:
        return nostril_base
    return int(candidates[np.argmax(side * normals[candidates, 0])])


def rigid_region(model: IctModel, nose_tip_y: float) -> np.ndarray:
    """Vertices that the expressions hardly move, (k,) int.

    The published ``idx_to_rigid_verts`` meet the face region only at the jaw angles and the chin (24 vertices),
    and the chin moves with ``jawOpen``; so the region is those of them that no present expression moves by more
    than 2 mm at weight 1, plus every vertex above the nose tip that no present expression moves by more than
    0.5 mm (nose bridge, temples, and the forehead when brow shapes are absent).
    """
    published = np.asarray(model.vertex_indices.get("idx_to_rigid_verts", []), dtype=np.int64)
    published = published[(published >= 0) & (published < len(model.neutral))]
    if model.expression_modes:
        movement = np.max([np.linalg.norm(mode, axis=1) for mode in model.expression_modes.values()], axis=0)
    else:
        movement = np.zeros(len(model.neutral))
    still_upper = np.flatnonzero((movement < 0.5) & (model.neutral[:, 1] > nose_tip_y))
    return np.union1d(published[movement[published] < 2.0], still_upper)


def build_ict_template(model: IctModel) -> tuple[Template, dict]:
    """The ``ict`` template from the model's neutral face region, and a report of how it was built.

    Returns (template, report) where report holds the mirror error (mm) and the boundary loop sizes.
    """
    from core.mesh import Mesh

    vertices, faces = model.neutral, model.faces
    landmarks68 = [int(v) for v in model.vertex_indices["idx_to_landmark_verts"]]
    if max(landmarks68) >= len(vertices):
        raise OmoteError("ICT vertex_indices.json: a landmark lies outside the face region")
    graph = mesh_graph(vertices, faces)
    loops = boundary_loops(faces)
    if len(loops) < 4:
        raise OmoteError(f"ICT face region has {len(loops)} boundary loops; expected the outline, two eyes, a mouth")
    loops.sort(key=len)
    outline = loops[-1]
    openings = loops[:3]
    centres = [vertices[loop].mean(axis=0) for loop in openings]
    mouth_index = int(np.argmin([c[1] for c in centres]))
    mouth = openings[mouth_index]
    eyes = [loop for i, loop in enumerate(openings) if i != mouth_index]
    eye_left, eye_right = sorted(eyes, key=lambda loop: -vertices[loop, 0].mean())
    normals = Mesh(vertices, faces).vertex_normals()
    # the lines are the openings' edges as seen, not their boundaries rolled into the head
    mouth_rim, eye_left_rim, eye_right_rim = (visible_rim(graph, normals, loop) for loop in (mouth, eye_left,
                                                                                              eye_right))

    def lm(i: int) -> int:
        return landmarks68[i]

    def loop_from(loop: np.ndarray, start_near: int) -> tuple[int, ...]:
        start = int(np.argmin(np.linalg.norm(vertices[loop] - vertices[start_near], axis=1)))
        ordered = np.roll(loop, -start)
        # orient every loop the same way seen from the front: counter-clockwise in (x, y)
        xy = vertices[ordered][:, :2]
        signed_area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
        if signed_area < 0:
            ordered = np.concatenate([ordered[:1], ordered[1:][::-1]])
        return tuple(int(v) for v in ordered)

    symmetry, mirror_mean, mirror_max = mirror_map(vertices)
    on_plane = np.flatnonzero(np.abs(vertices[:, 0]) <= 1e-3)
    top = int(np.intersect1d(outline, on_plane)[np.argmax(vertices[np.intersect1d(outline, on_plane), 1])])
    mouth_plane = np.intersect1d(mouth_rim, on_plane)
    upper_stomion = int(mouth_plane[np.argmax(vertices[mouth_plane, 1])])
    # the midline is walked on the sagittal vertices only (they form a chain in the symmetric ICT mesh)
    plane_mask = np.zeros(len(vertices))
    plane_mask[on_plane] = 1.0
    sagittal = (diags(plane_mask) @ graph @ diags(plane_mask)).tocsr()
    midline_stops = [top, lm(27), lm(30), lm(33), lm(51), upper_stomion]
    try:
        midline = shortest_chain(sagittal, midline_stops)
    except OmoteError:
        midline = shortest_chain(graph, midline_stops)
    lines = {
        "brow_left": shortest_chain(graph, [lm(i) for i in _BROW_LEFT]),
        "brow_right": shortest_chain(graph, [lm(i) for i in _BROW_RIGHT]),
        "eye_left": loop_from(eye_left_rim, lm(42)),
        "eye_right": loop_from(eye_right_rim, lm(39)),
        "nose_bridge": shortest_chain(graph, [lm(i) for i in _NOSE_BRIDGE]),
        "nose_base": shortest_chain(graph, [lm(i) for i in _NOSE_BASE]),
        "upper_lip": shortest_chain(graph, [lm(i) for i in _UPPER_LIP]),
        "lower_lip": shortest_chain(graph, [lm(i) for i in _LOWER_LIP]),
        "mouth": loop_from(mouth_rim, lm(48)),
        "jaw": shortest_chain(graph, [lm(i) for i in _JAW]),
        "midline": midline,
    }
    feature_lines = {
        name: FeatureLine(tuple(chain), closed=name in ("eye_left", "eye_right", "mouth")) for name, chain in lines.items()
    }
    landmarks = {name: lm(i) for name, i in _LANDMARK_POINTS.items()}
    landmarks["alar_left"] = _alar_vertex(vertices, normals, lm(35), lm(30), +1.0)
    landmarks["alar_right"] = int(symmetry[landmarks["alar_left"]])
    brow_y = 0.5 * (vertices[lm(21), 1] + vertices[lm(22), 1])
    above_nasion = on_plane[vertices[on_plane, 1] > vertices[lm(27), 1]]
    landmarks["glabella"] = int(above_nasion[np.argmin(np.abs(vertices[above_nasion, 1] - brow_y))])

    xy = vertices[:, :2]
    front = vertices[:, 2] > vertices[[lm(48), lm(54)], 2].min() - 15.0
    lip_outline = np.array([vertices[lm(i), :2] for i in range(48, 60)])
    lips = np.flatnonzero((_inside_polygon(xy, lip_outline) & front) | np.isin(np.arange(len(vertices)), mouth))
    mouth_y = vertices[[lm(48), lm(54)], 1].mean()
    jaw_outline = np.array([vertices[lm(i), :2] for i in range(3, 14)]
                           + [[vertices[lm(13), 0], mouth_y], [vertices[lm(3), 0], mouth_y]])
    jaw = np.flatnonzero(_inside_polygon(xy, jaw_outline) & (vertices[:, 2] > vertices[lm(8), 2] - 60.0))
    rigid = rigid_region(model, vertices[lm(30), 1])
    template = Template(
        name=TEMPLATE_NAME,
        vertices=vertices,
        faces=faces,
        feature_lines=feature_lines,
        landmarks=landmarks,
        regions={"face": np.arange(len(vertices)), "rigid": rigid, "jaw": jaw, "lips": lips},
        symmetry=symmetry,
        description=(
            "ICT-FaceKit light, face region (vertices 0-9408), generic neutral in mm; eye and mouth lines are the "
            "openings' edges seen from the front (the first ring around each boundary loop that faces the front), "
            "the other lines follow the Multi-PIE 68 landmarks (shortest paths "
            "between them); the midline stops at the mouth opening; alar points and glabella from geometry; "
            "rigid = vertices the expressions hardly move (see core.synth.ict.rigid_region). Derived from ICT data (MIT licence): never shipped."
        ),
    )
    report = {
        "mirror_error_mean_mm": round(mirror_mean, 4),
        "mirror_error_max_mm": round(mirror_max, 4),
        "boundary_loops": [len(outline), len(eye_left), len(eye_right), len(mouth)],
        "rigid_vertices_in_face": int(len(rigid)),
    }
    return template, report


def install_ict_template(template: Template) -> Path:
    """Save the ICT template into the user cache (``cache_dir()/templates/ict``), so ``load_template("ict")``
    finds it. ICT-derived data never goes into the repository."""
    from core.resources import cache_dir

    return template.save(cache_dir() / "templates" / TEMPLATE_NAME)


# -- sampling subjects and postures ----------------------------------------------------------------------------------


def _style_map(n_identity_modes: int = IDENTITY_MODE_COUNT) -> np.ndarray:
    """The fixed (postures, style groups, identity modes) linear map from identity coefficients to style."""
    generator = np.random.default_rng(_STYLE_MAP_SEED)
    return generator.standard_normal((len(POSTURES), len(STYLE_GROUPS), n_identity_modes))


def style_amplitudes(
    identity_coefficients: np.ndarray,
    identity_indices: np.ndarray,
    noise: np.ndarray,
    style_correlation: float,
) -> np.ndarray:
    """Per-subject multipliers of the recipe weights, (postures, style groups).

    ``amplitude = exp(STYLE_LOG_SIGMA * (sqrt(c) * z_identity + sqrt(1 - c) * z_noise))`` with ``c`` the style
    correlation: ``z_identity`` is the fixed map :func:`_style_map` of the identity coefficients present (scaled to
    unit variance), ``z_noise`` the subject's own standard normal draws. ``c = 1``: style is a smooth function of
    identity (similar neutrals, similar expressions); ``c = 0``: style is independent of identity. ``c`` is the share
    of the log-amplitude variance that identity explains.

    identity_coefficients : (k,) float, weights of the identity modes present.
    identity_indices : (k,) int, which of the 100 modes they are.
    noise : (postures, style groups) float, standard normal.
    """
    if not 0.0 <= style_correlation <= 1.0:
        raise OmoteError(f"style correlation must lie in [0, 1], got {style_correlation}")
    weights = _style_map()[:, :, identity_indices]
    z_identity = weights @ identity_coefficients / np.sqrt(max(len(identity_indices), 1))
    z = np.sqrt(style_correlation) * z_identity + np.sqrt(1.0 - style_correlation) * noise
    return np.exp(STYLE_LOG_SIGMA * z)


def posture_weights(amplitudes: np.ndarray, available: set[str]) -> dict[str, dict[str, float]]:
    """Expression weights of every posture for one subject: recipe x amplitude, clipped to [0, 1], terms whose
    expression is not in `available` dropped. amplitudes : (postures, style groups)."""
    group_index = {group: g for g, group in enumerate(STYLE_GROUPS)}
    result = {}
    for p, posture in enumerate(POSTURES):
        result[posture] = {
            name: float(np.clip(weight * amplitudes[p, group_index[expression_group(name)]], 0.0, 1.0))
            for name, weight in POSTURE_RECIPES[posture].items() if name in available
        }
    return result


def dropped_recipe_terms(available: set[str]) -> dict[str, list[str]]:
    """posture -> recipe terms that cannot be used because their expression file is missing."""
    dropped = {posture: [n for n in recipe if n not in available] for posture, recipe in POSTURE_RECIPES.items()}
    return {posture: names for posture, names in dropped.items() if names}


def sample_subject(model: IctModel, generator: np.random.Generator, style_correlation: float):
    """One subject's nine shapes.

    Returns (shapes (9, n, 3) float mm in POSTURES order, identity coefficients (k,), weights per posture).
    """
    coefficients = generator.standard_normal(IDENTITY_MODE_COUNT)[model.identity_indices]
    noise = generator.standard_normal((len(POSTURES), len(STYLE_GROUPS)))
    amplitudes = style_amplitudes(coefficients, model.identity_indices, noise, style_correlation)
    weights = posture_weights(amplitudes, set(model.expression_modes))
    neutral = model.neutral + np.tensordot(coefficients, model.identity_modes, axes=1)
    shapes = np.empty((len(POSTURES), *neutral.shape))
    for p, posture in enumerate(POSTURES):
        shapes[p] = neutral
        for name, weight in weights[posture].items():
            shapes[p] += weight * model.expression_modes[name]
    return shapes, coefficients, weights


def import_ict(
    path: str | Path,
    subjects: int = 50,
    seed: int = 0,
    style_correlation: float = DEFAULT_STYLE_CORRELATION,
    model: IctModel | None = None,
) -> Generator[Progress, None, FaceDatabase]:
    """Build a face database of `subjects` sampled ICT identities in the nine postures.

    A generator yielding Progress (warnings about missing files come as messages starting with ``warning:``) and
    returning the :class:`FaceDatabase` (template ``ict``, shapes in mm). `model` skips reading when the caller
    already holds the :class:`IctModel` of `path`. Subject k's draws come from its own seed stream, so the first
    subjects are the same whatever `subjects` is.
    """
    if int(subjects) != subjects or subjects < 1:
        raise OmoteError(f"the number of subjects must be a whole number >= 1, got {subjects}")
    if not 0.0 <= float(style_correlation) <= 1.0:
        raise OmoteError(f"--style-correlation must lie in [0, 1], got {style_correlation}")
    if model is None:
        model = yield from scaled(read_ict_model(path), 0.0, 0.6)
    for line in model.warnings():
        yield Progress(0.6, f"warning: {line}")
    yield Progress(0.62, "building the ICT template")
    template, template_report = build_ict_template(model)
    streams = np.random.SeedSequence(int(seed)).spawn(int(subjects))
    shapes, subject_ids, posture_names = [], [], []
    for k, stream in enumerate(streams):
        if k % 5 == 0:
            yield Progress(0.7 + 0.3 * k / subjects, f"sampling subject {k + 1} of {subjects}")
        subject_shapes, _, _ = sample_subject(model, np.random.default_rng(stream), float(style_correlation))
        subject = f"ict{k:03d}"
        shapes.append(subject_shapes.astype(np.float32))
        subject_ids += [subject] * len(POSTURES)
        posture_names += list(POSTURES)
    available = set(model.expression_modes)
    provenance = {
        "source": "ICT-FaceKit light (USC ICT, MIT licence)",
        "folder": str(model.folder),
        "seed": int(seed),
        "subjects": int(subjects),
        "style_correlation": float(style_correlation),
        "style_log_sigma": STYLE_LOG_SIGMA,
        "units": "converted from cm to mm (x10)",
        "identity_modes_used": len(model.identity_indices),
        "missing_identity_modes": list(model.missing_identity_modes),
        "missing_expressions": list(model.missing_expressions),
        "dropped_recipe_terms": dropped_recipe_terms(available),
        "recipes": POSTURE_RECIPES,
        "warnings": model.warnings(),
        "template": template_report,
    }
    metadata = {s: {"sex": "unknown", "group": "unknown", "notes": f"ICT-FaceKit sample, seed {seed}"}
                for s in dict.fromkeys(subject_ids)}
    database = FaceDatabase(template, np.concatenate(shapes), subject_ids, posture_names, metadata, provenance)
    yield Progress(1.0, "done")
    return database


def import_ict_database(path: str | Path, subjects: int = 50, seed: int = 0,
                        style_correlation: float = DEFAULT_STYLE_CORRELATION) -> FaceDatabase:
    """Plain-function form of :func:`import_ict`."""
    return run(import_ict(path, subjects, seed, style_correlation))
