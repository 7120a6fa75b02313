"""The Scan panel: import (simulated raw scan, real textured scan, point cloud), step editors, preview, apply with
undo/redo, box crop, pipeline JSON, saving into the workspace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import vtk
from PySide6.QtWidgets import QCheckBox, QComboBox, QDoubleSpinBox, QSpinBox

from core.cleanup import CropBox, RemoveSmallPieces, RepairNonManifold, default_pipeline
from core.io import read_mesh, write_mesh
from core.mesh import Mesh
from tests.gui.conftest import on_screen

FRAN = Path(__file__).resolve().parents[3] / "shared" / "data" / "scans" / "fran_cut.vtk"


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A simulated raw scan in cm, unrotated (y up), with its neck/shoulder sheet, islands, spikes and holes."""
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    scan = synthesize_scan(template.vertices, template, seed=3, unit="cm",
                           options=ScanOptions(target_vertices=40_000, max_rotation_deg=0.0, max_translation_mm=0.0))
    path = tmp_path_factory.mktemp("scans") / "raw_scan.ply"
    write_mesh(path, scan.mesh)
    return path, scan


def _panel(window):
    return window.panels["scan"]


def _wait(qtbot, panel, timeout=30_000):
    qtbot.waitUntil(lambda: not panel.is_busy(), timeout=timeout)


def _import(qtbot, window, path):
    panel = _panel(window)
    panel.import_scans([path])
    _wait(qtbot, panel)
    return panel


def test_scan_panel_comes_first_and_enables_import(main_window):
    assert next(iter(main_window.docks)) == "scan"
    assert main_window.import_scan_action.isEnabled()
    assert main_window.tabs.tabText(0) == "Scan"


def test_import_of_a_simulated_raw_scan_converts_cm_and_shows_statistics(qtbot, main_window, simulated):
    path, scan = simulated
    panel = _import(qtbot, main_window, path)
    doc = main_window.document
    assert doc.scan is not None and doc.scan_id == "scan-1"
    assert panel.unit_combo.currentData() == "cm"
    np.testing.assert_allclose(doc.scan.vertices, scan.mesh.vertices * 10.0)  # inside Omote: millimetres
    assert panel.stats_text("imported", "faces") == f"{scan.mesh.n_faces:,}"
    assert int(panel.stats_text("current", "pieces")) > 1  # islands, hair cap, shoulders
    assert panel.shown_mesh is doc.scan
    assert main_window.last_error is None
    # overriding the unit converts again, as one undo step
    panel.unit_combo.setCurrentIndex(panel.unit_combo.findData("mm"))
    _wait(qtbot, panel)
    np.testing.assert_allclose(doc.scan.vertices, scan.mesh.vertices)
    doc.undo_stack.undo()
    np.testing.assert_allclose(doc.scan.vertices, scan.mesh.vertices * 10.0)
    assert panel.unit_combo.currentData() == "cm"


def test_dropping_a_mesh_file_imports_it(qtbot, main_window, simulated):
    path, scan = simulated
    main_window.open_paths([path])
    _wait(qtbot, _panel(main_window))
    assert main_window.document.scan.n_faces == scan.mesh.n_faces


def test_step_editors_come_from_the_dataclass_fields(qtbot, main_window):
    panel = _panel(main_window)
    kinds = [step.kind for step in panel.steps]
    assert kinds == [step.kind for step in default_pipeline().steps]
    panel.select_step(kinds.index("remove_small_pieces"))
    diameter = panel.editor("min_diameter_mm")
    assert isinstance(diameter, QDoubleSpinBox) and diameter.suffix() == " mm" and diameter.maximum() == 1000.0
    assert isinstance(panel.editor("min_faces"), QSpinBox)
    diameter.setValue(55.0)
    assert panel.steps[panel.step_list.currentRow()] == RemoveSmallPieces(min_diameter_mm=55.0)
    assert "55" in panel.step_list.currentItem().text()
    panel.select_step(kinds.index("repair_non_manifold"))
    method = panel.editor("edge_method")
    assert isinstance(method, QComboBox) and method.count() == 2
    method.setCurrentIndex(method.findData("split vertices"))
    assert panel.steps[panel.step_list.currentRow()] == RepairNonManifold(edge_method="split vertices")
    panel.select_step(kinds.index("close_holes"))
    assert isinstance(panel.editor("refine"), QCheckBox)
    # add, reorder, remove
    panel.select_step(0)
    panel.add_step("crop_sphere")
    assert panel.steps[1].kind == "crop_sphere" and panel.step_list.currentRow() == 1
    assert panel.editor("center").value() is None  # Vector3 | None: unset
    panel.move_step(-1)
    assert panel.steps[0].kind == "crop_sphere"
    panel.remove_step()
    assert [s.kind for s in panel.steps] == kinds and panel.step_list.count() == len(kinds)


