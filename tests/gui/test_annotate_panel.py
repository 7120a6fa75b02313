"""Annotate panel: place, drag, delete, undo and redo points through the VTK picker on a rendered scan; reload
from the workspace autosave."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt
from PySide6.QtTest import QTest

from core.synth.scan import ScanOptions, synthesize_scan
from core.template import load_template


@pytest.fixture(scope="module")
def simulated():
    template = load_template("default")
    options = ScanOptions(target_vertices=40_000, max_rotation_deg=8.0, max_translation_mm=10.0)
    return synthesize_scan(template.vertices, template, seed=3, clean=True, options=options), template


def _panel(qtbot, window, scan):
    panel = window.panels["annotate"]
    window._show_view("annotate")
    window.docks["annotate"].raise_()
    panel.open_scan(scan.mesh, "simulated.ply")
    qtbot.wait(50)
    panel.scan_view.plotter.render()
    return panel


def _qt_point(panel, world) -> QPoint:
    x, y = panel.display_position(world)
    widget = panel.scan_view.plotter.interactor
    ratio = widget.devicePixelRatioF()
    return QPoint(int(round(x / ratio)), int(round(widget.height() - (y + 1) / ratio)))


def _front_brow(scan, template, count=4):
    """Points of the true brow_left line that face the camera (so the picker hits them, not something in front)."""
    chain = template.feature_lines["brow_left"].vertex_array()
    return scan.truth_vertices[chain[np.linspace(3, len(chain) - 4, count).astype(int)]]


def test_picker_hits_known_surface_points(qtbot, main_window, simulated):
    scan, template = simulated
    panel = _panel(qtbot, main_window, scan)
    for name in ("nose_tip", "eye_outer_left", "mouth_corner_right", "chin"):
        x, y = panel.display_position(scan.landmarks[name])
        point = panel.pick_at_display(x, y)
        assert point is not None, name
        assert np.linalg.norm(point.position - scan.landmarks[name]) < 1.0, name
        corners = scan.mesh.vertices[scan.mesh.faces[point.face]]
        np.testing.assert_allclose(point.barycentric @ corners, point.position, atol=1e-9)
    assert panel.pick_at_display(2, 2) is None  # the background


def test_click_place_drag_delete_undo_redo(qtbot, main_window, simulated):
    scan, template = simulated
    panel = _panel(qtbot, main_window, scan)
    stack = main_window.document.undo_stack
    widget = panel.scan_view.plotter.interactor
    panel.select_item("brow_left")
    targets = _front_brow(scan, template)
    for target in targets:  # real mouse clicks on the interactor: press and release at one place
        QTest.mouseClick(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, _qt_point(panel, target))
    line = panel.annotation.line("brow_left")
    assert len(line) == 4 and stack.count() == 4
    np.testing.assert_array_less(np.linalg.norm(line.positions - targets, axis=1), 1.0)
    assert panel.annotation.status("brow_left") == "complete"
    assert panel.autosave_count >= 4

    # a camera drag (press, move 40 px, release) adds nothing and rotates the camera
    camera = np.array(panel.scan_view.plotter.camera.position)
    start = _qt_point(panel, scan.landmarks["nose_tip"])
    QTest.mousePress(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, start)
    for step in range(1, 5):
        QTest.mouseMove(widget, start + QPoint(10 * step, 0))
    QTest.mouseRelease(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, start + QPoint(40, 0))
    assert len(panel.annotation.line("brow_left")) == 4 and stack.count() == 4
    moved_camera = np.array(panel.scan_view.plotter.camera.position)
    panel.scan_view.plotter.camera.position = camera  # back, so display positions hold
    panel.scan_view.plotter.render()
    assert np.linalg.norm(moved_camera - camera) > 1e-3

    # drag point 1 to a new place in several moves: one undo step, the camera does not move
    before = panel.annotation
    old_position = before.line("brow_left").positions[1]
    goal = scan.truth_vertices[template.feature_lines["brow_left"].vertices[12]] + np.array([0.0, 4.0, 0.0])
    goal_point = panel.pick_at_display(*panel.display_position(goal))
    press = _qt_point(panel, old_position)
    release = _qt_point(panel, goal_point.position)
    QTest.mousePress(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, press)
    for t in (0.3, 0.6, 1.0):
        QTest.mouseMove(widget, press + (release - press) * t)
    QTest.mouseRelease(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, release)
    assert stack.count() == 5
    np.testing.assert_allclose(np.array(panel.scan_view.plotter.camera.position), camera, atol=1e-9)
    moved = panel.annotation.line("brow_left").positions[1]
    assert np.linalg.norm(moved - goal_point.position) < 1.0
    assert np.linalg.norm(moved - old_position) > 2.0
    stack.undo()
    assert panel.annotation == before
    stack.redo()
    assert np.linalg.norm(panel.annotation.line("brow_left").positions[1] - moved) < 1e-12

    # delete the selected point (the dragged one), undo, redo
    assert panel.state.selected_point == 1
    panel.delete_point()
    assert len(panel.annotation.line("brow_left")) == 3
    stack.undo()
    assert len(panel.annotation.line("brow_left")) == 4
    stack.redo()
    assert len(panel.annotation.line("brow_left")) == 3

    # shift+click inserts between two points instead of appending
    middle = (panel.annotation.line("brow_left").positions[0] + panel.annotation.line("brow_left").positions[1]) / 2
    middle_point = panel.pick_at_display(*panel.display_position(middle))
    QTest.mouseClick(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.ShiftModifier,
                     _qt_point(panel, middle_point.position))
    line = panel.annotation.line("brow_left")
    assert len(line) == 4 and np.linalg.norm(line.positions[1] - middle_point.position) < 1.0

    # a landmark click places it and moves on; N/P change the current item
    panel.select_item("nose_tip")
    QTest.mouseClick(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                     _qt_point(panel, scan.landmarks["nose_tip"]))
    assert np.linalg.norm(panel.annotation.landmarks["nose_tip"].position - scan.landmarks["nose_tip"]) < 1.0
    assert panel.state.current != "nose_tip"
    current = panel.state.current
    panel.next_item()
    panel.previous_item()
    assert panel.state.current == current


def test_mirror_and_propose(qtbot, main_window, simulated):
    scan, template = simulated
    panel = _panel(qtbot, main_window, scan)
    from core.annotation import surface_of

    surface = surface_of(scan.mesh)
    annotation = panel.annotation
    for name in ("eye_outer_left", "eye_outer_right", "nose_tip", "mouth_corner_left", "mouth_corner_right"):
        annotation = annotation.with_landmark(name, surface.snap(scan.landmarks[name]))
    panel.push(annotation, "landmarks")
    panel.select_item("brow_left")
    for target in _front_brow(scan, template, 5):
        panel.place(surface.snap(target))
    panel.mirror_current()
    right = panel.annotation.line("brow_right")
    true_right = scan.truth_vertices[template.feature_lines["brow_right"].vertex_array()]
    distance = np.linalg.norm(right.positions[:, None] - true_right[None], axis=2).min(axis=1)
    assert len(right) == 5 and distance.max() < 3.0  # the scanned face is the symmetric template
    count = main_window.document.undo_stack.count()
    panel.propose()
    qtbot.waitUntil(lambda: main_window.document.undo_stack.count() == count + 1, timeout=60_000)
    assert all(panel.annotation.status(n) == "complete" for n in template.feature_lines)
    assert panel.annotation.ready_to_fit(template)
    main_window.document.undo_stack.undo()
    assert panel.annotation.status("jaw") == "missing"


def test_reload_from_autosave_after_a_crash(qtbot, main_window, simulated, tmp_path):
    from PySide6.QtCore import QSettings

    from gui.app import MainWindow

    scan, template = simulated
    folder = tmp_path / "ws"
    assert main_window.save_workspace_as(folder)
    panel = _panel(qtbot, main_window, scan)
    widget = panel.scan_view.plotter.interactor
    panel.select_item("nose_bridge")
    chain = template.feature_lines["nose_bridge"].vertex_array()
    for vertex in chain[2:-2:6]:
        QTest.mouseClick(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                         _qt_point(panel, scan.truth_vertices[vertex]))
    panel.select_item("nose_tip")
    QTest.mouseClick(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                     _qt_point(panel, scan.landmarks["nose_tip"]))
    saved = panel.annotation
    assert len(saved.line("nose_bridge")) == 5 and "nose_tip" in saved.landmarks
    main_window.workspace.abandon()  # as if the app were killed: no clean end, nothing else written
    main_window.workspace = None
    main_window.document.workspace = None

    settings = QSettings(str(tmp_path / "settings2.ini"), QSettings.Format.IniFormat)
    second = MainWindow(settings=settings, persist=True, autosave=False)
    second.ask_save_changes = lambda: "discard"
    qtbot.addWidget(second)
    second.show()
    try:
        assert second.open_workspace(folder, check_unsaved=False)
        reopened = _panel(qtbot, second, scan)
        assert reopened.annotation == saved
        assert reopened.annotation.line("eye_left").closed and not reopened.annotation.line("nose_bridge").closed
    finally:
        second.close()


def test_detect_annotates_with_zero_clicks_in_one_undo_step(qtbot, main_window, simulated, tmp_path):
    """Detect: MediaPipe in the child process, the proposal in a worker; every line and landmark placed, the
    detected points drawn, one undo step that undo removes. The detected names carry their measured confidence,
    which an edit by hand drops; an annotation file imported brings its own confidence and closed openings."""
    scan, template = simulated
    panel = _panel(qtbot, main_window, scan)
    count = main_window.document.undo_stack.count()
    messages = []
    main_window.document.status_message.connect(messages.append)
    panel.detect_button.click()
    qtbot.waitUntil(lambda: main_window.document.undo_stack.count() == count + 1, timeout=180_000)
    assert panel.annotation.ready_to_fit(template)
    qtbot.waitUntil(lambda: any("mouth corners from" in m for m in messages), timeout=5_000)
    assert f"mouth corners from {panel.detection.mouth_corners_from}" in next(m for m in messages if "corners" in m)
    found = panel.annotation.landmarks["nose_tip"].position
    assert np.linalg.norm(found - scan.landmarks["nose_tip"]) < 6.0  # measured ~2 mm on simulated scans
    assert panel.detection is not None and panel.detection.found.mean() > 0.8
    assert "detection" in panel.scan_view.plotter.actors
    from core.assist import DETECTED_CONFIDENCE

    assert panel.annotation.confidence["jaw"] == DETECTED_CONFIDENCE["jaw"]  # unreviewed: weighed as measured
    jaw = panel.annotation.lines["jaw"]
    panel.push(panel.annotation.move_point("jaw", 0, jaw.control_points[0]), "touch the jaw")
    assert "jaw" not in panel.annotation.confidence  # a person placed it
    assert panel._items["jaw"].text(1) == "complete" and panel._items["upper_lip"].text(1) == "complete, detected"
    assert panel.annotation.confidence["upper_lip"] == DETECTED_CONFIDENCE["upper_lip"]
    # a landmark moved by hand is kept by the next Detect; the ones Detect placed are detected again
    from core.annotation import surface_of

    moved = surface_of(scan.mesh).snap(scan.landmarks["chin"] + np.array([0.0, 5.0, 0.0]))
    panel.push(panel.annotation.with_landmark("chin", moved), "move chin")
    count = main_window.document.undo_stack.count()
    panel.detect_button.click()
    qtbot.waitUntil(lambda: main_window.document.undo_stack.count() == count + 1, timeout=180_000)
    assert np.allclose(panel.annotation.landmarks["chin"].position, moved.position)
    assert "chin" not in panel._detected_landmarks and "nose_tip" in panel._detected_landmarks
    from core.annotation import save_annotation

    saved = save_annotation(tmp_path / "detected.json", panel.annotation.with_closed("mouth"))
    for _ in range(4):
        main_window.document.undo_stack.undo()
    assert not panel.annotation.ready_to_fit(template) and not panel.annotation.confidence
    panel.import_file(saved)
    assert panel.annotation.confidence == load_annotation_confidence(saved)
    assert panel.annotation.confidence["upper_lip"] == DETECTED_CONFIDENCE["upper_lip"]
    assert panel.annotation.closed_openings == ("mouth",) and panel.annotation.ready_to_fit(template)


def load_annotation_confidence(path):
    import json

    return json.loads(path.read_text())["confidence"]


def _rotation_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_the_scan_view_looks_at_a_turned_face_from_the_front_side_and_back(qtbot, main_window, simulated):
    """A scan turned 70 degrees is shown from its face's front (core.facing.view_axes), not down z; Side looks at
    it from the side, Front and Reset bring the front back."""
    from types import SimpleNamespace

    from core.mesh import Mesh

    scan, _ = simulated
    rotation = _rotation_y(70)
    turned = Mesh(np.asarray(scan.mesh.vertices) @ rotation.T, scan.mesh.faces)
    panel = _panel(qtbot, main_window, SimpleNamespace(mesh=turned))
    camera = panel.scan_view.plotter.renderer.GetActiveCamera()

    def direction() -> np.ndarray:
        d = np.subtract(camera.GetPosition(), camera.GetFocalPoint())
        return d / np.linalg.norm(d)

    facing = rotation @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(direction() @ facing)) < 20  # down z it would be 70
    panel.scan_view.camera_buttons["side"].click()
    assert abs(direction() @ facing) < 0.35
    panel.scan_view.camera_buttons["front"].click()
    assert np.degrees(np.arccos(direction() @ facing)) < 20
    panel.scan_view.camera_buttons["reset"].click()
    assert 10 < np.degrees(np.arccos(direction() @ facing)) < 40  # the first view: a little from the side


def _contrast(foreground, background) -> float:
    """WCAG's contrast ratio of two QColors."""
    def luminance(colour):
        channels = []
        for c in (colour.redF(), colour.greenF(), colour.blueF()):
            channels.append(c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4)
        return 0.2126 * channels[0] + 0.7152 * channels[1] + 0.0722 * channels[2]

    light, dark = sorted((luminance(foreground), luminance(background)), reverse=True)
    return (light + 0.05) / (dark + 0.05)


