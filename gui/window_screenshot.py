"""The main window's screenshots (a part of gui.app.MainWindow, kept in its own module): the whole window with
every 3D view painted from its own render, and ``--screenshot``'s wait until nothing loads."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import QPoint, QRect, QTimer
from PySide6.QtGui import QImage, QPainter
from PySide6.QtWidgets import QApplication

from core.errors import OmoteError

log = logging.getLogger("omote.gui")


class ScreenshotActions:
    """Mixed into gui.app.MainWindow: needs ``panels`` and ``is_busy``."""

    # -- screenshots -------------------------------------------------------------------------------------------

    def grab_window(self) -> QImage:
        """The whole window as an image, with every 3D view painted from its own render (OpenGL surfaces do not
        show in QWidget.grab)."""
        from pyvistaqt import QtInteractor

        QApplication.processEvents()
        image = self.grab().toImage()
        painter = QPainter(image)
        ratio = image.devicePixelRatio() or 1.0
        for interactor in self.findChildren(QtInteractor):
            if not interactor.isVisible() or getattr(interactor, "_closed", False):
                continue
            try:
                interactor.render()
                pixels = np.ascontiguousarray(interactor.screenshot(return_img=True))
            except Exception as error:  # noqa: BLE001 - a view that cannot render is left as grabbed
                log.warning("screenshot of a 3D view failed: %s", error)
                continue
            height, width = pixels.shape[:2]
            rendered = QImage(pixels.data, width, height, 3 * width, QImage.Format.Format_RGB888).copy()
            origin = interactor.mapTo(self, QPoint(0, 0))
            target = QRect(origin, interactor.size())
            painter.drawImage(QRect(int(target.x() * ratio), int(target.y() * ratio),
                                    int(target.width() * ratio), int(target.height() * ratio)), rendered)
        painter.end()
        return image

    def save_screenshot(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.grab_window().save(str(path), "PNG"):
            raise OmoteError(f"{path}: could not write the screenshot")
        return path

    def screenshot_when_ready(self, path: str | Path, on_done, timeout: float = 180.0) -> None:
        """Wait until nothing loads or computes (and stays so for 0.3 s), then save the window and call on_done."""
        started = time.monotonic()
        calm = {"polls": 0}
        timer = QTimer(self, interval=100)

        def poll():
            calm["polls"] = 0 if self.is_busy() else calm["polls"] + 1
            timed_out = time.monotonic() - started > timeout
            if calm["polls"] >= 3 or timed_out:
                timer.stop()
                if timed_out:
                    log.warning("screenshot: still busy after %.0f s; saving anyway", timeout)
                for panel in self.panels.values():
                    getattr(panel, "prepare_screenshot", lambda: None)()
                QApplication.processEvents()
                try:
                    saved = self.save_screenshot(path)
                    print(f"wrote {saved}")
                    on_done(True)
                except OmoteError as error:
                    print(f"omote: error: {error}", file=sys.stderr)
                    on_done(False)

        timer.timeout.connect(poll)
        timer.start()