def test_pipeline_json_round_trip(qtbot, main_window, tmp_path):
    panel = _panel(main_window)
    panel.set_steps([RemoveSmallPieces(min_diameter_mm=12.5), CropBox(minimum=(-1, -2, -3), maximum=(4, 5, 6))])
    saved = panel.save_pipeline(tmp_path / "pipeline.json")
    panel.set_steps(default_pipeline().steps)
    panel.load_pipeline(saved)
    assert panel.steps == [RemoveSmallPieces(min_diameter_mm=12.5), CropBox(minimum=(-1, -2, -3), maximum=(4, 5, 6))]
    assert panel.step_list.count() == 2


def test_preview_leaves_the_document_and_apply_undo_redo_restore_the_scan(qtbot, main_window, simulated):
    path, _ = simulated
    panel = _import(qtbot, main_window, path)
    doc = main_window.document
    before = doc.scan
    before_counts = (before.n_vertices, before.n_faces)
    panel.select_step([s.kind for s in panel.steps].index("remove_small_pieces"))
    with qtbot.waitSignal(panel.preview_ready, timeout=30_000):
        panel.preview()
    assert doc.scan is before and (doc.scan.n_vertices, doc.scan.n_faces) == before_counts
    assert panel.shown_mesh is panel.preview_mesh and panel.preview_mesh.n_vertices < before.n_vertices
    assert panel.stats_text("preview", "faces") == f"{panel.preview_mesh.n_faces:,}"
    depth = doc.undo_stack.count()
    panel.apply()  # uses the preview: no second run
    assert not panel.is_busy()
    after = doc.scan
    after_counts = (after.n_vertices, after.n_faces)
    assert after_counts[0] < before_counts[0] and doc.undo_stack.count() == depth + 1
    assert doc.scan_state.steps == (panel.steps[panel.step_list.currentRow()].to_json(),)
    assert int(panel.stats_text("current", "pieces")) < int(panel.stats_text("imported", "pieces"))
    applied = panel.run_status.text()
    assert applied.startswith("applied ")
    doc.undo_stack.undo()
    assert (doc.scan.n_vertices, doc.scan.n_faces) == before_counts and doc.scan is before
    assert panel.shown_mesh is before  # the view follows
    assert panel.run_status.text() == ""  # and the status: nothing is applied to the scan shown now
    doc.undo_stack.redo()
    assert (doc.scan.n_vertices, doc.scan.n_faces) == after_counts and doc.scan is after
    assert panel.shown_mesh is after
    assert panel.run_status.text() == applied


def test_apply_without_preview_runs_in_a_worker(qtbot, main_window, simulated):
    path, _ = simulated
    panel = _import(qtbot, main_window, path)
    doc = main_window.document
    before = doc.scan.n_faces
    panel.apply(panel.steps)  # the whole default pipeline
    assert doc.scan.n_faces == before  # not yet: the worker runs
    _wait(qtbot, panel, 60_000)
    assert doc.scan.n_faces != before and len(doc.scan_state.steps) == len(panel.steps)
    assert main_window.last_error is None


def test_box_crop_removes_the_shoulders(qtbot, main_window, simulated):
    path, scan = simulated
    panel = _import(qtbot, main_window, path)
    doc = main_window.document
    before = doc.scan
    chin_y = 10.0 * scan.landmarks["chin"][1]
    low, high = before.bounds()
    assert low[1] < chin_y - 40.0  # the neck and shoulders hang below the chin
    panel.box_button.setChecked(True)
    widget = panel.box_widget
    assert widget is not None and isinstance(panel.steps[panel.step_list.currentRow()], CropBox)
    # drag the box's bottom up to just under the chin, through the VTK widget and its interaction callback
    widget.PlaceWidget([low[0] - 1, high[0] + 1, chin_y - 8.0, high[1] + 1, low[2] - 1, high[2] + 1])
    widget.InvokeEvent(vtk.vtkCommand.EndInteractionEvent)
    step = panel.steps[panel.step_list.currentRow()]
    assert step.minimum[1] == pytest.approx(chin_y - 8.0, abs=0.5)
    with qtbot.waitSignal(panel.preview_ready, timeout=30_000):
        panel.preview()
    assert doc.scan is before
    panel.apply()
    cropped = doc.scan
    assert cropped.n_vertices < before.n_vertices
    new_low, new_high = cropped.bounds()
    assert new_low[1] >= chin_y - 8.5 and new_low[1] > low[1] + 30.0
    assert np.all(new_high - new_low <= high - low + 1e-9)
    assert panel.box_widget is None  # the scan changed: the box is put away
    doc.undo_stack.undo()
    assert doc.scan is before


