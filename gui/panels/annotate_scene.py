"""The Annotate panel's 3D scene (a part of gui.panels.annotate.AnnotatePanel, kept in its own module): picking on
the scan and the mouse (click to place, Shift+click to insert, drag a control point over the surface), and drawing
the annotation (each line's surface curve and control points, the landmarks, the template guide) and the checklist.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv
from PySide6.QtCore import QEvent, Qt
from PySide6.QtGui import QBrush, QColor, QIcon, QPainter, QPixmap

from core.alignment import closest_points_on_triangles
from core.annotation import SurfacePoint, cached_surface, curve, surface_of
from core.template import PRIMARY_LANDMARKS

CLICK_PIXELS = 4
GRAB_PIXELS = 10
# the checklist's status text, dark enough to read on the list's white (contrast >= 4.5:1, WCAG AA)
STATUS_COLOURS = {"missing": "#666666", "partial": "#a14f00", "complete": "#1d7a35"}
LINE_COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#46f0f0", "#f032e6", "#bcf60c",
                "#fabebe", "#008080", "#ffe119", "#e6beff")
LANDMARK_COLOUR = "#ffffff"
PRIMARY_MARK = "★ "  # the checklist's mark of the five landmarks Propose needs (core.template.PRIMARY_LANDMARKS)


def checklist_label(name: str, is_line: bool) -> str:
    """An item's text in the Annotate checklist: lines by name, landmarks after a bullet, the five that Propose needs
    after a star."""
    mark = "" if is_line else (PRIMARY_MARK if name in PRIMARY_LANDMARKS else "• ")
    return mark + name.replace("_", " ")


def colour_swatch(colour: str, size: int = 12) -> QIcon:
    """A filled square of `colour` with a dark outline: a line's colour in the 3D view, beside its name in the
    checklist (the colour as the text's own was unreadable on white for the pale ones)."""
    pixmap = QPixmap(size, size)
    pixmap.fill(QColor(colour))
    painter = QPainter(pixmap)
    painter.setPen(QColor("#333333"))
    painter.drawRect(0, 0, size - 1, size - 1)
    painter.end()
    return QIcon(pixmap)


class AnnotateScene:
    """Mixed into AnnotatePanel: needs its ``document``, ``template``, ``state``, ``scan``, ``scan_view``,
    ``guide_view``, ``checklist`` and the scene's state (``_picker``, ``_display``, ``_scene_scan``, ...)."""

    # -- picking and the mouse -------------------------------------------------------------------------------------

    def pick_at_display(self, x: float, y: float) -> SurfacePoint | None:
        """The scan surface point under VTK display position (x, y) (pixels, origin bottom-left), or None.

        The VTK cell picker hits what is drawn. When that is a decimated display copy, the view ray through (x, y)
        is intersected with the full-resolution scan around the hit (ScanSurface.along_ray): the point is always on
        the scan itself, where the ray meets it."""
        if not self._ensure_scene() or self._picker is None:
            return None
        renderer = self.scan_view.plotter.renderer
        if not self._picker.Pick(float(x), float(y), 0.0, renderer):
            return None
        face = int(self._picker.GetCellId())
        if face < 0 or face >= self._display.n_faces:
            return None
        position = np.array(self._picker.GetPickPosition(), dtype=np.float64)
        if self._display.decimated:
            near, far = (self._display_to_world(x, y, depth) for depth in (0.0, 1.0))
            return surface_of(self.scan).along_ray(near, far - near, position)
        corners = self.scan.vertices[self.scan.faces[face]]
        _, bary = closest_points_on_triangles(position[None], corners[None, 0], corners[None, 1], corners[None, 2])
        bary = np.clip(bary[0], 0.0, None)
        return SurfacePoint.on(self.scan, face, bary / bary.sum())

    def _display_to_world(self, x: float, y: float, depth: float) -> np.ndarray:
        """The world point at display (x, y) and depth (0: the near clipping plane, 1: the far one)."""
        renderer = self.scan_view.plotter.renderer
        renderer.SetDisplayPoint(float(x), float(y), float(depth))
        renderer.DisplayToWorld()
        point = np.array(renderer.GetWorldPoint(), dtype=np.float64)
        return point[:3] / point[3]

    @property
    def shown_face_count(self) -> int:
        """How many faces the 3D view draws of the scan (fewer than the scan has when a display copy is drawn)."""
        return 0 if self._scene_scan is None or self._display is None else self._display.n_faces

    def display_position(self, world) -> tuple[float, float]:
        """VTK display coordinates (origin bottom-left) of a world point."""
        renderer = self.scan_view.plotter.renderer
        renderer.SetWorldPoint(*[float(v) for v in world], 1.0)
        renderer.WorldToDisplay()
        x, y, _ = renderer.GetDisplayPoint()
        return x, y

    def _grab(self, x: float, y: float) -> int | None:
        """The control point of the current line under display (x, y), within GRAB_PIXELS."""
        annotation, name = self.state.annotation, self.state.current
        if annotation is None or not self._is_line(name):
            return None
        best, best_distance = None, GRAB_PIXELS
        for k, point in enumerate(annotation.line(name).control_points):
            px, py = self.display_position(point.position)
            distance = float(np.hypot(px - x, py - y))
            if distance <= best_distance:
                best, best_distance = k, distance
        return best

    def click(self, x: float, y: float, insert: bool = False) -> bool:
        """A click at display (x, y): select the control point there, else place a new point. True if it did."""
        grabbed = self._grab(x, y)
        if grabbed is not None:
            self.state.selected_point = grabbed
            self._redraw(self.state.current)
            return True
        point = self.pick_at_display(x, y)
        if point is None:
            return False
        self.place(point, insert)
        return True

    def begin_drag(self, x: float, y: float) -> bool:
        index = self._grab(x, y)
        if index is None:
            return False
        self._drag = {"name": self.state.current, "index": index, "start": self.state.annotation, "moved": False}
        self.state.selected_point = index
        return True

    def drag_to(self, x: float, y: float) -> None:
        if self._drag is None:
            return
        point = self.pick_at_display(x, y)
        if point is None:
            return
        name, index = self._drag["name"], self._drag["index"]
        self._drag["moved"] = True
        # a live preview, not an edit: the command is pushed once, at release
        self.document.set_annotation(self.state.annotation.move_point(name, index, point), name)

    def end_drag(self) -> None:
        drag, self._drag = self._drag, None
        if drag is None or not drag["moved"]:
            return
        after = self.document.annotation
        self.document.annotation = drag["start"]  # silently: so the command records the state before the drag
        self.push(after, f"move point {drag['index']} of {drag['name']}", drag["name"], drag["index"])
        if self.document.annotation is not after:  # nothing changed after all
            self.document.set_annotation(after, drag["name"])

    def eventFilter(self, watched, event) -> bool:  # noqa: N802 - Qt API
        kind = event.type()
        if watched is self._view:
            if kind == QEvent.Type.Show:
                self._draw_guide()
                self._ensure_scene()
            return False
        if kind not in (QEvent.Type.MouseButtonPress, QEvent.Type.MouseMove, QEvent.Type.MouseButtonRelease):
            return False
        widget = self.scan_view.plotter.interactor
        ratio = widget.devicePixelRatioF()
        position = event.position()
        x = position.x() * ratio
        y = (widget.height() - position.y()) * ratio - 1
        if kind == QEvent.Type.MouseButtonPress and event.button() == Qt.MouseButton.LeftButton:
            self._press = (position.x(), position.y())
            if self.begin_drag(x, y):
                return True  # the camera must not move while a point slides
            return False
        if kind == QEvent.Type.MouseMove and self._drag is not None:
            self.drag_to(x, y)
            return True
        if kind == QEvent.Type.MouseButtonRelease and event.button() == Qt.MouseButton.LeftButton:
            press, self._press = self._press, None
            if self._drag is not None:
                self.end_drag()
                return True
            if press is not None and np.hypot(position.x() - press[0], position.y() - press[1]) < CLICK_PIXELS:
                self.click(x, y, insert=bool(event.modifiers() & Qt.KeyboardModifier.ShiftModifier))
        return False

    # -- drawing -------------------------------------------------------------------------------------------------

    def _on_annotation_changed(self, changed: str) -> None:
        if self.state.annotation is not None and self._drag is None:
            self.autosave()
        self._refresh_checklist()
        if changed and changed in self.template.feature_lines:
            self._redraw(changed)
        else:
            self._redraw_all()

    def _on_current_changed(self, name: str) -> None:
        item = self._items.get(name)
        if item is not None and self.checklist.currentItem() is not item:
            self.checklist.blockSignals(True)
            self.checklist.setCurrentItem(item)
            self.checklist.blockSignals(False)
        self._redraw_all()
        self._draw_guide()

    def _refresh_checklist(self) -> None:
        annotation = self.state.annotation
        for name, item in self._items.items():
            status = "missing" if annotation is None else annotation.status(name)
            count = "" if annotation is None or not self._is_line(name) else str(len(annotation.line(name)))
            confidence = None if annotation is None else annotation.confidence.get(name)
            item.setText(1, status if confidence is None else f"{status}, detected")
            item.setToolTip(1, "" if confidence is None else (
                f"placed by the detection, unreviewed: the fit weighs it {confidence:.2f} as much as a point placed "
                "by hand (its measured accuracy); move or edit it to have it trusted fully"))
            item.setForeground(1, QBrush(QColor(STATUS_COLOURS[status])))
            item.setText(2, count)
        if annotation is None:
            self.ready_label.setText("")
            return
        missing = annotation.missing(self.template)
        self.ready_label.setText("Ready to fit." if not missing else f"{len(missing)} items to do before fitting.")

    def _curve(self, name: str) -> np.ndarray:
        line = self.state.annotation.line(name)
        cached = self._curve_cache.get(name)
        if cached is not None and cached[0] is line:
            return cached[1]
        points = curve(self.scan, line, n_points=max(self.template.feature_lines[name].samples * 2, 8))
        self._curve_cache[name] = (line, points)
        return points

    def _scene_current(self) -> bool:
        """Whether the 3D scene shows the current scan and its curves can be drawn (else the annotation is drawn
        when the view is shown and the closest-point index is ready)."""
        return self.scan is not None and self._scene_scan is self.scan and not self.scan_view.closed \
            and cached_surface(self.scan) is not None

    def _redraw_all(self) -> None:
        if not self._scene_current() or self.state.annotation is None:
            return
        for name in self.template.feature_lines:
            self._redraw(name, render=False)
        self._draw_landmarks()
        self.scan_view.plotter.render()

    def _redraw(self, name: str, render: bool = True) -> None:
        if not self._scene_current() or self.state.annotation is None or name not in self.template.feature_lines:
            return
        plotter = self.scan_view.plotter
        current = name == self.state.current
        for actor in (f"line:{name}", f"points:{name}", "selected"):
            if actor != "selected" or current:
                plotter.remove_actor(actor, render=False)
        line = self.state.annotation.line(name)
        colour = self._colours[name]
        if len(line) >= 2:
            points = self._curve(name)
            if line.closed and len(line) >= 3:
                points = np.concatenate([points, points[:1]])
            plotter.add_mesh(pv.lines_from_points(points), color=colour, line_width=5 if current else 2.5,
                             name=f"line:{name}", pickable=False, reset_camera=False, render_lines_as_tubes=current,
                             render=False)
        if len(line):
            plotter.add_mesh(pv.PolyData(line.positions), color=colour, point_size=13 if current else 7,
                             render_points_as_spheres=True, name=f"points:{name}", pickable=False, reset_camera=False,
                             render=False)
            selected = self.state.selected_point
            if current and selected is not None and selected < len(line):
                plotter.add_mesh(pv.PolyData(line.positions[selected:selected + 1]), color="yellow", point_size=19,
                                 render_points_as_spheres=True, name="selected", pickable=False, reset_camera=False,
                                 render=False)
        if render:
            plotter.render()

    def _draw_landmarks(self) -> None:
        plotter = self.scan_view.plotter
        plotter.remove_actor("landmarks", render=False)
        plotter.remove_actor("landmark:current", render=False)
        landmarks = self.state.annotation.landmarks
        if landmarks:
            plotter.add_mesh(pv.PolyData(np.array([p.position for p in landmarks.values()])), color=LANDMARK_COLOUR,
                             point_size=11, render_points_as_spheres=True, name="landmarks", pickable=False,
                             reset_camera=False, render=False)
        current = landmarks.get(self.state.current)
        if current is not None:
            plotter.add_mesh(pv.PolyData(current.position[None]), color="yellow", point_size=18,
                             render_points_as_spheres=True, name="landmark:current", pickable=False,
                             reset_camera=False, render=False)

    def _draw_guide(self) -> None:
        """The template with the current item, its start in yellow (drawn when the view is on screen)."""
        name = self.state.current
        self.guide_view.set_caption(f"template: {name.replace('_', ' ')}")
        if not self._view.isVisible() or self.guide_view.closed:
            return
        if self.guide_view.points is None:
            self.guide_view.show_mesh(self.template.vertices, self.template.faces, reset_camera=False)
            low, high = self.template.vertices.min(axis=0), self.template.vertices.max(axis=0)
            self.guide_view.set_front((low + high) / 2, (0.0, 0.0, 1.0), (0.0, 1.0, 0.0),
                                      tuple(1.1 * (high - low)[:2]))  # the whole template, any shape of view
            self.guide_view.look("front", render=False)
        plotter = self.guide_view.plotter
        for actor in ("guide:line", "guide:start"):
            plotter.remove_actor(actor, render=False)
        if name in self.template.feature_lines:
            line = self.template.feature_lines[name]
            points = self.template.vertices[line.vertex_array()]
            if line.closed:
                points = np.concatenate([points, points[:1]])
            plotter.add_mesh(pv.lines_from_points(points), color=self._colours[name], line_width=5,
                             name="guide:line", render_lines_as_tubes=True, reset_camera=False, render=False)
            start = points[:1]
        else:
            start = self.template.vertices[[self.template.landmarks[name]]]
        plotter.add_mesh(pv.PolyData(start), color="yellow", point_size=14, render_points_as_spheres=True,
                         name="guide:start", reset_camera=False, render=False)
        plotter.render()
