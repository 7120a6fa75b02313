"""Estimating expressions from a neutral face: the paper's neighbour method and its variants.

The paper (Kuratate, ATR): PCA over all shapes of all postures; the input neutral f_u is projected,
beta = U_k^T (f_u - mu); the database neutrals are ranked by distance to beta in the k-dimensional PC space; the n
nearest subjects give their posture-minus-neutral coefficient differences, combined with weights by rank
(0.50, 0.25, 0.10, 0.10, 0.05); beta_p = beta + sum_i w_i (alpha_{i,p} - alpha_{i,neutral}); each estimated posture
is U_k beta_p + mu.

Beyond the paper: any number of neighbours; uniform, inverse-distance or explicit weights; a whitened (Mahalanobis)
distance; neighbours restricted to a metadata group; and ``keep_detail``, which adds the estimated change
U_k (beta_p - beta) to the input itself, so detail outside the PC subspace (a statue's own shape) is kept.

Neighbours are chosen among the subjects that have a neutral and every posture being estimated, so one set of
neighbours serves all postures (as in the paper).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.database import POSTURES, FaceDatabase, check_posture, in_group
from core.errors import EstimationError, OmoteError
from core.pca import ShapeModel, ShapeSet

ESTIMATE_FILE = "estimate.json"
"""The summary file of an estimate folder (:func:`write_estimate`); a folder holding it may be replaced as a whole."""

PAPER_WEIGHTS = (0.50, 0.25, 0.10, 0.10, 0.05)
WEIGHT_SCHEMES = ("paper", "uniform", "inverse-distance")
METRICS = ("euclidean", "mahalanobis")


@dataclass(frozen=True)
class Neighbour:
    subject: str
    distance: float
    weight: float


@dataclass(frozen=True, eq=False)
class Estimate:
    """The result of one estimation.

    shapes : posture -> (N, 3) float; "neutral" is the input as the method sees it (its reconstruction U_k beta + mu,
        or the input itself with keep_detail), then every estimated posture.
    coefficients : posture -> (k,) beta_p; "neutral" -> beta.
    neighbours : the database subjects used, nearest first, with distance and weight.
    """

    shapes: dict[str, np.ndarray]
    coefficients: dict[str, np.ndarray]
    neighbours: tuple[Neighbour, ...]
    n_components: int
    weights: str
    metric: str
    keep_detail: bool

    @property
    def postures(self) -> tuple[str, ...]:
        """The estimated postures (without neutral), in the canonical order."""
        return tuple(p for p in POSTURES if p in self.shapes and p != "neutral")

    def summary(self) -> dict:
        return {
            "postures": list(self.postures),
            "n_components": self.n_components,
            "weights": self.weights,
            "metric": self.metric,
            "keep_detail": self.keep_detail,
            "neighbours": [
                {"subject": n.subject, "distance": round(n.distance, 6), "weight": round(n.weight, 6)}
                for n in self.neighbours
            ],
            "coefficients": {p: c.round(6).tolist() for p, c in self.coefficients.items()},
        }


def neighbour_weights(distances: np.ndarray, scheme: str | Sequence[float] = "paper") -> np.ndarray:
    """Weights for neighbours sorted nearest first.

    distances : (n,) one input's neighbour distances, or (T, n) for T inputs at once (one row each).
    scheme : "paper" (0.50, 0.25, 0.10, 0.10, 0.05; for fewer than 5 neighbours the leading weights, rescaled to sum
        to 1), "uniform", "inverse-distance" (proportional to 1/d; an exact match at distance 0 takes all the
        weight), or an explicit sequence of one weight per neighbour, used as given (weights that sum to more than 1
        exaggerate the expression).
    Returns weights of the same shape as `distances`.
    """
    distances = np.asarray(distances, dtype=np.float64)
    n = distances.shape[-1] if distances.ndim else 0
    if n == 0:
        raise EstimationError("no neighbours to weight")
    if isinstance(scheme, str):
        if scheme == "paper":
            if n > len(PAPER_WEIGHTS):
                raise EstimationError(
                    f"the paper's weights are defined for up to {len(PAPER_WEIGHTS)} neighbours, not {n}; "
                    "use uniform, inverse-distance or an explicit list"
                )
            weights = np.array(PAPER_WEIGHTS[:n])
            return np.broadcast_to(weights / weights.sum(), distances.shape).copy()
        if scheme == "uniform":
            return np.full(distances.shape, 1.0 / n)
        if scheme == "inverse-distance":
            scale = np.maximum(1.0, distances.max(axis=-1, keepdims=True))
            exact = distances <= 1e-12 * scale
            has_exact = exact.any(axis=-1, keepdims=True)
            with np.errstate(divide="ignore"):
                inverse = np.where(has_exact, exact.astype(float), 1.0 / distances)
            return inverse / inverse.sum(axis=-1, keepdims=True)
        raise EstimationError(f"unknown weights {scheme!r}; use {', '.join(WEIGHT_SCHEMES)} or a list of numbers")
    weights = np.asarray(scheme, dtype=np.float64).ravel()
    if len(weights) != n:
        raise EstimationError(f"{len(weights)} weights given for {n} neighbours")
    if not np.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
        raise EstimationError("weights must be finite, non-negative and not all zero")
    return np.broadcast_to(weights, distances.shape).copy()


def nearest_neighbours(
    beta: np.ndarray,
    neutrals: np.ndarray,
    n_neighbours: int,
    weights: str | Sequence[float] = "paper",
    metric: str = "euclidean",
    variances: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `n_neighbours` database neutrals nearest to `beta` in PC space, and their weights.

    beta : (k,) the input's coefficients. neutrals : (T, k) the candidates' neutral coefficients.
    metric : "euclidean", or "mahalanobis" (each coefficient divided by the square root of its variance).
    Returns (indices into `neutrals` (n,), distances (n,), weights (n,)), nearest first; ties keep candidate order.
    """
    if metric not in METRICS:
        raise EstimationError(f"unknown distance metric {metric!r}; use {' or '.join(METRICS)}")
    difference = neutrals - beta
    if metric == "mahalanobis":
        difference = difference / np.sqrt(variances[: len(beta)])
    distances = np.linalg.norm(difference, axis=1)
    order = np.argsort(distances, kind="stable")[:n_neighbours]
    return order, distances[order], neighbour_weights(distances[order], weights)


