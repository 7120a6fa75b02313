"""The synthetic face generator: identities in published ranges, determinism, postures, style, errors."""

from __future__ import annotations

import numpy as np
import pytest

from core.database import POSTURES, FaceDatabase
from core.errors import OmoteError
from core.progress import run
from core.synth import face, generate
from core.synth.generic_mesh import default_generic_mesh
from core.synth.postures import MIN_LIP_GAP, PostureStyle, deform
from core.template import Template


@pytest.fixture(scope="module")
def generic():
    return default_generic_mesh()


def _measure_mesh(vertices: np.ndarray, ids: dict[str, int]) -> dict[str, float]:
    p = {name: vertices[v] for name, v in ids.items()}

    def d(a, b):
        return float(np.linalg.norm(p[a] - p[b]))

    stomion = 0.5 * (p["stomion_superius"] + p["stomion_inferius"])
    return {
        "mouth_width": d("cheilion_left", "cheilion_right"), "intercanthal_width": d("endocanthion_left", "endocanthion_right"),
        "biocular_width": d("exocanthion_left", "exocanthion_right"), "nose_width": d("alare_left", "alare_right"),
        "face_width": d("zygion_left", "zygion_right"), "jaw_width": d("gonion_left", "gonion_right"),
        "face_height": d("nasion", "gnathion"), "nose_height": d("nasion", "subnasale"),
        "nose_protrusion": d("subnasale", "pronasale"), "forehead_height": d("trichion", "nasion"),
        "upper_lip_height": float(np.linalg.norm(p["subnasale"] - stomion)),
        "lower_face_height": float(np.linalg.norm(p["gnathion"] - stomion)),
    }


def test_paper_mix():
    cells = generate.sex_group_mix(187)
    counts = {cell: cells.count(cell) for cell in set(cells)}
    assert counts == {("male", "asian"): 69, ("female", "asian"): 36, ("male", "white"): 45,
                      ("female", "white"): 34, ("male", "black"): 2, ("female", "black"): 1}
    assert len(generate.sex_group_mix(40)) == 40
    assert generate.sex_group_mix(40) == generate.sex_group_mix(40)


@pytest.mark.parametrize("sex,group", [(s, g) for g in face.GROUPS for s in face.SEXES])
def test_measurements_in_published_ranges(generic, sex, group):
    rng = np.random.default_rng(7)
    for _ in range(4):
        identity = face.sample_identity(rng, sex, group)
        vertices = generate.generate_face(identity, "neutral", generic=generic)
        measured = _measure_mesh(vertices, generic.measurement_vertices)
        wanted = face.all_measurements(identity)
        for name, value in measured.items():
            mean, sd = face.MEASUREMENT_TABLE[name][(sex, group)]
            assert mean - 3 * sd <= value <= mean + 3 * sd, (name, value, mean, sd)
            if name != "face_height":  # the derived n-gn is checked against its published row only
                assert value == pytest.approx(wanted[name], abs=1.5), name


def test_mean_face_is_the_template(generic):
    vertices = generate.generate_face(face.mean_identity(), "neutral", generic=generic)
    np.testing.assert_allclose(vertices, generic.template.vertices, atol=1e-6)


def test_group_and_sex_differences(generic):
    def mean_of(sex, group, name, n=6):
        rng = np.random.default_rng(3)
        return np.mean([_measure_mesh(generate.generate_face(face.sample_identity(rng, sex, group), generic=generic),
                                      generic.measurement_vertices)[name] for _ in range(n)])

    assert mean_of("male", "black", "nose_width") > mean_of("male", "white", "nose_width") + 4
    assert mean_of("male", "white", "face_height") > mean_of("female", "white", "face_height") + 4


def test_database_is_deterministic_by_seed():
    a = generate.generate_database(3, seed=5)
    b = generate.generate_database(3, seed=5)
    c = generate.generate_database(3, seed=6)
    assert isinstance(a, FaceDatabase)
    assert a.posture_names == POSTURES and a.subject_ids == ("S000", "S001", "S002")
    assert np.array_equal(a.shapes, b.shapes) and a.metadata == b.metadata
    assert np.abs(a.shapes - c.shapes).max() > 1.0
    for subject, info in a.metadata.items():
        assert info["sex"] in face.SEXES and info["group"] in face.GROUPS and 18 <= info["age"] <= 60


