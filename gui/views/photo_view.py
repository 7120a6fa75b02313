"""PhotoView: a photograph with the face points detected on it (MediaPipe's 478, the ones the fit uses larger),
scaled to the widget with its aspect kept; image files dropped on it are offered through ``photo_dropped``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QColor, QImage, QPainter, QPen
from PySide6.QtWidgets import QSizePolicy, QWidget

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
POINT_COLOUR = QColor("#00e5ff")
USED_COLOUR = QColor("#ffcc00")
BACKGROUND = QColor("#2b2b2b")


def dropped_image(mime) -> str | None:
    """The first local image file of a drag's mime data, or None."""
    if mime is None or not mime.hasUrls():
        return None
    for url in mime.urls():
        path = url.toLocalFile()
        if path and Path(path).suffix.lower() in IMAGE_SUFFIXES:
            return path
    return None


class ImageDropTarget:
    """Mixin for a QWidget (listed before it) that takes image files dropped on it: each one is handed to
    :meth:`take_dropped_image` (with ``setAcceptDrops(True)`` on the widget)."""

    def take_dropped_image(self, path: str) -> None:
        raise NotImplementedError

    def dragEnterEvent(self, event) -> None:  # noqa: N802 - Qt API
        if dropped_image(event.mimeData()) is not None:
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802 - Qt API
        path = dropped_image(event.mimeData())
        if path is not None:
            event.acceptProposedAction()
            self.take_dropped_image(path)


class PhotoView(ImageDropTarget, QWidget):
    """The photograph an estimate was made from, and its detected points (see the module docstring)."""

    photo_dropped = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setAcceptDrops(True)
        self.setMinimumWidth(240)
        self.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Expanding)
        self._image: QImage | None = None
        self._pixels: np.ndarray | None = None
        self._points = np.zeros((0, 2))
        self._used = np.zeros(0, dtype=int)
        self.caption = "Drop a photograph here, or open one in the Estimate panel"

    def set_photo(self, image: np.ndarray | None, points: np.ndarray | None = None, used=None,
                  caption: str = "") -> None:
        """image : (h, w, 3) uint8 RGB, or None for none; points : (n, 2) pixel positions on it; used : indices of
        the points the fit uses (drawn larger)."""
        if image is None:
            self._image, self._pixels = None, None
        else:
            self._pixels = np.ascontiguousarray(np.asarray(image)[..., :3], dtype=np.uint8)
            height, width = self._pixels.shape[:2]
            self._image = QImage(self._pixels.data, width, height, 3 * width, QImage.Format.Format_RGB888)
        self._points = np.zeros((0, 2)) if points is None else np.asarray(points, dtype=float)[:, :2]
        self._used = np.zeros(0, dtype=int) if used is None else np.asarray(used, dtype=int)
        self.caption = caption or self.caption
        self.update()

    @property
    def n_points(self) -> int:
        return len(self._points)

    def image_rect(self) -> QRectF:
        """Where the photograph is drawn in the widget (aspect kept, a caption line below)."""
        if self._image is None:
            return QRectF()
        room = QRectF(self.rect()).adjusted(4, 4, -4, -24)
        scale = min(room.width() / self._image.width(), room.height() / self._image.height())
        width, height = self._image.width() * scale, self._image.height() * scale
        return QRectF(room.x() + (room.width() - width) / 2, room.y() + (room.height() - height) / 2, width, height)

    def paintEvent(self, _event) -> None:  # noqa: N802 - Qt API
        painter = QPainter(self)
        painter.fillRect(self.rect(), BACKGROUND)
        painter.setPen(QColor("#dddddd"))
        if self._image is None:
            painter.drawText(self.rect(), Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap, self.caption)
            return
        painter.setRenderHint(QPainter.RenderHint.SmoothPixmapTransform)
        painter.setRenderHint(QPainter.RenderHint.Antialiasing)
        target = self.image_rect()
        painter.drawImage(target, self._image)
        scale = target.width() / self._image.width()
        used = set(self._used.tolist())
        for k, (x, y) in enumerate(self._points):
            centre = QPointF(target.x() + x * scale, target.y() + y * scale)
            big = k in used
            painter.setPen(QPen(USED_COLOUR if big else POINT_COLOUR, 1.2))
            painter.setBrush(USED_COLOUR if big else POINT_COLOUR)
            radius = 2.2 if big else 1.1
            painter.drawEllipse(centre, radius, radius)
        painter.setPen(QColor("#dddddd"))
        caption = painter.fontMetrics().elidedText(self.caption, Qt.TextElideMode.ElideRight, self.width() - 8)
        painter.drawText(QRectF(4, target.bottom() + 2, self.width() - 8, 20), Qt.AlignmentFlag.AlignCenter, caption)

    def take_dropped_image(self, path: str) -> None:
        self.photo_dropped.emit(path)
