"""Fixtures for the GUI tests: a small face database, an isolated main window, and closing every plotter.

The tests run under Xvfb (``xvfb-run -a pytest tests/gui``) on the real xcb platform; without a display they are
skipped with the reason below rather than failing or silently switching to the offscreen platform.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from core.database import POSTURES, FaceDatabase
from core.template import Template

HAVE_DISPLAY = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or \
    os.environ.get("QT_QPA_PLATFORM") == "offscreen"


def pytest_collection_modifyitems(config, items):
    here = os.path.dirname(__file__)
    for item in items:
        if str(item.fspath).startswith(here):
            item.add_marker(pytest.mark.gui)
            if not HAVE_DISPLAY:
                item.add_marker(pytest.mark.skip(reason="GUI tests need a display: run them under xvfb-run -a"))


@pytest.fixture(scope="session", autouse=True)
def gl_backend_known():
    """The OpenGL checks made once, before any window, as the app makes them (gui.views.mesh_view.check_gl_backend:
    each makes a VTK render window, which a window on screen must not see made on the UI thread)."""
    if HAVE_DISPLAY:
        from gui.views.mesh_view import check_gl_backend

        check_gl_backend()


def _template() -> Template:
    from core.resources import resources_dir

    if (resources_dir() / "templates" / "default" / "template.json").is_file():
        from core.template import load_template

        return load_template("default")
    nx, ny = 12, 10
    xs, ys = np.meshgrid(np.arange(nx) * 10.0, np.arange(ny) * 10.0)
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)])
    faces = [[j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1] for j in range(ny - 1) for i in range(nx - 1)]
    faces += [[j * nx + i, (j + 1) * nx + i + 1, (j + 1) * nx + i] for j in range(ny - 1) for i in range(nx - 1)]
    return Template("grid", vertices, np.array(faces))


def make_database(n_subjects: int = 14, seed: int = 0, template: Template | None = None) -> FaceDatabase:
    """Subjects in all nine postures: the template plus smooth random identity and posture displacements."""
    template = template or _template()
    rng = np.random.default_rng(seed)
    v = template.vertices
    scale = np.ptp(v, axis=0).max()
    unit = (v - v.mean(axis=0)) / scale

    def smooth_field(amplitude: float) -> np.ndarray:
        frequencies = rng.normal(size=(3, 3)) * 3.0
        phases = rng.uniform(0, 2 * np.pi, size=3)
        waves = np.sin(unit @ frequencies + phases)  # (n, 3): one smooth wave per axis
        return amplitude * waves * np.array([1.0, 1.0, 1.5])

    posture_fields = {p: smooth_field(0.0 if p == "neutral" else 4.0) for p in POSTURES}
    shapes, subjects, postures, metadata = [], [], [], {}
    for s in range(n_subjects):
        subject = f"S{s:03d}"
        identity = smooth_field(5.0) + smooth_field(2.0)
        strength = 0.6 + 0.8 * rng.random()
        metadata[subject] = {"sex": "female" if s % 2 else "male", "group": "asian" if s % 3 else "white",
                             "age": 20 + 3 * s}
        for posture in POSTURES:
            shapes.append(v + identity + strength * posture_fields[posture])
            subjects.append(subject)
            postures.append(posture)
    return FaceDatabase(template, np.array(shapes, dtype=np.float32), subjects, postures, metadata,
                        {"source": "tests/gui/conftest.py", "seed": seed})


def use_fake_demo_generator(monkeypatch, database_folder, job=None) -> None:
    """Stand in for the demo generator: core.synth.generate.default_database_job returns `database_folder` (the
    real generator is slow the first time and is tested with core); `job`, a generator function, replaces that
    job. The rest of the module (default_database_path) is the real one."""
    from core.progress import Progress
    from core.synth import generate

    def default_database_job():
        yield Progress(0.0, "checking the demo database")
        return database_folder

    monkeypatch.setattr(generate, "default_database_job", job or default_database_job)


@pytest.fixture(scope="session")
def database_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gui-db") / "small_db"
    make_database().save(folder)
    return folder


@pytest.fixture
def main_window(qtbot, tmp_path):
    """A MainWindow with its own settings file; closed (plotters included) at teardown."""
    from PySide6.QtCore import QSettings

    from gui.app import MainWindow
    from gui.workers import active_jobs

    settings = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    window = MainWindow(settings=settings, persist=True, autosave=False)
    window.ask_save_changes = lambda: "discard"
    qtbot.addWidget(window)
    window.resize(1400, 900)
    window.show()
    qtbot.waitExposed(window)
    yield window
    window.close()
    qtbot.waitUntil(lambda: not active_jobs(), timeout=60_000)
    from pyvistaqt import QtInteractor

    for interactor in window.findChildren(QtInteractor):
        assert interactor._closed, "a plotter was left open"


def display_point(renderer, point) -> tuple[float, float]:
    """Where a VTK renderer draws the 3D `point`: display pixels (x right, y up from the bottom)."""
    renderer.SetWorldPoint(*point, 1.0)
    renderer.WorldToDisplay()
    x, y, _ = renderer.GetDisplayPoint()
    return x, y


def on_screen(view, points) -> tuple:
    """Where `points` ((n, 3) world) are drawn in a MeshView after a render: their (minimum, maximum) corner in display
    pixels, and the viewport's size in pixels."""
    renderer = view.plotter.renderer
    view.plotter.render()
    pixels = np.array([display_point(renderer, point) for point in np.asarray(points, dtype=float)])
    return pixels.min(axis=0), pixels.max(axis=0), np.array(renderer.GetSize(), dtype=float)


def wait_idle(qtbot, window, timeout: int = 30_000) -> None:
    """Wait until every job is done and the model is built."""
    qtbot.waitUntil(lambda: not window.is_busy(), timeout=timeout)


@pytest.fixture
def loaded_window(qtbot, main_window, database_folder):
    main_window.open_database(database_folder)
    qtbot.waitUntil(lambda: main_window.document.model is not None and not main_window.is_busy(), timeout=60_000)
    return main_window
