"""The Fit panel's drawing (a part of gui.panels.fit.FitPanel, kept in its own module): the scan (plain or as the
residual heat map on its shared display mesh), the fit over it with its flipped triangles, the colour bar, the QA
banner, the summary, the per-line table and the residual histogram. The scene itself is drawn by gui.views.fit_scene
(shared with the Review panel)."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QTableWidgetItem

from core.fit_review import RESIDUAL_LIMIT_MM
from core.fitting import FitResult
from gui.views import fit_scene
from gui.views.scan_display import display_of, scan_polydata

HISTOGRAM_BINS = 40
NO_FIT = "no fit yet"


class FitDrawing:
    """Mixed into FitPanel: needs its ``mesh_view``, ``plotter``, ``review``, the Show widgets and the labels."""

    # -- drawing -------------------------------------------------------------------------------------------------

    def _show_scan(self, scan) -> None:
        if self.mesh_view.closed:
            return
        new = scan is not self._scan_shown
        if new:  # the shared display mesh (a decimated copy of a big scan; made by the Annotate panel's worker)
            self._scan_poly = scan_polydata(display_of(scan))
            self._scan_shown = scan
            self._framed = False
        self._draw_scan(render=False)
        if new:  # its face from the front until a fit frames the fitted face (_frame_face)
            self.mesh_view.frame_face(display_of(scan).face, "reset", render=False)
        self.plotter.render()

    def _draw_scan(self, *_args, render: bool = True) -> None:
        """(Re)add the scan actor: plain, or coloured by the residual with a colour bar in mm."""
        if self.mesh_view.closed or self._scan_poly is None:
            return
        if self._scalar_bar:
            fit_scene.remove_scalar_bar(self.plotter)
            self._scalar_bar = False
        heat = self.colour_combo.currentData() == "residual" and self.review is not None \
            and self.review.scan is self._scan_shown
        shown = None
        if heat:
            shown = self.review.shown_residual_mm
            if shown is None:  # a FitReview made elsewhere
                shown = display_of(self.review.scan).vertex_values(self.review.residual_mm)
        fit_scene.draw_scan(self.plotter, self._scan_poly, shown, self.limit_spin.value(),
                            display=display_of(self._scan_shown))
        self._scalar_bar = heat
        self._update_visibility(render=render)

    def _set_fit_points(self, vertices: np.ndarray) -> None:
        vertices = np.asarray(vertices, dtype=np.float64)
        if self._fit_poly is None or self._fit_poly.n_points != len(vertices):
            self._fit_poly = fit_scene.fit_polydata(vertices, self.template.faces)
            fit_scene.draw_fit(self.plotter, self._fit_poly, self.opacity_slider.value() / 100)
            self._update_visibility(render=False)
        else:
            self._fit_poly.points = vertices  # in place: same topology
        self.plotter.remove_actor("fit_outline", render=False)  # (made again from these points when it is shown)

    def _remove_fit_actor(self) -> None:
        if not self.mesh_view.closed:
            self.plotter.remove_actor("folds", render=False)
            self.plotter.remove_actor("fit_outline", render=False)
            self.plotter.remove_actor("fit", render=True)
        self._fit_poly = None

    def _draw_folds(self, vertices: np.ndarray, folds: np.ndarray | None) -> None:
        """The fit's flipped triangles (the QA's folds) in red over the fit, shown with it."""
        fit_scene.draw_folds(self.plotter, vertices, None if folds is None else self.template.faces[folds])
        self._update_visibility(render=False)

    def _update_visibility(self, *_args, render: bool = True) -> None:
        if self.mesh_view.closed:
            return
        actors = self.plotter.actors
        if "scan" in actors:
            actors["scan"].SetVisibility(self.show_scan_check.isChecked())
        if "folds" in actors:
            actors["folds"].SetVisibility(self.show_fit_check.isChecked())
        over_heat_map, show_fit = self._scalar_bar, self.show_fit_check.isChecked()
        if "fit" in actors:  # over the heat map the fit's outline stands for it (fit_scene.draw_fit_outline)
            actors["fit"].SetVisibility(show_fit and not over_heat_map)
            actors["fit"].GetProperty().SetOpacity(self.opacity_slider.value() / 100)
        if over_heat_map and show_fit and self._fit_poly is not None and "fit_outline" not in actors:
            fit_scene.draw_fit_outline(self.plotter, self._fit_poly)
        if "fit_outline" in actors:
            actors["fit_outline"].SetVisibility(show_fit and over_heat_map)
        if render:
            self.plotter.render()

    def _show_review(self) -> None:
        review = self.review
        result, report = review.result, review.result.report
        self._set_fit_points(result.vertices_in_scan_frame())
        self._draw_folds(result.vertices_in_scan_frame(), review.folds)
        measured = review.measured
        p95 = float(np.percentile(measured, 95)) if len(measured) else float("nan")
        if len(measured):  # a colour scale that shows the spread: twice the p95, at least 0.1 mm
            self.limit_spin.blockSignals(True)
            self.limit_spin.setValue(float(np.clip(2 * p95, 0.1, RESIDUAL_LIMIT_MM)))
            self.limit_spin.blockSignals(False)
        self._draw_scan(render=False)
        if not self._framed:
            self._frame_face(result)
        self._draw_histogram(measured, p95)
        self._show_qa(report.get("qa"))
        self.summary_label.setText(review.summary(self.template.n_vertices))
        self.summary_label.setToolTip(f"shape prior: {review.prior.source}" if review.prior is not None else "")
        rows = [(name.replace("_", " "), e["mean_mm"], e["max_mm"]) for name, e in report["line_errors_mm"].items()]
        rows += [("• " + name.replace("_", " "), e, e) for name, e in report["landmark_errors_mm"].items()]
        self.line_table.setRowCount(len(rows))
        for k, (name, mean, worst) in enumerate(rows):
            self.line_table.setItem(k, 0, QTableWidgetItem(name))
            for column, value in ((1, mean), (2, worst)):
                item = QTableWidgetItem(f"{value:.3f}")
                item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                self.line_table.setItem(k, column, item)
        self.verdict_label.setText("not reviewed yet")
        self.mesh_view.set_caption(f"fit of {self._scan_name}")
        self._update_buttons()

    def _show_qa(self, qa: dict | None) -> None:
        """The report's QA verdict as a coloured banner with its reasons (core.fit_quality.verdict)."""
        fit_scene.show_qa(self.qa_label, qa)

    def _frame_face(self, result: FitResult) -> None:
        """Look at the fitted face from the front (the template's +z and +y, in the scan's frame), filling most of
        the view: a raw scan's neck, shoulders and hair cap stay at the edges."""
        self.mesh_view.set_front(*fit_scene.face_front(self.template, result.vertices_in_scan_frame(),
                                                       result.template_to_scan))  # Front / Side / Reset
        self.mesh_view.look("reset")
        self._framed = True

    def _clear_histogram(self, message: str = NO_FIT) -> None:
        """The histogram with nothing to count: an empty 0..colour-max mm axis, no counts on the other, and
        `message` in the middle (not a flat line at 0 on a -0.5..0.5 count axis)."""
        limit = self.limit_spin.value()
        self.histogram_curve.setData([0.0, limit], [0])
        self.histogram_curve.setVisible(False)
        self.p95_line.setVisible(False)
        self.histogram.setTitle(None)
        self.histogram.getAxis("left").setTicks([[], []])  # no counts: no count ticks
        self.histogram.setXRange(0.0, limit, padding=0.02)
        self.histogram.setYRange(0.0, 1.0, padding=0)
        self.histogram_message.setText(message)
        self.histogram_message.setPos(limit / 2, 0.5)
        self.histogram_message.setVisible(True)
        self.histogram_counts = np.zeros(0, dtype=int)

    def _on_limit_changed(self, *_args) -> None:
        if self.histogram_message.isVisible():  # the empty axis follows the colour scale
            self._clear_histogram(self.histogram_message.toPlainText())

    def _draw_histogram(self, measured: np.ndarray, p95: float) -> None:
        """Residual histogram up to three times the p95 (at least the colour scale); larger values in the last bin."""
        if not len(measured):
            self._clear_histogram("no scan vertices on the skin the fit covers")
            return
        self.histogram_message.setVisible(False)
        self.histogram_curve.setVisible(True)
        self.histogram.getAxis("left").setTicks(None)
        self.histogram.enableAutoRange()
        top = max(min(float(measured.max()), max(3 * p95, self.limit_spin.value())), 1e-3)
        counts, edges = np.histogram(np.minimum(measured, top), bins=HISTOGRAM_BINS, range=(0.0, top))
        beyond = int((measured > top).sum())
        self.histogram.setTitle(f"{len(measured):,} scan vertices on the skin the fit covers; {beyond:,} beyond "
                                f"{top:.2f} mm (in the last bin)" if beyond else
                                f"{len(measured):,} scan vertices on the skin the fit covers", color="#cccccc",
                                size="9pt")
        self.histogram_curve.setData(edges, counts)
        self.p95_line.setValue(p95)
        self.p95_line.setVisible(True)
        self.histogram_counts = counts
