"""The Annotate panel: place the template's feature lines and landmarks on a scan.

Controls (dock): the checklist of every line and landmark of the template with its colour and status (missing /
partial / complete); the current item is the one being edited. Buttons: Propose from 5 landmarks (assisted
placement, in a worker), Mirror (the current *_left / *_right line or landmark onto the other side across the
symmetry plane estimated from the landmarks), Delete point, Clear, Import / Export (.json, .pp, .mrk.json).

View (central tab): the scan, with every annotated line (its surface curve) and control point, the current line
thicker; beside it a small guide view of the template with the current line highlighted and its first vertex
marked (a line's control points go in the template's direction, starting there).

Mouse on the scan: a left click (the mouse moved less than :data:`~gui.panels.annotate_scene.CLICK_PIXELS` between press and release --
otherwise it was a camera drag) adds a control point where the VTK cell picker hits the scan, or places the current
landmark; Shift+click inserts it into the nearest segment instead of appending. Pressing on a control point of the
current line (within :data:`~gui.panels.annotate_scene.GRAB_PIXELS`) and dragging slides it over the surface; the camera does not move, and
the whole drag is one undo step. Keys (on the view and the panel): N / P next / previous item, Delete or Backspace
delete the selected (else the last) control point, M mirror; Ctrl+Z / Ctrl+Shift+Z undo / redo (main window).

State and autosave: the scan being annotated and its annotation (an immutable core.annotation.Annotation) are the
Document's (``annotated_scan``, ``annotation``, signal ``annotation_changed``); :class:`AnnotationState` holds only the
panel's current item and control point. Every edit is a gui.commands.SetAnnotation command on the Document's undo
stack (before/after values); after every change the annotation is written to the workspace (``Workspace.set_annotation``, one SQLite
transaction) -- into the open workspace, or the recovery workspace for untitled work
(``document.workspace_or_recovery()``). The scan is
recorded in the workspace once (matched by its sha256), so reopening the workspace and the same scan restores the
annotation exactly.

The scan to annotate is the Document's current scan (``document.scan`` / ``scan_changed``, from the Scan panel)
when there is one; ``open_scan(mesh)`` sets it directly (tests, the Open Scan button).

Modules: the picking, the mouse and the drawing are gui.panels.annotate_scene, the autosave and the files
gui.panels.annotate_files (both mixed into the panel); the scan is drawn in the shared gui.views.scan_view.ScanView.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyvista as pv
from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtGui import QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QFileDialog, QGridLayout, QLabel, QPushButton, QSplitter, QTreeWidget, QTreeWidgetItem, QVBoxLayout,
    QWidget,
)

from core.annotation import (
    Annotation, FeatureLineAnnotation, SurfacePoint, cached_surface, mirror_line, mirror_name, scan_hash, surface_of,
)
from core.errors import OmoteError
from core.template import PRIMARY_LANDMARKS
from gui.commands import SetAnnotation
from gui.panels import Panel, register_panel
from gui.panels.annotate_files import AnnotationFiles
from gui.panels.annotate_scene import LANDMARK_COLOUR, LINE_COLOURS, AnnotateScene, checklist_label, colour_swatch
from gui.templates import default_template
from gui.views.mesh_view import MeshView
from gui.views.scan_display import display_of
from gui.views.scan_view import ScanView
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")

class AnnotationState(QObject):
    """The Annotate panel's view state: which item / control point is current. The annotation itself is the
    Document's (``document.annotation``); this forwards its changes (annotation_changed) to the panel's views."""

    annotation_changed = Signal(str)  # the name of the changed line/landmark ("" for many)
    current_changed = Signal(str)

    def __init__(self, document, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.document = document
        self.current: str = ""
        self.selected_point: int | None = None
        document.annotation_changed.connect(self._on_annotation_changed)

    @property
    def annotation(self) -> Annotation | None:
        return self.document.annotation

    def _on_annotation_changed(self, changed: str) -> None:
        annotation = self.document.annotation
        if self.selected_point is not None and annotation is not None and self.current in annotation.lines:
            if self.selected_point >= len(annotation.line(self.current)):
                self.selected_point = None
        self.annotation_changed.emit(changed)

    def set_current(self, name: str) -> None:
        if name == self.current:
            return
        self.current = name
        self.selected_point = None
        self.current_changed.emit(name)


@register_panel
class AnnotatePanel(AnnotateScene, AnnotationFiles, Panel):
    key = "annotate"
    title = "Annotate"
    object_name = "annotate_panel"

    def __init__(self, document, main_window) -> None:
        super().__init__(document, main_window)
        self.template = default_template()
        self.state = AnnotationState(document, self)
        self.detection = None  # the last Detect's core.landmarks.Detection
        self._detected_landmarks: dict = {}  # name -> position that Detect placed (re-detected by the next Detect)
        self._workspace_scan_id: int | None = None
        self._display = None  # what the view draws of the scan (gui.views.scan_display.display_of)
        self._scene_scan = None  # the scan the 3D scene was built for (drawn lazily, when the view is visible)
        self._index_job = None  # building the closest-point index of `_index_for` (see _build_index)
        self._index_for = None
        self._polydata = None
        self._scan_actor = None
        self._picker = None
        self._press: tuple[int, int] | None = None
        self._drag: dict | None = None
        self._curve_cache: dict[str, tuple[FeatureLineAnnotation, np.ndarray]] = {}
        self._job = None
        self.autosave_count = 0
        self.last_autosave_error: str | None = None
        self._names = list(self.template.feature_lines) + list(self.template.landmarks)
        self._colours = {name: LINE_COLOURS[k % len(LINE_COLOURS)] for k, name in enumerate(self.template.feature_lines)}
        for name in self.template.landmarks:
            self._colours[name] = LANDMARK_COLOUR
        self._build_controls()
        self._build_view()
        self.state.annotation_changed.connect(self._on_annotation_changed)
        self.state.current_changed.connect(self._on_current_changed)
        document.scan_changed.connect(self._on_document_scan_changed)
        self.state.set_current(self._names[0])
        self._refresh_checklist()

    # -- construction ------------------------------------------------------------------------------------------

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        self.scan_label = QLabel("No scan. Import one in the Scan panel, or Open Scan…")
        self.scan_label.setWordWrap(True)
        layout.addWidget(self.scan_label)
        self.checklist = QTreeWidget()
        self.checklist.setObjectName("annotation_checklist")
        self.checklist.setHeaderLabels(["item", "status", "points"])
        self.checklist.setRootIsDecorated(False)
        self.checklist.setColumnWidth(0, 170)
        self.checklist.setColumnWidth(1, 150)  # ("complete, detected" in full)
        self._items: dict[str, QTreeWidgetItem] = {}
        for name in self._names:
            item = QTreeWidgetItem([checklist_label(name, name in self.template.feature_lines), "", ""])
            item.setData(0, Qt.ItemDataRole.UserRole, name)
            if name in self.template.feature_lines:  # its colour in the 3D view, as a swatch (text stays dark)
                item.setIcon(0, colour_swatch(self._colours[name]))
            if name in PRIMARY_LANDMARKS:
                font = item.font(0)
                font.setBold(True)
                item.setFont(0, font)
                item.setToolTip(0, "one of the five landmarks that “Propose from 5 landmarks” needs")
            self._items[name] = item
            self.checklist.addTopLevelItem(item)
        self.checklist.currentItemChanged.connect(
            lambda item, _old: item is not None and self.state.set_current(item.data(0, Qt.ItemDataRole.UserRole)))
        layout.addWidget(self.checklist, 1)
        self.ready_label = QLabel("")
        self.ready_label.setWordWrap(True)
        layout.addWidget(self.ready_label)
        grid = QGridLayout()
        self.open_button = QPushButton("Open Scan…")
        self.detect_button = QPushButton("Detect (zero clicks)")
        self.detect_button.setToolTip("Find the face automatically (MediaPipe on rendered views) and propose every "
                                      "line and landmark; landmarks you placed are kept")
        self.propose_button = QPushButton("Propose from 5 landmarks")
        self.propose_button.setToolTip("Place the five landmarks marked ★ (" + ", ".join(PRIMARY_LANDMARKS)
                                       + "); Omote proposes the rest")
        self.mirror_button = QPushButton("Mirror to other side (M)")
        self.delete_button = QPushButton("Delete point (Del)")
        self.clear_button = QPushButton("Clear item")
        self.import_button = QPushButton("Import…")
        self.export_button = QPushButton("Export…")
        for k, button in enumerate((self.open_button, self.detect_button, self.propose_button, self.mirror_button,
                                    self.delete_button, self.clear_button, self.import_button, self.export_button)):
            grid.addWidget(button, k // 2, k % 2)
        layout.addLayout(grid)
        hint = QLabel("Click: add point · Shift+click: insert · drag a point: slide it · N/P: next/previous · "
                      "Del: delete · Ctrl+Z / Ctrl+Shift+Z: undo/redo")
        hint.setWordWrap(True)
        hint.setObjectName("annotate_hint")
        layout.addWidget(hint)
        self.open_button.clicked.connect(self._open_scan_dialog)
        self.propose_button.clicked.connect(self.propose)
        self.detect_button.clicked.connect(self.detect)
        self.mirror_button.clicked.connect(self.mirror_current)
        self.delete_button.clicked.connect(self.delete_point)
        self.clear_button.clicked.connect(self.clear_current)
        self.import_button.clicked.connect(self._import_dialog)
        self.export_button.clicked.connect(self._export_dialog)

    def _build_view(self) -> None:
        self._view = QSplitter(Qt.Orientation.Horizontal)
        self._view.setObjectName("annotate_view")
        self.scan_view = ScanView(caption="scan")
        self.guide_view = MeshView(caption="template guide")
        self._view.addWidget(self.scan_view)
        self._view.addWidget(self.guide_view)
        self._view.setStretchFactor(0, 3)
        self._view.setStretchFactor(1, 1)
        self._view.setSizes([900, 300])
        # both plotters are made when the view is first shown (_draw_guide, _show_scan): a QtInteractor and its
        # first software-OpenGL frame take ~0.1-0.3 s of the UI thread, which start-up need not spend on a hidden tab
        self._view.installEventFilter(self)  # its Show event: draw a scan that came while the view was hidden
        for widget in (self._view, self):
            for keys, slot in (("N", self.next_item), ("P", self.previous_item), ("Delete", self.delete_point),
                               ("Backspace", self.delete_point), ("M", self.mirror_current)):
                shortcut = QShortcut(QKeySequence(keys), widget)
                shortcut.setContext(Qt.ShortcutContext.WidgetWithChildrenShortcut)
                shortcut.activated.connect(slot)

    def view(self) -> QWidget:
        return self._view

    @property
    def scan(self):
        """The scan being annotated (the Document's ``annotated_scan``), or None."""
        return self.document.annotated_scan

    @property
    def scan_path(self) -> str | None:
        return self.document.annotated_scan_path

    def close_views(self) -> None:
        self.scan_view.close()
        self.guide_view.close()

    # -- the scan ------------------------------------------------------------------------------------------------

    def _on_document_scan_changed(self, _scan_id: str = "") -> None:
        mesh = self.document.scan
        if mesh is not None and mesh is not self.scan:
            path = self.document.scan_state.path
            self.open_scan_in_background(mesh, None if path is None else str(path))

    def open_scan_in_background(self, mesh, path: str | None = None) -> None:
        """Like `open_scan`, with the scan's hash and its display mesh (shared with the other panels: the Scan
        panel's worker has usually made it already) made in a worker first, so a 1M-face scan does not stall the
        window. The closest-point index (picking, curves) is built there too when the view is on screen, else in a
        worker when the view is first shown (:meth:`_ensure_scene`): a scan that is only cleaned, not annotated,
        never needs one (~1 s and ~100 MB per 1M faces, and VTK holds the GIL for ~0.12 s of it)."""
        with_index = self._view.isVisible()

        def prepare() -> tuple:
            digest = scan_hash(mesh)
            display_of(mesh)  # with where its face is (core.facing.face_view)
            if with_index:
                surface_of(mesh)
            return digest

        def done(digest: str) -> None:
            if self.document.scan is mesh:  # still the current scan
                self.open_scan(mesh, path, digest, build_index=False)

        run_job(self, prepare, done, description="preparing the scan for annotation",
                show_progress=with_index)  # without the index it is a hash and a cache look-up: no progress bar

    def _open_scan_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open scan", "", "Meshes (*.ply *.obj *.stl *.off *.vtk *.vtp)")
        if path:
            from core.io import read_mesh

            try:
                self.open_scan(read_mesh(path), path)
            except OmoteError as error:
                report_error(self, "opening a scan", error)

    def open_scan(self, mesh, path: str | None = None, digest: str | None = None, build_index: bool = True) -> None:
        """Annotate `mesh`; its annotation is restored from the workspace when it has one. With `build_index`, the
        closest-point index is built now (else when the view needs it, in a worker). The view looks at its face from
        the front (gui.views.scan_view)."""
        self.detection = None
        self._detected_landmarks = {}
        if build_index:
            surface_of(mesh)
        self._workspace_scan_id = None
        annotation = None
        workspace = self.document.workspace_or_recovery()
        digest = digest or scan_hash(mesh)
        if workspace is not None:
            try:
                for record in workspace.scans():
                    if record.metadata.get("sha256") == digest:
                        self._workspace_scan_id = record.id
                        content = workspace.annotation(record.id)
                        if content is not None:
                            annotation = Annotation.from_json(content, self.template, mesh, where="workspace")
                        break
            except OmoteError as error:
                log.warning("restoring the annotation: %s", error)
        if annotation is None:
            annotation = Annotation.for_scan(mesh, self.template, scan_path=path)
        self._curve_cache.clear()
        self._display = display_of(mesh)  # made in the worker by open_scan_in_background (cached)
        self.state.selected_point = None
        # draws nothing yet: the scene still shows the previous scan
        self.document.set_annotated_scan(mesh, path, annotation)
        if self._view.isVisible():
            self._ensure_scene()
        name = Path(path).name if path else "scan"
        self.scan_label.setText(f"{name}: {mesh.n_vertices:,} vertices, {mesh.n_faces:,} faces")

    def _ensure_scene(self) -> bool:
        """Build the 3D scene of the current scan if it shows another (or none): the scan's display mesh (its
        decimated copy above DISPLAY_FACES faces), the picker on it, the annotation. False when there is no scan."""
        if self.scan is None or self.scan_view.closed:
            return False
        if self._scene_scan is not self.scan:
            self._show_scan()
            if cached_surface(self.scan) is None:  # the lines follow when the index is ready
                self._build_index()
                self.scan_view.plotter.render()
            elif self.state.annotation is not None:
                self._redraw_all()  # renders
            else:
                self.scan_view.plotter.render()
        return True

    def _build_index(self) -> None:
        """Build the current scan's closest-point index in a worker, then draw the annotation."""
        mesh = self.scan
        if self._index_job is not None and self._index_job.running and self._index_for is mesh:
            return

        def done(_surface) -> None:
            if self.scan is mesh:
                self._redraw_all()

        self._index_for = mesh
        self._index_job = run_job(self, lambda: surface_of(mesh), done, description="preparing the scan for picking")

    def _show_scan(self) -> None:
        import vtk

        plotter = self.scan_view.plotter
        plotter.interactor.installEventFilter(self)  # the mouse on the scan (eventFilter; once per plotter in Qt)
        plotter.clear_actors()
        self._polydata, self._scan_actor = self.scan_view.draw_scan(self._display, pickable=True)  # with its texture
        self._picker = vtk.vtkCellPicker()
        self._picker.SetTolerance(0.0005)
        self._picker.PickFromListOn()
        self._picker.AddPickList(self._scan_actor)
        self._scene_scan = self.scan
        self.scan_view.frame_face(self._display.face, "front", render=False)

    # -- editing -------------------------------------------------------------------------------------------------

    @property
    def annotation(self) -> Annotation | None:
        return self.state.annotation

    def push(self, after: Annotation, text: str, changed: str = "", selected: int | None = None) -> None:
        if self.state.annotation is None or after == self.state.annotation:
            return
        self.document.undo_stack.push(SetAnnotation(self.document, after, text, changed, self.state, selected))

    def _is_line(self, name: str) -> bool:
        return name in self.template.feature_lines

    def place(self, point: SurfacePoint, insert: bool = False) -> None:
        """What a click does: add (or with `insert`, insert) a control point of the current line, or place the
        current landmark (then move on to the next missing landmark)."""
        annotation, name = self.state.annotation, self.state.current
        if annotation is None:
            return
        if self._is_line(name):
            line = annotation.line(name)
            index = line.insertion_index(point.position) if insert else len(line)
            self.push(annotation.insert_point(name, index, point),
                      f"{'insert' if insert else 'add'} point {index} on {name}", name, index)
        else:
            self.push(annotation.with_landmark(name, point), f"place {name}", name)
            for candidate in self._names[self._names.index(name) + 1:]:
                if not self._is_line(candidate) and candidate not in self.state.annotation.landmarks:
                    self.select_item(candidate)
                    break

    def delete_point(self) -> None:
        annotation, name = self.state.annotation, self.state.current
        if annotation is None:
            return
        if self._is_line(name):
            line = annotation.line(name)
            if not len(line):
                return
            index = self.state.selected_point if self.state.selected_point is not None else len(line) - 1
            self.push(annotation.delete_point(name, index), f"delete point {index} of {name}", name, None)
        elif name in annotation.landmarks:
            self.push(annotation.with_landmark(name, None), f"remove {name}", name)

    def clear_current(self) -> None:
        annotation, name = self.state.annotation, self.state.current
        if annotation is None:
            return
        if self._is_line(name):
            empty = FeatureLineAnnotation(name, (), self.template.feature_lines[name].closed)
            self.push(annotation.with_line(empty), f"clear {name}", name)
        else:
            self.push(annotation.with_landmark(name, None), f"remove {name}", name)

    def mirror_current(self) -> None:
        annotation, name = self.state.annotation, self.state.current
        if annotation is None or self.scan is None:
            return
        try:
            after = mirror_line(annotation, self.scan, name, self.template)
        except OmoteError as error:
            self.document.status_message.emit(str(error))
            self.last_error = str(error)
            return
        self.push(after, f"mirror {name} to {mirror_name(name)}", mirror_name(name))

    def propose(self) -> None:
        """Assisted placement from the five primary landmarks, in a worker; the result is one undo step."""
        from core.assist import propose_annotation

        annotation = self.state.annotation
        if annotation is None or self.scan is None:
            return
        missing = [n for n in PRIMARY_LANDMARKS if n not in annotation.landmarks]
        if missing:
            message = "place these landmarks first: " + ", ".join(missing)
            self.ready_label.setText(message)
            self.document.status_message.emit(message)
            return
        scan, template = self.scan, self.template
        landmarks = {n: p.position for n, p in annotation.landmarks.items()}

        def done(result: Annotation) -> None:
            if self.state.annotation is annotation:
                self.push(result, "propose lines and landmarks from 5 landmarks")

        self._job = run_job(self, lambda: propose_annotation(scan, template, landmarks, annotation), done,
                            description="proposing feature lines")

    def detect(self) -> None:
        """Zero-click annotation: landmark detection (in the child process), then the proposal from it (in a
        worker); landmarks already placed (by hand, or restored) are hard constraints, those a previous Detect
        placed are detected again. The result is one undo step; the detected points
        are drawn until the next scan."""
        from core.assist import propose_from_detection_job
        from gui.cleanup_process import child_detect, in_child

        annotation = self.state.annotation
        if annotation is None or self.scan is None:
            return
        scan, template = self.scan, self.template
        detected = self._detected_landmarks  # what the previous Detect placed is detected again; the rest is kept
        given = {n: p.position for n, p in annotation.landmarks.items()
                 if n not in detected or not np.allclose(detected[n], p.position)}

        def job():
            detection = yield from in_child(child_detect, (scan,), "detecting landmarks", span=(0.0, 0.6))
            result = yield from propose_from_detection_job(scan, template, detection, given)
            return detection, result

        def done(outcome) -> None:
            detection, result = outcome
            if self.state.annotation is not annotation:
                return
            self.detection = detection
            self._detected_landmarks = {n: p.position for n, p in result.landmarks.items() if n not in given}
            closed = ", ".join(detection.closed) or "none"
            self.push(result, "detect landmarks and propose every line")
            message = (f"detected {int(detection.found.sum())} of {len(detection.found)} face points; closed: "
                       f"{closed}; unit from the face: {detection.unit}; mouth corners from "
                       f"{detection.mouth_corners_from}")
            self.document.status_message.emit(message)
            self._draw_detection()

        self._job = run_job(self, job, done, description="detecting landmarks")

    def _draw_detection(self) -> None:
        if not self._scene_current():
            return
        plotter = self.scan_view.plotter
        plotter.remove_actor("detection", render=False)
        detection = getattr(self, "detection", None)
        if detection is not None:
            points = detection.points[np.isfinite(detection.points).all(axis=1)]
            plotter.add_mesh(pv.PolyData(points), color="#19a974", point_size=4, render_points_as_spheres=True,
                             name="detection", pickable=False, reset_camera=False, render=False)
            front = detection.views[0]  # look at the face from the front, as the detection saw it
            plotter.camera.position = tuple(front.position)
            plotter.camera.focal_point = tuple(front.focal_point)
            plotter.camera.up = tuple(front.up)
            plotter.camera.view_angle = front.view_angle_deg
            plotter.reset_camera_clipping_range()
        plotter.render()

    def select_item(self, name: str) -> None:
        self.state.set_current(name)

    def next_item(self) -> None:
        index = self._names.index(self.state.current)
        self.select_item(self._names[(index + 1) % len(self._names)])

    def previous_item(self) -> None:
        index = self._names.index(self.state.current)
        self.select_item(self._names[(index - 1) % len(self._names)])
