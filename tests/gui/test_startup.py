"""The demo's start-up keeps the UI thread free: hidden views make no plotter, the shown one makes it while the
database opens, the panels' modules are imported by the preload worker, the Database view's first face is drawn in
a turn of its own with one render."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.gui.conftest import display_point, use_fake_demo_generator


def _painted_demo_window(qtbot, monkeypatch, database_folder):
    """A window as `omote demo` makes it, painted with its Database panel alone (nothing else started yet)."""
    from gui.app import MainWindow

    use_fake_demo_generator(monkeypatch, database_folder)
    window = MainWindow(settings=None, persist=False, autosave=False, first_panel="database")
    window.ask_save_changes = lambda: "discard"
    qtbot.addWidget(window)
    window.resize(1400, 900)
    with qtbot.waitSignal(window.first_painted, timeout=10_000):
        window.show()
    return window


@pytest.fixture
def demo_window(qtbot, monkeypatch, database_folder):
    """A window started as `omote demo` starts it: the Database panel alone, painted, then the others built."""
    from gui.workers import active_jobs

    window = _painted_demo_window(qtbot, monkeypatch, database_folder)
    mesh_view = window.panels["database"].mesh_view
    window.plotter_when_the_database_came = None
    window.document.database_changed.connect(
        lambda: setattr(window, "plotter_when_the_database_came", mesh_view.has_plotter))
    window.open_demo()
    window.build_remaining_panels()
    qtbot.waitUntil(lambda: window.document.model is not None and not window.is_busy(), timeout=60_000)
    yield window
    window._closing = True
    window.close()
    qtbot.waitUntil(lambda: not active_jobs(), timeout=60_000)


def test_the_demo_database_opens_once_every_panel_is_built(qtbot, monkeypatch, database_folder):
    """Opening the demo database (a worker: Python and numpy, holding the GIL in slices) waits for the panels (built
    on the UI thread, one per turn): side by side on two cores, each panel's turn waited for the GIL and the UI
    thread stalled for ~100 ms at a time."""
    from gui.panels import registered_panels
    from gui.workers import active_jobs

    window = _painted_demo_window(qtbot, monkeypatch, database_folder)
    started_with = []
    start = window._start_database_job
    monkeypatch.setattr(window, "_start_database_job",
                        lambda *args: (started_with.append(sorted(window.panels)), start(*args))[-1])
    window.open_demo()
    window.build_remaining_panels()
    qtbot.waitUntil(lambda: window.document.model is not None and not window.is_busy(), timeout=60_000)
    assert started_with == [sorted(cls.key for cls in registered_panels())]
    window._closing = True
    window.close()
    qtbot.waitUntil(lambda: not active_jobs(), timeout=60_000)


def test_start_up_takes_its_long_lived_objects_out_of_the_ui_threads_collections(qtbot, demo_window):
    """The modules, classes and widgets of start-up are frozen (gc.freeze) once loaded and built: a full collection
    on the UI thread traverses only what came after them (with them it was a ~100 ms stall of the first use)."""
    import gc

    assert gc.get_freeze_count() > 5 * len(gc.get_objects())


def test_start_up_makes_only_the_shown_views_plotter(qtbot, demo_window):
    """The Estimate grid (nine viewports) and the Animate view are hidden tabs at start-up: their QtInteractors are
    made when first used, and then show what they did."""
    from pyvistaqt import QtInteractor

    database_panel = demo_window.panels["database"]
    # the shown view's plotter was made while the database opened (Panel.prepare_view), not with its first face
    assert demo_window.plotter_when_the_database_came is True
    interactors = demo_window.findChildren(QtInteractor)
    assert interactors == [database_panel.mesh_view.plotter]
    assert database_panel.shown_face == (demo_window.document.database.subject_ids[0], "neutral")

    estimate, animate = demo_window.panels["estimate"], demo_window.panels["animate"]
    assert not estimate.grid.has_plotter and not animate.view_widget.has_plotter
    demo_window.show_panel("estimate")
    estimate.choose_subject(demo_window.document.database.subject_ids[1])
    qtbot.waitUntil(lambda: animate.model is not None and not estimate.is_busy(), timeout=30_000)
    assert estimate.grid.has_plotter and len(estimate.grid.meshes()) == 9
    assert estimate.grid.plotter.interactor.isVisible()  # in the placeholder's place, on screen
    assert estimate.grid._labels[0].GetText(2) == "neutral (input)"
    demo_window.show_panel("animate")
    qtbot.waitUntil(lambda: animate.view_widget.plotter.interactor.isVisible(), timeout=5000)
    assert np.allclose(animate.view_widget.mesh.points, demo_window.document.estimate.shapes["neutral"], atol=1e-3)


def _assert_an_iris_at(plotter, point) -> None:
    """The plotter's first viewport shows an iris at the 3D point `point`: dark and brown, not the background
    seen through the eye's opening."""
    pixel = _pixel_at(plotter, point)
    background = np.array(plotter.background_color.int_rgb)
    assert pixel.max() < 140 and np.abs(pixel - background).max() > 15, (pixel, background)


