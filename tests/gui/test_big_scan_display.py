"""A big scan in the whole window: one display copy, made off the UI thread and shared by the panels that draw the
scan; annotation picks on that copy land on the full-resolution surface, where the view ray meets it.

"Big" here is above a lowered DISPLAY_FACES (20,000 faces) so the test scan stays small; the benchmark
benchmarks/ui_responsiveness.py times the real thing (1M faces)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from core.io import write_mesh

DISPLAY_FACES = 20_000


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A clean simulated scan (~80k faces) in mm, written as a file for the Scan panel to import."""
    from core.synth.scan import ScanOptions, synthesize_scan
    from core.template import load_template

    template = load_template("default")
    options = ScanOptions(target_vertices=40_000, max_rotation_deg=8.0, max_translation_mm=10.0)
    scan = synthesize_scan(template.vertices, template, seed=3, clean=True, options=options)
    path = tmp_path_factory.mktemp("scans") / "simulated.ply"
    write_mesh(path, scan.mesh)
    return path, scan


@pytest.fixture
def recorded(monkeypatch):
    """Lower DISPLAY_FACES and record the thread of every display-mesh and closest-point-index build."""
    import core.annotation as annotation
    import gui.views.scan_display as scan_display

    monkeypatch.setattr(scan_display, "DISPLAY_FACES", DISPLAY_FACES)
    builds = {"display": [], "decimation": [], "surface": []}
    make_display, decimate = scan_display._make_display, scan_display.decimated_copy
    surface_init = annotation.ScanSurface.__init__

    def display(mesh):
        builds["display"].append((mesh, threading.current_thread() is threading.main_thread()))
        return make_display(mesh)

    def decimation(mesh, target):
        builds["decimation"].append((mesh, threading.current_thread() is threading.main_thread()))
        return decimate(mesh, target)

    def surface(self, mesh):
        builds["surface"].append((mesh, threading.current_thread() is threading.main_thread()))
        surface_init(self, mesh)

    monkeypatch.setattr(scan_display, "_make_display", display)
    monkeypatch.setattr(scan_display, "decimated_copy", decimation)
    monkeypatch.setattr(annotation.ScanSurface, "__init__", surface)
    return builds


def _import(qtbot, window, path):
    from gui.views.scan_display import cached_display

    window.panels["scan"].import_scans([path])
    qtbot.waitUntil(lambda: window.panels["annotate"].scan is not None and not window.is_busy(), timeout=60_000)
    scan = window.document.scan
    assert window.panels["annotate"].scan is scan
    return scan, cached_display(scan)


def _first_crossing(mesh, origin, direction):
    """The ray's first crossing of `mesh`, by brute force over every triangle (Moller-Trumbore)."""
    corners = mesh.vertices[mesh.faces]
    edge1, edge2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    p = np.cross(direction, edge2)
    det = np.einsum("ij,ij->i", edge1, p)
    valid = np.abs(det) > 1e-12
    inverse = np.where(valid, 1.0 / np.where(valid, det, 1.0), 0.0)
    offset = origin - corners[:, 0]
    u = np.einsum("ij,ij->i", offset, p) * inverse
    q = np.cross(offset, edge1)
    v = (q @ direction) * inverse
    t = np.einsum("ij,ij->i", edge2, q) * inverse
    hit = valid & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not hit.any():
        return None
    return origin + t[hit].min() * direction


def _pixel_ray(renderer, x, y):
    points = []
    for depth in (0.0, 1.0):
        renderer.SetDisplayPoint(float(x), float(y), depth)
        renderer.DisplayToWorld()
        world = np.array(renderer.GetWorldPoint())
        points.append(world[:3] / world[3])
    return points[0], (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])


