"""The Scan panel on seamed textured heads: drawn split at the seams, the preview's change table and change maps,
the rendered texture the same before and after the default pipeline."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from core.io import write_mesh
from tests.core.seamed import seamed_template_mesh

SHOTS = os.environ.get("OMOTE_SHOTS")  # a folder: also save the renders there (for looking at them)


def _panel(window):
    return window.panels["scan"]


def _wait(qtbot, panel, timeout=60_000):
    qtbot.waitUntil(lambda: not panel.is_busy(), timeout=timeout)


def _render(panel) -> np.ndarray:
    panel.plotter.render()
    return np.asarray(panel.plotter.screenshot(return_img=True), dtype=np.float64)


def _changed_pixels(a: np.ndarray, b: np.ndarray) -> int:
    """How many pixels differ visibly (by more than 40 in some channel) between two renders."""
    return int((np.abs(a - b).max(axis=2) > 40).sum())


def _save(image: np.ndarray, name: str) -> None:
    if SHOTS:
        from PIL import Image

        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        Image.fromarray(image.astype(np.uint8)).save(Path(SHOTS) / name)


@pytest.fixture(scope="module")
def seamed_file(tmp_path_factory):
    """The seamed template written as an OBJ (per-corner uv, texture beside it)."""
    path = tmp_path_factory.mktemp("seamed") / "seamed_head.obj"
    write_mesh(path, seamed_template_mesh())
    return path


def test_a_seamed_head_is_drawn_split_at_its_seams(qtbot, main_window, seamed_file):
    from gui.views.scan_display import display_of

    panel = _panel(main_window)
    panel.import_scans([seamed_file])
    _wait(qtbot, panel)
    mesh = main_window.document.scan
    assert mesh.wedge_uv is not None and mesh.n_seam_corners > 0
    display = display_of(mesh)
    assert display.source_vertex is not None and len(display.vertices) > mesh.n_vertices
    np.testing.assert_allclose(display.uv[display.faces], mesh.wedge_uv)  # exact per point, seams included
    np.testing.assert_array_equal(display.vertex_values(np.arange(mesh.n_vertices)), display.source_vertex)
    assert panel.stats_text("current", "pieces") == "1"


def test_default_preview_of_a_seamed_head_changes_nothing_and_looks_the_same(qtbot, main_window, seamed_file):
    panel = _panel(main_window)
    panel.import_scans([seamed_file])
    _wait(qtbot, panel)
    before = _render(panel)
    with qtbot.waitSignal(panel.preview_ready, timeout=60_000):
        panel.preview(panel.steps)
    view = panel.changes_view
    assert view.isVisible() and view.table.rowCount() == len(panel.steps) + 1
    assert all(view.table.item(row, 4).text() == "0.000" for row in range(view.table.rowCount()))
    assert all(view.table.item(row, 2).text() == "0.0" for row in range(view.table.rowCount()))
    after = _render(panel)
    _save(before, "seamed_before.png")
    _save(after, "seamed_after_default_pipeline.png")
    assert _changed_pixels(before, after) < 20  # the rendered texture is the same
    # the comparison can fail: the same head with its seams smeared (per-vertex uv) renders differently
    from core.mesh import Mesh

    smeared = Mesh(panel.preview_mesh.vertices, panel.preview_mesh.faces, uv=panel.preview_mesh.uv,
                   texture=panel.preview_mesh.texture)
    panel._show(smeared, "smeared")
    smeared_image = _render(panel)
    _save(smeared_image, "seamed_smeared_for_comparison.png")
    assert _changed_pixels(before, smeared_image) > 200  # the black gap between the charts shows along the seam
    panel.discard_preview()
    assert not view.isVisible()


def test_change_maps_show_what_each_step_moved_and_removed(qtbot, main_window, tmp_path):
    from core.cleanup import RemoveSmallPieces, TaubinSmooth
    from tests.core.raw_scans import face_scan

    write_mesh(tmp_path / "raw.ply", face_scan(small_holes=True, islands=3, spike=True, noise_mm=0.2))
    panel = _panel(main_window)
    panel.import_scans([tmp_path / "raw.ply"])
    _wait(qtbot, panel)
    panel.set_steps([RemoveSmallPieces(), TaubinSmooth(iterations=5)])
    with qtbot.waitSignal(panel.preview_ready, timeout=60_000):
        panel.preview(panel.steps)
    view = panel.changes_view
    assert float(view.table.item(0, 2).text()) > 200  # the islands' area
    assert float(view.table.item(1, 4).text()) > 0.05  # smoothing moved the surface
    view.choose_map(0)
    assert "removed" in panel.plotter.actors and panel.plotter.scalar_bars
    assert "change map" in panel.mesh_view.caption.text()
    _save(_render(panel), "change_map_remove_small_pieces.png")
    view.choose_map(1)
    assert "removed" not in panel.plotter.actors  # smoothing removed nothing
    shown = panel.plotter.actors["scan"].mapper.dataset.point_data["moved (mm)"]
    assert float(np.max(shown)) == pytest.approx(float(view.table.item(1, 4).text()), abs=1e-3)
    _save(_render(panel), "change_map_taubin.png")
    view.choose_map(-1)
    assert "removed" not in panel.plotter.actors and not panel.plotter.scalar_bars


def test_crop_to_head_is_offered_and_cuts_the_shoulders(qtbot, main_window, tmp_path):
    from core.meshstats import mesh_stats
    from tests.core.raw_scans import face_scan

    write_mesh(tmp_path / "bust.ply", face_scan(shoulders=True))
    panel = _panel(main_window)
    assert panel.add_combo.findData("crop_to_head") >= 0
    panel.import_scans([tmp_path / "bust.ply"])
    _wait(qtbot, panel)
    panel.set_steps([])
    step = panel.add_step("crop_to_head")
    assert step.kind == "crop_to_head" and panel.editor("below_chin_mm") is not None
    panel.set_steps([type(step)(up=(0.0, 1.0, 0.0), detect=False)])  # (the estimate: this test is about the panel)
    with qtbot.waitSignal(panel.preview_ready, timeout=60_000):
        panel.preview(panel.steps)
    assert mesh_stats(panel.preview_mesh).size_mm[0] < 145  # the shoulders (380 mm wide) are gone
    assert float(panel.changes_view.table.item(0, 2).text()) > 10_000  # and the table says how much went
