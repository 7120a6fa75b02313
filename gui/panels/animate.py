"""The Animate panel: PCA of the estimated faces, sliders per component, posture sequences, motion mapping, export.

It follows the Document's estimate: every new estimate gives a new :class:`core.animate.AnimationModel` (the PCA of
the neutral and the eight estimated postures). The panel shows

- the variance of each component (bars) and a slider per leading component (in standard deviations), with the face
  updating live; the sliders start at the neutral's coefficients;
- a timeline that plays a posture sequence (e.g. ``neutral, a, i, u, o`` as visemes; ``a`` = wide_open) by smooth
  interpolation in that PC space (core.animate.interpolate);
- motion mapping: with a database subject as the source, its own posture trajectory for the sequence is expressed in
  its posture PCs and replayed on the target through the corresponding PCs (core.animate.MotionMapping);
- export of the sequence as GIF or MP4 (frames rendered one per timer tick, so the UI keeps responding).

What is shown here (slider positions, the sequence, the source) is view state, not an edit of the Document, so it is
not on the undo stack.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pyqtgraph as pg
import pyvista as pv
from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtWidgets import (
    QComboBox, QDoubleSpinBox, QFileDialog, QFormLayout, QGroupBox, QHBoxLayout, QLabel, QLineEdit, QPushButton,
    QSlider, QVBoxLayout, QWidget,
)
from pyvistaqt import QtInteractor

from core.animate import INTERPOLATIONS, AnimationModel, MotionMapping, parse_sequence, sequence_coefficients
from core.errors import OmoteError
from gui.export import AnimationWriter
from gui.panels import Panel, register_panel
from gui.views.expression_grid import FACE_COLOUR, _vtk_faces, vertex_normals
from gui.views.face_props import FaceProps
from gui.views.mesh_view import LazyPlotter, enable_fxaa
from gui.workers import report_error

log = logging.getLogger("omote.gui")

N_SLIDERS = 4
SLIDER_STEPS = 100  # slider units per standard deviation
SLIDER_RANGE = 3.0  # standard deviations either side


class AnimationView(LazyPlotter, QWidget):
    """One QtInteractor showing the animated face; points and normals are updated in place. The plotter is made on
    first use (``plotter``): start-up builds this panel hidden, and an empty view looks the same without it."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self._add_placeholder(layout, "white")
        self.label = None  # the corner text, made with the plotter
        self.mesh: pv.PolyData | None = None
        self._faces: np.ndarray | None = None
        self.template = None
        self.props: FaceProps | None = None  # eyeballs and the mouth interior behind the openings

    def _make_plotter(self) -> QtInteractor:
        plotter = QtInteractor(self, multi_samples=0)
        plotter.ren_win.SetMultiSamples(0)
        enable_fxaa(plotter)
        plotter.set_background("white")
        self.label = plotter.add_text("", position="upper_left", font_size=10, color="black")
        self.props = FaceProps(plotter.renderer)
        return plotter

    def show_shape(self, vertices: np.ndarray, faces: np.ndarray, text: str | None = None) -> None:
        """Show a face; the eyes and mouth props follow it when ``template`` (its core.template.Template) is set."""
        if self._closed:
            return
        vertices = np.asarray(vertices, dtype=np.float64)
        self.plotter  # noqa: B018 - made on first use (with its label and props)
        if self.mesh is None or self._faces is None or not np.array_equal(faces, self._faces) \
                or self.mesh.n_points != len(vertices):
            self.plotter.remove_actor("face", render=False)
            self.mesh = pv.PolyData(vertices.copy(), _vtk_faces(faces))
            self.mesh.point_data["normals"] = vertex_normals(vertices, faces)
            self.mesh.point_data.active_normals_name = "normals"
            actor = self.plotter.add_mesh(self.mesh, color=FACE_COLOUR, name="face", render=False, reset_camera=False)
            actor.prop.interpolation = "gouraud"
            actor.prop.ambient, actor.prop.diffuse, actor.prop.specular = 0.15, 0.8, 0.15
            self._faces = np.asarray(faces)
            self.plotter.view_xy()
            self.plotter.reset_camera()
            self.plotter.camera.zoom(1.2)
        else:
            self.mesh.points = vertices
            self.mesh.point_data["normals"] = vertex_normals(vertices, self._faces)
        self.props.update(vertices, self.template)
        if text is not None:
            self.label.SetText(2, text)
        self.plotter.render()

    def screenshot(self) -> np.ndarray:
        self.plotter.render()
        return self.plotter.screenshot(None, return_img=True)