def test_one_display_copy_made_in_a_worker_and_drawn_by_every_panel(qtbot, main_window, simulated, recorded):
    path, _ = simulated
    scan, display = _import(qtbot, main_window, path)
    assert display is not None and display.decimated
    assert 0 < display.n_faces <= DISPLAY_FACES < scan.n_faces

    # made once for the scan, in a worker; no closest-point index while the Annotate view is hidden
    def built(kind):
        return [on_main for mesh, on_main in recorded[kind] if mesh is scan]

    assert built("display") == [False] and built("decimation") == [False]
    assert built("surface") == []

    # the Scan panel draws it
    scan_panel = main_window.panels["scan"]
    shown = scan_panel.plotter.actors["scan"].mapper.dataset
    assert scan_panel.shown_face_count == shown.n_cells == display.n_faces

    # the Annotate panel, whose view was hidden, draws it when shown (not the full scan, not a copy of its own)
    annotate = main_window.panels["annotate"]
    assert annotate.shown_face_count == 0
    main_window.show_panel("annotate")
    qtbot.waitUntil(lambda: annotate.shown_face_count > 0, timeout=10_000)
    assert annotate.scan_view.plotter.actors["scan"].mapper.dataset.n_cells == display.n_faces
    qtbot.waitUntil(lambda: not main_window.is_busy(), timeout=30_000)  # the index for picking, in a worker
    assert built("surface") == [False]

    # the Fit panel draws the same display mesh
    fit = main_window.panels["fit"]
    main_window.show_panel("fit")
    fit._show_scan(scan)
    assert fit._scan_poly.n_cells == display.n_faces
    assert built("display") == [False] and built("decimation") == [False]  # nobody decimated it again


def test_picks_on_the_display_copy_land_on_the_full_resolution_surface(qtbot, main_window, simulated, recorded):
    path, simulated_scan = simulated
    scan, display = _import(qtbot, main_window, path)
    annotate = main_window.panels["annotate"]
    main_window.show_panel("annotate")
    qtbot.waitUntil(lambda: annotate.shown_face_count == display.n_faces and not main_window.is_busy(),
                    timeout=30_000)
    annotate.scan_view.plotter.render()
    renderer = annotate.scan_view.plotter.renderer
    picked = 0
    for name in ("nose_tip", "eye_outer_left", "mouth_corner_right", "chin", "eye_inner_right"):
        x, y = annotate.display_position(simulated_scan.landmarks[name])
        point = annotate.pick_at_display(x, y)
        assert point is not None, name
        assert 0 <= point.face < scan.n_faces
        corners = scan.vertices[scan.faces[point.face]]  # a point of the full scan: its face and barycentric
        np.testing.assert_allclose(point.barycentric @ corners, point.position, atol=1e-9)
        assert point.barycentric.min() >= 0 and point.barycentric.sum() == pytest.approx(1.0)
        origin, direction = _pixel_ray(renderer, x, y)
        exact = _first_crossing(scan, origin, direction)  # where a picker on the full scan would land
        np.testing.assert_allclose(point.position, exact, atol=1e-6, err_msg=name)
        assert np.linalg.norm(point.position - simulated_scan.landmarks[name]) < 1.0, name
        picked += 1
    assert picked == 5
    assert annotate.pick_at_display(2, 2) is None  # the background

    # a click places the current landmark on the full scan
    annotate.select_item("nose_tip")
    assert annotate.click(*annotate.display_position(simulated_scan.landmarks["nose_tip"]))
    placed = annotate.annotation.landmarks["nose_tip"]
    assert placed.face < scan.n_faces
    assert np.linalg.norm(placed.position - simulated_scan.landmarks["nose_tip"]) < 1.0


def test_display_values_average_the_full_vertices_of_each_cluster():
    from core.mesh import Mesh
    from gui.views.scan_display import decimated_copy

    grid = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0), indexing="ij"), -1).reshape(-1, 2)
    vertices = np.column_stack([grid, np.zeros(len(grid))])
    index = np.arange(3600).reshape(60, 60)
    quads = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], -1).reshape(-1, 4)
    mesh = Mesh(vertices, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))
    copy = decimated_copy(mesh, 1500)
    assert copy.decimated and copy.n_faces < mesh.n_faces
    values = vertices[:, 0].copy()
    values[::7] = np.nan  # not measured there
    shown = copy.vertex_values(values)
    assert shown.shape == (len(copy.vertices),)
    for k in (0, len(copy.vertices) // 2, len(copy.vertices) - 1):
        members = (copy.vertex_map == k) & np.isfinite(values)
        if members.any():
            assert shown[k] == pytest.approx(values[members].mean())
    # clustered vertices stay near the values' positions (x is the value)
    finite = np.isfinite(shown)
    np.testing.assert_allclose(shown[finite], copy.vertices[finite, 0], atol=2.0)
    with pytest.raises(ValueError, match="one per vertex"):
        copy.vertex_values(values[:-1])
