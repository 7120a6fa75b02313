"""From a photograph to a neutral face (core.photo, `omote photo`): synthetic photographs rendered from generated
faces whose 3D truth is known. Every threshold was measured first (see each comment)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.alignment import apply_similarity, similarity_transform
from core.mesh import Mesh
from core.photo import PhotoError, fit_photo, neutral_model, read_photo, render_photo
from core.progress import run
from core.synth.generate import generate_database

pytest.importorskip("mediapipe")


TEST_DETECTOR_FACES = 8  # faces rendered to learn MediaPipe's displacements (24 in use; 8 keeps the file fast)


@pytest.fixture(scope="module")
def training():
    return generate_database(20, seed=0)  # every posture: the command line's test estimates them


@pytest.fixture(scope="module", autouse=True)
def measured(training):
    """The 20-subject model's calibration, measured once for the file (with fewer learning faces) and put in the
    in-memory cache, so each test's own empty user cache does not measure it again."""
    from core import photo

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(photo, "DETECTOR_FACES", TEST_DETECTOR_FACES)
        model, template = neutral_model(training)
        calibration = run(photo._measure_calibration(model, template))
        key, measure = photo.calibration_key(model, template), photo._measure_calibration

        def measured_once(m, t):  # a job, as photo._measure_calibration is
            if photo.calibration_key(m, t) == key:
                return calibration
            return (yield from measure(m, t))

        patch.setattr(photo, "_measure_calibration", measured_once)
        photo.correspondence(model, template)
        yield calibration


@pytest.fixture(scope="module")
def truth(training):
    held_out = generate_database(1, seed=1, postures=("neutral",))
    return held_out.shape(held_out.subject_ids[0])


@pytest.fixture(scope="module")
def photograph(training, truth):
    return render_photo(Mesh(truth, training.template.faces), 0.0, 30.0)


def face_error(fitted, truth, template) -> float:
    face = template.region("face")
    scale, rotation, translation = similarity_transform(fitted[face], truth[face])
    return float(np.linalg.norm(apply_similarity(fitted[face], scale, rotation, translation) - truth[face],
                                axis=1).mean())


def test_a_photograph_gives_a_neutral_closer_than_the_mean_face(training, truth, photograph):
    image, focal = photograph
    before = image.copy()
    fit = fit_photo(image, training)
    template = training.template
    model, _ = neutral_model(training)
    fitted = face_error(fit.neutral, truth, template)
    mean = face_error(model.mean.reshape(-1, 3), truth, template)
    # measured: 2.14 mm against the mean face's 2.63 mm (0.81, with the file's 8 learning faces and the shading
    # refinement; 2.20, 0.84, by the landmarks alone; a fit that leaves the mean face fails)
    assert fitted < 0.9 * mean
    assert np.array_equal(image, before)
    assert fit.neutral.shape == (template.n_vertices, 3)
    # measured 3.5 / 8.5 px (2.6 / 7.0 by the landmarks alone: the shading moves the face off MediaPipe's points)
    assert fit.reprojection_px[0] < 4.5 and fit.reprojection_px[1] < 11.0
    assert abs(fit.camera.yaw_deg) < 5.0
    assert 0.6 * focal < fit.camera.focal_px < 1.6 * focal and fit.camera.focal_source == "default"
    assert fit.colours.shape == (template.n_vertices, 3) and fit.colours.dtype == np.uint8
    # skin colour over the face (a few vertices over the rendered eye and mouth holes sample the black background)
    brightness = fit.colours[template.region("face")].max(axis=1)
    assert np.median(brightness) > 100 and (brightness > 20).mean() > 0.95
    assert fit.warnings == () and fit.n_faces == 1