def test_a_point_cloud_gives_a_clear_message_and_can_be_reconstructed(qtbot, main_window, tmp_path):
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(3000, 3))
    direction[:, 2] = np.abs(direction[:, 2])
    points = 90.0 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    path = write_mesh(tmp_path / "cloud.ply", Mesh(points, np.zeros((0, 3), dtype=np.int64)))
    panel = _import(qtbot, main_window, path)
    assert main_window.document.scan is None and main_window.last_error is None
    assert panel.notice.isVisible() and "point cloud" in panel.notice_label.text()
    assert panel.reconstruct_button.isEnabled() and not panel.apply_all_button.isEnabled()
    panel.depth_spin.setValue(5)
    panel.reconstruct()
    _wait(qtbot, panel, 60_000)
    assert main_window.last_error is None
    surface = main_window.document.scan
    assert surface is not None and surface.n_faces > 100 and not panel.notice.isVisible()
    assert main_window.isVisible()


def test_save_to_workspace_and_read_back(qtbot, main_window, simulated, tmp_path):
    from core.workspace import Workspace

    path, scan = simulated
    panel = _import(qtbot, main_window, path)
    doc = main_window.document
    panel.select_step([s.kind for s in panel.steps].index("remove_small_pieces"))
    panel.apply()
    _wait(qtbot, panel)
    assert main_window.save_workspace_as(tmp_path / "ws")
    scan_id, cleaned_id = panel.save_to_workspace()
    assert cleaned_id is not None
    expected_cleaned = (doc.scan.n_vertices, doc.scan.n_faces)
    main_window._close_workspace()
    with Workspace.open(tmp_path / "ws") as workspace:
        (record,) = workspace.scans()
        assert record.id == scan_id and (record.n_vertices, record.n_faces) == (scan.mesh.n_vertices, scan.mesh.n_faces)
        assert record.metadata["file_unit"] == "cm"
        stored = read_mesh(record.mesh_file)
        np.testing.assert_allclose(stored.vertices, scan.mesh.vertices * 10.0, rtol=1e-6, atol=1e-4)
        ((cid, cleaned_file, steps),) = workspace.cleaned_scans(scan_id)
        assert cid == cleaned_id and [s["step"] for s in steps] == ["remove_small_pieces"]
        cleaned = read_mesh(cleaned_file)
        assert (cleaned.n_vertices, cleaned.n_faces) == expected_cleaned


def test_a_big_scan_is_shown_decimated_but_kept_whole(qtbot, main_window, simulated, monkeypatch):
    import gui.views.scan_display as scan_display

    monkeypatch.setattr(scan_display, "DISPLAY_FACES", 20_000)
    path, _ = simulated
    panel = _import(qtbot, main_window, path)
    doc = main_window.document
    assert doc.scan.n_faces > 20_000
    assert panel.shown_mesh is doc.scan
    shown = panel.plotter.actors["scan"].mapper.dataset
    assert 0 < panel.shown_face_count == shown.n_cells <= 20_000 < doc.scan.n_faces
    assert f"shown with {shown.n_cells:,} of {doc.scan.n_faces:,} faces" in panel.mesh_view.caption.text()
    assert "Normals" in shown.point_data
    assert panel.stats_text("current", "faces") == f"{doc.scan.n_faces:,}"  # statistics of the full mesh


@pytest.mark.skipif(not FRAN.is_file(), reason=f"real scan {FRAN} is not present")
def test_the_real_scan_shows_its_texture(qtbot, main_window):
    panel = _import(qtbot, main_window, FRAN)
    doc = main_window.document
    assert panel.unit_combo.currentData() == "m"
    assert doc.scan.uv is not None and doc.scan.texture is not None
    actor = panel.plotter.actors["scan"]
    assert actor.texture is not None
    size = np.ptp(doc.scan.vertices, axis=0)
    assert 100.0 < size.max() < 400.0  # a head in mm
    # the Annotate panel shows it textured too (it showed the scan grey), and its guide shows the whole template
    annotate = main_window.panels["annotate"]
    main_window.show_panel("annotate")
    qtbot.waitUntil(lambda: annotate._scene_scan is doc.scan, timeout=60_000)
    assert annotate.scan_view.plotter.actors["scan"].texture is not None
    for name in ("brow_left", "jaw", "upper_lip"):  # each line the guide can highlight, inside the guide's view
        annotate.state.set_current(name)
        low, high, frame = on_screen(annotate.guide_view, annotate.template.vertices[
            annotate.template.feature_lines[name].vertex_array()])
        assert (low >= 0).all() and (high <= frame).all(), name