def _pixel_at(plotter, point) -> np.ndarray:
    """The colour the plotter's first viewport shows at a 3D point."""
    x, y = display_point(plotter.renderers[0], point)
    image = plotter.screenshot()
    return image[image.shape[0] - 1 - round(y), round(x)].astype(int)


def test_the_demo_opens_on_the_papers_figure_with_eyes_in_every_face(qtbot, demo_window):
    """`omote demo`'s opening state: the first subject selected with an arrow from its neutral to each posture in
    the PC scatter, and its face with eyeballs in the eye openings (not see-through: the background is light); the
    Animate view's face has them too."""
    from gui.startup import show_demo_view

    database = demo_window.document.database
    show_demo_view(demo_window, None)
    first = database.subject_ids[0]
    assert demo_window.document.selected_subjects == (first,)
    scatter = demo_window.panels["database"].scatter
    assert len(scatter.arrow_heads) == len(database.postures_of(first)) - 1
    template = database.template
    eye = list(template.feature_lines["eye_left"].vertices)
    database_panel = demo_window.panels["database"]
    qtbot.waitUntil(lambda: database_panel.shown_face == (first, "neutral"), timeout=10_000)
    _assert_an_iris_at(database_panel.mesh_view.plotter, database.shape(first, "neutral")[eye].mean(0))
    estimate, animate = demo_window.panels["estimate"], demo_window.panels["animate"]
    demo_window.show_panel("estimate")
    estimate.choose_subject(database.subject_ids[1])
    qtbot.waitUntil(lambda: animate.model is not None and not estimate.is_busy(), timeout=30_000)
    demo_window.show_panel("animate")
    qtbot.waitUntil(lambda: animate.view_widget.plotter.interactor.isVisible(), timeout=5000)
    qtbot.wait(100)
    _assert_an_iris_at(animate.view_widget.plotter, np.asarray(animate.view_widget.mesh.points)[eye].mean(0))


def test_the_databases_first_face_is_a_turn_of_its_own_with_one_render(qtbot, main_window, database_folder):
    """Filling the table, making the 3D view's QtInteractor and drawing the face are three event-loop turns, and
    the face's first frame is one render (add_mesh rendered once more before the camera was set)."""
    panel = main_window.panels["database"]
    main_window.show_panel("database")
    calls = []
    show_mesh = panel.mesh_view.show_mesh

    def spy(*args, **kwargs):
        calls.append(panel.mesh_view.has_plotter)
        plotter = panel.mesh_view.plotter
        renders = []
        tag = plotter.ren_win.AddObserver("EndEvent", lambda *_: renders.append(1))
        try:
            show_mesh(*args, **kwargs)
        finally:
            plotter.ren_win.RemoveObserver(tag)
        calls.append(len(renders))

    panel.mesh_view.show_mesh = spy
    seen = []  # when the database came (read then: a loaded machine may run the next turns before waitSignal returns)
    main_window.document.database_changed.connect(
        lambda: seen.append((panel.table_model.rowCount(), panel.shown_face, panel.mesh_view.has_plotter)))
    with qtbot.waitSignal(main_window.document.database_changed, timeout=30_000):
        main_window.open_database(database_folder)
    assert seen == [(14, None, False)]  # the table now; the plotter and the face later
    qtbot.waitUntil(lambda: panel.shown_face is not None, timeout=10_000)
    assert calls == [True, 1]  # the plotter was made in an earlier turn; the new face rendered once