def test_the_shading_refinement_brings_the_fit_closer_than_the_landmarks_alone(training):
    """A face the 20-subject model can represent (its landmark fit is held back by MediaPipe's noise, not by the
    model), rendered with skin shading: the refinement must find what the landmarks cannot."""
    model, template = neutral_model(training)
    rng = np.random.default_rng(5)
    truth = model.instance(np.clip(rng.standard_normal(model.n_components), -2.0, 2.0) * np.sqrt(model.variances))
    image, _ = render_photo(Mesh(truth, template.faces), 0.0, 30.0)
    before_image = image.copy()
    refined = fit_photo(image, training, texture=False)
    landmarks = fit_photo(image, training, texture=False, shading=False)
    assert np.array_equal(image, before_image)
    assert landmarks.landmark_coefficients is None and "shading" not in landmarks.timings
    assert np.allclose(refined.landmark_coefficients, landmarks.coefficients)  # it starts from the landmark fit
    before = face_error(landmarks.neutral, truth, template)
    after = face_error(refined.neutral, truth, template)
    assert after < 0.5 * before  # measured 0.62 mm against the landmark fit's 2.81 (0.22)
    # the lighting is estimated from the photograph: darker and bluer, the refinement still finds the face
    darker = np.clip(image * np.array([0.6, 0.65, 0.8]), 0, 255).astype(np.uint8)
    dim = fit_photo(darker, training, texture=False)
    assert face_error(dim.neutral, truth, template) < 0.5 * before  # measured 0.93 mm (0.33)

def test_a_turned_face_uses_the_displacement_learned_at_its_yaw(training, truth):
    from core import photo

    image, _ = render_photo(Mesh(truth, training.template.faces), 20.0, 30.0)  # the camera on the face's left
    fit = fit_photo(image, training, texture=False)
    model, template = neutral_model(training)
    corr = photo.correspondence(model, template)
    fitted = face_error(fit.neutral, truth, template)
    mean = face_error(model.mean.reshape(-1, 3), truth, template)
    assert -25.0 < fit.camera.yaw_deg < -15.0  # measured -20.0 (-22.4 by the landmarks alone)
    assert not np.allclose(corr.offset(fit.camera.yaw_deg), corr.offset(0.0))
    assert fitted < 0.85 * mean  # measured 2.09 mm against the mean face's 2.63 (0.79; 1.98 by the landmarks alone)
    assert fit.reprojection_px[0] < 4.5  # measured 3.6 px (2.8 by the landmarks alone)


def test_a_blank_image_is_the_no_face_error(training):
    with pytest.raises(PhotoError, match="no face was found"):
        fit_photo(np.full((320, 320, 3), 128, dtype=np.uint8), training)


def test_two_faces_the_largest_is_used_and_said(training, photograph):
    image, _ = photograph
    from PIL import Image

    small = np.asarray(Image.fromarray(image).resize((320, 320)))
    pair = np.zeros((640, 960, 3), dtype=np.uint8)
    pair[:, :640] = image
    pair[160:480, 640:] = small
    fit = fit_photo(pair, training, texture=False)
    assert fit.n_faces == 2
    assert any("largest" in warning for warning in fit.warnings)
    assert fit.landmarks_px[:, 0].max() < 640  # the large face, on the left


def test_a_face_turned_too_far_is_an_error(training, truth):
    image, _ = render_photo(Mesh(truth, training.template.faces), 70.0, 30.0)
    with pytest.raises(PhotoError, match="no face was found|turned"):
        fit_photo(image, training, texture=False)


def test_exif_focal_length_is_used(tmp_path, training, photograph):
    from PIL import Image

    image, _ = photograph
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 85  # FocalLengthIn35mmFilm
    path = tmp_path / "face.jpg"
    Image.fromarray(image).save(path, exif=exif, quality=95)
    pixels, focal = read_photo(path)
    assert pixels.shape == image.shape
    assert focal == pytest.approx(85 * np.hypot(640, 640) / 43.27)
    fit = fit_photo(pixels, training, focal_px=focal, texture=False)
    assert fit.camera.focal_source == "exif" and fit.camera.focal_px == pytest.approx(focal)
    Image.fromarray(image).save(tmp_path / "plain.png")
    assert read_photo(tmp_path / "plain.png")[1] is None


