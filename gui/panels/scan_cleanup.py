"""The Scan panel's cleanup (a part of gui.panels.scan.ScanPanel, kept in its own module): the step list and its
parameter editors (gui.widgets.parameters), pipeline JSON, the crop box widget, and Preview / Apply.

The step list starts as core.cleanup's default pipeline; steps can be added, removed, reordered, loaded and saved.
*Preview* runs the selected step (or all steps) on the current scan in the cleanup process and shows the result
without changing the Document, with what each step changed (gui.views.cleanup_changes); *Apply* pushes a
gui.commands.SetScanState. The box crop puts pyvista's box widget around the scan; its bounds are the parameters of
a ``crop_box`` step.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
from PySide6.QtWidgets import (
    QComboBox, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout, QLabel, QListWidget, QListWidgetItem, QPushButton,
    QVBoxLayout, QWidget,
)

from core.cleanup import STEP_TYPES, CleanupStep, CropBox, Pipeline, PipelineError, default_pipeline, step_parameters
from core.errors import OmoteError
from gui.commands import SetScanState
from gui.document import ScanState
from gui.panels.scan_jobs import cleanup_job, preview_job
from gui.views.cleanup_changes import CleanupChangesView, draw_change_map
from gui.views.scan_display import display_of
from gui.widgets.parameters import parameter_editor, step_summary

PIPELINE_FILTER = "Cleanup pipelines (*.json)"


class ScanCleanup:
    """Mixed into ScanPanel: needs its ``document``, ``mesh_view`` (a ScanView), ``plotter``, ``run_status``, ``_run``,
    ``_update_enabled``, ``_show``, ``_show_current``, ``_cached``, ``_remember``, ``_fill_stats`` and
    ``_show_error``."""

    # -- construction ------------------------------------------------------------------------------------------

    def _build_cleanup_controls(self, layout) -> None:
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
        self._applied_status = (new, self.run_status.text())

    @staticmethod
    def _describe_steps(steps) -> str:
        if len(steps) == 1:
            return steps[0].label.lower()
        return f"{len(steps)} steps"