def posture_shape(
    model: ShapeModel, neutral: np.ndarray, beta: np.ndarray, delta: np.ndarray, keep_detail: bool
) -> np.ndarray:
    """An estimated posture, (N, 3): U_k (beta + delta) + mu, or with keep_detail the input plus U_k delta."""
    k = len(beta)
    if keep_detail:
        return neutral + (delta @ model.components[:k]).reshape(-1, 3)
    return model.instance(beta + delta)


class ExpressionEstimator:
    """The database side of the estimator, prepared once: the model and every shape's coefficients.

    database : the face database.
    n_components : components of the PCA over all shapes of all postures (count or variance fraction).
    exclude_subjects : subjects left out of the model and the neighbour search (a held-out input).
    shape_set : a prepared ShapeSet over *all* of `database`'s shapes, to build held-out models quickly.
    """

    def __init__(
        self,
        database: FaceDatabase,
        n_components: int | float | None = 50,
        exclude_subjects: Sequence[str] = (),
        shape_set: ShapeSet | None = None,
        model: ShapeModel | None = None,
    ) -> None:
        self.database = database
        unknown = [s for s in exclude_subjects if s not in database.metadata]
        if unknown:
            raise EstimationError(f"cannot hold out unknown subject(s): {', '.join(unknown)}")
        self.excluded = frozenset(exclude_subjects)
        self.rows = database.select(exclude_subjects=self.excluded)
        if len(self.rows) < 2:
            raise EstimationError("fewer than 2 shapes remain after holding out; nothing to build a model from")
        if model is not None:
            if model.n_vertices != database.n_vertices:
                raise EstimationError(f"model has {model.n_vertices} vertices, database {database.n_vertices}")
            shapes = np.asarray(database.shapes[self.rows], dtype=np.float64)
            coefficients = model.project(shapes.reshape(len(self.rows), -1))
        elif shape_set is not None:
            if shape_set.n_shapes != database.n_shapes:
                raise EstimationError("the prepared shape set does not match the database")
            model, every_coefficient = shape_set.fit(self.rows, n_components)
            coefficients = every_coefficient[self.rows]
        else:
            model, coefficients = ShapeSet(database.shapes[self.rows]).fit(None, n_components)
        self.model = model
        self.coefficients = coefficients
        self._row_of = {(database.subjects[r], database.postures[r]): i for i, r in enumerate(self.rows)}

    @property
    def n_components(self) -> int:
        return self.model.n_components

    def candidates(self, postures: Sequence[str], group: str | None = None) -> list[str]:
        """Subjects usable as neighbours: not held out, in `group` (if given), with neutral and every posture."""
        subjects = []
        for subject in self.database.subject_ids:
            if subject in self.excluded:
                continue
            if group is not None and not in_group(self.database.metadata[subject], group):
                continue
            if all((subject, p) in self._row_of for p in ("neutral", *postures)):
                subjects.append(subject)
        return subjects

    def coefficient(self, subject: str, posture: str) -> np.ndarray:
        return self.coefficients[self._row_of[(subject, posture)]]

    def estimate(
        self,
        neutral: np.ndarray,
        n_neighbours: int = 5,
        weights: str | Sequence[float] = "paper",
        metric: str = "euclidean",
        group: str | None = None,
        keep_detail: bool = False,
        postures: Sequence[str] | None = None,
    ) -> Estimate:
        """Estimate the postures of one neutral face.

        neutral : (N, 3) float, in the database's template topology and frame (millimetres).
        postures : which to estimate; default every non-neutral posture of the database.
        """
        template = self.database.template
        try:
            neutral = template.check_shape(neutral, "the input neutral face")
        except OmoteError as error:
            raise EstimationError(str(error)) from None
        if postures is None:
            postures = [p for p in self.database.posture_names if p != "neutral"]
        else:
            postures = [check_posture(p) for p in postures if p != "neutral"]
            missing = [p for p in postures if p not in self.database.posture_names]
            if missing:
                raise EstimationError(f"the database has no {', '.join(missing)} shapes to estimate from")
        if not postures:
            raise EstimationError("the database has only neutral shapes: there is no expression to estimate")
        if isinstance(n_neighbours, bool) or int(n_neighbours) != n_neighbours or n_neighbours < 1:
            raise EstimationError(f"the number of neighbours must be a whole number >= 1, got {n_neighbours}")
        n_neighbours = int(n_neighbours)
        candidates = self.candidates(postures, group)
        if len(candidates) < n_neighbours:
            where = f" in group {group!r}" if group is not None else ""
            raise EstimationError(
                f"{n_neighbours} neighbours asked for, but only {len(candidates)} subject(s){where} have a neutral "
                f"and all of {', '.join(postures)}"
            )
        beta = self.model.project(neutral)
        neutrals = np.array([self.coefficient(s, "neutral") for s in candidates])
        order, distances, weight = nearest_neighbours(beta, neutrals, n_neighbours, weights, metric, self.model.variances)
        chosen = [candidates[i] for i in order]
        coefficients = {"neutral": beta}
        shapes = {"neutral": posture_shape(self.model, neutral, beta, np.zeros_like(beta), keep_detail)}
        for posture in postures:
            changes = np.array([self.coefficient(s, posture) - self.coefficient(s, "neutral") for s in chosen])
            delta = weight @ changes
            coefficients[posture] = beta + delta
            shapes[posture] = posture_shape(self.model, neutral, beta, delta, keep_detail)
        neighbours = tuple(Neighbour(s, float(d), float(w)) for s, d, w in zip(chosen, distances, weight))
        return Estimate(shapes, coefficients, neighbours, self.n_components,
                        weights if isinstance(weights, str) else "explicit", metric, bool(keep_detail))