def test_the_checklist_reads_on_white_and_marks_the_five_landmarks_propose_needs(qtbot, main_window, simulated):
    """Every text in the checklist has a contrast of at least 4.5:1 against the list's background (pale line colours
    as text were unreadable); each line carries its 3D colour as a swatch; the five landmarks that Propose needs are
    starred and bold, and only they."""
    from PySide6.QtGui import QColor, QPalette

    from core.template import PRIMARY_LANDMARKS
    from gui.panels.annotate_scene import PRIMARY_MARK, STATUS_COLOURS

    scan, template = simulated
    panel = _panel(qtbot, main_window, scan)
    checklist = panel.checklist
    background = checklist.palette().color(QPalette.ColorRole.Base)
    default_text = checklist.palette().color(QPalette.ColorRole.Text)
    starred = []
    for name, item in panel._items.items():
        for column in (0, 1):
            brush = item.foreground(column)
            colour = brush.color() if brush.style() != Qt.BrushStyle.NoBrush else default_text
            assert _contrast(colour, background) >= 4.5, (name, column, colour.name())
        if name in template.feature_lines:
            image = item.icon(0).pixmap(12, 12).toImage()
            assert image.pixelColor(6, 6).name() == panel._colours[name]
        if item.text(0).startswith(PRIMARY_MARK):
            assert item.font(0).bold()
            starred.append(name)
    assert sorted(starred) == sorted(PRIMARY_LANDMARKS)
    for status in ("missing", "partial", "complete"):  # the colours the status column takes
        assert _contrast(QColor(STATUS_COLOURS[status]), background) >= 4.5, status