def test_cli_writes_the_folder(tmp_path, training, photograph, capsys):
    from PIL import Image

    from core.cli import main

    database = training  # its model's calibration is the file's (measured once)
    database.save(tmp_path / "db")
    Image.fromarray(photograph[0]).save(tmp_path / "face.png")
    out = tmp_path / "out"
    assert main(["photo", str(tmp_path / "face.png"), "--out", str(out), "--db", str(tmp_path / "db"),
                 "--keep-detail", "--no-shading"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["neutral.ply", "photo.json"] + [f"{p}.ply" for p in database.posture_names
                                                            if p != "neutral"])
    summary = json.loads((out / "photo.json").read_text())
    assert len(summary["mediapipe_points_px"]) == 478 and summary["camera"]["focal_source"] == "default"
    assert summary["estimate"]["keep_detail"] is True and summary["shading_refined"] is False
    assert main(["photo", str(tmp_path / "nothing.png"), "--out", str(out), "--db", str(tmp_path / "db")]) == 2
    assert "omote: error:" in capsys.readouterr().err
    assert (out / "photo.json").is_file()  # a failed run leaves the folder as it was


def test_the_calibration_is_cached_on_disk_and_a_corrupt_cache_is_rebuilt(training, measured, monkeypatch):
    from core import photo

    model, template = neutral_model(training)
    calls = []

    def measure(*args):  # a job, as photo._measure_calibration is (it yields its progress)
        from core.progress import Progress

        calls.append(args)
        yield Progress(0.5, "measuring")
        return {name: array.copy() for name, array in measured.items()}

    monkeypatch.setattr(photo, "_measure_calibration", measure)
    monkeypatch.setattr(photo, "_CALIBRATIONS", {})
    first = photo.correspondence(model, template)
    path = photo.calibration_path(photo.calibration_key(model, template))
    assert path.is_file() and len(calls) == 1
    photo._CALIBRATIONS.clear()
    second = photo.correspondence(model, template)  # from the file: not measured again
    assert len(calls) == 1
    assert np.array_equal(first.ids, second.ids) and np.array_equal(first.barycentric, second.barycentric)
    assert np.array_equal(first.vertices, second.vertices)
    for corrupt in (b"not an archive", path.read_bytes()[:200]):
        path.write_bytes(corrupt)
        photo._CALIBRATIONS.clear()
        again = photo.correspondence(model, template)
        assert np.array_equal(again.barycentric, first.barycentric)
        assert photo._read_calibration(path, photo.calibration_key(model, template), template.n_vertices,
                                       len(template.faces)) is not None  # rewritten whole
    assert len(calls) == 3
    # an archive that reads but does not hold this key's calibration (another key; out-of-range triangles)
    for key, triangles in (("another", measured["triangles"]), (None, measured["triangles"] + len(template.faces))):
        right_key = photo.calibration_key(model, template)
        with open(path, "wb") as handle:
            np.savez(handle, **{**measured, "key": np.array(key or right_key), "triangles": triangles})
        photo._CALIBRATIONS.clear()
        photo.correspondence(model, template)
    assert len(calls) == 5
    # another model (another mean face) is another key, so another file
    other = photo.calibration_key(type(model)(model.mean + 1.0, model.components, model.variances,
                                              model.total_variance, model.n_samples), template)
    assert other != photo.calibration_key(model, template)
    assert not list(path.parent.glob(".*staging*"))


def test_the_learned_displacement_is_linear_in_yaw_between_the_learned_yaws_and_held_beyond():
    from core.photo import Correspondence

    offsets = np.stack([np.full((2, 3), -2.0), np.zeros((2, 3)), np.full((2, 3), 4.0)])
    corr = Correspondence(np.array([1, 2]), np.zeros((2, 3), dtype=np.int64), np.full((2, 3), 1 / 3), np.ones(2),
                          ("a", "b"), offsets, np.array([-20.0, 0.0, 20.0]), np.ones(2))
    assert np.allclose(corr.offset(0.0), 0.0)
    assert np.allclose(corr.offset(10.0), 2.0) and np.allclose(corr.offset(-5.0), -0.5)
    assert np.allclose(corr.offset(35.0), 4.0) and np.allclose(corr.offset(-90.0), -2.0)
    plain = Correspondence(np.array([1, 2]), np.zeros((2, 3), dtype=np.int64), np.full((2, 3), 1 / 3),
                           np.ones(2), ("a", "b"))
    assert np.array_equal(plain.offset(12.0), np.zeros((2, 3)))
