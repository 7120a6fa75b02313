"""Alignment helpers shared by annotation and fitting: similarity transforms, closest points on a mesh, a smooth
thin-plate-spline warp. No Qt; numpy and scipy only.

- :func:`similarity_transform` -- least-squares scale, rotation and translation between corresponding points
  (Umeyama 1991; with ``allow_scale=False`` it is the Kabsch rigid fit, which :func:`core.database.rigid_transform`
  uses, so there is one implementation).
- :func:`apply_similarity` -- ``scale * R @ x + t`` over an (n, 3) array.
- :func:`closest_points_on_mesh` -- exact closest point on a triangle mesh for many query points.
  Implementation: VTK's ``vtkStaticCellLocator.FindClosestPoint`` (exact) picks the triangle, one call per point
  (about 11 us each); the position and barycentric coordinates are then recomputed vectorised in numpy (Ericson,
  *Real-Time Collision Detection*, 5.1.5) so they are consistent to rounding. Measured on the default template
  (25,828 triangles, 5,000 points 3 mm off the surface): 0.055 s through the locator against 1.2 s for a
  vectorised KD-tree-of-centroids candidate search with an exactness fallback, identical distances (1e-14).
  Build a :class:`SurfaceIndex` once per mesh and reuse it.
- :class:`ThinPlateWarp` -- a smooth R^3 -> R^3 warp interpolating (or, with smoothing, approximating) landmark
  displacements, over ``scipy.interpolate.RBFInterpolator(kernel="thin_plate_spline")``.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np

from core.errors import OmoteError
from core.mesh import Mesh, vertex_normals
from core.progress import Progress, run


def _points(array, name: str, min_rows: int = 1) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise OmoteError(f"{name} must be an (n, 3) array of points, got shape {array.shape}")
    if len(array) < min_rows:
        raise OmoteError(f"{name} needs at least {min_rows} points, got {len(array)}")
    if not np.isfinite(array).all():
        raise OmoteError(f"{name} has NaN or infinite coordinates")
    return array


# -- similarity ----------------------------------------------------------------------------------------------------


def similarity_transform(
    source: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray | None = None,
    allow_scale: bool = True,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity with ``scale * R @ source_i + t ~ target_i`` (Umeyama 1991).

    Parameters
    ----------
    source, target : (k, 3) float corresponding points (k >= 3 for a unique rotation); not modified.
    weights : (k,) float >= 0, optional per-pair weights.
    allow_scale : False gives the rigid (Kabsch) fit with scale 1.

    Returns
    -------
    scale : float; R : (3, 3) proper rotation (det +1); t : (3,).
    """
    source = _points(source, "source")
    target = _points(target, "target")
    if source.shape != target.shape:
        raise OmoteError(f"source and target must have the same shape, got {source.shape} and {target.shape}")
    if weights is None:
        w = np.full(len(source), 1.0 / len(source))
    else:
        w = np.asarray(weights, dtype=np.float64).ravel()
        if w.shape != (len(source),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
            raise OmoteError(f"weights must be {len(source)} finite non-negative numbers with a positive sum")
        w = w / w.sum()
    source_mean, target_mean = w @ source, w @ target
    x, y = source - source_mean, target - target_mean
    covariance = (y * w[:, None]).T @ x
    u, singular, vt = np.linalg.svd(covariance)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    signs = np.array([1.0, 1.0, d])
    rotation = u @ np.diag(signs) @ vt
    scale = 1.0
    if allow_scale:
        variance = float(w @ np.einsum("ij,ij->i", x, x))
        if variance <= 0:
            raise OmoteError("source points are all at one place: no scale can be estimated")
        scale = float((singular * signs).sum() / variance)
    translation = target_mean - scale * rotation @ source_mean
    return scale, rotation, translation


def apply_similarity(points: np.ndarray, scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``scale * R @ p + t`` for every row p of `points` (n, 3); returns a new (n, 3) array."""
    points = np.asarray(points, dtype=np.float64)
    return scale * points @ np.asarray(rotation, dtype=np.float64).T + np.asarray(translation, dtype=np.float64)


# -- closest points ------------------------------------------------------------------------------------------------


def closest_points_on_triangles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point on triangle (a_i, b_i, c_i) to points_i, all (n, 3). Returns (positions (n, 3),
    barycentric (n, 3)). Ericson's region tests, vectorised; degenerate triangles fall back to their edges."""
    p = np.asarray(points, dtype=np.float64)
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    n = len(p)
    bary = np.empty((n, 3))
    done = np.zeros(n, dtype=bool)

    def assign(mask, u, v, w):
        mask = mask & ~done
        bary[mask, 0], bary[mask, 1], bary[mask, 2] = u[mask], v[mask], w[mask]
        done[mask] = True

    zero, one = np.zeros(n), np.ones(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        assign((d1 <= 0) & (d2 <= 0), one, zero, zero)  # vertex a
        assign((d3 >= 0) & (d4 <= d3), zero, one, zero)  # vertex b
        assign((d6 >= 0) & (d5 <= d6), zero, zero, one)  # vertex c
        t = d1 / (d1 - d3)
        assign((vc <= 0) & (d1 >= 0) & (d3 <= 0), 1 - t, t, zero)  # edge ab
        t = d2 / (d2 - d6)
        assign((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - t, zero, t)  # edge ac
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        assign((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), zero, 1 - t, t)  # edge bc
        denominator = va + vb + vc
        v, w = vb / denominator, vc / denominator
        assign(np.isfinite(v) & np.isfinite(w), 1 - v - w, v, w)  # interior
    if not done.all():  # degenerate leftovers: closest vertex
        rest = ~done
        corners = np.stack([a[rest], b[rest], c[rest]], axis=1)
        nearest = np.argmin(np.linalg.norm(corners - p[rest, None], axis=2), axis=1)
        bary[rest] = np.eye(3)[nearest]
    positions = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    return positions, bary


class SurfaceIndex:
    """A reusable closest-point index of one mesh (a ``vtkStaticCellLocator``). Build once per scan, query often."""

    def __init__(self, mesh: Mesh) -> None:
        from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData, vtkStaticCellLocator

        if mesh.n_faces == 0:
            raise OmoteError("closest points need a mesh with triangles, got a point cloud")
        self.vertices = mesh.vertices
        self.faces = mesh.faces
        points = vtkPoints()
        points.SetData(numpy_to_vtk(np.ascontiguousarray(mesh.vertices), deep=True))
        cells = vtkCellArray()
        offsets = np.arange(0, 3 * mesh.n_faces + 1, 3, dtype=np.int64)
        cells.SetData(numpy_to_vtkIdTypeArray(offsets, deep=True),
                      numpy_to_vtkIdTypeArray(np.ascontiguousarray(mesh.faces.ravel()), deep=True))
        self._polydata = vtkPolyData()
        self._polydata.SetPoints(points)
        self._polydata.SetPolys(cells)
        self._locator = vtkStaticCellLocator()
        self._locator.SetDataSet(self._polydata)
        self._locator.BuildLocator()

    @classmethod
    def build(cls, mesh: Mesh) -> "SurfaceIndex":
        return cls(mesh)

    def query(self, points: np.ndarray):
        """See :func:`closest_points_on_mesh`."""
        from vtkmodules.vtkCommonCore import reference

        points = _points(points, "points", min_rows=0)
        n = len(points)
        face_ids = np.empty(n, dtype=np.int64)
        closest = [0.0, 0.0, 0.0]
        cell, sub, distance2 = reference(0), reference(0), reference(0.0)
        find = self._locator.FindClosestPoint
        for i, point in enumerate(points.tolist()):
            find(point, closest, cell, sub, distance2)
            face_ids[i] = int(cell)
        corners = self.vertices[self.faces[face_ids]]
        positions, bary = closest_points_on_triangles(points, corners[:, 0], corners[:, 1], corners[:, 2])
        return positions, face_ids, bary, np.linalg.norm(positions - points, axis=1)


def closest_points_on_mesh(mesh: Mesh | SurfaceIndex, points: np.ndarray):
    """The exact closest point on the surface of `mesh` to every query point.

    Parameters
    ----------
    mesh : a triangle Mesh, or a :class:`SurfaceIndex` built from one (reuse it for repeated queries).
    points : (n, 3) float, not modified.

    Returns
    -------
    positions : (n, 3) float, on the surface.
    face_ids : (n,) int, the triangle each position lies on.
    barycentric : (n, 3) float, non-negative, summing to 1: ``positions = sum_j bary_j * vertices[faces[face_j]]``.
    distances : (n,) float.
    """
    index = mesh if isinstance(mesh, SurfaceIndex) else SurfaceIndex.build(mesh)
    return index.query(points)


# -- thin-plate-spline warp ----------------------------------------------------------------------------------------


class ThinPlateWarp:
    """A smooth warp of R^3 with ``warp(source_i) ~ target_i``.

    source, target : (k, 3) float (k >= 4 points not all in a plane give a well-posed affine part).
    smoothing : 0 interpolates exactly; larger values trade exactness for smoothness. A float, or (k,) per point
        (e.g. ``lambda / weight`` to down-weight doubtful correspondences while keeping landmarks at 0).

    The warp is identity plus an interpolated displacement field (thin-plate kernel r with a linear polynomial), so
    with no landmarks moved it is the identity, and an affine motion of the landmarks is reproduced exactly.
    """

    def __init__(self, source: np.ndarray, target: np.ndarray, smoothing: float | np.ndarray = 0.0) -> None:
        from scipy.interpolate import RBFInterpolator

        source = _points(source, "source", min_rows=4)
        target = _points(target, "target", min_rows=4)
        if source.shape != target.shape:
            raise OmoteError(f"source and target must have the same shape, got {source.shape} and {target.shape}")
        smoothing = np.asarray(smoothing, dtype=np.float64)
        if smoothing.ndim == 1 and smoothing.shape != (len(source),):
            raise OmoteError(f"smoothing must be a number or {len(source)} numbers, got {smoothing.shape}")
        if not np.isfinite(smoothing).all() or (smoothing < 0).any():
            raise OmoteError("smoothing must be finite and non-negative")
        self.source = source.copy()
        self.target = target.copy()
        self.smoothing = smoothing
        try:
            self._rbf = RBFInterpolator(source, target - source, kernel="thin_plate_spline",
                                        smoothing=smoothing if smoothing.ndim else float(smoothing), degree=1)
        except (ValueError, np.linalg.LinAlgError) as error:
            raise OmoteError(f"thin-plate warp cannot be built from these points ({error})") from None

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Warped copies of `points` (n, 3)."""
        points = _points(points, "points", min_rows=0)
        if len(points) == 0:
            return points.copy()
        return points + self._rbf(points)


# -- statistical shape-model fit -----------------------------------------------------------------------------------


class ShapeFit(NamedTuple):
    """The result of :func:`fit_shape_model`.

    vertices : (N, 3) float, the fitted model instance in the scan's coordinates (``pose`` applied).
    coefficients : (k,) float, the model coefficients (k = the components used).
    pose : (scale, rotation (3, 3), translation (3,)), model frame -> scan coordinates.
    """

    vertices: np.ndarray
    coefficients: np.ndarray
    pose: tuple[float, np.ndarray, np.ndarray]


def boundary_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(m,) bool: triangles touching the mesh boundary (a hole rim or the outer border) by an edge or a vertex."""
    faces = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, inverse, counts = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    open_edge = (counts == 1)[inverse.ravel()]
    vertex = np.zeros(n_vertices, dtype=bool)
    vertex[edges[open_edge].ravel()] = True
    return vertex[faces].any(axis=1) | open_edge.reshape(3, -1).any(axis=0)




def fit_shape_model_job(
    model,
    surface_index: SurfaceIndex,
    landmark_targets: dict[str, np.ndarray],
    template,
    *,
    samples: np.ndarray | None = None,
    n_components: int | None = None,
    gates_mm: tuple[float, ...] = (15.0, 12.0, 10.0, 8.0, 6.0, 5.0, 4.0, 4.0, 3.0, 3.0),
    prior_weight: float = 1.0,
    landmark_weight: float = 25.0,
    rim: np.ndarray | None = None,
    extra_targets: tuple[tuple[np.ndarray, np.ndarray, float], ...] = (),
    starts: np.ndarray | None = None,
    scout_rounds: int = 2,
) -> Generator[Progress, None, ShapeFit]:
    """Fit a linear shape model (similarity pose + k coefficients) to a scan surface and landmark positions
    (generator form: yields a :class:`core.progress.Progress` after every round, so a caller can cancel between
    rounds; :func:`fit_shape_model` runs it to the end).

    Minimises, over the coefficients b and the similarity (s, R, t) from the model frame to the scan,

        sum_landmarks w_L |x_L(b) - y_L|^2  +  sum_samples w_i (n_i . (x_i(b) - y_i))^2 + 0.1 w_i |x_i(b) - y_i|^2
        + prior_weight * sum_k b_k^2 / variance_k

    in the model frame (millimetres, residuals mapped back through the pose), where x(b) = mean + U^T b, y_i is the
    exact closest point of the posed sample vertex on the scan and n_i the scan normal there (point-to-plane, so
    samples can slide along the surface, plus a weak point-to-point term), and w_i a Geman-McClure weight of the
    distance. A correspondence is dropped when it is farther than the round's gate (`gates_mm`, one round each),
    lies on a triangle at the scan's boundary (hole rims, the border), or its scan normal disagrees with the model
    normal by more than 60 degrees (back-facing or folded matches). Each round alternates closest points, a linear
    least-squares (Gauss-Newton, exact here since x is linear in b) solve for b with the pose fixed, and a weighted
    Umeyama refit of the pose; the number of components grows over the rounds (coarse to fine). The Mahalanobis
    prior (divide by the variances) keeps b plausible where the scan says nothing (holes, the mouth opening).

    Parameters
    ----------
    model : a :class:`core.pca.ShapeModel` in `template`'s topology (its shapes in the template frame, mm).
    surface_index : a :class:`SurfaceIndex` of the scan (any unit and pose), or another closest-point search
        with its ``query(points)`` result and ``vertices`` / ``faces`` (core.fitting passes its vectorised one).
    landmark_targets : template landmark name -> (3,) float position on the scan; at least 3, not collinear.
    template : the :class:`core.template.Template` (landmark vertex ids, faces, the ``face`` region).
    samples : (m,) int template vertex ids matched to the surface; default about 1500 vertices of the ``face``
        region.
    n_components : how many leading components to use; all when None.
    prior_weight : scales the prior (larger: closer to the mean shape).
    landmark_weight : weight of each landmark, in units of one surface sample: one number, or (j,) one per landmark
        of `landmark_targets` (in its order).
    rim : (n_scan_faces,) bool, triangles to reject matches on; default :func:`boundary_faces` of the scan.
    extra_targets : (vertex ids (j,), target positions (j, 3) in scan coordinates, weight: one or (j,)) point-to-point terms,
        e.g. a feature line matched to a curve seen on the scan; ids may repeat.
    starts : (j, <= k) float, extra starting coefficients besides the mean (e.g. each posture's mean in the
        model's training set): each start runs `scout_rounds` rounds, the one with the lowest robust energy (sum
        of Geman-McClure distances, 1 per rejected sample, plus the prior) is continued. Guards against the
        local minimum of a dropped jaw read as a closed one.

    Returns
    -------
    :class:`ShapeFit` (vertices (N, 3) in scan coordinates, coefficients (k,), pose). Inputs are not modified.

    Cost: one closest-point query of the samples per round (about 20 ms for 1500 samples) and a k x k solve; with
    ten rounds about 0.5 s on the default template.
    """
    if model.n_vertices != template.n_vertices:
        raise OmoteError(f"the shape model has {model.n_vertices} vertices but template {template.name!r} has "
                         f"{template.n_vertices}: it is not in the template's topology")
    names = [n for n in landmark_targets if n in template.landmarks]
    unknown = [n for n in landmark_targets if n not in template.landmarks]
    if unknown:
        raise OmoteError(f"{', '.join(unknown)}: not landmarks of template {template.name!r}")
    if len(names) < 3:
        raise OmoteError(f"a shape-model fit needs at least 3 landmarks, got {len(names)}")
    targets = _points([landmark_targets[n] for n in names], "landmark targets")
    landmark_ids = np.array([template.landmarks[n] for n in names], dtype=np.int64)
    landmark_weight = np.broadcast_to(np.asarray(landmark_weight, dtype=np.float64), (len(landmark_ids),))
    k_all = model.n_components if n_components is None else int(min(n_components, model.n_components))
    if samples is None:
        face = template.region("face")
        samples = face[:: max(1, len(face) // 1500)]
    samples = np.unique(np.asarray(samples, dtype=np.int64))
    extras = [(np.asarray(ids, dtype=np.int64), _points(points, "extra targets"),
               np.broadcast_to(np.asarray(weight, dtype=np.float64), (len(ids),)))
              for ids, points, weight in extra_targets if len(ids)]
    # work on the vertices that matter: samples, their one-ring triangles (for normals), landmarks, extra ids
    incident = np.isin(template.faces, samples).any(axis=1)
    working = np.unique(np.concatenate([template.faces[incident].ravel(), samples, landmark_ids]
                                       + [ids for ids, _, _ in extras]))
    local = np.full(template.n_vertices, -1, dtype=np.int64)
    local[working] = np.arange(len(working))
    faces = local[template.faces[incident]]
    all_samples = local[samples]
    scout_samples = all_samples[:: max(1, len(all_samples) // 400)]
    landmark_ids = local[landmark_ids]
    extras = [(local[ids], points, weight) for ids, points, weight in extras]
    full_mean = model.mean.reshape(-1, 3)
    full_components = model.components[:k_all].reshape(k_all, -1, 3)  # (k, N, 3), a view
    mean = full_mean[working]
    components = full_components[:, working]
    variances = np.asarray(model.variances[:k_all], dtype=np.float64)
    if rim is None:
        rim = boundary_faces(surface_index.faces, len(surface_index.vertices))
    corners = surface_index.vertices[surface_index.faces]
    scan_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    scan_normals /= np.maximum(np.linalg.norm(scan_normals, axis=1, keepdims=True), 1e-30)

    schedule = np.round(np.geomspace(min(6, k_all), k_all, len(gates_mm))).astype(int)
    schedule = np.maximum.accumulate(np.clip(schedule, 1, k_all))
    state = {"orientation": None}

    flat = components.reshape(k_all, -1)  # (k, 3w)
    by_vertex = np.ascontiguousarray(components.transpose(1, 2, 0))  # (w, 3, k)

    def one_round(coefficients, pose, gate, k, samples=all_samples):
        """One alternation; returns (coefficients, pose, energy before the update)."""
        scale, rotation, translation = pose
        shape = mean + (coefficients @ flat).reshape(-1, 3)
        normals = vertex_normals(shape, faces)[samples]
        posed = apply_similarity(shape[samples], scale, rotation, translation)
        positions, face_ids, _, distances = surface_index.query(posed)
        found = ((positions - translation) @ rotation) / scale  # back into the model frame
        distances = distances / scale
        n_scan = scan_normals[face_ids] @ rotation
        agreement = np.einsum("ij,ij->i", n_scan, normals)
        if state["orientation"] is None:  # scans may be wound either way
            near = distances < gate
            state["orientation"] = 1.0 if (not near.any() or np.median(agreement[near]) >= 0) else -1.0
        orientation = state["orientation"]
        agreement *= orientation
        keep = (distances < gate) & ~rim[face_ids] & (agreement > 0.5)
        sigma = gate / 2.0
        weight = np.where(keep, sigma ** 2 / (sigma ** 2 + distances ** 2), 0.0)
        # robust energy of this state: Geman-McClure of the distances, 1 for every rejected sample
        energy = float(np.where(keep, 1.0 - weight, 1.0).sum())
        # linear system for the first k components in the model frame (the others keep their values)
        active = np.zeros(k_all)
        active[:k] = coefficients[:k]
        base = shape - (active @ flat).reshape(-1, 3)
        landmark_model = ((targets - translation) @ rotation) / scale
        basis = by_vertex[samples][:, :, :k]  # (m, 3, k)
        n_plane = orientation * n_scan
        plane_rows = np.einsum("mjk,mj->mk", basis, n_plane)  # (m, k)
        plane_rhs = np.einsum("mj,mj->m", found - base[samples], n_plane)
        lhs = (plane_rows * weight[:, None]).T @ plane_rows
        rhs = (plane_rows * weight[:, None]).T @ plane_rhs
        point_rows = basis.reshape(-1, k)  # (3m, k)
        point_weight = 0.1 * np.repeat(weight, 3)
        lhs += (point_rows * point_weight[:, None]).T @ point_rows
        rhs += (point_rows * point_weight[:, None]).T @ (found - base[samples]).reshape(-1)
        blocks = [(landmark_ids, landmark_model, landmark_weight)]
        blocks += [(ids, ((points - translation) @ rotation) / scale, w) for ids, points, w in extras]
        for ids, goal, w in blocks:  # w: (j,) per target
            rows = by_vertex[ids][:, :, :k].reshape(-1, k)
            row_weight = np.repeat(w, 3)[:, None]
            lhs += rows.T @ (row_weight * rows)
            rhs += rows.T @ (row_weight[:, 0] * (goal - base[ids]).reshape(-1))
        lhs[np.diag_indices(k)] += prior_weight / variances[:k]
        coefficients = coefficients.copy()
        coefficients[:k] = np.linalg.solve(lhs, rhs)
        # pose refit: weighted similarity of the new shape's matched samples and landmarks onto the scan
        shape = mean + (coefficients @ flat).reshape(-1, 3)
        source = [shape[samples][keep], shape[landmark_ids]]
        goal = [positions[keep], targets]
        pair_weight = [weight[keep], landmark_weight]
        for ids, points, w in extras:
            source.append(shape[ids])
            goal.append(points)
            pair_weight.append(w)
        pose = similarity_transform(np.concatenate(source), np.concatenate(goal), np.concatenate(pair_weight))
        return coefficients, pose, energy

    start_list = [np.zeros(k_all)]
    if starts is not None:
        start_list += [np.asarray(row, dtype=np.float64)[:k_all] for row in np.atleast_2d(starts)]
        start_list = [np.pad(row, (0, k_all - len(row))) for row in start_list]
    scout = min(scout_rounds, len(gates_mm)) if len(start_list) > 1 else 0
    best = None
    rounds = len(start_list) * (scout + 1) * 0.3 + len(gates_mm) - scout  # scout rounds are about 0.3 of a round
    done = 0.0
    for number, start in enumerate(start_list):
        coefficients = start
        pose = similarity_transform((mean + (start @ flat).reshape(-1, 3))[landmark_ids], targets)
        for gate, k in zip(gates_mm[:scout], schedule[:scout]):
            coefficients, pose, _ = one_round(coefficients, pose, gate, k, scout_samples)
        energy = one_round(coefficients, pose, gates_mm[scout - 1], k_all, scout_samples)[2] if scout else 0.0
        if best is None or energy < best[0]:
            best = (energy, coefficients, pose)
        done += (scout + 1) * 0.3
        yield Progress(min(done / rounds, 1.0), f"shape model: start {number + 1} of {len(start_list)}")
    _, coefficients, pose = best
    for gate, k in zip(gates_mm[scout:], schedule[scout:]):
        coefficients, pose, _ = one_round(coefficients, pose, gate, k)
        done += 1.0
        yield Progress(min(done / rounds, 1.0), f"shape model: {k} components, gate {gate:g} mm")
    scale, rotation, translation = pose
    shape = full_mean + np.tensordot(coefficients, full_components, axes=1)
    return ShapeFit(apply_similarity(shape, scale, rotation, translation), coefficients, (scale, rotation, translation))


def fit_shape_model(model, surface_index: SurfaceIndex, landmark_targets: dict[str, np.ndarray], template,
                    **options) -> ShapeFit:
    """:func:`fit_shape_model_job` run to the end (same parameters)."""
    return run(fit_shape_model_job(model, surface_index, landmark_targets, template, **options))
