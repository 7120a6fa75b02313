import numpy as np
import pytest

from core.errors import EstimationError
from core.estimate import ExpressionEstimator, estimate_expressions, neighbour_weights
from tests.core.helpers import random_database


@pytest.fixture(scope="module")
def database():
    # 8 subjects x 3 postures of a 30-vertex template: 24 shapes in 90 dimensions, so the model's span has at most
    # 23 dimensions; tests that need exactness take inputs from the database's own affine span.
    return random_database(n_subjects=8)


def hand_estimate(database, neutral, subjects, weights, posture):
    """The paper's estimate computed in shape space without PCA: with every component kept and the input inside
    the span of the centred data, U beta_p + mu = f_u + sum_i w_i (P_i - N_i)."""
    return neutral + sum(w * (database.shape(s, posture) - database.shape(s, "neutral")) for s, w in zip(subjects, weights))


def test_paper_method_equals_hand_computation(database):
    # input: an affine combination of database shapes (weights sum to 1) lies in the model's affine span
    mix = np.zeros(database.n_shapes)
    mix[[0, 4, 9]] = [0.5, 0.3, 0.2]
    neutral = np.tensordot(mix, np.asarray(database.shapes, dtype=float), axes=1)
    result = estimate_expressions(database, neutral, n_components=None, n_neighbours=5)
    # neighbours ranked by Euclidean distance in shape space (an orthonormal basis keeps distances in the span)
    distances = {s: np.linalg.norm(neutral - database.shape(s, "neutral")) for s in database.subject_ids}
    ranked = sorted(distances, key=distances.get)[:5]
    assert [n.subject for n in result.neighbours] == ranked
    np.testing.assert_allclose([n.distance for n in result.neighbours], [distances[s] for s in ranked], rtol=1e-6)
    assert [n.weight for n in result.neighbours] == pytest.approx([0.50, 0.25, 0.10, 0.10, 0.05])
    for posture in ("i", "wide_open"):
        expected = hand_estimate(database, neutral, ranked, [0.50, 0.25, 0.10, 0.10, 0.05], posture)
        np.testing.assert_allclose(result.shapes[posture], expected, atol=1e-3)
    np.testing.assert_allclose(result.shapes["neutral"], neutral, atol=1e-3)
    assert result.postures == ("i", "wide_open")


def test_coefficients_follow_the_formula(database):
    estimator = ExpressionEstimator(database, n_components=6)
    neutral = database.shape("S003") + 0.7
    result = estimator.estimate(neutral, n_neighbours=3, weights=[0.6, 0.3, 0.1])
    beta = estimator.model.project(neutral)
    np.testing.assert_allclose(result.coefficients["neutral"], beta)
    delta = sum(n.weight * (estimator.coefficient(n.subject, "i") - estimator.coefficient(n.subject, "neutral"))
                for n in result.neighbours)
    np.testing.assert_allclose(result.coefficients["i"], beta + delta)
    np.testing.assert_allclose(result.shapes["i"], estimator.model.instance(beta + delta))
    # keep detail: the input itself plus the change in the subspace
    kept = estimator.estimate(neutral, n_neighbours=3, weights=[0.6, 0.3, 0.1], keep_detail=True)
    np.testing.assert_allclose(kept.shapes["neutral"], neutral)
    np.testing.assert_allclose(kept.shapes["i"] - neutral, result.shapes["i"] - result.shapes["neutral"], atol=1e-9)


def test_own_neutral_is_first_neighbour_at_distance_zero(database):
    result = estimate_expressions(database, database.shape("S005"), n_components=10)
    assert result.neighbours[0].subject == "S005"
    assert result.neighbours[0].distance == pytest.approx(0.0, abs=1e-4)
    assert result.neighbours[1].distance > 1.0


def test_held_out_subject_is_not_a_neighbour(database):
    result = estimate_expressions(database, database.shape("S005"), n_components=10, exclude_subjects=["S005"])
    assert "S005" not in [n.subject for n in result.neighbours]
    estimator = ExpressionEstimator(database, 10, exclude_subjects=["S005"])
    assert estimator.model.n_samples == database.n_shapes - 3
    # a prepared ShapeSet over the whole database gives the same held-out estimate
    from core.pca import ShapeSet

    prepared = ExpressionEstimator(database, 10, exclude_subjects=["S005"], shape_set=ShapeSet(database.shapes))
    again = prepared.estimate(database.shape("S005"))
    np.testing.assert_allclose(again.shapes["i"], result.shapes["i"], atol=1e-6)
    assert [n.subject for n in again.neighbours] == [n.subject for n in result.neighbours]


