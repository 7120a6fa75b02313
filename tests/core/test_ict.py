"""The ICT-FaceKit importer, on the trimmed ICT-FaceKit copy in ../shared/data/ict-facekit (or OMOTE_ICT_DIR)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from core.cli import main
from core.database import POSTURES, FaceDatabase
from core.errors import OmoteError
from core.progress import run
from core.synth import ict
from core.template import LANDMARK_NAMES, Template, load_template
from tests.conftest import ict_dir

ICT = ict_dir()
pytestmark = pytest.mark.skipif(
    not (ICT / "FaceXModel" / "generic_neutral_mesh.obj").is_file(),
    reason=f"ICT-FaceKit data not found at {ICT} (set OMOTE_ICT_DIR to an ICT-FaceKit folder)",
)


@pytest.fixture(scope="module")
def model() -> ict.IctModel:
    return run(ict.read_ict_model(ICT))


@pytest.fixture(scope="module")
def database(model) -> FaceDatabase:
    return run(ict.import_ict(ICT, subjects=3, seed=5, model=model))


def _partial_copy(folder: Path, names: list[str]) -> Path:
    """An ICT-FaceKit folder in `folder` holding only `names` (symbolic links to the shared files)."""
    facex = folder / "FaceXModel"
    facex.mkdir(parents=True)
    for name in names:
        os.symlink(ICT / "FaceXModel" / name, facex / name)
    return folder


def test_template_lines_are_chains_and_openings_are_loops(database):
    template = database.template
    assert template.name == "ict" and template.n_vertices == ict.FACE_VERTEX_COUNT
    assert set(template.feature_lines) == {"brow_left", "brow_right", "eye_left", "eye_right", "nose_bridge",
                                           "nose_base", "upper_lip", "lower_lip", "mouth", "jaw", "midline"}
    edges = template.edge_set()
    for name, line in template.feature_lines.items():
        chain = list(line.vertices) + ([line.vertices[0]] if line.closed else [])
        assert all((min(a, b), max(a, b)) in edges for a, b in zip(chain[:-1], chain[1:])), name
        assert len(set(line.vertices)) == len(line.vertices), name
    loops = ict.boundary_loops(template.faces)
    assert sorted(len(loop) for loop in loops) == [42, 42, 74, 204]  # two eyes, the mouth, the outline
    # each opening's line is its edge as seen from the front: the first ring around its boundary loop whose surface
    # faces the front (ICT's lids and lips roll into the openings: their boundaries' normals point into the head)
    from scipy.sparse.csgraph import dijkstra

    normals = template.mesh.vertex_normals()
    graph = ict.mesh_graph(template.vertices, template.faces)
    for name in ("eye_left", "eye_right", "mouth"):
        line = template.feature_lines[name].vertex_array()
        assert template.feature_lines[name].closed
        boundary = min(sorted(loops, key=len)[:3], key=lambda loop: np.linalg.norm(template.vertices[loop].mean(axis=0)
                                                                  - template.vertices[line].mean(axis=0)))
        assert len(line) == len(boundary), name
        hops = dijkstra(graph, indices=boundary, min_only=True, unweighted=True)
        assert len(np.unique(hops[line])) == 1 and hops[line][0] >= 2, name  # one ring, 2 (eyes) or 8 (mouth) out
        assert np.median(normals[boundary, 2]) < -0.5 < 0.0 <= np.median(normals[line, 2]), name
        inner = np.flatnonzero(hops == hops[line][0] - 1)
        assert np.median(normals[inner, 2]) < 0.0, name  # the ring inside it still faces back
    v = template.vertices
    assert v[list(template.feature_lines["eye_left"].vertices), 0].min() > 10.0  # subject's left is +x
    assert v[list(template.feature_lines["eye_right"].vertices), 0].max() < -10.0
    assert np.abs(v[list(template.feature_lines["midline"].vertices), 0]).max() < 1e-3
    assert v[template.feature_lines["mouth"].vertex_array(), 1].mean() < v[template.landmarks["subnasale"], 1]


def test_template_landmarks_symmetry_and_regions(database):
    template = database.template
    v = template.vertices
    assert set(template.landmarks) == set(LANDMARK_NAMES)
    for name in LANDMARK_NAMES:
        if name.endswith("_left"):
            right = template.landmarks[name.replace("_left", "_right")]
            assert v[template.landmarks[name], 0] > 5.0
            assert template.symmetry[template.landmarks[name]] == right or np.allclose(
                v[template.landmarks[name]] * [-1, 1, 1], v[right], atol=0.5), name
    assert v[template.landmarks["nose_tip"], 2] == pytest.approx(v[:, 2].max(), abs=1.0)
    assert v[template.landmarks["chin"], 1] < v[template.landmarks["lower_lip_mid"], 1] < v[
        template.landmarks["upper_lip_mid"], 1] < v[template.landmarks["subnasale"], 1]
    assert v[template.landmarks["glabella"], 1] > v[template.landmarks["eye_inner_left"], 1]
    symmetry = template.symmetry
    assert np.array_equal(symmetry[symmetry], np.arange(template.n_vertices))
    mirror_error = np.linalg.norm(v * [-1, 1, 1] - v[symmetry], axis=1)
    assert mirror_error.mean() < 0.01 and mirror_error.max() < 0.5
    assert database.provenance["template"]["mirror_error_max_mm"] < 0.5
    regions = template.regions
    assert len(regions["face"]) == template.n_vertices
    assert len(regions["rigid"]) > 100 and len(regions["lips"]) > 100 and len(regions["jaw"]) > 100
    assert v[regions["jaw"], 1].max() < v[template.landmarks["subnasale"], 1]
    low_rigid = regions["rigid"][v[regions["rigid"], 1] < v[template.landmarks["lower_lip_mid"], 1]]
    assert len(low_rigid) and v[low_rigid, 2].max() < 0.0  # jaw angles kept, the published chin vertices left out


def test_units_are_millimetres(model, database):
    landmarks = model.vertex_indices["idx_to_landmark_verts"]
    neutral = database.shape("ict000", "neutral")
    width = np.linalg.norm(neutral[landmarks[16]] - neutral[landmarks[0]])
    assert 130.0 < width < 160.0  # jaw landmark to jaw landmark, ear to ear across the face
    eye_width = np.linalg.norm(neutral[landmarks[45]] - neutral[landmarks[36]])
    assert 80.0 < eye_width < 105.0
    assert database.shapes.dtype == np.float32 and database.shapes.shape == (27, ict.FACE_VERTEX_COUNT, 3)


def test_sampling_is_deterministic_and_prefix_stable(model, database):
    again = run(ict.import_ict(ICT, subjects=2, seed=5, model=model))
    assert np.array_equal(again.shapes, database.shapes[:18])
    other = run(ict.import_ict(ICT, subjects=2, seed=6, model=model))
    assert np.abs(other.shapes - again.shapes).max() > 1.0
    neutrals = database.shapes[database.select(postures=["neutral"])]
    assert np.linalg.norm(neutrals[0] - neutrals[1], axis=1).mean() > 1.0  # subjects differ


def test_postures_move_the_expected_region(database):
    template = database.template
    chin, glabella = template.landmarks["chin"], template.landmarks["glabella"]
    corner = template.landmarks["mouth_corner_left"]
    for subject in database.subject_ids:
        neutral = database.shape(subject, "neutral")
        wide = database.shape(subject, "wide_open")
        assert neutral[chin, 1] - wide[chin, 1] > 10.0
        assert np.linalg.norm(wide[glabella] - neutral[glabella]) < 1.0
        smile = database.shape(subject, "open_smile")
        assert smile[corner, 1] - neutral[corner, 1] > 2.0 and smile[corner, 0] > neutral[corner, 0]
        pucker = database.shape(subject, "u")
        upper = template.landmarks["upper_lip_mid"]
        assert pucker[upper, 2] - neutral[upper, 2] > 2.0
        for posture in POSTURES[1:]:
            moved = np.linalg.norm(database.shape(subject, posture) - neutral, axis=1)
            assert moved[template.regions["lips"]].max() > 2.0, posture
            assert np.median(moved[template.regions["rigid"]]) < 0.5, posture


def test_style_correlation_controls_identity_dependence():
    indices = np.arange(40)
    coefficients = np.random.default_rng(0).standard_normal(40)
    noise_a, noise_b = np.random.default_rng(1).standard_normal((2, len(POSTURES), len(ict.STYLE_GROUPS)))
    assert np.allclose(ict.style_amplitudes(coefficients, indices, noise_a, 1.0),
                       ict.style_amplitudes(coefficients, indices, noise_b, 1.0))
    assert np.allclose(ict.style_amplitudes(coefficients, indices, noise_a, 0.0),
                       ict.style_amplitudes(-coefficients, indices, noise_a, 0.0))
    halfway = np.log(ict.style_amplitudes(coefficients, indices, noise_a, 0.5)) / ict.STYLE_LOG_SIGMA
    assert 0.5 < halfway.std() < 1.5
    with pytest.raises(OmoteError, match="style correlation"):
        ict.style_amplitudes(coefficients, indices, noise_a, 1.5)


def test_missing_files_are_reported_and_recipes_drop_terms(tmp_path):
    names = ["generic_neutral_mesh.obj", "vertex_indices.json", "identity000.obj", "identity001.obj",
             "jawOpen.obj", "mouthSmile_L.obj", "mouthSmile_R.obj"]
    folder = _partial_copy(tmp_path / "partial", names)
    reports = []
    database = run(ict.import_ict(folder / "FaceXModel", subjects=2, seed=1), reports.append)
    warnings = [r.message for r in reports if r.message.startswith("warning:")]
    assert len(warnings) == 2 and "98 of 100 identity modes missing (002-099)" in warnings[0]
    assert "mouthFunnel" in warnings[1]
    provenance = database.provenance
    assert provenance["missing_identity_modes"] == list(range(2, 100))
    assert "mouthFunnel" in provenance["missing_expressions"] and "jawOpen" not in provenance["missing_expressions"]
    assert provenance["dropped_recipe_terms"]["o"] == ["mouthFunnel"]
    neutral, o_shape = database.shape("ict000", "neutral"), database.shape("ict000", "o")
    assert neutral[database.template.landmarks["chin"], 1] - o_shape[database.template.landmarks["chin"], 1] > 3.0
    assert np.array_equal(database.shape("ict000", "neutral"), database.shape("ict000", "clenched"))


def test_broken_folders_give_clear_errors(tmp_path, capsys):
    with pytest.raises(OmoteError, match="no such folder"):
        run(ict.read_ict_model(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(OmoteError, match="not an ICT-FaceKit folder"):
        run(ict.read_ict_model(tmp_path / "empty"))
    folder = _partial_copy(tmp_path / "no_json", ["generic_neutral_mesh.obj", "identity000.obj"])
    with pytest.raises(OmoteError, match="vertex_indices.json is missing"):
        run(ict.read_ict_model(folder))
    folder = _partial_copy(tmp_path / "truncated", ["generic_neutral_mesh.obj", "vertex_indices.json"])
    text = (ICT / "FaceXModel" / "identity000.obj").read_text().splitlines()
    (folder / "FaceXModel" / "identity000.obj").write_text("\n".join(text[:10000]))
    with pytest.raises(OmoteError, match=r"identity000\.obj: \d+ vertices where 26719 were expected"):
        run(ict.read_ict_model(folder))
    garbled = [line.replace("v ", "v 1.0x ", 1) if k == 500 else line for k, line in enumerate(text)]
    (folder / "FaceXModel" / "identity000.obj").write_text("\n".join(garbled))
    with pytest.raises(OmoteError, match="garbled vertex line"):
        run(ict.read_ict_model(folder))
    assert main(["import-ict", str(folder), "--subjects", "2", "--out", str(tmp_path / "db")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and error[0].startswith("omote: error:") and "garbled" in error[0]
    assert not (tmp_path / "db").exists()
    with pytest.raises(OmoteError, match="whole number"):
        run(ict.import_ict(ICT, subjects=0))


def test_cli_writes_database_and_caches_template(tmp_path, capsys):
    names = ["generic_neutral_mesh.obj", "vertex_indices.json", "identity000.obj", "jawOpen.obj"]
    folder = _partial_copy(tmp_path / "kit", names)
    out = tmp_path / "db"
    assert main(["import-ict", str(folder), "--subjects", "2", "--seed", "3", "--style-correlation", "0.8",
                 "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "99 of 100 identity modes missing" in captured.err and captured.err.count("omote: warning:") == 2
    database = FaceDatabase.load(out)
    assert database.n_shapes == 18 and database.provenance["style_correlation"] == 0.8
    assert database.metadata["ict000"]["sex"] == "unknown" and "age" not in database.metadata["ict000"]
    cached = load_template("ict")
    assert isinstance(cached, Template) and cached.n_vertices == database.n_vertices
    assert np.array_equal(cached.symmetry, database.template.symmetry)
    assert main(["import-ict", str(folder), "--style-correlation", "2", "--out", str(out)]) == 2


def test_reading_does_not_modify_the_model(model):
    before = model.neutral.copy(), model.identity_modes[0].copy()
    run(ict.import_ict(ICT, subjects=1, seed=0, model=model))
    assert np.array_equal(model.neutral, before[0]) and np.array_equal(model.identity_modes[0], before[1])
