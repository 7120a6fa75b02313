"""Principal component analysis of face shapes: the ShapeModel.

The paper writes the covariance as F F^T over 3N dimensions. With 3N near 30,000 that matrix would take 7 GB, so the
model is built from the M x M Gram matrix of the centred shapes instead (M = number of shapes): its eigenvectors give
the left singular vectors, and the components follow as ``V^T X / s``. This is exact (it is the SVD, computed through
the smaller side), not an approximation. When only k components are asked for and k is much smaller than M, only k
eigenpairs are computed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse.linalg

from core.errors import ModelError
from core.npzfile import read_npz

MODEL_FORMAT = "omote-shape-model"
MODEL_VERSION = 1


def _as_matrix(shapes: np.ndarray) -> np.ndarray:
    """(M, N, 3) or (M, 3N) shapes as a float64 (M, 3N) matrix (a copy)."""
    shapes = np.asarray(shapes)
    if shapes.ndim == 3 and shapes.shape[2] == 3:
        matrix = shapes.reshape(len(shapes), -1)
    elif shapes.ndim == 2:
        matrix = shapes
    else:
        raise ModelError(f"shapes must be (M, N, 3) or (M, 3N), got {shapes.shape}")
    matrix = np.array(matrix, dtype=np.float64)
    if not np.isfinite(matrix).all():
        raise ModelError("shapes contain NaN or infinite coordinates")
    return matrix


@dataclass(frozen=True, eq=False)
class ShapeModel:
    """A linear shape model: ``shape = mean + components.T @ coefficients``.

    mean : (3N,) float64, the mean shape flattened (x1, y1, z1, x2, ...).
    components : (k, 3N) float64, orthonormal rows, by decreasing variance.
    variances : (k,) float64, the variance along each component (eigenvalues of the sample covariance, ddof=1).
    total_variance : the sum of all eigenvalues of the sample covariance, also those not kept.
    n_samples : the number of shapes the model was built from.
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    total_variance: float
    n_samples: int

    def __post_init__(self) -> None:
        for name in ("mean", "components", "variances"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        if self.components.ndim != 2 or self.components.shape[1] != self.mean.shape[0]:
            raise ModelError(f"components {self.components.shape} do not match the mean {self.mean.shape}")
        if self.variances.shape != (self.components.shape[0],):
            raise ModelError(f"{len(self.variances)} variances for {len(self.components)} components")

    # -- construction ------------------------------------------------------------------------------------------------

    @classmethod
    def from_shapes(cls, shapes: np.ndarray, n_components: int | float | None = None) -> "ShapeModel":
        """Build the model from shapes.

        Parameters
        ----------
        shapes : (M, N, 3) or (M, 3N) float
        n_components : int k (at most M - 1), a float in (0, 1] meaning the fewest components that explain that
            fraction of the variance, or None for all components with non-zero variance.
        """
        return ShapeSet(shapes).model(n_components=n_components)

    # -- the statistical API -------------------------------------------------------------------------------------

    @property
    def n_components(self) -> int:
        return int(len(self.components))

    @property
    def n_vertices(self) -> int:
        return int(self.mean.shape[0] // 3)

    @property
    def variance_ratio(self) -> np.ndarray:
        """(k,) fraction of the total variance explained by each component."""
        if self.total_variance <= 0:
            return np.zeros(self.n_components)
        return self.variances / self.total_variance

    @property
    def mean_shape(self) -> np.ndarray:
        """(N, 3) the mean shape."""
        return self.mean.reshape(-1, 3).copy()

    def truncated(self, n_components: int | float) -> "ShapeModel":
        """The same model keeping only the leading components (count or variance fraction)."""
        k = self.components_for(n_components)
        return ShapeModel(self.mean, self.components[:k], self.variances[:k], self.total_variance, self.n_samples)

    def components_for(self, n_components: int | float | None) -> int:
        """How many components a request (count, variance fraction or None = all) means for this model."""
        if n_components is None:
            return self.n_components
        wanted = _component_request(n_components, self.n_components)
        if isinstance(wanted, float):
            cumulative = np.cumsum(self.variance_ratio)
            return int(min(np.searchsorted(cumulative, wanted - 1e-12) + 1, self.n_components))
        return wanted

    def _vectors(self, shapes: np.ndarray) -> np.ndarray:
        shapes = np.asarray(shapes, dtype=np.float64)
        single = shapes.ndim == 2 and shapes.shape[1] == 3 and shapes.size == self.mean.size
        if single or shapes.ndim == 1:
            shapes = shapes.reshape(1, -1)
        elif shapes.ndim == 3:
            shapes = shapes.reshape(len(shapes), -1)
        if shapes.shape[1] != self.mean.size:
            raise ModelError(
                f"shape has {shapes.shape[1] // 3} vertices but the model has {self.n_vertices}"
            )
        if not np.isfinite(shapes).all():
            raise ModelError("shape has NaN or infinite coordinates")
        return shapes

    def project(self, shape: np.ndarray, n_components: int | None = None) -> np.ndarray:
        """Coefficients of `shape` in the model's principal subspace: beta = U_k^T (f - mu).

        Parameters
        ----------
        shape : (N, 3), (3N,) or a stack (M, N, 3) float
        n_components : how many leading components to use; all when None.

        Returns
        -------
        (k,) float, or (M, k) for a stack.
        """
        k = self.components_for(n_components)
        vectors = self._vectors(shape)
        coefficients = (vectors - self.mean) @ self.components[:k].T
        stacked = np.asarray(shape).ndim == 3 or (np.asarray(shape).ndim == 2 and np.asarray(shape).shape[1] != 3)
        return coefficients if stacked else coefficients[0]

    def instance(self, coefficients: np.ndarray) -> np.ndarray:
        """The shape U_k beta + mu for coefficients (k,) -> (N, 3), or (M, k) -> (M, N, 3); k may be fewer than all."""
        coefficients = np.asarray(coefficients, dtype=np.float64)
        single = coefficients.ndim == 1
        coefficients = np.atleast_2d(coefficients)
        k = coefficients.shape[1]
        if k > self.n_components:
            raise ModelError(f"{k} coefficients for a model with {self.n_components} components")
        if not np.isfinite(coefficients).all():
            raise ModelError("coefficients contain NaN or infinite values")
        shapes = (coefficients @ self.components[:k] + self.mean).reshape(len(coefficients), -1, 3)
        return shapes[0] if single else shapes

    def reconstruct(self, shape: np.ndarray, n_components: int | None = None) -> np.ndarray:
        """The model's closest shape to `shape`: instance(project(shape)), same layout as the input."""
        return self.instance(self.project(shape, n_components))

    # -- persistence -------------------------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        np.savez(
            path,
            format=np.array(MODEL_FORMAT),
            version=np.array(MODEL_VERSION),
            mean=self.mean,
            components=self.components,
            variances=self.variances,
            total_variance=np.array(self.total_variance),
            n_samples=np.array(self.n_samples),
        )
        return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> "ShapeModel":
        """The model saved at `path` by :meth:`save`; ModelError for anything else.

        The archive's declared sizes and array headers are checked before anything is loaded
        (:func:`core.npzfile.read_npz`): a zip bomb or a header declaring 10^13 values is an error line, not a
        MemoryError."""
        path = Path(path)
        arrays = read_npz(path, "model file", ModelError)
        missing = [name for name in _MODEL_ARRAYS if name not in arrays]
        if "format" in arrays and (arrays["format"].dtype.kind != "U" or str(arrays["format"]) != MODEL_FORMAT):
            raise ModelError(f"{path}: not an Omote shape model")
        if missing:
            raise ModelError(f"{path}: not an Omote shape model (no {', '.join(missing)})")
        for name in ("version", "total_variance", "n_samples"):
            if arrays[name].shape != () or arrays[name].dtype.kind not in "iuf":
                raise ModelError(f"{path}: unreadable model file ({name} is not a number)")
        if arrays["version"] != MODEL_VERSION:
            raise ModelError(f"{path}: model version {arrays['version']} is not supported")
        for name in ("mean", "components", "variances"):
            if arrays[name].dtype.kind not in "iuf":
                raise ModelError(f"{path}: unreadable model file ({name} is not an array of numbers)")
        try:
            return cls(arrays["mean"], arrays["components"], arrays["variances"],
                       float(arrays["total_variance"]), int(arrays["n_samples"]))
        except (ValueError, OverflowError) as error:
            raise ModelError(f"{path}: unreadable model file ({error})") from None


_MODEL_ARRAYS = ("format", "version", "mean", "components", "variances", "total_variance", "n_samples")


def _eigh(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and eigenvectors of a symmetric matrix, by numpy's LAPACK ?syevd, which releases the
    GIL: scipy.linalg.eigh holds it, so a model built in a worker of the GUI froze its UI thread for the whole
    decomposition (~1.6 s for 900 shapes; numpy's worst heartbeat gap meanwhile: ~25 ms)."""
    return np.linalg.eigh(matrix)


class ShapeSet:
    """Shapes prepared for building many exact models from subsets of them (leave-one-out, hold-outs, groups).

    The Gram matrix of all shapes is computed once, after subtracting the overall mean (which keeps its entries small
    and costs no precision). The exact model of any subset then follows without another pass over the data:

    * a subset that leaves out few shapes (a held-out subject): in the basis of the full model every shape has
      coordinates y_j, and the subset's covariance there is ``diag(s^2) - B B^T`` with B of rank (left-out + 1).
      Its leading eigenpairs come from ARPACK (``scipy.sparse.linalg.eigsh``) on that operator, whose product with
      a vector costs O(M): exact to machine precision, and about ten times faster than a dense eigen-decomposition;
    * any other subset: a dense eigen-decomposition of its centred Gram matrix, which follows from the full Gram
      matrix in O(m^2).

    shapes : (M, N, 3) or (M, 3N) float
    """

    DOWNDATE_LIMIT = 64  # most shapes left out for the low-rank route

    def __init__(self, shapes: np.ndarray) -> None:
        matrix = _as_matrix(shapes)
        if len(matrix) < 2:
            raise ModelError(f"a shape model needs at least 2 shapes, got {len(matrix)}")
        self.offset = matrix.mean(axis=0)
        matrix -= self.offset
        self.matrix = matrix  # (M, 3N), shifted by `offset`
        self.gram = matrix @ matrix.T  # numpy uses a symmetric rank-k update for A @ A.T
        self._basis: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_shapes(self) -> int:
        return int(len(self.matrix))

    def _full_basis(self) -> tuple[np.ndarray, np.ndarray]:
        """(s^2 (r,), Y (M, r)): eigenvalues of the full centred Gram matrix and every shape's coordinates."""
        if self._basis is None:
            eigenvalues, eigenvectors = _eigh(self.gram)  # already centred
            order = np.argsort(eigenvalues)[::-1]
            eigenvalues, eigenvectors = eigenvalues[order], eigenvectors[:, order]
            keep = eigenvalues > max(float(eigenvalues[0]), 0.0) * self.n_shapes * np.finfo(float).eps * 10
            self._basis = (eigenvalues[keep], eigenvectors[:, keep] * np.sqrt(eigenvalues[keep]))
        return self._basis

    def _decompose(self, rows: np.ndarray, n_components: int | float | None):
        """Eigen-decomposition of the subset's covariance.

        Returns (eigenvalues (k,), weights (M, k), coefficients (M, k), total) where the components are
        ``weights.T @ matrix`` and ``coefficients`` are every shape's coefficients in the subset's model.
        """
        m = len(rows)
        wanted = _component_request(n_components, m - 1)
        left_out = self.n_shapes - m
        if isinstance(wanted, int) and 0 < left_out <= self.DOWNDATE_LIMIT:
            squared, coordinates = self._full_basis()
            if wanted < len(squared) - 1:
                return self._downdate(rows, wanted, squared, coordinates)
        return self._dense(rows, wanted)

    def _downdate(self, rows, k, squared, coordinates):
        m = len(rows)
        outside = np.setdiff1d(np.arange(self.n_shapes), rows)
        centre = coordinates[rows].mean(axis=0)
        update = np.column_stack([coordinates[outside].T, np.sqrt(m) * centre])  # (r, left out + 1)
        r = len(squared)
        operator = scipy.sparse.linalg.LinearOperator(
            (r, r), dtype=np.float64,
            matvec=lambda x: squared * x.ravel() - update @ (update.T @ x.ravel()),
            matmat=lambda x: squared[:, None] * x - update @ (update.T @ x),
        )
        start = np.ones(r) / np.sqrt(r)  # a fixed start keeps results identical run to run
        try:
            eigenvalues, eigenvectors = scipy.sparse.linalg.eigsh(operator, k=k, which="LA", v0=start)
        except scipy.sparse.linalg.ArpackError:
            return self._dense(rows, k)
        order = np.argsort(eigenvalues)[::-1]
        eigenvalues, eigenvectors = eigenvalues[order], eigenvectors[:, order]
        tolerance = max(float(eigenvalues[0]), 0.0) * m * np.finfo(float).eps * 10
        keep = eigenvalues > tolerance
        eigenvalues, eigenvectors = eigenvalues[keep], eigenvectors[:, keep]
        if len(eigenvalues) == 0:
            raise ModelError("the shapes do not vary: every shape is the same")
        total = float(squared.sum() - (update**2).sum()) / (m - 1)
        # The full basis vectors are (U / s)^T X with Y = U s, so eigenvector w of the subset's covariance is the
        # component ((Y / s^2) w)^T X.
        weights = (coordinates / squared) @ eigenvectors
        coefficients = (coordinates - centre) @ eigenvectors
        return eigenvalues, weights, coefficients, total

    def _dense(self, rows, wanted):
        m = len(rows)
        gram = self.gram[np.ix_(rows, rows)]
        row_means = gram.mean(axis=0)
        centred = gram - row_means[:, None] - row_means[None, :] + row_means.mean()
        centred = (centred + centred.T) / 2
        total = float(np.trace(centred)) / (m - 1)
        eigenvalues, eigenvectors = _eigh(centred)
        order = np.argsort(eigenvalues)[::-1]
        eigenvalues, eigenvectors = eigenvalues[order], eigenvectors[:, order]
        # Discard the null space: centring removes one dimension, and duplicate shapes remove more.
        tolerance = max(float(eigenvalues[0]), 0.0) * m * np.finfo(float).eps * 10
        keep = eigenvalues > tolerance
        eigenvalues, eigenvectors = eigenvalues[keep], eigenvectors[:, keep]
        if len(eigenvalues) == 0:
            raise ModelError("the shapes do not vary: every shape is the same")
        if isinstance(wanted, float):
            explained = np.cumsum(eigenvalues) / (total * (m - 1))
            wanted = int(np.searchsorted(explained, wanted - 1e-12) + 1)
        k = min(wanted, len(eigenvalues))
        eigenvalues = eigenvalues[:k]
        # Eigenvectors of the centred Gram matrix are orthogonal to the ones vector, so the subset mean drops out
        # of the components; scattering the weights over all rows avoids copying the rows out of the matrix.
        weights = np.zeros((self.n_shapes, k))
        weights[rows] = eigenvectors[:, :k] / np.sqrt(eigenvalues)
        # coefficient of shape j: sum_r w_r (G[r, j] - mean_r' G[r, r']), r over rows
        coefficients = self.gram @ weights - row_means @ weights[rows]
        return eigenvalues, weights, coefficients, total

    def model(self, rows: np.ndarray | None = None, n_components: int | float | None = None) -> ShapeModel:
        """The exact PCA model of the shapes `rows` (all when None); see `ShapeModel.from_shapes`."""
        return self.fit(rows, n_components)[0]

    def fit(self, rows: np.ndarray | None = None, n_components: int | float | None = None) -> tuple[ShapeModel, np.ndarray]:
        """The model of `rows` and the coefficients of *every* shape of the set in it, (M, k).

        The coefficients come from the Gram matrix, so shapes outside `rows` (a held-out subject) cost nothing more.
        """
        rows = np.arange(self.n_shapes) if rows is None else np.unique(np.asarray(rows, dtype=np.int64))
        m = len(rows)
        if m < 2:
            raise ModelError(f"a shape model needs at least 2 shapes, got {m}")
        if rows[0] < 0 or rows[-1] >= self.n_shapes:
            raise ModelError(f"shape rows must lie in [0, {self.n_shapes - 1}]")
        eigenvalues, weights, coefficients, total = self._decompose(rows, n_components)
        components = weights.T @ self.matrix
        signs = _sign_convention(components)
        components *= signs[:, None]
        coefficients = coefficients * signs
        selector = np.zeros(self.n_shapes)
        selector[rows] = 1.0 / m
        mean = self.offset + selector @ self.matrix
        return ShapeModel(mean, components, eigenvalues / (m - 1), total, m), coefficients


def _component_request(n_components: int | float | None, rank_limit: int) -> int | float:
    """A component count (int, at most `rank_limit`) or a variance fraction (float in (0, 1])."""
    if n_components is None:
        return rank_limit
    if isinstance(n_components, bool) or not isinstance(n_components, (int, float, np.integer, np.floating)):
        raise ModelError(f"the component count must be a number, got {n_components!r}")
    if isinstance(n_components, (float, np.floating)) and 0 < n_components <= 1:
        return float(n_components)
    if n_components != int(n_components) or n_components < 1:
        raise ModelError(f"the component count must be a whole number >= 1 or a fraction in (0, 1], got {n_components}")
    k = int(n_components)
    if k > rank_limit:
        raise ModelError(f"{k} components asked for, but at most {rank_limit} are available")
    return k


def _sign_convention(components: np.ndarray) -> np.ndarray:
    """Signs (k,) that make each component's largest-magnitude entry positive, so models are comparable run to run."""
    rows = np.arange(len(components))
    signs = np.sign(components[rows, np.abs(components).argmax(axis=1)])
    signs[signs == 0] = 1
    return signs
