"""Every panel's 3D view of a scan frames its face from the front: the shared scan view (gui.views.scan_view.ScanView)
of the Scan, Annotate and Fit panels, and the Review panel's view of a batch item. A raw scan in a random pose is
seen from its face's front in each, and the face fills a good part of the view (not the whole scan with its neck,
shoulders and hair cap); undo then redo of the import brings the face-oriented view back."""

from __future__ import annotations

import numpy as np
import pytest

from core.io import write_mesh
from core.mesh import Mesh
from tests.gui.conftest import on_screen

SHIFT_MM = np.array([40.0, -20.0, 300.0])


def random_pose(seed: int) -> np.ndarray:
    """(3, 3) a random pose as a scanner writes one (seeded): the face turned any way about the vertical (yaw up to
    180 degrees), tilted up to 40 degrees and rolled up to 30 (y, the scanner's up, stays within 50 degrees of the
    face's up: view_axes takes y as up)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    return Rotation.from_euler("yxz", [rng.uniform(-180, 180), rng.uniform(-40, 40), rng.uniform(-30, 30)],
                               degrees=True).as_matrix()


@pytest.fixture(scope="module")
def turned(tmp_path_factory):
    """A simulated raw scan (two camera pieces, neck and shoulders, hair cap, islands) in mm, turned and moved; the
    truth face (the template's face region) in the same pose."""
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=2, options=ScanOptions(
        target_vertices=30_000, max_rotation_deg=0.0, max_translation_mm=0.0))
    rotation = random_pose(7)
    mesh = Mesh(np.asarray(scan.mesh.vertices) @ rotation.T + SHIFT_MM, scan.mesh.faces)
    face = (np.asarray(scan.truth_vertices) @ rotation.T + SHIFT_MM)[template.region("face")]
    path = tmp_path_factory.mktemp("scans") / "turned_scan.ply"
    write_mesh(path, mesh)
    return path, face, rotation @ np.array([0.0, 0.0, 1.0]), rotation @ np.array([0.0, 1.0, 0.0])


def _import(qtbot, window, path):
    panel = window.panels["scan"]
    with qtbot.waitSignal(panel.scan_shown, timeout=60_000):
        panel.import_scans([path])
    qtbot.waitUntil(lambda: not panel.is_busy(), timeout=60_000)
    return panel


def _direction(view) -> np.ndarray:
    camera = view.plotter.renderer.GetActiveCamera()
    d = np.subtract(camera.GetPosition(), camera.GetFocalPoint())
    return d / np.linalg.norm(d)


def _assert_framed_from_the_front(view, face, facing, what: str, up=None) -> None:
    angle = np.degrees(np.arccos(np.clip(_direction(view) @ facing, -1.0, 1.0)))
    assert angle < 30, f"{what}: the camera is {angle:.0f} degrees off the face's front"
    if up is not None:  # upright: the camera's up is the face's (the first view looks a little from the side)
        view_up = np.asarray(view.plotter.renderer.GetActiveCamera().GetViewUp())
        tilt = np.degrees(np.arccos(np.clip(view_up @ up / np.linalg.norm(view_up), -1.0, 1.0)))
        assert tilt < 20, f"{what}: the face is shown {tilt:.0f} degrees off upright"
    low, high, size = on_screen(view, face)
    assert (low >= -0.02 * size).all() and (high <= 1.02 * size).all(), f"{what}: the face is cut off"
    filled = (high - low) / size
    assert filled.max() > 0.55, f"{what}: the face fills only {filled} of the view"


def test_scan_annotate_and_fit_look_at_the_face_of_a_turned_raw_scan_from_the_front(qtbot, main_window, turned):
    path, face, facing, up = turned
    doc = main_window.document
    scan_panel = _import(qtbot, main_window, path)
    _assert_framed_from_the_front(scan_panel.mesh_view, face, facing, "Scan", up)

    annotate = main_window.panels["annotate"]
    main_window.show_panel("annotate")
    qtbot.waitUntil(lambda: annotate._scene_scan is doc.scan, timeout=60_000)
    _assert_framed_from_the_front(annotate.scan_view, face, facing, "Annotate", up)

    fit = main_window.panels["fit"]
    main_window.show_panel("fit")
    qtbot.waitUntil(lambda: fit._scan_shown is doc.scan, timeout=30_000)
    _assert_framed_from_the_front(fit.mesh_view, face, facing, "Fit", up)
    qtbot.waitUntil(lambda: not main_window.is_busy(), timeout=60_000)


def test_undo_then_redo_of_an_import_restores_the_face_oriented_view(qtbot, main_window, turned):
    path, face, facing, up = turned
    doc = main_window.document
    view = _import(qtbot, main_window, path).mesh_view
    first = _direction(view)
    view.camera_buttons["side"].click()
    assert abs(_direction(view) @ facing) < 0.35  # looking at the face's side now
    doc.undo_stack.undo()
    assert doc.scan is None
    doc.undo_stack.redo()
    qtbot.waitUntil(lambda: doc.scan is not None, timeout=10_000)
    np.testing.assert_allclose(_direction(view), first, atol=1e-6)
    _assert_framed_from_the_front(view, face, facing, "Scan after undo and redo", up)
    qtbot.waitUntil(lambda: not main_window.is_busy(), timeout=60_000)


@pytest.mark.parametrize("posed", ["random", "turned 10 degrees"])
def test_the_review_panel_looks_at_the_face_of_a_batch_item_in_a_random_pose(qtbot, main_window, tmp_path,
                                                                            monkeypatch, posed):
    """A batch item whose scan lies in a random pose, or turned a little (its first view, 20 degrees to the side,
    cut the cheek off): the Review panel's scan-and-fit view sees its face from the front, whole and filling it."""
    from PySide6.QtWidgets import QFileDialog

    from core.template import load_template
    from tests.core.batch_folders import make_batch_folder, scan_transform

    def pose(seed: int) -> np.ndarray:
        if posed != "random":
            return scan_transform(seed)
        transform = np.eye(4)
        transform[:3, :3], transform[:3, 3] = random_pose(20 + seed), SHIFT_MM
        return transform

    batch = make_batch_folder(tmp_path / "batch", to_scan=pose)
    template = load_template("default")
    face = template.vertices @ pose(0)[:3, :3].T + pose(0)[:3, 3]  # item s0's fit (the whole mask), in its scan
    panel = main_window.panels["review"]
    main_window.show_panel("review")
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", staticmethod(lambda *a, **k: str(batch)))
    with qtbot.waitSignal(panel.item_shown, timeout=60_000):
        panel.open_button.click()
    _assert_framed_from_the_front(panel.mesh_view, face, pose(0)[:3, :3] @ np.array([0.0, 0.0, 1.0]), "Review",
                                  pose(0)[:3, :3] @ np.array([0.0, 1.0, 0.0]))
    qtbot.waitUntil(lambda: not main_window.is_busy(), timeout=60_000)