@register_panel
class AnimatePanel(Panel):
    key = "animate"
    title = "Animate"
    object_name = "animate_panel"

    export_finished = Signal(object)  # the path written, or None when it failed

    def __init__(self, document, main_window=None) -> None:
        super().__init__(document, main_window)
        self.view_widget = AnimationView()
        self.model: AnimationModel | None = None
        self.coefficients: np.ndarray | None = None  # (k,) what is on screen
        self.timeline: np.ndarray | None = None  # (T, k) the sequence's coefficients
        self._faces: np.ndarray | None = None
        self._source_models: dict[str, AnimationModel] = {}
        self._writer: AnimationWriter | None = None
        self._export_frame = 0
        self._updating = False
        self._build_controls()
        self.play_timer = QTimer(self, interval=40)
        self.play_timer.timeout.connect(self._advance)
        self.export_timer = QTimer(self, interval=0)
        self.export_timer.timeout.connect(self._export_step)
        document.estimate_changed.connect(self._on_estimate_changed)
        document.database_changed.connect(self._on_database_changed)
        self._on_database_changed()

    def _build_controls(self) -> None:
        layout = QVBoxLayout(self)
        self.info = QLabel("run an estimate in the Estimate panel", objectName="animate_info", wordWrap=True)
        layout.addWidget(self.info)
        self.variance_plot = pg.PlotWidget(objectName="variance_plot", background="w")
        self.variance_plot.setMinimumHeight(130)
        self.variance_plot.setLabel("left", "variance %")
        self.variance_plot.setLabel("bottom", "component")
        self.variance_plot.setMouseEnabled(False, False)
        self.variance_bars = pg.BarGraphItem(x=[], height=[], width=0.7, brush="#4a7ab5")
        self.variance_plot.addItem(self.variance_bars)
        layout.addWidget(self.variance_plot)

        sliders = QGroupBox("Components (standard deviations)")
        form = QFormLayout(sliders)
        self.sliders: list[QSlider] = []
        self.slider_labels: list[QLabel] = []
        for j in range(N_SLIDERS):
            slider = QSlider(Qt.Orientation.Horizontal, objectName=f"pc_slider_{j + 1}")
            slider.setRange(int(-SLIDER_RANGE * SLIDER_STEPS), int(SLIDER_RANGE * SLIDER_STEPS))
            slider.valueChanged.connect(lambda value, j=j: self._on_slider_moved(j, value))
            label = QLabel(f"PC{j + 1}")
            form.addRow(label, slider)
            self.sliders.append(slider)
            self.slider_labels.append(label)
        self.reset_button = QPushButton("Back to neutral", objectName="reset_sliders")
        self.reset_button.clicked.connect(self.reset_to_neutral)
        form.addRow(self.reset_button)
        layout.addWidget(sliders)

        sequence = QGroupBox("Sequence")
        form = QFormLayout(sequence)
        self.sequence_edit = QLineEdit("neutral, a, i, u, o, neutral", objectName="sequence")
        self.sequence_edit.setToolTip("Postures or visemes (a = wide_open), separated by commas")
        self.step_spin = QDoubleSpinBox(objectName="seconds_per_step", minimum=0.1, maximum=5.0, singleStep=0.1,
                                        value=0.5, suffix=" s")
        self.fps_spin = QDoubleSpinBox(objectName="fps", minimum=5, maximum=60, value=25, decimals=0)
        self.interpolation_combo = QComboBox(objectName="interpolation")
        self.interpolation_combo.addItems(list(INTERPOLATIONS))
        self.source_combo = QComboBox(objectName="motion_source")
        self.source_combo.setToolTip("Replay a database subject's own posture trajectory on this face through "
                                     "corresponding posture PCs")
        form.addRow("Postures", self.sequence_edit)
        form.addRow("Per step", self.step_spin)
        form.addRow("Frames/s", self.fps_spin)
        form.addRow("Interpolation", self.interpolation_combo)
        form.addRow("Motion from", self.source_combo)
        self.mapping_label = QLabel(objectName="mapping_info", wordWrap=True)
        form.addRow(self.mapping_label)
        self.timeline_slider = QSlider(Qt.Orientation.Horizontal, objectName="timeline")
        self.timeline_slider.valueChanged.connect(self._on_timeline_moved)
        form.addRow("Time", self.timeline_slider)
        row = QHBoxLayout()
        self.play_button = QPushButton("Play", objectName="play", checkable=True)
        self.play_button.toggled.connect(self.set_playing)
        self.export_button = QPushButton("Export GIF / MP4…", objectName="export_animation")
        self.export_button.clicked.connect(self.export_dialog)
        row.addWidget(self.play_button)
        row.addWidget(self.export_button)
        form.addRow(row)
        layout.addWidget(sequence)
        layout.addStretch(1)
        self.status = QLabel(objectName="animate_status", wordWrap=True)
        layout.addWidget(self.status)
        for signal in (self.sequence_edit.editingFinished, self.step_spin.valueChanged, self.fps_spin.valueChanged,
                       self.interpolation_combo.currentIndexChanged, self.source_combo.currentIndexChanged):
            signal.connect(self.rebuild_timeline)
        self._set_enabled(False)

    def view(self) -> QWidget:
        return self.view_widget

    def close_views(self) -> None:
        self.play_timer.stop()
        self.export_timer.stop()
        self.view_widget.close_plotter()

    def is_busy(self) -> bool:
        return self.export_timer.isActive()

    def _set_enabled(self, enabled: bool) -> None:
        for widget in (*self.sliders, self.reset_button, self.play_button, self.export_button, self.timeline_slider):
            widget.setEnabled(enabled)

    # -- Document ------------------------------------------------------------------------------------------------

    def _on_database_changed(self) -> None:
        database = self.document.database
        self._source_models.clear()
        self._updating = True
        try:
            self.source_combo.clear()
            self.source_combo.addItem("(this face's own postures)", None)
            if database is not None:
                full = set(database.posture_names)
                for subject in database.subject_ids:
                    if set(database.postures_of(subject)) == full:
                        self.source_combo.addItem(subject, subject)
        finally:
            self._updating = False

    def _on_estimate_changed(self) -> None:
        estimate = self.document.estimate
        self.set_playing(False)
        if estimate is None or self.document.database is None:
            self.model = None
            self._set_enabled(False)
            self.info.setText("run an estimate in the Estimate panel")
            return
        try:
            self.model = AnimationModel.from_estimate(estimate)
        except OmoteError as error:
            self.model = None
            self._set_enabled(False)
            self.info.setText(str(error))
            return
        self._faces = self.document.database.faces
        self.view_widget.template = self.document.database.template
        ratio = self.model.variance_ratio
        self.variance_bars.setOpts(x=np.arange(1, len(ratio) + 1), height=100 * ratio, width=0.7)
        self.variance_plot.setXRange(0.4, len(ratio) + 0.6)
        self.variance_plot.setYRange(0, 100 * float(ratio.max()) * 1.05 if len(ratio) else 1)
        for j, label in enumerate(self.slider_labels):
            if j < self.model.n_components:
                label.setText(f"PC{j + 1} ({100 * ratio[j]:.1f}%)")
                self.sliders[j].setVisible(True)
                label.setVisible(True)
            else:
                self.sliders[j].setVisible(False)
                label.setVisible(False)
        self.info.setText(f"PCA of {len(self.model.postures)} faces (the neutral and the estimated postures): "
                          f"{self.model.n_components} components")
        self._set_enabled(True)
        self.reset_to_neutral()
        self.rebuild_timeline()

    # -- sliders -------------------------------------------------------------------------------------------------

    def reset_to_neutral(self) -> None:
        if self.model is not None:
            self.show_coefficients(self.model.coefficient("neutral"), "neutral")

    def show_coefficients(self, coefficients: np.ndarray, text: str | None = None) -> None:
        """Put the face for `coefficients` (k,) on screen and move the sliders to match."""
        if self.model is None:
            return
        self.coefficients = np.array(coefficients, dtype=np.float64)
        sd = self.model.standard_deviations
        self._updating = True
        try:
            for j, slider in enumerate(self.sliders[: self.model.n_components]):
                slider.setValue(int(round(np.clip(self.coefficients[j] / sd[j], -SLIDER_RANGE, SLIDER_RANGE)
                                          * SLIDER_STEPS)))
        finally:
            self._updating = False
        self.view_widget.show_shape(self.model.instance(self.coefficients), self._faces, text)

    def _on_slider_moved(self, j: int, value: int) -> None:
        if self._updating or self.model is None or self.coefficients is None:
            return
        coefficients = self.coefficients.copy()
        coefficients[j] = value / SLIDER_STEPS * self.model.standard_deviations[j]
        self.coefficients = coefficients
        self.view_widget.show_shape(self.model.instance(coefficients), self._faces,
                                    f"PC{j + 1} = {value / SLIDER_STEPS:+.2f} sd")

    # -- sequence ------------------------------------------------------------------------------------------------

    def _source_model(self, subject: str) -> AnimationModel:
        if subject not in self._source_models:
            self._source_models[subject] = AnimationModel.from_subject(self.document.database, subject)
        return self._source_models[subject]

    def rebuild_timeline(self) -> None:
        if self._updating or self.model is None:
            return
        try:
            sequence = parse_sequence(self.sequence_edit.text())
            fps, step, method = self.fps_spin.value(), self.step_spin.value(), self.interpolation_combo.currentText()
            source = self.source_combo.currentData()
            if source is None:
                _, self.timeline = sequence_coefficients(self.model, sequence, fps, step, method)
                self.mapping_label.setText("")
            else:
                source_model = self._source_model(source)
                mapping = MotionMapping.between(source_model, self.model)
                _, source_trajectory = sequence_coefficients(source_model, sequence, fps, step, method)
                self.timeline = mapping.map_coefficients(source_trajectory)
                pairs = ", ".join(f"{a + 1}→{b + 1} (r={r:.2f})" for (a, b), r in
                                  zip(mapping.pairs[:N_SLIDERS], mapping.correlations[:N_SLIDERS]))
                self.mapping_label.setText(f"{source}'s PCs → this face's PCs: {pairs}")
        except OmoteError as error:
            self.status.setText(str(error))
            self.status.setStyleSheet("color: #c0392b;")
            self.timeline = None
            return
        self.status.setText(f"{len(self.timeline)} frames, {len(self.timeline) / self.fps_spin.value():.1f} s")
        self.status.setStyleSheet("")
        self.play_timer.setInterval(int(round(1000 / self.fps_spin.value())))
        self._updating = True
        self.timeline_slider.setRange(0, len(self.timeline) - 1)
        self.timeline_slider.setValue(0)
        self._updating = False

    def _on_timeline_moved(self, frame: int) -> None:
        if self._updating or self.timeline is None:
            return
        self.show_frame(frame)

    def show_frame(self, frame: int) -> None:
        if self.timeline is None:
            return
        frame = int(np.clip(frame, 0, len(self.timeline) - 1))
        self.show_coefficients(self.timeline[frame], f"frame {frame + 1} / {len(self.timeline)}")
        if self.timeline_slider.value() != frame:
            self._updating = True
            self.timeline_slider.setValue(frame)
            self._updating = False

    def set_playing(self, playing: bool) -> None:
        if playing and self.timeline is not None:
            self.play_timer.start()
        else:
            self.play_timer.stop()
        if self.play_button.isChecked() != (playing and self.timeline is not None):
            self.play_button.blockSignals(True)
            self.play_button.setChecked(playing and self.timeline is not None)
            self.play_button.blockSignals(False)
        self.play_button.setText("Stop" if self.play_timer.isActive() else "Play")

    def _advance(self) -> None:
        if self.timeline is None:
            self.set_playing(False)
            return
        self.show_frame((self.timeline_slider.value() + 1) % len(self.timeline))

    # -- export --------------------------------------------------------------------------------------------------

    def export_dialog(self) -> None:
        path, _ = QFileDialog.getSaveFileName(self, "Export the animation", "animation.gif",
                                              "Animated GIF (*.gif);;MP4 video (*.mp4)")
        if path:
            self.export(path)

    def export(self, path: str | Path) -> None:
        """Render every frame of the timeline (one per timer tick) and write them to `path` (.gif or .mp4)."""
        if self.timeline is None:
            report_error(self, "exporting the animation", OmoteError("there is no sequence to export"))
            self.export_finished.emit(None)
            return
        try:
            self._writer = AnimationWriter(path, self.fps_spin.value())
        except OmoteError as error:
            report_error(self, "exporting the animation", error)
            self.export_finished.emit(None)
            return
        self.set_playing(False)
        self._export_frame = 0
        self.export_button.setEnabled(False)
        self.export_timer.start()

    def _export_step(self) -> None:
        frame = self._export_frame
        if frame < len(self.timeline):
            self.show_frame(frame)
            self._writer.add(self.view_widget.screenshot())
            self._export_frame += 1
            self.status.setText(f"rendering frame {frame + 1} of {len(self.timeline)}")
            return
        self.export_timer.stop()
        self.export_button.setEnabled(True)
        try:
            path = self._writer.write()
        except (OmoteError, OSError) as error:
            report_error(self, "writing the animation", error)
            self.export_finished.emit(None)
            return
        finally:
            self._writer = None
        self.status.setText(f"wrote {path}")
        self.export_finished.emit(path)
