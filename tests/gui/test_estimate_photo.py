"""Estimate panel, photograph input: a synthetic photograph of a generated face (core.photo.render_photo, as in
tests/core/test_photo.py) is fitted in the child process (MediaPipe never in the GUI process), shown with its
detected points beside the 3x3 grid of estimated postures coloured from the photograph; the Animate panel and its
GIF export follow; undo / redo; a photograph without a face is a clear error and the app goes on."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest
from PySide6.QtWidgets import QFileDialog

from core.mesh import Mesh
from core.pca import ShapeSet

# not importorskip: importing MediaPipe here would put it in the GUI process this test checks it stays out of
pytestmark = pytest.mark.skipif(importlib.util.find_spec("mediapipe") is None, reason="needs mediapipe")


@pytest.fixture(scope="module")
def database():
    from core.synth.generate import generate_database

    return generate_database(12, seed=0)


@pytest.fixture(scope="module")
def photograph(database, tmp_path_factory):
    from PIL import Image

    from core.photo import render_photo
    from core.synth.generate import generate_database

    held_out = generate_database(1, seed=1, postures=("neutral",))
    image, _ = render_photo(Mesh(held_out.shape(held_out.subject_ids[0]), database.template.faces), 0.0, 30.0)
    path = tmp_path_factory.mktemp("photo") / "visitor.png"
    Image.fromarray(image).save(path)
    return path


def _open(qtbot, window, database, path, monkeypatch):
    window.document.set_database(database, None, ShapeSet(database.shapes))
    panel = window.panels["estimate"]
    window.show_panel("estimate")
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (str(path), "")))
    panel.kind_combo.setCurrentIndex(panel.kind_combo.findData("photo"))
    assert panel.photo_view.isVisible()  # the drop target is on screen before any photograph
    return panel


def test_a_photograph_gives_nine_faces_animate_and_gif(qtbot, main_window, database, photograph, monkeypatch,
                                                      tmp_path):
    panel = _open(qtbot, main_window, database, photograph, monkeypatch)
    document = main_window.document
    with qtbot.waitSignal(panel.estimate_finished, timeout=180_000):
        panel.photo_button.click()
    qtbot.waitUntil(lambda: not panel.is_busy(), timeout=60_000)
    photo = document.input_photo
    assert photo is not None and photo.path == photograph
    assert document.input_mesh.colors.shape == (database.template.n_vertices, 3)
    assert photo.fit.reprojection_px[0] < 6.0  # measured 2.9 px on this photograph (core: 3.2 px on another)
    assert panel.photo_view.isVisible() and panel.photo_view.n_points == 478
    assert panel.photo_label.text() == "visitor.png" and "reprojection error" in panel.photo_label.toolTip()
    estimate = document.estimate
    assert estimate is not None and len(estimate.shapes) == 9
    assert np.allclose(document.input_mesh.vertices, photo.fit.neutral)
    assert np.abs(estimate.shapes["neutral"] - photo.fit.neutral).mean() < 1.0  # its model reconstruction
    assert panel.colour_combo.currentData() == "texture" and panel.grid.colouring == "texture"
    pixels = np.asarray(panel.grid.screenshot()).reshape(-1, 3).astype(int)
    face = pixels[(pixels.sum(axis=1) < 740) & (pixels.sum(axis=1) > 0)]  # neither the white background nor holes
    assert len(face) > 1000 and np.median(face.max(axis=1)) > 80  # coloured from the photograph's skin, not black
    assert "mediapipe" not in sys.modules and "cv2" not in sys.modules  # the fit ran in the child process

    written = panel.export_meshes(tmp_path / "meshes")
    from core.io import read_mesh

    assert len(written) == 9 and np.array_equal(read_mesh(written[0]).colors[:, :3], document.input_mesh.colors)

    animate = main_window.panels["animate"]
    assert animate.model is not None  # the Animate panel follows the estimate of the photograph
    gif = tmp_path / "visitor.gif"
    with qtbot.waitSignal(animate.export_finished, timeout=120_000) as blocker:
        animate.export(gif)
    assert blocker.args[0] is not None and gif.stat().st_size > 1000

    stack = document.undo_stack
    assert stack.text(stack.index() - 1) == "input: photograph visitor.png"
    stack.undo()
    assert document.input_photo is None and document.input_mesh is None
    assert panel.photo_view.n_points == 0
    stack.redo()
    assert document.input_photo is photo and panel.photo_view.n_points == 478


def test_a_photograph_without_a_face_is_a_clear_error(qtbot, main_window, database, tmp_path, monkeypatch):
    from PIL import Image

    blank = tmp_path / "wall.png"
    Image.fromarray(np.full((320, 320, 3), 180, dtype=np.uint8)).save(blank)
    panel = _open(qtbot, main_window, database, blank, monkeypatch)
    with qtbot.waitSignal(panel.photo_finished, timeout=120_000):
        panel.photo_button.click()
    assert "no face was found" in main_window.last_error[1]
    assert main_window.document.input_photo is None and "no face" in panel.status.text()


def test_cancel_stops_the_fit_and_keeps_the_input(qtbot, main_window, database, photograph, monkeypatch):
    panel = _open(qtbot, main_window, database, photograph, monkeypatch)
    with qtbot.waitSignal(panel.photo_finished, timeout=60_000):
        panel.photo_button.click()
        qtbot.waitUntil(lambda: panel.is_busy(), timeout=10_000)
        panel.cancel_photo()
    qtbot.waitUntil(lambda: not panel.is_busy(), timeout=30_000)
    assert main_window.document.input_photo is None and main_window.document.input_mesh is None
    assert panel.photo_label.text() == "no photograph"


def test_an_image_dropped_on_the_panel_or_on_the_photograph_is_opened(qtbot, main_window, database, photograph,
                                                                      monkeypatch):
    from PySide6.QtCore import QMimeData, QPointF, Qt, QUrl
    from PySide6.QtGui import QDropEvent

    panel = _open(qtbot, main_window, database, photograph, monkeypatch)

    def drop(widget, path):
        mime = QMimeData()
        mime.setUrls([QUrl.fromLocalFile(str(path))])
        event = QDropEvent(QPointF(5, 5), Qt.DropAction.CopyAction, mime, Qt.MouseButton.LeftButton,
                           Qt.KeyboardModifier.NoModifier)
        event.ignore()  # a new event starts accepted
        widget.dropEvent(event)
        return event.isAccepted()

    opened = []
    monkeypatch.setattr(panel, "open_photo", opened.append)
    assert drop(panel, photograph) and opened == [str(photograph)]
    with qtbot.waitSignal(panel.photo_view.photo_dropped) as blocker:
        assert drop(panel.photo_view, photograph)
    assert blocker.args == [str(photograph)] and opened == [str(photograph)] * 2  # the panel opens it
    assert not drop(panel, photograph.with_suffix(".txt")) and len(opened) == 2  # not an image: refused