def test_worker_processes_give_the_same_database_and_stop_when_the_job_is_closed():
    serial = generate.generate_database(4, seed=7)
    reports = []
    parallel = run(generate.generate_database_job(4, seed=7, workers=2), reports.append)
    assert np.array_equal(serial.shapes, parallel.shapes)
    assert serial.metadata == parallel.metadata and serial.subject_ids == parallel.subject_ids
    assert [r.fraction for r in reports][-1] == 1.0 and "of 4 subjects" in reports[-1].message
    # a cancelled job (the GUI closes the generator) ends its worker processes and returns
    job = generate.generate_database_job(6, seed=7, workers=2)
    while "of 6 subjects" not in next(job).message:
        pass
    job.close()
    import multiprocessing

    assert not multiprocessing.active_children()


def test_postures_are_plausible(generic):
    database = generate.generate_database(4, seed=2)
    template = generic.template
    mouth = template.feature_lines["mouth"].vertices
    upper = np.array(mouth[: len(mouth) // 2 + 1])
    for subject in database.subject_ids:
        neutral = database.shape(subject, "neutral")
        chin = template.landmarks["chin"]
        for posture in POSTURES:
            shape = database.shape(subject, posture).astype(float)
            delta = np.linalg.norm(shape - neutral, axis=1)
            rigid = delta[template.region("rigid")]
            assert rigid.max() < 0.5, (posture, rigid.max())  # forehead and nose bridge stay put
            opening = _lip_gaps(shape, template)
            assert opening.min() >= MIN_LIP_GAP, (subject, posture, opening.min(), opening.max())
            if posture in ("wide_open", "o"):
                assert shape[chin, 1] < neutral[chin, 1] - 5
            if posture in ("closed_smile", "open_smile"):
                corner = template.landmarks["mouth_corner_left"]
                assert shape[corner, 0] > neutral[corner, 0] + 2  # corners pulled outward
                if posture == "closed_smile":
                    assert shape[corner, 1] > neutral[corner, 1] + 1  # and up (with the jaw closed)
        wide = _lip_gaps(database.shape(subject, "wide_open").astype(float), template).max()
        assert wide > 15
        assert _lip_gaps(database.shape(subject, "closed_smile").astype(float), template).max() < 2.0
        protrusion = database.shape(subject, "protrusion")[upper, 2].mean() - neutral[upper, 2].mean()
        u = database.shape(subject, "u")[upper, 2].mean() - neutral[upper, 2].mean()
        o = database.shape(subject, "o")[upper, 2].mean() - neutral[upper, 2].mean()
        assert protrusion > u > o > 0


def _lip_gaps(shape: np.ndarray, template) -> np.ndarray:
    """Vertical gap between the upper and lower inner lip over the central 60 % of the mouth width, (k,)."""
    mouth = np.array(template.feature_lines["mouth"].vertices)
    left, right = template.landmarks["mouth_corner_left"], template.landmarks["mouth_corner_right"]
    i, j = sorted((list(mouth).index(left), list(mouth).index(right)))
    first, second = mouth[i: j + 1], np.concatenate([mouth[j:], mouth[: i + 1]])
    a, b = shape[first], shape[second]
    if a[:, 1].mean() < b[:, 1].mean():
        a, b = b, a
    x_left, x_right = shape[left, 0], shape[right, 0]
    centre, half = 0.5 * (x_left + x_right), 0.3 * abs(x_left - x_right)
    xs = np.linspace(centre - half, centre + half, 25)
    order_a, order_b = np.argsort(a[:, 0]), np.argsort(b[:, 0])
    return np.interp(xs, a[order_a, 0], a[order_a, 1]) - np.interp(xs, b[order_b, 0], b[order_b, 1])


def _neighbour_vs_mean(style_correlation: float) -> tuple[float, float]:
    database = generate.generate_database(40, seed=11, style_correlation=style_correlation, style_noise=0.3,
                                          postures=("neutral", "wide_open", "open_smile", "protrusion"),
                                          detail_amplitude=0.0)
    subjects = database.subject_ids
    neutrals = np.array([database.shape(s, "neutral").reshape(-1) for s in subjects], dtype=float)
    deltas = np.array([np.concatenate([(database.shape(s, p) - database.shape(s, "neutral")).reshape(-1)
                                       for p in ("wide_open", "open_smile", "protrusion")]) for s in subjects],
                      dtype=float)
    distances = np.linalg.norm(neutrals[:, None] - neutrals[None], axis=2)
    np.fill_diagonal(distances, np.inf)
    neighbour = distances.argmin(1)
    neighbour_error = np.linalg.norm(deltas - deltas[neighbour], axis=1).mean()
    total = deltas.sum(0)
    mean_error = np.mean([np.linalg.norm(deltas[k] - (total - deltas[k]) / (len(subjects) - 1))
                          for k in range(len(subjects))])
    return neighbour_error, mean_error


def test_posture_deltas_vary_and_neighbours_predict_only_with_style_correlation():
    neighbour, mean = _neighbour_vs_mean(1.0)
    assert neighbour < mean
    neighbour, mean = _neighbour_vs_mean(0.0)
    assert neighbour > mean
    assert mean > 1.0  # deltas differ between subjects


def test_inputs_not_modified(generic):
    identity = face.sample_identity(np.random.default_rng(1), "female", "white")
    measurements = dict(identity.measurements)
    neutral, frontal, anatomy = face.face_points(generic.frontal, identity)
    neutral_copy, frontal_copy = neutral.copy(), frontal.copy()
    frontal_reference = generic.frontal.copy()
    deform(neutral, frontal, anatomy, "open_smile", PostureStyle(jaw=1.2))
    assert np.array_equal(neutral, neutral_copy) and np.array_equal(frontal, frontal_copy)
    assert np.array_equal(generic.frontal, frontal_reference)
    assert identity.measurements == measurements


def test_bad_parameters_are_clear_errors():
    with pytest.raises(OmoteError, match="style_correlation"):
        generate.generate_database(2, style_correlation=1.5)
    with pytest.raises(OmoteError, match="n_subjects"):
        generate.generate_database(0)
    with pytest.raises(OmoteError, match="seed"):
        generate.generate_database(2, seed=-1)
    with pytest.raises(OmoteError, match="posture"):
        generate.generate_database(2, postures=("neutral", "grin"))
    with pytest.raises(OmoteError, match="sex"):
        face.sample_identity(np.random.default_rng(0), "other", "white")
    with pytest.raises(OmoteError, match="group"):
        face.mean_identity(group="martian")


def test_job_yields_progress():
    reports = []
    database = run(generate.generate_database_job(2, seed=0, postures=("neutral",)), reports.append)
    assert reports[-1].fraction == 1.0 and len(reports) == 3
    assert database.shapes.shape[0] == 2


def test_default_database_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(generate, "DEFAULT_SUBJECTS", 2)
    reports = []
    path = generate.ensure_default_database(reports.append)
    assert path == generate.default_database_path() == tmp_path / "databases" / "default-v1"
    # the first use is a job with progress (the app shows it), from checking the cache to the database written
    fractions = [report.fraction for report in reports]
    assert len(reports) >= 3 and fractions == sorted(fractions) and fractions[0] == 0.0
    assert all(report.message for report in reports)
    database = FaceDatabase.load(path)
    assert len(database.subject_ids) == 2
    stamp = (path / "database.json").stat().st_mtime_ns
    reports.clear()
    assert generate.ensure_default_database(reports.append) == path
    assert len(reports) == 1  # cached: checked, not generated
    assert (path / "database.json").stat().st_mtime_ns == stamp
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no staging left


def test_default_database_cache_on_an_older_template_is_replaced(tmp_path, monkeypatch):
    """A cache left by an Omote whose generic mesh had other vertices is regenerated on the shipped template."""
    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(generate, "DEFAULT_SUBJECTS", 2)
    template = default_generic_mesh().template
    keep = np.arange(template.n_vertices - 10)
    older = Template("default", template.vertices[keep], template.faces[np.all(template.faces < len(keep), axis=1)])
    stale = FaceDatabase(older, np.zeros((1, len(keep), 3), np.float32), ("old",), ("neutral",))
    stale.save(generate.default_database_path())
    path = generate.ensure_default_database()
    database = FaceDatabase.load(path)
    assert database.n_vertices == template.n_vertices and len(database.subject_ids) == 2
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]


def test_cli_synth(tmp_path):
    from core.cli import main

    assert main(["synth", "--subjects", "2", "--seed", "1", "--out", str(tmp_path / "db"),
                 "--style-correlation", "0.5"]) == 0
    database = FaceDatabase.load(tmp_path / "db")
    assert database.provenance["style_correlation"] == 0.5
    assert main(["synth", "--subjects", "2", "--style-correlation", "2", "--out", str(tmp_path / "x")]) == 2
