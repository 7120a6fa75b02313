"""ColourBar: one titled colour bar (a Qt widget) beside a view whose faces are coloured through one lookup table.

Drawn by Qt outside the 3D views, so it takes no space in any viewport and its title is as long as it needs to be.
"""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import QRectF, Qt
from PySide6.QtGui import QColor, QLinearGradient, QPainter, QPen
from PySide6.QtWidgets import QLabel, QSizePolicy, QVBoxLayout, QWidget

N_TICKS = 5


class _Gradient(QWidget):
    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.colours = np.zeros((2, 3), dtype=np.uint8)  # (n, 3) low to high
        self.clim = (0.0, 1.0)
        self.setMinimumSize(90, 120)
        self.setSizePolicy(QSizePolicy.Policy.Fixed, QSizePolicy.Policy.Expanding)

    def tick_labels(self) -> list[str]:
        low, high = self.clim
        return [f"{v:.1f}" for v in np.linspace(high, low, N_TICKS)]  # top to bottom

    def paintEvent(self, event) -> None:  # noqa: N802 (Qt)
        painter = QPainter(self)
        painter.setRenderHint(QPainter.RenderHint.Antialiasing)
        metrics = painter.fontMetrics()
        margin = metrics.height() // 2 + 2
        bar = QRectF(6, margin, 24, max(self.height() - 2 * margin, 1))
        gradient = QLinearGradient(0, bar.bottom(), 0, bar.top())
        for k, colour in enumerate(self.colours):
            gradient.setColorAt(k / max(len(self.colours) - 1, 1), QColor(*(int(c) for c in colour[:3])))
        painter.fillRect(bar, gradient)
        painter.setPen(QPen(QColor("#404040")))
        painter.drawRect(bar)
        for k, text in enumerate(self.tick_labels()):
            y = bar.top() + bar.height() * k / (N_TICKS - 1)
            painter.drawLine(int(bar.right()), int(y), int(bar.right()) + 4, int(y))
            painter.drawText(int(bar.right()) + 7, int(y + metrics.ascent() / 2 - 1), text)
        painter.end()


class ColourBar(QWidget):
    """A title above a vertical gradient with tick labels; hidden until ``set_range``."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("colour_bar")
        layout = QVBoxLayout(self)
        layout.setContentsMargins(4, 8, 4, 8)
        self.title = QLabel(objectName="colour_bar_title", wordWrap=True)
        self.title.setAlignment(Qt.AlignmentFlag.AlignHCenter | Qt.AlignmentFlag.AlignBottom)
        self.title.setFixedWidth(110)
        self.gradient = _Gradient(self)
        layout.addWidget(self.title)
        layout.addWidget(self.gradient, 1, Qt.AlignmentFlag.AlignHCenter)
        self.setStyleSheet("background-color: white; color: black;")
        self.setAutoFillBackground(True)

    def set_range(self, colours: np.ndarray, clim: tuple[float, float], title: str) -> None:
        """colours : (n, 3|4) uint8, the lookup table low to high; clim : the values at its ends; title : what
        and in which unit."""
        self.gradient.colours = np.asarray(colours)[:, :3]
        self.gradient.clim = (float(clim[0]), float(clim[1]))
        self.title.setText(title)
        self.gradient.update()

    def tick_labels(self) -> list[str]:
        return self.gradient.tick_labels()