def test_weight_schemes():
    d = np.array([1.0, 2.0, 4.0])
    np.testing.assert_allclose(neighbour_weights(d, "uniform"), [1 / 3] * 3)
    np.testing.assert_allclose(neighbour_weights(d, "inverse-distance"), np.array([1, 0.5, 0.25]) / 1.75)
    np.testing.assert_allclose(neighbour_weights(d, "paper"), np.array([0.5, 0.25, 0.1]) / 0.85)
    np.testing.assert_allclose(neighbour_weights(np.array([0.0, 1.0]), "inverse-distance"), [1.0, 0.0])
    np.testing.assert_allclose(neighbour_weights(d, [2, 0, 0]), [2, 0, 0])
    rows = np.array([[1.0, 2.0, 4.0], [0.0, 3.0, 3.0]])
    for scheme in ("paper", "uniform", "inverse-distance", [0.2, 0.3, 0.5]):
        np.testing.assert_allclose(neighbour_weights(rows, scheme), [neighbour_weights(r, scheme) for r in rows])
    with pytest.raises(EstimationError, match="up to 5"):
        neighbour_weights(np.ones(6), "paper")
    with pytest.raises(EstimationError, match="2 weights given for 3"):
        neighbour_weights(d, [0.5, 0.5])
    with pytest.raises(EstimationError, match="non-negative"):
        neighbour_weights(d, [1, -1, 0])
    with pytest.raises(EstimationError, match="unknown weights"):
        neighbour_weights(d, "triangle")


def test_mahalanobis_and_group(database):
    estimator = ExpressionEstimator(database, n_components=5)
    neutral = database.shape("S002")
    whitened = estimator.estimate(neutral, n_neighbours=2, metric="mahalanobis", weights="uniform")
    beta = estimator.model.project(neutral)
    scale = 1 / np.sqrt(estimator.model.variances)
    second = whitened.neighbours[1]
    expected = np.linalg.norm((estimator.coefficient(second.subject, "neutral") - beta) * scale)
    assert second.distance == pytest.approx(expected)
    grouped = estimator.estimate(neutral, n_neighbours=2, group="white", weights="uniform")
    assert all(database.metadata[n.subject]["group"] == "white" for n in grouped.neighbours)
    # a group as `db info` lists it (group/sex) selects the same way as `db model --group`
    label = next(f"white/{m['sex']}" for m in database.metadata.values() if m.get("group") == "white")
    listed = estimator.estimate(neutral, n_neighbours=1, group=label, weights="uniform")
    assert all(f"{database.metadata[n.subject]['group']}/{database.metadata[n.subject]['sex']}" == label
               for n in listed.neighbours)


def test_edge_cases_give_clear_errors(database):
    estimator = ExpressionEstimator(database, n_components=5)
    neutral = database.shape("S001")
    with pytest.raises(EstimationError, match="only 8 subject"):
        estimator.estimate(neutral, n_neighbours=9, weights="uniform")
    with pytest.raises(EstimationError, match="group 'black'"):
        estimator.estimate(neutral, n_neighbours=1, group="black")
    with pytest.raises(EstimationError, match="no o shapes"):
        estimator.estimate(neutral, postures=["o"])
    bad = neutral.copy()
    bad[2, 1] = np.nan
    with pytest.raises(EstimationError, match="NaN"):
        estimator.estimate(bad)
    with pytest.raises(EstimationError, match="vertices"):
        estimator.estimate(neutral[:-1])
    with pytest.raises(EstimationError, match="metric"):
        estimator.estimate(neutral, metric="cosine")
    with pytest.raises(EstimationError, match="unknown subject"):
        ExpressionEstimator(database, 5, exclude_subjects=["nobody"])


def test_missing_posture_of_one_subject_excludes_it_as_neighbour(database):
    keep = [i for i, (s, p) in enumerate(zip(database.subjects, database.postures)) if not (s == "S001" and p == "i")]
    partial = database.subset(keep)
    estimator = ExpressionEstimator(partial, n_components=5)
    assert "S001" not in estimator.candidates(["i"])
    assert "S001" in estimator.candidates(["wide_open"])
    result = estimator.estimate(partial.shape("S001"), n_neighbours=7, weights="uniform")
    assert "S001" not in [n.subject for n in result.neighbours]
    with pytest.raises(EstimationError, match="only 7 subject"):
        estimator.estimate(partial.shape("S001"), n_neighbours=8, weights="uniform")