def estimate_expressions(
    database: FaceDatabase,
    neutral: np.ndarray,
    n_components: int | float | None = 50,
    exclude_subjects: Sequence[str] = (),
    **options,
) -> Estimate:
    """Build the estimator for `database` and estimate the postures of `neutral` (see ExpressionEstimator.estimate)."""
    return ExpressionEstimator(database, n_components, exclude_subjects).estimate(neutral, **options)


# -- output --------------------------------------------------------------------------------------------------------


def check_estimate_folder(folder: str | Path) -> Path:
    """`folder` if :func:`write_estimate` may write it: new, empty, or an earlier estimate folder (it holds
    estimate.json); an OmoteError otherwise (a file, or a folder of something else, which would be replaced)."""
    from core.safefile import refuse_foreign_folder
    from core.jsonfile import check_writable

    folder = Path(folder)
    refuse_foreign_folder(folder, ESTIMATE_FILE, f"an estimate folder (no {ESTIMATE_FILE} in it)", EstimationError)
    if not folder.exists():
        check_writable(folder, "folder for the estimate", EstimationError)
    return folder


def write_estimate(folder: str | Path, estimate: Estimate, faces: np.ndarray, summary: dict | None = None) -> Path:
    """Write `estimate` as ``<posture>.ply`` per posture and estimate.json (`summary` added to its summary) into
    `folder`, as a whole: written beside it and swapped into place, so an earlier estimate there is replaced
    entirely (no stale posture stays) and a failed or killed run leaves it as it was."""
    from core.io import write_mesh
    from core.jsonfile import dumps
    from core.mesh import Mesh
    from core.safefile import atomic_folder

    folder = check_estimate_folder(folder)
    with atomic_folder(folder) as staging:
        for posture in estimate.postures:
            write_mesh(staging / f"{posture}.ply", Mesh(estimate.shapes[posture], faces))
        (staging / ESTIMATE_FILE).write_text(dumps({**(summary or {}), **estimate.summary()}), encoding="utf-8")
    return folder
