"""core.fit_review: the Fit panel's computation without Qt -- residuals, shape prior choices and resolution, the
subject and posture a file names, appending approved fits to a database."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from core.fit_review import (
    PriorRequest, add_subject_job, database_identity, default_prior_choice, guess_subject_posture, prior_choices,
    resolve_prior_job, scan_residuals,
)
from core.mesh import Mesh, vertex_normals
from core.progress import run
from core.template import load_template
from tests.core.helpers import grid_template, random_database


@pytest.mark.parametrize("name, expected", [
    ("S012_open_smile.ply", ("S012", "open_smile")),
    ("F101-neutral.obj", ("F101", "neutral")),
    ("M202_wide_open.mesh.vtk", ("M202", "wide_open")),
    ("fran_cut.vtk", ("fran_cut", "neutral")),
    ("", ("subject", "neutral")),
])
def test_guess_subject_posture(name, expected):
    assert guess_subject_posture(name) == expected


def test_scan_residuals_measure_an_offset_scan_and_leave_out_what_the_fit_does_not_cover():
    template = load_template("default")
    fit = np.asarray(template.vertices, dtype=np.float64)
    normals = vertex_normals(fit, template.faces)
    scan_vertices = fit + 0.5 * normals  # 0.5 mm off the fit everywhere
    before = scan_vertices.copy()
    scan = Mesh(scan_vertices, template.faces)
    result = SimpleNamespace(template=template, vertices=fit, scan_to_template=np.eye(4))
    residual, excluded = scan_residuals(scan, result)
    measured = residual[np.isfinite(residual)]
    assert residual.shape == (scan.n_vertices,)
    assert len(measured) > 0.3 * scan.n_vertices
    np.testing.assert_allclose(np.median(measured), 0.5, atol=0.05)
    assert int(np.isnan(residual).sum()) == sum(excluded.values())  # every vertex is measured or counted
    assert excluded["outside_face_region"] > 0  # the back of the head is not the fit's skin
    np.testing.assert_array_equal(scan.vertices, before)


def test_prior_choices_say_why_a_prior_is_unavailable(tmp_path, monkeypatch):
    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path / "cache"))
    grid = grid_template()
    choices = prior_choices(grid)
    assert choices["none"][0] and not choices["demo"][0] and not choices["database"][0]
    assert "default template" in choices["demo"][1] and "No database is open" in choices["database"][1]
    assert default_prior_choice(choices) == "none"
    on_grid = random_database(n_subjects=4)  # in the grid template's topology
    choices = prior_choices(grid, on_grid, tmp_path / "db")
    assert choices["database"][0] and "db (12 shapes of 4 subjects)" in choices["database"][1]
    choices = prior_choices(load_template("default"), on_grid, tmp_path / "db")
    assert "not in the cache yet" in choices["demo"][1]
    assert not choices["database"][0] and "not in the topology" in choices["database"][1]


def test_prior_choices_offer_the_demo_prior_once_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path / "cache"))
    from core.synth.generate import default_database_path

    folder = default_database_path()
    folder.mkdir(parents=True)
    (folder / "database.json").write_text("{}")
    choices = prior_choices(load_template("default"))
    assert choices["demo"][0] and default_prior_choice(choices) == "demo"
    assert database_identity(object(), folder) == (folder.name, True)
    assert database_identity(object(), tmp_path / "other") == ("other", False)
    assert database_identity(object(), None) == ("(in memory)", False)


def test_resolve_prior_job_none_and_a_cached_database_prior():
    template = load_template("default")
    assert run(resolve_prior_job(PriorRequest("none"), template)) is None
    cached = object()
    request = PriorRequest("database", database=object(), database_name="db", prior=cached)
    assert run(resolve_prior_job(request, template)) is cached
    with pytest.raises(Exception, match="unknown shape prior"):
        run(resolve_prior_job(PriorRequest("database"), template))


def test_add_subject_job_appends_the_fits_to_a_new_database(tmp_path):
    from core.database import FaceDatabase
    from core.io import write_mesh

    base = random_database(n_subjects=3)
    files = {}
    for posture in ("neutral", "i"):
        files[posture] = write_mesh(tmp_path / f"{posture}.obj", Mesh(base.shape("S000", posture), base.faces))
    folder = tmp_path / "new-db"
    reports = []
    saved = run(add_subject_job(folder, "F900", files, {"sex": "female", "group": "asian", "age": 30, "notes": ""},
                                base.template), reports.append)
    assert saved == folder and reports[-1].fraction == 1.0
    loaded = FaceDatabase.load(folder)
    assert loaded.subject_ids == ("F900",) and set(loaded.postures_of("F900")) == {"neutral", "i"}


def test_the_command_line_and_the_fit_panel_resolve_the_same_prior(tmp_path, monkeypatch):
    """``--model none|auto|DB`` (omote fit, annotate, batch) and the Fit panel's none / demo / open database go
    through core.assist.resolve_shape_prior_job: the same prior (model arrays, starts) for the same choice, and for
    the demo prior the same name in the report."""
    from core.assist import shape_prior_from_option
    from core.database import FaceDatabase
    from core.fitting import resolve_model_job
    from core.synth import generate

    template = grid_template()
    folder = random_database(n_subjects=4, template=template).save(tmp_path / "db")
    assert run(shape_prior_from_option("none", template)) == (None, "none")
    assert run(resolve_prior_job(PriorRequest("none"), template)) is None

    command_line, used = run(shape_prior_from_option(str(folder), template))
    request = PriorRequest("database", database=FaceDatabase.load(folder), database_name=folder.name)
    panel = run(resolve_prior_job(request, template))
    for prior in (panel, run(resolve_model_job(FaceDatabase.load(folder), template))):
        np.testing.assert_array_equal(prior.model.mean, command_line.model.mean)
        np.testing.assert_array_equal(prior.model.components, command_line.model.components)
        np.testing.assert_array_equal(prior.starts, command_line.starts)
    assert used == command_line.source == f"database {folder}"
    assert panel.source.startswith(f"database {folder.name}: 4 subjects x 3 postures")

    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(generate, "DEFAULT_SUBJECTS", 2)
    default = load_template("default")
    assert run(shape_prior_from_option("auto", default)) == (None, "none (no cached demo database for this template)")
    assert run(resolve_prior_job(PriorRequest("demo"), default)) is None
    generate.ensure_default_database()
    command_line, used = run(shape_prior_from_option("auto", default))
    for prior in (run(resolve_prior_job(PriorRequest("demo"), default)), run(resolve_model_job("auto", default))):
        np.testing.assert_array_equal(prior.model.mean, command_line.model.mean)
        np.testing.assert_array_equal(prior.model.components, command_line.model.components)
        assert prior.source == used == command_line.source and used.startswith("demo database ")
