"""core.jobs: the app's long jobs as generators (no Qt): they yield progress and return what the GUI hands in."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import OmoteError
from core.jobs import build_model_job, load_database_job, read_mesh_job
from core.mesh import Mesh
from core.progress import Progress, run
from tests.core.helpers import random_database


def _collect(job):
    reports = []
    result = run(job, reports.append)
    return reports, result


def test_load_database_job_opens_the_folder_and_prepares_its_shape_set(tmp_path):
    database = random_database(n_subjects=5)
    database.save(tmp_path / "db")
    reports, (loaded, shape_set) = _collect(load_database_job(tmp_path / "db"))
    assert loaded.subject_ids == database.subject_ids and loaded.n_shapes == database.n_shapes
    assert shape_set.matrix.shape[0] == database.n_shapes
    assert all(isinstance(r, Progress) for r in reports) and reports[-1].fraction == 1.0
    fractions = [r.fraction for r in reports]
    assert fractions == sorted(fractions)


def test_build_model_job_clamps_components_and_projects_every_shape():
    from core.pca import ShapeSet

    database = random_database(n_subjects=6)
    shape_set = ShapeSet(database.shapes)
    rows = database.select(postures=["neutral"])
    _, (model, model_rows, coefficients) = _collect(build_model_job(shape_set, rows, 50))
    assert model.n_components == len(rows) - 1  # clamped
    np.testing.assert_array_equal(model_rows, rows)
    assert coefficients.shape == (database.n_shapes, model.n_components)
    # the coefficients of a model row are its projection
    np.testing.assert_allclose(coefficients[rows[0]], model.project(database.shapes[rows[0]]), atol=1e-3)


def test_build_model_job_needs_two_shapes():
    from core.pca import ShapeSet

    shape_set = ShapeSet(random_database(n_subjects=3).shapes)
    with pytest.raises(OmoteError, match="at least 2"):
        run(build_model_job(shape_set, [0], 5))


def test_read_mesh_job_keeps_the_file_vertex_order(tmp_path):
    from core.io import write_mesh

    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], dtype=float)  # a duplicate, kept
    mesh = Mesh(vertices, np.array([[0, 1, 2], [3, 2, 1]]))
    write_mesh(tmp_path / "m.obj", mesh)
    _, read = _collect(read_mesh_job(tmp_path / "m.obj"))
    assert read.n_vertices == 4
    np.testing.assert_allclose(read.vertices, vertices)
