"""Long jobs of the desktop app as plain generators (they yield core.progress.Progress and return a result).

They run in a worker of the GUI (gui.workers.run_job) or to the end in scripts and tests (core.progress.run);
none touches Qt.

    load_database_job(path)                     -> (FaceDatabase, ShapeSet)
    demo_database_job()                         -> (FaceDatabase, ShapeSet, folder)   generated once, then cached
    build_model_job(shape_set, rows, k)         -> (ShapeModel, rows, coefficients of every shape)
    read_mesh_job(path)                         -> Mesh in the file's vertex order (no welding)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.progress import Progress, scaled


def load_database_job(path):
    """Open a database folder and prepare its ShapeSet; returns (database, shape_set)."""
    from core.database import FaceDatabase
    from core.pca import ShapeSet

    yield Progress(0.05, f"opening {Path(path).name}")
    database = FaceDatabase.load(path)
    yield Progress(0.2, f"preparing {database.n_shapes} shapes for PCA")
    shape_set = ShapeSet(database.shapes)
    yield Progress(1.0, "database ready")
    return database, shape_set


def demo_database_job():
    """The default demo database (generated once, then cached) and its ShapeSet; returns (database, shape_set, path)."""
    from core.database import FaceDatabase
    from core.pca import ShapeSet
    from core.synth.generate import default_database_job

    yield Progress(0.0, "opening the demo database")
    path = yield from scaled(default_database_job(), 0.0, 0.9)
    yield Progress(0.9, "opening the demo database")
    database = FaceDatabase.load(path)
    yield Progress(0.95, f"preparing {database.n_shapes} shapes for PCA")
    shape_set = ShapeSet(database.shapes)
    yield Progress(1.0, "demo database ready")
    return database, shape_set, path


def build_model_job(shape_set, rows, n_components: int):
    """The PCA model of the shapes `rows` of `shape_set` (at most len(rows) - 1 components) and the coefficients of
    every shape in it.

    Returns
    -------
    (ShapeModel, (m,) int rows, (M, k) float coefficients)
    """
    rows = np.asarray(rows)
    if len(rows) < 2:
        raise OmoteError(f"only {len(rows)} shape(s) match the selection; a model needs at least 2")
    k = int(min(n_components, len(rows) - 1))
    yield Progress(0.1, f"building a {k}-component model of {len(rows)} shapes")
    model = shape_set.model(rows, k)
    yield Progress(0.8, "projecting every shape")
    coefficients = shape_set.matrix @ model.components.T + (shape_set.offset - model.mean) @ model.components.T
    yield Progress(1.0, "model ready")
    return model, rows, coefficients


def read_mesh_job(path):
    """Read a mesh file keeping the file's vertex ids (a face in a template's topology: seams or not)."""
    from core.io import read_mesh

    yield Progress(0.1, f"reading {Path(path).name}")
    return read_mesh(path, weld=False)
