"""The Scan panel: import a range scan, look at it, clean it step by step, and save it into the workspace.

Import
    File > Import Scan, the panel's Import button, or dropping mesh files on the window (every format core.io
    reads). The file is read in a worker; its unit is guessed (core.io.guess_unit) and can be overridden (mm / cm /
    m): inside Omote the scan is in millimetres. A file without faces (a point cloud) is not an error: the panel
    says so and offers a screened-Poisson surface reconstruction (core.io.reconstruct_surface).

Cleanup
    The step list starts as core.cleanup's default pipeline; each step's parameter editor is generated from the
    step's typed dataclass fields and their metadata (label, unit, range, choices). Steps can be added, removed,
    reordered; the list loads from and saves to pipeline JSON. *Preview* runs the selected step (or all steps) on
    the current scan in a worker and shows the result without changing the Document, with a table of what each step
    changed and a change map per step (gui.views.cleanup_changes: displacement in mm, removed triangles in red);
    *Apply* pushes a gui.commands.SetScanState (before/after references, no copies) so Edit > Undo / Redo go back
    and forth. The box crop puts pyvista's box widget around the scan; its bounds are the parameters of a
    ``crop_box`` step; ``crop_to_head`` (in the step list) cuts below the chin and behind the ears. All of it is
    gui.panels.scan_cleanup (mixed into the panel); the parameter editors are gui.widgets.parameters.

Workers
    Reading, statistics and normals run in gui.workers threads. Every pymeshlab call (cleanup steps, Poisson) runs
    in one child process driven from such a thread (gui.cleanup_process.in_child): pymeshlab in a thread of the GUI
    process corrupted the heap. Cancel kills the child; the next run starts another. The jobs are
    gui.panels.scan_jobs.

Display
    Statistics (core.meshstats) and what to draw (gui.views.scan_display.display_of: float32 vertex normals, and
    above DISPLAY_FACES faces an untextured mesh's decimated display copy) are computed in workers for every mesh
    shown; statistics are cached per mesh object here, the display mesh in display_of's cache, which the Annotate
    and Fit panels share (the copy is made once per mesh). The UI thread only copies arrays into a VTK PolyData and
    renders, in the ScanView the Annotate and Fit panels use too (gui.views.scan_view: a texture (``Mesh.uv`` +
    ``Mesh.texture``) or vertex colours when present; a new scan framed on its face). A decimated copy
    is for display only (the caption says "shown with N of M faces"): statistics, steps, the crop box and saving
    all use the full mesh.

Saving
    *Save to workspace* stores the imported scan (in mm) in the workspace's ``scans`` table and, when steps were
    applied, the current mesh in ``cleaned_scans`` with the steps as JSON. Without a workspace it asks the Document
    for one (``request_workspace``: the main window's Save Workspace As dialog).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QAbstractItemView, QComboBox, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout, QHeaderView, QLabel, QPushButton,
    QScrollArea, QSpinBox, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget,
)

from core.cleanup import CleanupStep, default_pipeline
from core.errors import OmoteError
from core.io import READ_SUFFIXES, UNIT_SCALES, to_millimetres
from gui.commands import SetScanState
from gui.document import ScanState
from gui.panels import Panel, register_panel
from gui.panels.scan_cleanup import ScanCleanup
from gui.panels.scan_jobs import (
    ImportResult, ScanInfo, convert_job, describe, describe_job, import_job, reconstruct_job,
)
from gui.views.cleanup_changes import clear_change_map
from gui.views.scan_display import display_of
from gui.views.scan_view import ScanView
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")

UNITS = tuple(UNIT_SCALES)  # mm, cm, m
SCAN_FILTER = "Meshes (" + " ".join(f"*{s}" for s in READ_SUFFIXES) + ")"
STAT_ROWS = (
    ("vertices", lambda s: f"{s.n_vertices:,}"),
    ("faces", lambda s: f"{s.n_faces:,}"),
    ("unreferenced vertices", lambda s: f"{s.n_unreferenced_vertices:,}"),
    ("pieces", lambda s: f"{s.n_pieces}"),
    ("boundary loops", lambda s: f"{s.n_boundary_loops}"),
    ("non-manifold edges", lambda s: f"{s.n_non_manifold_edges}"),
    ("size x (mm)", lambda s: f"{s.size_mm[0]:.1f}"),
    ("size y (mm)", lambda s: f"{s.size_mm[1]:.1f}"),
    ("size z (mm)", lambda s: f"{s.size_mm[2]:.1f}"),
    ("area (cm²)", lambda s: f"{s.area_mm2 / 100:.1f}"),
)
STAT_COLUMNS = ("imported", "current", "preview")
INFO_CACHE_SIZE = 8


# -- the panel -----------------------------------------------------------------------------------------------------


@register_panel
class ScanPanel(ScanCleanup, Panel):
    key = "scan"
    title = "Scan"
    object_name = "scan_panel"

    scan_shown = Signal()  # the view shows a new mesh (the document's scan or a preview); tests wait for this
    preview_ready = Signal()

    def __init__(self, document, main_window=None) -> None:
        super().__init__(document, main_window)
        self.steps: list[CleanupStep] = list(default_pipeline().steps)
        self.preview_mesh = None  # the mesh of the last preview, not in the document
        self._preview_key = None  # (base mesh id, steps json) the preview was computed for
        self._preview_caption = ""
        self._info: OrderedDict[int, tuple[object, ScanInfo]] = OrderedDict()  # id(mesh) -> (mesh, info)
        self._jobs: set = set()
        self._count = 0
        self._pending_cloud: ImportResult | None = None
        self._saved: dict[str, int] = {}  # scan_id -> workspace scan id
        self._camera_for: str | None = None  # the scan_id the camera was last framed for
        self._frame_next = False  # frame the face of the next mesh shown (a new scan)
        self._box_widget = None
        self._box_step_index: int | None = None
        self._editors: list = []
        self._updating = False
        self._shown_mesh = None
        self._shown_faces = 0
        self._applied_status: tuple = (None, "")  # (the ScanState an "applied ..." status describes, its text)
        self._build_view()
        self._build_controls()
        document.scan_changed.connect(self._on_scan_changed)
        self._fill_steps(0)
        self._fill_stats()
        self._update_enabled()

    # -- construction --------------------------------------------------------------------------------------------

    def _build_view(self) -> None:
        self.mesh_view = ScanView(caption="No scan. File > Import Scan…, or drop a mesh file on the window.")
        self.mesh_view.setObjectName("scan_view")

    @property
    def plotter(self):
        """The view's QtInteractor, made on first use (not while start-up builds the hidden panel)."""
        return self.mesh_view.plotter

    def _build_controls(self) -> None:
        outer = QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QScrollArea.Shape.NoFrame)
        outer.addWidget(scroll)
        inner = QWidget()
        scroll.setWidget(inner)
        layout = QVBoxLayout(inner)

        scan_box = QGroupBox("Scan")
        form = QFormLayout(scan_box)
        row = QHBoxLayout()
        self.import_button = QPushButton("Import…", objectName="import_scan")
        self.import_button.setToolTip("Read a scan file (" + " ".join(READ_SUFFIXES) + "); or drop files on the window")
        self.save_button = QPushButton("Save to workspace", objectName="save_scan")
        self.save_button.setToolTip("Store the imported scan and the cleaned result in the workspace")
        row.addWidget(self.import_button)
        row.addWidget(self.save_button)
        form.addRow(row)
        self.file_label = QLabel("no scan", objectName="scan_file", wordWrap=True)
        form.addRow("File", self.file_label)
        self.unit_combo = QComboBox(objectName="scan_unit")
        for unit in UNITS:
            self.unit_combo.addItem(unit, unit)
        self.unit_combo.setToolTip("The unit the file is in; Omote converts the scan to millimetres")
        form.addRow("File unit", self.unit_combo)
        self.unit_label = QLabel(objectName="unit_guess", wordWrap=True)
        self.unit_label.setStyleSheet("color: #999;")
        form.addRow(self.unit_label)
        layout.addWidget(scan_box)

        self.notice = QGroupBox("Point cloud", objectName="point_cloud_notice")
        notice_layout = QVBoxLayout(self.notice)
        self.notice_label = QLabel(wordWrap=True, objectName="point_cloud_message")
        notice_layout.addWidget(self.notice_label)
        row = QHBoxLayout()
        self.depth_spin = QSpinBox(minimum=4, maximum=12, value=8, objectName="poisson_depth")
        self.depth_spin.setPrefix("depth ")
        self.depth_spin.setToolTip("Octree depth: 8 gives ~2-3 mm detail on a face; each +1 doubles the resolution")
        self.reconstruct_button = QPushButton("Reconstruct surface", objectName="reconstruct_surface")
        row.addWidget(self.depth_spin)
        row.addWidget(self.reconstruct_button, 1)
        notice_layout.addLayout(row)
        self.notice.hide()
        layout.addWidget(self.notice)

        self.stats_table = QTableWidget(len(STAT_ROWS), len(STAT_COLUMNS), objectName="scan_stats")
        self.stats_table.setHorizontalHeaderLabels(list(STAT_COLUMNS))
        self.stats_table.setVerticalHeaderLabels([label for label, _ in STAT_ROWS])
        self.stats_table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.stats_table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
        self.stats_table.setSelectionMode(QAbstractItemView.SelectionMode.NoSelection)
        self.stats_table.verticalHeader().setDefaultSectionSize(20)
        self.stats_table.setFixedHeight(24 + 20 * len(STAT_ROWS) + 4)
        stats_box = QGroupBox("Statistics")
        QVBoxLayout(stats_box).addWidget(self.stats_table)
        layout.addWidget(stats_box)

        self._build_cleanup_controls(layout)
        layout.addStretch(1)

        self.import_button.clicked.connect(self.import_dialog)
        self.save_button.clicked.connect(self.save_to_workspace)
        self.unit_combo.currentIndexChanged.connect(self._on_unit_chosen)
        self.reconstruct_button.clicked.connect(self.reconstruct)

    def view(self) -> QWidget:
        return self.mesh_view

    def close_views(self) -> None:
        for job in list(self._jobs):
            job.cancel()
        if self._box_widget is not None and not self.mesh_view.closed:
            self.plotter.clear_box_widgets()
            self._box_widget = None
        self.mesh_view.close()

    def is_busy(self) -> bool:
        return bool(self._jobs)

    def _run(self, factory, on_result, description: str):
        job = run_job(self, factory, on_result, description=description)
        self._jobs.add(job)
        job.finished.connect(lambda job=job: (self._jobs.discard(job), self._update_enabled()))
        self._update_enabled()
        return job

    def _update_enabled(self) -> None:
        has_scan = self.document.scan is not None
        idle = not self._jobs
        for button in (self.preview_step_button, self.preview_all_button, self.apply_step_button,
                       self.apply_all_button, self.box_button):
            button.setEnabled(has_scan and idle)
        self.save_button.setEnabled(has_scan and idle)
        self.unit_combo.setEnabled((has_scan or self._pending_cloud is not None) and idle)
        self.discard_button.setEnabled(self.preview_mesh is not None)
        self.reconstruct_button.setEnabled(idle and self._pending_cloud is not None)
        row = self.step_list.currentRow()
        self.remove_button.setEnabled(0 <= row < len(self.steps))
        self.up_button.setEnabled(row > 0)
        self.down_button.setEnabled(0 <= row < len(self.steps) - 1)

    # -- import ----------------------------------------------------------------------------------------------------

    def import_dialog(self) -> None:
        files, _ = QFileDialog.getOpenFileNames(self, "Import scans", "", SCAN_FILTER)
        if files:
            self.import_scans([Path(f) for f in files])

    def import_scans(self, paths) -> None:
        """Import a scan file in a worker (the first of `paths`: the panel holds one scan at a time)."""
        paths = [Path(p) for p in paths]
        if not paths:
            return
        path = paths[0]
        if len(paths) > 1:
            self.document.status_message.emit(f"importing {path.name}; the Scan panel holds one scan at a time, "
                                              f"{len(paths) - 1} other file(s) not imported")
        self.document.request_view(self.key)
        self._run(lambda: import_job(path), self._on_imported, f"importing {path.name}")

    def _on_imported(self, result: ImportResult) -> None:
        self._remember(result.source, result.info)
        self._set_unit_combo(result.guess.unit)
        self.unit_label.setText(f"guessed {result.guess.unit}: {result.guess.reason}")
        self.unit_label.setStyleSheet("color: #999;" if result.guess.confident else "color: #e0a040;")
        if result.raw.is_point_cloud:
            self._pending_cloud = result
            self.notice_label.setText(
                f"{result.path.name} has {result.raw.n_vertices:,} points and no faces: it is a point cloud, not a "
                "surface. Cleanup needs a surface: reconstruct one (screened Poisson, about a minute for a "
                "million points), or import a mesh.")
            self.notice.show()
            self.file_label.setText(f"{result.path.name} (point cloud)")
            self._show_points(result.source, f"{result.path.name}: point cloud of {result.raw.n_vertices:,} points "
                                             "— no surface yet")
            self.document.status_message.emit(f"{result.path.name} is a point cloud: reconstruct a surface in the "
                                              "Scan panel")
            self._update_enabled()
            return
        self._pending_cloud = None
        self.notice.hide()
        self._count += 1
        state = ScanState(raw=result.raw, unit=result.guess.unit, source=result.source, mesh=result.source,
                          scan_id=f"scan-{self._count}", path=result.path)
        self.document.undo_stack.push(SetScanState(self.document, state, f"import scan {result.path.name}"))

    def reconstruct(self) -> None:
        pending = self._pending_cloud
        if pending is None:
            return
        unit = self.unit_combo.currentData()
        cloud = to_millimetres(pending.raw, unit)
        depth = self.depth_spin.value()

        def done(result):
            surface, info = result
            self._remember(surface, info)
            self._pending_cloud = None
            self.notice.hide()
            self._count += 1
            state = ScanState(raw=pending.raw, unit=unit, source=surface, mesh=surface, scan_id=f"scan-{self._count}",
                              path=pending.path, steps=({"step": "reconstruct_surface", "depth": depth},))
            self.document.undo_stack.push(SetScanState(self.document, state,
                                                       f"import scan {pending.path.name} (reconstructed)"))

        self._run(lambda: reconstruct_job(cloud, depth), done, "reconstructing a surface")

    def _set_unit_combo(self, unit: str) -> None:
        self._updating = True
        try:
            self.unit_combo.setCurrentIndex(max(0, self.unit_combo.findData(unit)))
        finally:
            self._updating = False

    def _on_unit_chosen(self) -> None:
        if self._updating:
            return
        self.set_unit(self.unit_combo.currentData())

    def set_unit(self, unit: str) -> None:
        """Take the file to be in `unit`: the scan is converted again (applied steps are dropped; undoable)."""
        state = self.document.scan_state
        if self._pending_cloud is not None or state is None or unit == state.unit:
            return
        raw, old_unit = state.raw, state.unit

        def done(result):
            source, info = result
            self._remember(source, info)
            current = self.document.scan_state
            if current is None or current.scan_id != state.scan_id:
                return
            new = replace(state, unit=unit, source=source, mesh=source, steps=())
            self.document.undo_stack.push(SetScanState(self.document, new, f"scan unit: {unit}"))

        if raw.is_point_cloud:  # reconstructed: scale the surface (Poisson is scale-invariant)
            ratio = UNIT_SCALES[unit] / UNIT_SCALES[old_unit]
            source = state.source

            def factory():
                scaled = source.with_vertices(source.vertices * ratio)
                return scaled, describe(scaled)
        else:
            def factory():
                return convert_job(raw, unit)
        self._run(factory, done, f"converting the scan from {unit}")

    def _show_error(self, what: str, message: str) -> None:
        report_error(self, what, OmoteError(message))


    # -- saving ------------------------------------------------------------------------------------------------

    def save_to_workspace(self) -> tuple[int, int | None] | None:
        """Store the imported scan (once per import) and, when steps were applied, the cleaned scan.

        Returns (workspace scan id, cleaned scan id or None), or None when nothing was saved.
        """
        state = self.document.scan_state
        if state is None:
            return None
        workspace = self.document.workspace
        if workspace is None:
            self.document.request_workspace()  # the window asks where to save it (a modal dialog)
            workspace = self.document.workspace
        if workspace is None:
            return None
        name = state.path.name if state.path is not None else state.scan_id
        try:
            with workspace.transaction():
                scan_id = self._saved.get(state.scan_id)
                if scan_id is None:
                    scan_id = workspace.add_scan(name, state.source, source=None if state.path is None else str(state.path),
                                                 metadata={"file_unit": state.unit, "omote_scan": state.scan_id})
                cleaned_id = workspace.add_cleaned_scan(scan_id, state.mesh, list(state.steps)) if state.steps else None
        except OmoteError as error:
            self._show_error("saving the scan", str(error))
            return None
        self._saved[state.scan_id] = scan_id
        what = f"scan {scan_id}" + (f" and cleaned scan {cleaned_id}" if cleaned_id is not None else "")
        self.run_status.setText(f"saved {what} into workspace {workspace.name}")
        self.document.status_message.emit(f"saved {what} into {workspace.folder}")
        return scan_id, cleaned_id

    # -- Document -> view ------------------------------------------------------------------------------------

    def _on_scan_changed(self, _scan_id: str) -> None:
        state = self.document.scan_state
        # the status line describes the scan it was written for: an undo leaves no "applied 8 steps" under the scan
        # before them, and a redo brings the text back with its scan
        applied_state, applied_text = self._applied_status
        self.run_status.setText(applied_text if state is not None and state is applied_state else "")
        if self.preview_mesh is not None and (state is None or self._preview_key[0] != id(state.mesh)):
            self.preview_mesh, self._preview_key = None, None
            self.changes_view.set_changes(None)
        if state is None:
            self.file_label.setText("no scan")
            self.mesh_view.clear("No scan")
            self._shown_mesh = None
            self._shown_faces = 0
        else:
            self._set_unit_combo(state.unit)
            name = state.path.name if state.path is not None else state.scan_id
            steps = f", {len(state.steps)} cleanup step(s) applied" if state.steps else ""
            self.file_label.setText(f"{name} ({state.scan_id}{steps})")
            if self._box_widget is not None:
                self.show_box_widget(False)
            self._show_current()
        self._update_enabled()

    def _show_current(self) -> None:
        state = self.document.scan_state
        if state is None:
            return
        mesh = state.mesh
        if self._camera_for != state.scan_id:
            self._camera_for = state.scan_id
            self.run_status.setText("")
            self._frame_next = True
        name = state.path.name if state.path is not None else state.scan_id
        caption = f"{name}: {mesh.n_vertices:,} vertices, {mesh.n_faces:,} faces" + (
            f" — after {len(state.steps)} step(s)" if state.steps else "")
        if self._cached(mesh) is not None:
            self._show(mesh, caption)
            self._fill_stats()
            return
        self.mesh_view.set_caption(caption + " (preparing…)")

        def done(info):
            self._remember(mesh, info)
            if self.document.scan is mesh and self.preview_mesh is None:
                self._show(mesh, caption)
            self._fill_stats()

        self._run(lambda: describe_job(mesh), done, "statistics of the scan")

    def _cached(self, mesh) -> ScanInfo | None:
        entry = self._info.get(id(mesh))
        if entry is None or entry[0] is not mesh:
            return None
        self._info.move_to_end(id(mesh))
        return entry[1]

    def _remember(self, mesh, info: ScanInfo) -> None:
        self._info[id(mesh)] = (mesh, info)
        self._info.move_to_end(id(mesh))
        keep = {id(m) for m in (self.document.scan, self.preview_mesh,
                                getattr(self.document.scan_state, "source", None)) if m is not None}
        while len(self._info) > INFO_CACHE_SIZE:
            oldest = next((k for k in self._info if k not in keep), None)
            if oldest is None:
                break
            del self._info[oldest]

    def _show(self, mesh, caption: str) -> None:
        """Render what the worker prepared for `mesh` (gui.views.scan_display): the mesh with its normals, or its
        decimated display copy (more than DISPLAY_FACES faces, no texture); the caption then says so. The first
        mesh of a scan is framed on its face (gui.views.scan_view)."""
        if self.mesh_view.closed:
            return
        info = self._cached(mesh)
        display = info.display if info is not None else display_of(mesh)
        first = self._shown_mesh is None
        clear_change_map(self.plotter)
        if display.decimated:
            caption += f" — shown with {display.n_faces:,} of {mesh.n_faces:,} faces"
        self.mesh_view.draw_scan(display)
        self._shown_mesh = mesh
        self._shown_faces = display.n_faces
        self.mesh_view.set_caption(caption)
        if first or self._frame_next:
            self.mesh_view.frame_face(display.face, "reset", render=False)
            self._frame_next = False
        self.plotter.render()
        self.scan_shown.emit()

    def _show_points(self, cloud, caption: str) -> None:
        if self.mesh_view.closed:
            return
        self.mesh_view.draw_points(cloud.vertices)
        self._shown_mesh = cloud
        self._shown_faces = 0
        self._camera_for = None
        self.mesh_view.set_caption(caption)
        self.mesh_view.frame_face(None, "reset", render=False)
        self.plotter.render()
        self.scan_shown.emit()

    def reset_view(self) -> None:
        """The first view of the scan: its face from the front, a little from the side."""
        self.mesh_view.look("reset")

    @property
    def shown_mesh(self):
        """The mesh the 3D view shows now (the document's scan, a preview, or a point cloud)."""
        return self._shown_mesh

    @property
    def shown_face_count(self) -> int:
        """How many faces the 3D view draws for the shown mesh (fewer than it has when a display copy is shown)."""
        return self._shown_faces

    def _fill_stats(self) -> None:
        state = self.document.scan_state
        columns = {
            "imported": None if state is None else state.source,
            "current": None if state is None else state.mesh,
            "preview": self.preview_mesh,
        }
        for column, name in enumerate(STAT_COLUMNS):
            info = self._cached(columns[name]) if columns[name] is not None else None
            for row, (_, render) in enumerate(STAT_ROWS):
                text = render(info.stats) if info is not None else ""
                item = QTableWidgetItem(text)
                item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                self.stats_table.setItem(row, column, item)
        self.stats_table.setColumnHidden(2, self.preview_mesh is None)

    def stats_text(self, column: str, row: str) -> str:
        """The statistics table's cell (tests)."""
        item = self.stats_table.item([label for label, _ in STAT_ROWS].index(row), STAT_COLUMNS.index(column))
        return "" if item is None else item.text()