def test_the_preload_worker_imports_the_panels_modules():
    """gui.app.preload (the start-up worker) imports every panel's module, so building a panel after the first
    paint does not import it on the UI thread."""
    code = ("import sys, gui.app\n"
            "gui.app.preload()\n"
            "from gui.panels import WORKFLOW\n"
            "missing = [k for k in WORKFLOW if 'gui.panels.' + k not in sys.modules]\n"
            "print('missing', missing)\n"
            "sys.exit(1 if missing else 0)\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr[-2000:]


def test_a_plotters_stand_in_is_an_opengl_surface_of_the_plotters_background(qtbot):
    """The stand-in is a QOpenGLWidget, as the QtInteractor that replaces it: a window painted with it composites
    through OpenGL from its first paint, so the first plotter does not switch the whole window over (measured: the
    longest start-up stall 386 -> 252 ms, benchmarks/gui_latency.py). It is cleared to the plotter's colour."""
    from PySide6.QtGui import QColor
    from PySide6.QtOpenGLWidgets import QOpenGLWidget

    from gui.views.mesh_view import BACKGROUND, MeshView

    view = MeshView(caption="a face")
    qtbot.addWidget(view)
    view.resize(300, 300)
    view.show()
    qtbot.waitExposed(view)
    stand_in = view._placeholder
    assert isinstance(stand_in, QOpenGLWidget) and not view.has_plotter
    qtbot.waitUntil(lambda: stand_in.isValid(), timeout=5000)
    image = stand_in.grabFramebuffer()
    centre = QColor(image.pixel(image.width() // 2, image.height() // 2))
    assert centre.name() == QColor(BACKGROUND).name()


def test_the_first_paint_has_every_panels_dock_in_workflow_order(qtbot, monkeypatch, database_folder):
    """A `first_panel` start-up tabifies the docks of the panels still to build before the window is shown (empty,
    titled), so building them later fills hidden docks instead of relaying the window out on screen."""
    from PySide6.QtWidgets import QDockWidget, QTabBar

    from gui.panels import WORKFLOW
    from gui.workers import active_jobs

    window = _painted_demo_window(qtbot, monkeypatch, database_folder)

    def dock_tabs() -> list[str]:
        bars = [bar for bar in window.findChildren(QTabBar) if bar.isVisible() and bar.count() > 1]
        assert len(bars) == 1
        return [bars[0].tabText(i) for i in range(bars[0].count())]

    titles = [key.capitalize() for key in WORKFLOW]
    assert list(window.panels) == ["database"] and dock_tabs() == titles
    before = {dock.objectName() for dock in window.findChildren(QDockWidget)}
    assert window.docks["database"].isVisible() and not window.docks["database"].visibleRegion().isEmpty()
    window.open_demo()
    window.build_remaining_panels()
    qtbot.waitUntil(lambda: not window._deferred and window.document.model is not None, timeout=60_000)
    assert list(window.panels) == list(WORKFLOW) and dock_tabs() == [window.panels[k].title for k in WORKFLOW]
    assert {dock.objectName() for dock in window.findChildren(QDockWidget)} == before  # filled, not made again
    assert all(window.docks[key].widget() is window.panels[key] for key in WORKFLOW)
    window._closing = True
    window.close()
    qtbot.waitUntil(lambda: not active_jobs(), timeout=60_000)
