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
    ``crop_box`` step; ``crop_to_head`` (in the step list) cuts below the chin and behind the ears.

Workers
    Reading, statistics and normals run in gui.workers threads. Every pymeshlab call (cleanup steps, Poisson) runs
    in one child process driven from such a thread (gui.cleanup_process.in_child): pymeshlab in a thread of the GUI
    process corrupted the heap. Cancel kills the child; the next run starts another.

Display
    Statistics (core.meshstats) and what to draw (gui.views.scan_display.display_of: float32 vertex normals, and
    above DISPLAY_FACES faces an untextured mesh's decimated display copy) are computed in workers for every mesh
    shown; statistics are cached per mesh object here, the display mesh in display_of's cache, which the Annotate
    and Fit panels share (the copy is made once per mesh). The UI thread only copies arrays into a VTK PolyData and
    renders; a texture (``Mesh.uv`` + ``Mesh.texture``) or vertex colours are shown when present. A decimated copy
    is for display only (the caption says "shown with N of M faces"): statistics, steps, the crop box and saving
    all use the full mesh.

Saving
    *Save to workspace* stores the imported scan (in mm) in the workspace's ``scans`` table and, when steps were
    applied, the current mesh in ``cleaned_scans`` with the steps as JSON.
"""

from __future__ import annotations

import logging
import typing
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyvista as pv
from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QAbstractItemView, QCheckBox, QComboBox, QDoubleSpinBox, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout,
    QHeaderView, QLabel, QListWidget, QListWidgetItem, QPushButton, QScrollArea, QSpinBox, QTableWidget,
    QTableWidgetItem, QVBoxLayout, QWidget,
)

from core.cleanup import STEP_TYPES, CleanupStep, CropBox, Pipeline, PipelineError, default_pipeline, step_parameters
from core.errors import OmoteError
from core.facing import view_axes
from core.io import READ_SUFFIXES, UNIT_SCALES, guess_unit, read_mesh, to_millimetres
from core.meshstats import MeshStats, mesh_stats
from core.progress import Progress
from gui.cleanup_process import child_clean, child_clean_measured, child_reconstruct, in_child, start_child
from gui.commands import SetScanState
from gui.document import ScanState
from gui.panels import Panel, register_panel
from gui.views.cleanup_changes import CleanupChangesView, clear_change_map, draw_change_map
from gui.views.mesh_view import BACKGROUND, FACE_COLOUR, MeshView, smooth_texture
from gui.views.scan_display import DisplayMesh, display_of, scan_polydata
from gui.workers import run_job

log = logging.getLogger("omote.gui")

UNITS = tuple(UNIT_SCALES)  # mm, cm, m
SCAN_FILTER = "Meshes (" + " ".join(f"*{s}" for s in READ_SUFFIXES) + ")"
PIPELINE_FILTER = "Cleanup pipelines (*.json)"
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


# -- worker jobs (numpy and core only: no VTK, no widgets) ---------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ScanInfo:
    """What the UI needs to show one mesh: its statistics and what to draw (gui.views.scan_display.display_of: the
    mesh with its normals, or its decimated copy; None for a point cloud)."""

    stats: MeshStats
    display: DisplayMesh | None


def describe(mesh) -> ScanInfo:
    """Statistics and the display mesh (shared with the other panels through display_of's cache)."""
    return ScanInfo(mesh_stats(mesh), display_of(mesh))


@dataclass(frozen=True, eq=False)
class ImportResult:
    path: Path
    raw: object  # Mesh in the file's unit
    guess: object  # core.io.UnitGuess
    source: object  # Mesh in mm
    info: ScanInfo
    view: tuple | None = None  # (toward the viewer, up) unit vectors for the first camera, see view_axes


def import_job(path: Path):
    # cleanup is likely next: the cleanup process starts now and imports while the file is read -- not on the UI
    # thread (forking holds the GIL for ~50 ms) and not beside the first frame of the scan (its import takes a core
    # for a second or two, and software OpenGL wants both)
    start_child()
    yield Progress(0.05, f"reading {path.name}")
    raw = read_mesh(path, allow_point_cloud=True)
    yield Progress(0.45, f"{path.name}: guessing the unit")
    guess = guess_unit(raw)
    source = to_millimetres(raw, guess.unit)
    yield Progress(0.55, f"{path.name}: statistics and normals")
    info = describe(source)
    yield Progress(0.9, f"{path.name}: facing direction")
    view = view_axes(source, info.stats.n_pieces)
    yield Progress(1.0, f"read {path.name}")
    return ImportResult(path, raw, guess, source, info, view)


def convert_job(raw, unit: str):
    yield Progress(0.1, f"converting from {unit} to mm")
    source = to_millimetres(raw, unit)
    yield Progress(0.4, "statistics and normals")
    return source, describe(source)


def reconstruct_job(cloud_mm, depth: int):
    message = f"reconstructing a surface through {cloud_mm.n_vertices:,} points (screened Poisson)"
    surface = yield from in_child(child_reconstruct, (cloud_mm, depth), message)
    yield Progress(0.85, "statistics and normals")
    return surface, describe(surface)


def cleanup_job(mesh, pipeline: Pipeline):
    """Run `pipeline` on `mesh` in the cleanup process, then describe the result; returns (mesh, ScanInfo)."""
    result = yield from in_child(child_clean, (mesh, pipeline), f"cleanup: {len(pipeline.steps)} step(s)")
    yield Progress(0.9, "statistics and normals of the result")
    return result, describe(result)


def preview_job(mesh, pipeline: Pipeline):
    """Run `pipeline` on `mesh` in the cleanup process step by step, measuring each step; returns (mesh, ScanInfo,
    core.cleanup_changes.MeasuredCleanup)."""
    measured = yield from in_child(child_clean_measured, (mesh, pipeline),
                                   f"cleanup preview: {len(pipeline.steps)} step(s), each measured")
    yield Progress(0.9, "statistics and normals of the result")
    return measured.mesh, describe(measured.mesh), measured


def describe_job(mesh):
    yield Progress(0.1, "statistics, normals and (above DISPLAY_FACES faces) the display copy")
    return describe(mesh)


# -- parameter editors ---------------------------------------------------------------------------------------------


def _optional(hint) -> tuple[bool, object]:
    if typing.get_origin(hint) in (typing.Union, __import__("types").UnionType) and type(None) in typing.get_args(hint):
        return True, next(a for a in typing.get_args(hint) if a is not type(None))
    return False, hint


class _VectorEditor(QWidget):
    """Three spin boxes (x, y, z in mm), optionally with an 'unset' check box for `Vector3 | None`."""

    edited = Signal()

    def __init__(self, value, optional: bool, unit: str) -> None:
        super().__init__()
        layout = QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(2)
        self.enabled_check = QCheckBox() if optional else None
        if self.enabled_check is not None:
            self.enabled_check.setToolTip("unchecked: none (the step chooses)")
            layout.addWidget(self.enabled_check)
        self.spins = []
        for axis, number in zip("xyz", value if value is not None else (0.0, 0.0, 0.0)):
            spin = QDoubleSpinBox(minimum=-100_000.0, maximum=100_000.0, decimals=1, singleStep=1.0)
            spin.setPrefix(f"{axis} ")
            spin.setValue(float(number))
            spin.setToolTip(unit)
            spin.valueChanged.connect(self.edited)
            layout.addWidget(spin, 1)
            self.spins.append(spin)
        if self.enabled_check is not None:
            self.enabled_check.setChecked(value is not None)
            self._enable(value is not None)
            self.enabled_check.toggled.connect(self._enable)
            self.enabled_check.toggled.connect(self.edited)

    def _enable(self, on: bool) -> None:
        for spin in self.spins:
            spin.setEnabled(on)

    def value(self):
        if self.enabled_check is not None and not self.enabled_check.isChecked():
            return None
        return tuple(spin.value() for spin in self.spins)


def parameter_editor(info, value) -> tuple[QWidget, typing.Callable[[], object], object]:
    """A widget editing one step parameter (core.cleanup.ParameterInfo), its value getter, and its change signal."""
    optional, kind = _optional(info.type)
    suffix = f" {info.unit}" if info.unit else ""
    if kind is bool:
        widget = QCheckBox()
        widget.setChecked(bool(value))
        return widget, widget.isChecked, widget.toggled
    if kind is int:
        widget = QSpinBox(minimum=int(info.minimum if info.minimum is not None else -2**31 + 1),
                          maximum=int(min(info.maximum if info.maximum is not None else 2**31 - 1, 2**31 - 1)))
        widget.setSuffix(suffix)
        widget.setValue(int(value))
        widget.setSingleStep(max(1, int(value) // 10) if value else 1)
        return widget, widget.value, widget.valueChanged
    if kind is float:
        widget = QDoubleSpinBox(minimum=info.minimum if info.minimum is not None else -1e6,
                                maximum=info.maximum if info.maximum is not None else 1e6, decimals=3)
        widget.setSuffix(suffix)
        span = (info.maximum - info.minimum) if info.minimum is not None and info.maximum is not None else 100.0
        widget.setSingleStep(0.01 if span <= 2 else 0.5 if span <= 200 else 1.0)
        widget.setValue(float(value))
        return widget, widget.value, widget.valueChanged
    if kind is str:
        widget = QComboBox()
        for choice in info.choices or (str(value),):
            widget.addItem(choice, choice)
        widget.setCurrentIndex(max(0, widget.findData(value)))
        return widget, widget.currentData, widget.currentIndexChanged
    widget = _VectorEditor(value, optional, info.unit)  # Vector3 or Vector3 | None
    return widget, widget.value, widget.edited


def step_summary(step: CleanupStep) -> str:
    """One line for the step list: the label and the parameters that differ from their defaults."""
    changed = [f"{info.name}={getattr(step, info.name)}" for info in step_parameters(type(step))
               if getattr(step, info.name) != info.default and not isinstance(getattr(step, info.name), tuple)]
    if isinstance(step, CropBox):
        low, high = np.array(step.minimum), np.array(step.maximum)
        changed = [f"{' x '.join(f'{v:.0f}' for v in high - low)} mm box"]
    return step.label + (f"  ({', '.join(changed)})" if changed else "")


# -- the panel -----------------------------------------------------------------------------------------------------


@register_panel
class ScanPanel(Panel):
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
        self._views: dict[str, tuple | None] = {}  # scan_id -> view axes for the camera
        self._camera_for: str | None = None  # the scan_id the camera was last reset for
        self._next_view = None
        self._box_widget = None
        self._box_step_index: int | None = None
        self._editors: list = []
        self._updating = False
        self._shown_mesh = None
        self._shown_bounds = None  # (2, 3) corners of the shown mesh (computed in the worker with its display)
        self._shown_faces = 0
        self._build_view()
        self._build_controls()
        document.scan_changed.connect(self._on_scan_changed)
        self._fill_steps(0)
        self._fill_stats()
        self._update_enabled()

    # -- construction --------------------------------------------------------------------------------------------

    def _build_view(self) -> None:
        self.mesh_view = MeshView(caption="No scan. File > Import Scan…, or drop a mesh file on the window.")
        self.mesh_view.setObjectName("scan_view")
        self.plotter = self.mesh_view.plotter
        self.plotter.set_background(BACKGROUND)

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

        steps_box = QGroupBox("Cleanup steps")
        steps_layout = QVBoxLayout(steps_box)
        self.step_list = QListWidget(objectName="cleanup_steps")
        self.step_list.setMinimumHeight(120)
        steps_layout.addWidget(self.step_list)
        row = QHBoxLayout()
        self.add_combo = QComboBox(objectName="add_step_kind")
        for kind, step_type in STEP_TYPES.items():
            self.add_combo.addItem(step_type.label, kind)
        self.add_button = QPushButton("Add", objectName="add_step")
        row.addWidget(self.add_combo, 1)
        row.addWidget(self.add_button)
        steps_layout.addLayout(row)
        row = QHBoxLayout()
        self.remove_button = QPushButton("Remove", objectName="remove_step")
        self.up_button = QPushButton("Up", objectName="step_up")
        self.down_button = QPushButton("Down", objectName="step_down")
        self.default_button = QPushButton("Default", objectName="default_pipeline")
        self.default_button.setToolTip("Replace the list by the default pipeline")
        for button in (self.remove_button, self.up_button, self.down_button, self.default_button):
            row.addWidget(button)
        steps_layout.addLayout(row)
        row = QHBoxLayout()
        self.load_button = QPushButton("Load…", objectName="load_pipeline")
        self.save_pipeline_button = QPushButton("Save…", objectName="save_pipeline")
        row.addWidget(QLabel("Pipeline JSON"))
        row.addWidget(self.load_button)
        row.addWidget(self.save_pipeline_button)
        steps_layout.addLayout(row)
        layout.addWidget(steps_box)

        run_box = QGroupBox("Run")
        grid = QVBoxLayout(run_box)
        row = QHBoxLayout()
        self.preview_step_button = QPushButton("Preview step", objectName="preview_step")
        self.preview_all_button = QPushButton("Preview all", objectName="preview_all")
        self.discard_button = QPushButton("Discard preview", objectName="discard_preview")
        row.addWidget(self.preview_step_button)
        row.addWidget(self.preview_all_button)
        row.addWidget(self.discard_button)
        grid.addLayout(row)
        row = QHBoxLayout()
        self.apply_step_button = QPushButton("Apply step", objectName="apply_step")
        self.apply_all_button = QPushButton("Apply all", objectName="apply_all")
        self.box_button = QPushButton("Box crop", objectName="box_crop", checkable=True)
        self.box_button.setToolTip("Show a box around the scan in the 3D view; drag its faces. Its bounds become the "
                                   "selected 'Crop to a box' step (one is added when none is selected)")
        row.addWidget(self.apply_step_button)
        row.addWidget(self.apply_all_button)
        row.addWidget(self.box_button)
        grid.addLayout(row)
        self.run_status = QLabel(objectName="scan_status", wordWrap=True)
        grid.addWidget(self.run_status)
        self.changes_view = CleanupChangesView()  # what the preview's steps changed, and their change maps
        grid.addWidget(self.changes_view)
        layout.addWidget(run_box)
        self.editor_box = QGroupBox("Step parameters", objectName="step_parameters")
        self.editor_form = QFormLayout(self.editor_box)
        layout.addWidget(self.editor_box)
        self.param_error = QLabel(objectName="parameter_error", wordWrap=True)
        self.param_error.setStyleSheet("color: #e06c6c;")
        self.param_error.hide()
        layout.addWidget(self.param_error)

        layout.addStretch(1)

        self.import_button.clicked.connect(self.import_dialog)
        self.save_button.clicked.connect(self.save_to_workspace)
        self.unit_combo.currentIndexChanged.connect(self._on_unit_chosen)
        self.reconstruct_button.clicked.connect(self.reconstruct)
        self.step_list.currentRowChanged.connect(self._on_step_selected)
        self.add_button.clicked.connect(lambda: self.add_step(self.add_combo.currentData()))
        self.remove_button.clicked.connect(self.remove_step)
        self.up_button.clicked.connect(lambda: self.move_step(-1))
        self.down_button.clicked.connect(lambda: self.move_step(+1))
        self.default_button.clicked.connect(lambda: self.set_steps(default_pipeline().steps))
        self.load_button.clicked.connect(self._load_pipeline_dialog)
        self.save_pipeline_button.clicked.connect(self._save_pipeline_dialog)
        self.box_button.toggled.connect(self.show_box_widget)
        self.preview_step_button.clicked.connect(lambda: self.preview(self.selected_steps()))
        self.preview_all_button.clicked.connect(lambda: self.preview(self.steps))
        self.discard_button.clicked.connect(self.discard_preview)
        self.apply_step_button.clicked.connect(lambda: self.apply(self.selected_steps()))
        self.apply_all_button.clicked.connect(lambda: self.apply(self.steps))
        self.changes_view.map_chosen.connect(self.show_change_map)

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
        self._views[f"scan-{self._count}"] = result.view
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

    # -- the step list ---------------------------------------------------------------------------------------------

    def set_steps(self, steps) -> None:
        self.steps = list(steps)
        self._box_step_index = None
        self._fill_steps(0 if self.steps else -1)

    def _fill_steps(self, select: int) -> None:
        self.step_list.blockSignals(True)
        try:
            self.step_list.clear()
            for number, step in enumerate(self.steps, start=1):
                item = QListWidgetItem(f"{number}. {step_summary(step)}")
                item.setToolTip(step.description)
                self.step_list.addItem(item)
            self.step_list.setCurrentRow(select if 0 <= select < len(self.steps) else -1)
        finally:
            self.step_list.blockSignals(False)
        self._on_step_selected(self.step_list.currentRow())

    def selected_steps(self) -> list[CleanupStep]:
        row = self.step_list.currentRow()
        return [self.steps[row]] if 0 <= row < len(self.steps) else []

    def select_step(self, row: int) -> None:
        self.step_list.setCurrentRow(row)

    def add_step(self, kind: str, **parameters) -> CleanupStep:
        """Add a step of `kind` (after the selected one, else at the end) and select it."""
        step = STEP_TYPES[kind](**parameters)
        row = self.step_list.currentRow()
        at = row + 1 if 0 <= row < len(self.steps) else len(self.steps)
        self.steps.insert(at, step)
        if self._box_step_index is not None and self._box_step_index >= at:
            self._box_step_index += 1
        self._fill_steps(at)
        return step

    def remove_step(self) -> None:
        row = self.step_list.currentRow()
        if 0 <= row < len(self.steps):
            del self.steps[row]
            if self._box_step_index == row:
                self.box_button.setChecked(False)
            self._fill_steps(min(row, len(self.steps) - 1))

    def move_step(self, offset: int) -> None:
        row = self.step_list.currentRow()
        target = row + offset
        if 0 <= row < len(self.steps) and 0 <= target < len(self.steps):
            self.steps[row], self.steps[target] = self.steps[target], self.steps[row]
            if self._box_step_index in (row, target):
                self._box_step_index = target if self._box_step_index == row else row
            self._fill_steps(target)

    def _on_step_selected(self, row: int) -> None:
        while self.editor_form.rowCount():
            self.editor_form.removeRow(0)
        self._editors = []
        self.param_error.hide()
        if not 0 <= row < len(self.steps):
            self.editor_box.setTitle("Step parameters")
            self._update_enabled()
            return
        step = self.steps[row]
        self.editor_box.setTitle(f"Step parameters: {step.label}")
        description = QLabel(step.description, wordWrap=True)
        description.setStyleSheet("color: #999;")
        self.editor_form.addRow(description)
        infos = step_parameters(type(step))
        if not infos:
            self.editor_form.addRow(QLabel("(no parameters)"))
        for info in infos:
            widget, getter, changed = parameter_editor(info, getattr(step, info.name))
            widget.setObjectName(f"param_{info.name}")
            if info.help:
                widget.setToolTip(info.help)
            changed.connect(lambda *_args, name=info.name, getter=getter: self._on_parameter_edited(name, getter()))
            self.editor_form.addRow(info.label, widget)
            self._editors.append((info.name, widget))
        self._update_enabled()

    def editor(self, name: str) -> QWidget | None:
        """The editor widget of parameter `name` of the selected step (tests)."""
        return dict(self._editors).get(name)

    def _on_parameter_edited(self, name: str, value) -> None:
        row = self.step_list.currentRow()
        if self._updating or not 0 <= row < len(self.steps):
            return
        try:
            step = replace(self.steps[row], **{name: value})
        except PipelineError as error:
            self.param_error.setText(str(error))
            self.param_error.show()
            return
        self.param_error.hide()
        self.steps[row] = step
        self.step_list.item(row).setText(f"{row + 1}. {step_summary(step)}")
        if row == self._box_step_index and isinstance(step, CropBox) and self._box_widget is not None:
            self._box_widget.PlaceWidget([v for pair in zip(step.minimum, step.maximum) for v in pair])
            self.plotter.render()

    def save_pipeline(self, path) -> Path:
        return Pipeline(tuple(self.steps)).save(path)

    def load_pipeline(self, path) -> None:
        self.set_steps(Pipeline.load(path).steps)

    def _save_pipeline_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Save cleanup pipeline", "pipeline.json", PIPELINE_FILTER)
        if path:
            try:
                self.document.status_message.emit(f"wrote {self.save_pipeline(path)}")
            except OSError as error:
                self._show_error("saving the pipeline", f"{path}: {error}")

    def _load_pipeline_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Load cleanup pipeline", "", PIPELINE_FILTER)
        if path:
            try:
                self.load_pipeline(path)
            except OmoteError as error:
                self._show_error("loading the pipeline", str(error))

    def _show_error(self, what: str, message: str) -> None:
        show = getattr(self.main_window, "show_error", None)
        if callable(show):
            show(f"Omote: {what}", message)
        else:
            self.run_status.setText(message)

    # -- crop box widget -------------------------------------------------------------------------------------------

    def show_box_widget(self, on: bool = True) -> None:
        """Show (or remove) the box widget; its bounds drive the selected 'crop_box' step (added if none)."""
        if self.mesh_view.closed:
            return
        if self.box_button.isChecked() != on:
            self.box_button.setChecked(on)  # re-enters through toggled
            return
        if not on:
            if self._box_widget is not None:
                self.plotter.clear_box_widgets()
                self._box_widget = None
            self._box_step_index = None
            self.plotter.render()
            return
        mesh = self.document.scan
        if mesh is None:
            self.box_button.setChecked(False)
            return
        row = self.step_list.currentRow()
        if not (0 <= row < len(self.steps) and isinstance(self.steps[row], CropBox)):
            low, high = mesh.bounds()
            self.add_step("crop_box", minimum=tuple(low), maximum=tuple(high))
            row = self.step_list.currentRow()
        self._box_step_index = row
        step = self.steps[row]
        bounds = [v for pair in zip(step.minimum, step.maximum) for v in pair]
        self._box_widget = self.plotter.add_box_widget(self._on_box_moved, bounds=bounds, factor=1.0,
                                                       rotation_enabled=False, color="#f0c040",
                                                       interaction_event="end")
        self.plotter.render()

    @property
    def box_widget(self):
        return self._box_widget

    def _on_box_moved(self, box) -> None:
        row = self._box_step_index
        if row is None or not 0 <= row < len(self.steps):
            return
        low, high = np.array(box.bounds).reshape(3, 2).T
        self.set_crop_box(low, high, place_widget=False)

    def set_crop_box(self, minimum, maximum, place_widget: bool = True) -> None:
        """Set the crop box (the box widget's step, or the selected crop_box step) to these corners in mm."""
        row = self._box_step_index if self._box_step_index is not None else self.step_list.currentRow()
        if not (0 <= row < len(self.steps) and isinstance(self.steps[row], CropBox)):
            row = self.steps.index(self.add_step("crop_box", minimum=tuple(minimum), maximum=tuple(maximum)))
        self.steps[row] = replace(self.steps[row], minimum=tuple(float(v) for v in minimum),
                                  maximum=tuple(float(v) for v in maximum))
        self.step_list.item(row).setText(f"{row + 1}. {step_summary(self.steps[row])}")
        if self.step_list.currentRow() == row:
            self._on_step_selected(row)  # the editors show the new corners
        else:
            self.step_list.setCurrentRow(row)
        if place_widget and self._box_widget is not None:
            self._box_widget.PlaceWidget([v for pair in zip(minimum, maximum) for v in pair])
            self.plotter.render()

    # -- preview and apply -------------------------------------------------------------------------------------

    def _key(self, mesh, steps) -> tuple:
        return id(mesh), tuple(str(step.to_json()) for step in steps)

    def preview(self, steps=None) -> None:
        """Run `steps` (default: the selected one) on the current scan in a worker and show the result only."""
        steps = list(self.selected_steps() if steps is None else steps)
        mesh = self.document.scan
        if mesh is None or not steps:
            return
        key = self._key(mesh, steps)
        pipeline = Pipeline(tuple(steps))

        def done(result):
            result_mesh, info, measured = result
            self._remember(result_mesh, info)
            if self.document.scan is not mesh:
                return  # the scan changed meanwhile: the preview is stale
            self.preview_mesh, self._preview_key = result_mesh, key
            self._preview_caption = (f"PREVIEW (not applied): {self._describe_steps(steps)} — "
                                     f"{result_mesh.n_faces:,} faces")
            self.changes_view.set_changes(measured)
            self._show(result_mesh, self._preview_caption)
            self._fill_stats()
            self.run_status.setText(f"preview of {self._describe_steps(steps)}: {mesh.n_faces:,} → "
                                    f"{result_mesh.n_faces:,} faces. Apply to keep it.")
            self._update_enabled()
            self.preview_ready.emit()

        self._run(lambda: preview_job(mesh, pipeline), done, f"preview: {self._describe_steps(steps)}")

    def show_change_map(self, index: int) -> None:
        """Draw the preview coloured by step `index`'s change (-1: the plain preview; len(steps): the whole run)."""
        if self.preview_mesh is None or self.mesh_view.closed:
            return
        chosen = self.changes_view.map_values(index)
        if chosen is None:
            self._show(self.preview_mesh, self._preview_caption)
            return
        values, removed, title = chosen
        info = self._cached(self.preview_mesh)
        draw_change_map(self.plotter, info.display if info is not None else display_of(self.preview_mesh), values,
                        removed)
        self.mesh_view.set_caption(f"{self._preview_caption} — change map: {title} (mm; removed in red)")
        self.plotter.render()

    def discard_preview(self) -> None:
        if self.preview_mesh is None:
            return
        self.changes_view.set_changes(None)
        self.preview_mesh, self._preview_key = None, None
        self._show_current()
        self._update_enabled()

    def apply(self, steps=None) -> None:
        """Apply `steps` (default: the selected one) to the current scan as one undoable command.

        Uses the preview when it was computed for the same scan and steps; otherwise runs them in a worker first.
        """
        steps = list(self.selected_steps() if steps is None else steps)
        state = self.document.scan_state
        if state is None or not steps:
            return
        key = self._key(state.mesh, steps)
        text = f"clean: {self._describe_steps(steps)}"
        if self.preview_mesh is not None and self._preview_key == key:
            self._push_cleaned(state, self.preview_mesh, steps, text)
            return
        pipeline = Pipeline(tuple(steps))

        def done(result):
            result_mesh, info = result
            self._remember(result_mesh, info)
            if self.document.scan_state is not state:
                self.run_status.setText("the scan changed while the steps ran; not applied")
                return
            self._push_cleaned(state, result_mesh, steps, text)

        self._run(lambda: cleanup_job(state.mesh, pipeline), done, text)

    def _push_cleaned(self, state: ScanState, mesh, steps, text: str) -> None:
        new = replace(state, mesh=mesh, steps=state.steps + tuple(step.to_json() for step in steps))
        self.changes_view.set_changes(None)
        self.preview_mesh, self._preview_key = None, None
        self.document.undo_stack.push(SetScanState(self.document, new, text))
        self.run_status.setText(f"applied {self._describe_steps(steps)}: {state.mesh.n_faces:,} → {mesh.n_faces:,} "
                                "faces (Edit > Undo to go back)")

    @staticmethod
    def _describe_steps(steps) -> str:
        if len(steps) == 1:
            return steps[0].label.lower()
        return f"{len(steps)} steps"

    # -- saving ------------------------------------------------------------------------------------------------

    def save_to_workspace(self) -> tuple[int, int | None] | None:
        """Store the imported scan (once per import) and, when steps were applied, the cleaned scan.

        Returns (workspace scan id, cleaned scan id or None), or None when nothing was saved.
        """
        state = self.document.scan_state
        if state is None:
            return None
        workspace = self.document.workspace
        if workspace is None and self.main_window is not None:
            if not self.main_window.save_workspace_as_dialog():
                return None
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
        if self.preview_mesh is not None and (state is None or self._preview_key[0] != id(state.mesh)):
            self.preview_mesh, self._preview_key = None, None
            self.changes_view.set_changes(None)
        if state is None:
            self.file_label.setText("no scan")
            self.mesh_view.clear("No scan")
            self._shown_mesh = self._shown_bounds = None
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
            self._next_view = ("reset", self._views.get(state.scan_id))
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
        decimated display copy (more than DISPLAY_FACES faces, no texture); the caption then says so."""
        if self.mesh_view.closed:
            return
        info = self._cached(mesh)
        display = info.display if info is not None else display_of(mesh)
        first = self._shown_mesh is None
        plotter = self.plotter
        plotter.remove_actor("scan", render=False)
        clear_change_map(plotter)
        if display.decimated:
            caption += f" — shown with {display.n_faces:,} of {mesh.n_faces:,} faces"
        poly = scan_polydata(display)
        options = dict(name="scan", reset_camera=False, smooth_shading=False, specular=0.15, render=False)
        if display.texture is not None:
            actor = plotter.add_mesh(poly, texture=smooth_texture(display.texture),
                                     color="white", **options)
        elif display.colors is not None:
            actor = plotter.add_mesh(poly, scalars=np.asarray(display.colors)[:, :3], rgb=True, **options)
        else:
            actor = plotter.add_mesh(poly, color=FACE_COLOUR, **options)
        actor.prop.interpolation = "phong"  # smooth shading with the worker's normals (no VTK normals filter)
        self._shown_mesh = mesh
        self._shown_bounds = display.bounds
        self._shown_faces = display.n_faces
        self.mesh_view.set_caption(caption)
        if first or self._next_view is not None:
            self._reset_camera(None if self._next_view is None else self._next_view[1])
            self._next_view = None
        plotter.render()
        self.scan_shown.emit()

    def _show_points(self, cloud, caption: str) -> None:
        if self.mesh_view.closed:
            return
        self.plotter.remove_actor("scan", render=False)
        self.plotter.add_points(np.array(cloud.vertices), color=FACE_COLOUR, point_size=2.0, name="scan",
                                reset_camera=False, render_points_as_spheres=False, render=False)
        self._shown_mesh = cloud
        self._shown_bounds = cloud.bounds()
        self._shown_faces = 0
        self._camera_for = None
        self.mesh_view.set_caption(caption)
        self._reset_camera()
        self.plotter.render()
        self.scan_shown.emit()

    def _reset_camera(self, view: tuple | None = None) -> None:
        """Look at the shown scan from `view` = (toward the viewer, up), default +z / +y, a little from the side.

        Plain VTK camera calls: pyvista's camera helpers render on every call, and one frame of a 1M-face scan takes
        a second in software OpenGL (the caller renders once)."""
        toward, up = view if view is not None else (np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
        bounds = self._shown_bounds
        centre = np.zeros(3) if bounds is None else 0.5 * np.add(*bounds)
        renderer = self.plotter.renderer
        camera = renderer.GetActiveCamera()
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*(centre + 500.0 * np.asarray(toward, dtype=float)))
        camera.SetViewUp(*up)
        camera.Azimuth(-20.0)
        camera.Elevation(5.0)
        camera.OrthogonalizeViewUp()
        renderer.ResetCamera()
        camera.Zoom(1.1)
        renderer.ResetCameraClippingRange()

    def reset_view(self) -> None:
        state = self.document.scan_state
        self._reset_camera(None if state is None else self._views.get(state.scan_id))
        self.plotter.render()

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
