"""PCScatter: the PC-space scatter plot of a face database (pyqtgraph).

One ScatterPlotItem holds every point (per-point brushes), so hover and click stay fast with thousands of points.
On top of it: a legend of the colour categories; arrows from each selected subject's neutral to its other postures
(the paper's figure 1); the current input face (a star) and its neighbours (rings sized by weight).

The view knows nothing of the Document: the Database panel feeds it arrays and listens to its signals:

    point_hovered(int)      index into the points given to set_points, or -1 when the cursor leaves every point
    point_clicked(int, object)   index, and the Qt keyboard modifiers of the click
    region_selected(object) (n,) int indices inside a box or lasso drawn in a selection mode
"""

from __future__ import annotations

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QPointF, Qt, Signal
from PySide6.QtGui import QColor, QPainterPath, QPen
from PySide6.QtWidgets import QGraphicsPathItem, QVBoxLayout, QWidget

MODES = ("pan", "box", "lasso")

# A qualitative palette (Okabe-Ito then Tableau), readable on the dark plot background.
PALETTE = ("#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00", "#CC79A7", "#bbbbbb", "#8dd3c7",
           "#fb8072", "#80b1d3", "#fdb462", "#b3de69", "#fccde5", "#bc80bd", "#ccebc5")


def category_colours(categories) -> dict[str, QColor]:
    return {c: QColor(PALETTE[i % len(PALETTE)]) for i, c in enumerate(categories)}


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(n,) bool: which of `points` (n, 2) lie inside `polygon` (k, 2) (even-odd rule, vectorised ray casting)."""
    points = np.asarray(points, dtype=float)
    polygon = np.asarray(polygon, dtype=float)
    if len(polygon) < 3 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    x, y = points[:, 0][:, None], points[:, 1][:, None]
    x1, y1 = polygon[:, 0][None, :], polygon[:, 1][None, :]
    x2, y2 = np.roll(polygon[:, 0], -1)[None, :], np.roll(polygon[:, 1], -1)[None, :]
    crosses = (y1 > y) != (y2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    return (crosses & (x < x_at)).sum(axis=1) % 2 == 1


class _SelectingViewBox(pg.ViewBox):
    """A ViewBox that, in box or lasso mode, turns a left-button drag into a selection polygon."""

    def __init__(self, scatter: "PCScatter") -> None:
        super().__init__()
        self._scatter = scatter
        self.mode = "pan"
        self._path: list[QPointF] = []
        self._outline = QGraphicsPathItem()
        self._outline.setPen(pg.mkPen("#ffffff", width=1, style=Qt.PenStyle.DashLine, cosmetic=True))
        self._outline.setZValue(1000)
        self.addItem(self._outline, ignoreBounds=True)
        self._outline.hide()

    def mouseDragEvent(self, event, axis=None) -> None:  # noqa: N802 - pyqtgraph API
        if self.mode == "pan" or event.button() != Qt.MouseButton.LeftButton:
            super().mouseDragEvent(event, axis)
            return
        event.accept()
        position = self.mapSceneToView(event.scenePos())
        if event.isStart():
            self._path = [self.mapSceneToView(event.buttonDownScenePos()), position]
        else:
            self._path.append(position)
        polygon = self.polygon()
        outline = QPainterPath()
        if len(polygon):
            outline.moveTo(*polygon[0])
            for px, py in polygon[1:]:
                outline.lineTo(px, py)
            outline.closeSubpath()
        self._outline.setPath(outline)
        self._outline.show()
        if event.isFinish():
            self._outline.hide()
            self._scatter._finish_region(polygon)
            self._path = []

    def polygon(self) -> np.ndarray:
        if not self._path:
            return np.zeros((0, 2))
        if self.mode == "box":
            a, b = self._path[0], self._path[-1]
            return np.array([[a.x(), a.y()], [b.x(), a.y()], [b.x(), b.y()], [a.x(), b.y()]])
        return np.array([[p.x(), p.y()] for p in self._path])


AXIS_WIDTH = 84  # px: the left axis's tick labels (down to "-110000") and its title
AXIS_HEIGHT = 44  # px: the bottom axis's tick labels and its title


def fix_axis_sizes(plot: pg.PlotItem, left_width: int, bottom_height: int) -> None:
    """Give a plot's left and bottom axes fixed sizes. An axis sized to its tick labels resizes the plot at the
    first paint after new data, and that paint changes the view again: two or three repaints of the whole window
    for one change of data (each ~20 ms under software OpenGL, back to back)."""
    plot.getAxis("left").setWidth(left_width)
    plot.getAxis("bottom").setHeight(bottom_height)


class PCScatter(QWidget):
    """Scatter plot of shapes in two principal components, with legend, arrows and highlights."""

    point_hovered = Signal(int)
    point_clicked = Signal(int, object)
    region_selected = Signal(object)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.view_box = _SelectingViewBox(self)
        self.plot_widget = pg.PlotWidget(viewBox=self.view_box, background="#1e1e1e")
        self.plot_widget.setObjectName("pc_scatter_plot")
        layout.addWidget(self.plot_widget)
        self.plot = self.plot_widget.getPlotItem()
        self.plot.showGrid(x=True, y=True, alpha=0.15)
        self.plot.setMenuEnabled(False)
        fix_axis_sizes(self.plot, AXIS_WIDTH, AXIS_HEIGHT)
        self.scatter = pg.ScatterPlotItem(size=7, pen=pg.mkPen(None), hoverable=True,
                                          hoverPen=pg.mkPen("#ffffff", width=2), hoverSize=11)
        self.scatter.setZValue(10)
        self.plot.addItem(self.scatter)
        self.arrow_lines: list[pg.PlotCurveItem] = []  # one per colour (posture), segments as pairs
        self.arrow_heads: list[pg.ArrowItem] = []
        self.selected_ring = pg.ScatterPlotItem(size=12, brush=pg.mkBrush(None), pen=pg.mkPen("#ffffff", width=1.5))
        self.selected_ring.setZValue(15)
        self.plot.addItem(self.selected_ring)
        self.neighbour_rings = pg.ScatterPlotItem(brush=pg.mkBrush(None), pen=pg.mkPen("#ff4fa3", width=2.5))
        self.neighbour_rings.setZValue(30)
        self.plot.addItem(self.neighbour_rings)
        self.input_marker = pg.ScatterPlotItem(symbol="star", size=22, brush=pg.mkBrush("#ff4fa3"),
                                               pen=pg.mkPen("#ffffff", width=1.5))
        self.input_marker.setZValue(40)
        self.plot.addItem(self.input_marker)
        # the neighbours named in one box in the plot's lower-left corner (labels at the points overlapped each
        # other where neighbours lie close together, and were clipped at the plot's edges)
        self.neighbour_box = pg.TextItem("", color="#ff9fce", anchor=(0, 1), fill=pg.mkBrush(20, 20, 20, 200),
                                         border=pg.mkPen("#ff4fa3"))
        self.neighbour_box.setParentItem(self.plot.getViewBox())
        self.neighbour_box.setZValue(60)
        self.neighbour_box.hide()
        self.plot.getViewBox().sigResized.connect(self._place_neighbour_box)
        self.legend = pg.LegendItem(offset=(-10, 10), labelTextColor="#dddddd", brush=pg.mkBrush(20, 20, 20, 190))
        self.legend.setParentItem(self.plot.getViewBox())
        self.hover_label = pg.TextItem("", color="#ffffff", anchor=(0, 1), fill=pg.mkBrush(0, 0, 0, 170))
        self.hover_label.setZValue(100)
        self.hover_label.hide()
        self.plot.addItem(self.hover_label, ignoreBounds=True)

        self.positions = np.zeros((0, 2))
        self.names: list[str] = []  # hover text of each point
        self.hovered = -1
        self.scatter.sigClicked.connect(self._on_clicked)
        self.plot.scene().sigMouseMoved.connect(self._on_mouse_moved)

    # -- data ----------------------------------------------------------------------------------------------------

    def set_points(self, positions: np.ndarray, names: list[str], categories: list[str],
                   order: list[str] | None = None, title: str = "", axis_labels: tuple[str, str] = ("", ""),
                   category_labels: dict[str, str] | None = None) -> None:
        """positions : (n, 2); names : hover text per point; categories : colour category per point;
        category_labels : the legend's text for a category (default the category itself)."""
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        self.positions = positions
        self.names = list(names)
        order = list(order) if order is not None else list(dict.fromkeys(categories))
        colours = category_colours(order)
        brushes = {c: pg.mkBrush(colours[c]) for c in order}
        self.scatter.setData(pos=positions, data=np.arange(len(positions)),
                             brush=[brushes[c] for c in categories])
        self.legend.clear()
        present = set(categories)
        for category in order:
            if category in present:
                sample = pg.ScatterPlotItem(size=9, brush=brushes[category], pen=pg.mkPen(None))
                self.legend.addItem(sample, (category_labels or {}).get(category, category))
        self.plot.setTitle(title, color="#dddddd", size="10pt")
        self.plot.setLabel("bottom", axis_labels[0])
        self.plot.setLabel("left", axis_labels[1])
        self.hover_label.hide()
        self.hovered = -1

    def set_selected(self, indices: np.ndarray) -> None:
        """Rings around the points of selected subjects."""
        indices = np.asarray(indices, dtype=int)
        self.selected_ring.setData(pos=self.positions[indices] if len(indices) else np.zeros((0, 2)))

    def set_arrows(self, starts: np.ndarray, ends: np.ndarray, colours: list[QColor] | None = None) -> None:
        """Arrows from starts (n, 2) to ends (n, 2) (neutral -> posture)."""
        for item in self.arrow_heads + self.arrow_lines:
            self.plot.removeItem(item)
        self.arrow_heads, self.arrow_lines = [], []
        starts = np.asarray(starts, dtype=float).reshape(-1, 2)
        ends = np.asarray(ends, dtype=float).reshape(-1, 2)
        # the other shapes fade behind a subject's arrows (in a dense cluster the arrows were lost among them)
        self.scatter.setOpacity(1.0 if len(starts) == 0 else 0.3)
        if len(starts) == 0:
            return
        names = [QColor(c).name() for c in colours] if colours is not None else ["#ffffff"] * len(starts)
        for name in dict.fromkeys(names):  # each arrow's shaft in its posture's colour
            chosen = np.array([n == name for n in names])
            pairs = np.empty((2 * int(chosen.sum()), 2))
            pairs[0::2], pairs[1::2] = starts[chosen], ends[chosen]
            # a dark outline under the coloured shaft keeps it readable over points of the same colour
            for pen, z in ((pg.mkPen("#000000", width=4.5), 19), (pg.mkPen(name, width=2.2), 20)):
                line = pg.PlotCurveItem(pairs[:, 0], pairs[:, 1], pen=pen, connect="pairs")
                line.setZValue(z)
                self.plot.addItem(line)
                self.arrow_lines.append(line)
        for k, (start, end) in enumerate(zip(starts[:300], ends[:300])):
            # ArrowItem angles are in screen degrees; the view may be scaled differently in x and y
            scene_start = self.view_box.mapViewToScene(QPointF(*start))
            scene_end = self.view_box.mapViewToScene(QPointF(*end))
            angle = np.degrees(np.arctan2(scene_end.y() - scene_start.y(), scene_end.x() - scene_start.x()))
            colour = colours[k] if colours is not None else QColor("#ffffff")
            head = pg.ArrowItem(pos=tuple(end), angle=180 + angle, headLen=18, tipAngle=34,
                                pen=pg.mkPen("#000000", width=1), brush=pg.mkBrush(colour))
            head.setZValue(25)
            self.plot.addItem(head)
            self.arrow_heads.append(head)

    def set_highlights(self, input_position: np.ndarray | None, neighbour_positions: np.ndarray | None = None,
                       weights: np.ndarray | None = None, labels: list[str] | None = None) -> None:
        """The current input face (a star) and its neighbours (rings sized by weight)."""
        self.neighbour_box.hide()
        if input_position is None:
            self.input_marker.setData(pos=np.zeros((0, 2)))
        else:
            self.input_marker.setData(pos=np.asarray(input_position, dtype=float).reshape(1, 2))
        if neighbour_positions is None or len(neighbour_positions) == 0:
            self.neighbour_rings.setData(pos=np.zeros((0, 2)))
            return
        weights = np.ones(len(neighbour_positions)) if weights is None else np.asarray(weights, dtype=float)
        sizes = 10 + 40 * weights / max(float(weights.max()), 1e-12)
        self.neighbour_rings.setData(pos=np.asarray(neighbour_positions, dtype=float), size=sizes)
        if labels:
            self.neighbour_box.setText("neighbours (weight)\n" + "\n".join(labels))
            self.neighbour_box.show()
            self._place_neighbour_box()

    def _place_neighbour_box(self, *_args) -> None:
        """Keep the neighbour box in the lower-left corner of the plot area, inside it."""
        self.neighbour_box.setPos(8, self.plot.getViewBox().height() - 8)

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        self.view_box.mode = mode
        self.view_box.setMouseEnabled(True, True)

    def auto_range(self) -> None:
        self.plot.autoRange(padding=0.06)

    # -- interaction ---------------------------------------------------------------------------------------------

    def index_at_scene(self, scene_pos: QPointF) -> int:
        """The point under a scene position nearest to it on screen (in a dense cluster many are under the cursor;
        the topmost is not the one the cursor is on), or -1."""
        if len(self.positions) == 0:
            return -1
        points = self.scatter.pointsAt(self.view_box.mapSceneToView(scene_pos))
        if len(points) == 0:
            return -1
        indices = np.array([int(p.data()) for p in points])
        on_screen = [self.view_box.mapViewToScene(QPointF(*self.positions[k])) for k in indices]
        distances = [np.hypot(q.x() - scene_pos.x(), q.y() - scene_pos.y()) for q in on_screen]
        return int(indices[int(np.argmin(distances))])

    def _on_mouse_moved(self, scene_pos: QPointF) -> None:
        self.hover_at_scene(scene_pos)

    def hover_at_scene(self, scene_pos: QPointF) -> int:
        index = self.index_at_scene(scene_pos)
        if index != self.hovered:
            self.hovered = index
            if index < 0:
                self.hover_label.hide()
                self.plot_widget.setToolTip("")
            else:
                self.hover_label.setText(self.names[index])
                self.hover_label.setPos(*self.positions[index])
                self.hover_label.show()
                self.plot_widget.setToolTip(self.names[index])
            self.point_hovered.emit(index)
        return index

    def _on_clicked(self, item, points, event) -> None:
        if len(points) == 0:
            return
        index = self.index_at_scene(event.scenePos()) if event is not None else -1  # the nearest to the cursor
        modifiers = event.modifiers() if event is not None else Qt.KeyboardModifier.NoModifier
        self.point_clicked.emit(index if index >= 0 else int(points[0].data()), modifiers)

    def click_index(self, index: int, modifiers=Qt.KeyboardModifier.NoModifier) -> None:
        """Act as if point `index` was clicked (keyboard navigation, scripts)."""
        self.point_clicked.emit(int(index), modifiers)

    def _finish_region(self, polygon: np.ndarray) -> None:
        inside = np.flatnonzero(points_in_polygon(self.positions, polygon))
        self.region_selected.emit(inside)

    def select_polygon(self, polygon: np.ndarray) -> np.ndarray:
        """Select the points inside a polygon given in data coordinates (as a lasso would)."""
        inside = np.flatnonzero(points_in_polygon(self.positions, polygon))
        self.region_selected.emit(inside)
        return inside
