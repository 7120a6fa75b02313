"""Monkey test: hundreds of seeded random user actions on a window with a small database loaded (menu actions,
clicks in the 3D views, clicks and hovers in the PC scatter, random values in the panels' spin boxes, combo boxes,
check boxes and sliders, undo/redo, docks shown and hidden, central tabs switched). Fails on any unhandled
exception and on any error dialog that reports an unexpected error (not an OmoteError).

OMOTE_MONKEY_ACTIONS (default 500) and OMOTE_MONKEY_SEED (default 0) change the run.
"""

from __future__ import annotations

import os
import sys
import time
from collections import Counter

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QPointF, Qt
from PySide6.QtTest import QTest
from PySide6.QtWidgets import (QAbstractSlider, QAbstractSpinBox, QCheckBox, QComboBox, QDialog, QDockWidget,
                               QDoubleSpinBox, QFileDialog, QMessageBox, QRadioButton, QScrollBar, QSpinBox)

from gui.workers import active_jobs
from tests.gui.conftest import use_fake_demo_generator

ACTIONS = int(os.environ.get("OMOTE_MONKEY_ACTIONS", "500"))
SEED = int(os.environ.get("OMOTE_MONKEY_SEED", "0"))


@pytest.fixture
def no_modal_dialogs(monkeypatch, database_folder):
    """Every file dialog is cancelled, every message box answers at once, Open Demo opens the small database."""
    monkeypatch.setattr(QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: ("", "")))
    monkeypatch.setattr(QFileDialog, "getOpenFileNames", staticmethod(lambda *a, **k: ([], "")))
    monkeypatch.setattr(QFileDialog, "getSaveFileName", staticmethod(lambda *a, **k: ("", "")))
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", staticmethod(lambda *a, **k: ""))
    for name in ("question", "warning", "information", "critical"):
        monkeypatch.setattr(QMessageBox, name, staticmethod(lambda *a, **k: QMessageBox.StandardButton.Cancel))
    monkeypatch.setattr(QMessageBox, "about", staticmethod(lambda *a, **k: None))
    monkeypatch.setattr(QMessageBox, "aboutQt", staticmethod(lambda *a, **k: None))
    monkeypatch.setattr(QMessageBox, "exec", lambda self: int(QMessageBox.StandardButton.Cancel))
    monkeypatch.setattr(QDialog, "exec", lambda self: int(QDialog.DialogCode.Rejected))
    from PySide6.QtWidgets import QApplication

    monkeypatch.setattr(QApplication, "aboutQt", staticmethod(lambda *a, **k: None))
    use_fake_demo_generator(monkeypatch, database_folder)


def _menu_actions(window):
    found = []

    def walk(menu):
        menu.aboutToShow.emit()  # menus filled on show (recent files)
        for action in menu.actions():
            if action.menu() is not None:
                walk(action.menu())
            elif not action.isSeparator() and action.isEnabled() and action is not window.quit_action:
                found.append(action)

    for action in window.menuBar().actions():
        if action.menu() is not None:
            walk(action.menu())
    return found


def _visible(widgets):
    return [w for w in widgets if w.isVisible() and w.isEnabled()]


def test_monkey(qtbot, no_modal_dialogs, loaded_window, monkeypatch):
    # no_modal_dialogs first: the window binds some slots (About Qt) to the patched functions when it is built
    from pyvistaqt import QtInteractor

    from gui.views.pc_scatter import PCScatter

    window = loaded_window
    rng = np.random.default_rng(SEED)
    errors: list[tuple[str, str]] = []
    unhandled: list[str] = []

    original_show_error = window.show_error

    def show_error(title, message, details=""):
        errors.append((title, message))
        original_show_error(title, message, details)
        for box in window.findChildren(QMessageBox, "error_dialog"):
            box.close()

    monkeypatch.setattr(window, "show_error", show_error)
    previous_hook = sys.excepthook

    def hook(kind, value, trace):
        import traceback

        unhandled.append("".join(traceback.format_exception(kind, value, trace)))
        previous_hook(kind, value, trace)

    monkeypatch.setattr(sys, "excepthook", hook)

    def menu_action():
        actions = _menu_actions(window)
        action = actions[rng.integers(len(actions))]
        log.append(f"menu {action.text()!r}")
        action.trigger()

    def click_3d():
        interactors = _visible(window.findChildren(QtInteractor))
        if not interactors:
            return False
        widget = interactors[rng.integers(len(interactors))]
        x, y = int(rng.integers(0, max(widget.width(), 1))), int(rng.integers(0, max(widget.height(), 1)))
        log.append(f"3d click {x},{y} in {widget.width()}x{widget.height()}")
        if rng.random() < 0.2:  # a short drag: the camera turns, or a control point slides
            QTest.mousePress(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, QPoint(x, y))
            QTest.mouseMove(widget, QPoint(x + int(rng.integers(-30, 30)), y + int(rng.integers(-30, 30))))
            QTest.mouseRelease(widget, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, QPoint(x, y))
        else:
            modifier = Qt.KeyboardModifier.ShiftModifier if rng.random() < 0.2 else Qt.KeyboardModifier.NoModifier
            QTest.mouseClick(widget, Qt.MouseButton.LeftButton, modifier, QPoint(x, y))
        return True

    def scatter():
        scatters = _visible(window.findChildren(PCScatter))
        if not scatters:
            return False
        view = scatters[rng.integers(len(scatters))]
        points = view.scatter.points()
        if rng.random() < 0.5 and len(points):
            point = points[rng.integers(len(points))]
            log.append(f"scatter click {point.data()}")
            view.scatter.sigClicked.emit(view.scatter, [point], None)
        else:
            rect = view.plot.sceneBoundingRect()
            position = QPointF(rect.left() + rng.random() * rect.width(), rect.top() + rng.random() * rect.height())
            if len(points) and rng.random() < 0.5:
                position = view.view_box.mapViewToScene(points[rng.integers(len(points))].pos())
            log.append(f"scatter hover {position.x():.0f},{position.y():.0f}")
            view.plot.scene().sigMouseMoved.emit(position)
        return True

    def set_value():
        kinds = [QAbstractSpinBox, QComboBox, QCheckBox, QRadioButton, QAbstractSlider]
        widgets = [w for kind in kinds for w in _visible(window.findChildren(kind)) if not isinstance(w, QScrollBar)]
        if not widgets:
            return False
        widget = widgets[rng.integers(len(widgets))]
        name = f"{type(widget).__name__} {widget.objectName() or widget.toolTip()[:30]!r}"
        if isinstance(widget, QDoubleSpinBox):
            value = float(rng.uniform(widget.minimum(), widget.maximum()))
            log.append(f"{name} = {value}")
            widget.setValue(value)
            widget.editingFinished.emit()
        elif isinstance(widget, QSpinBox):
            value = int(rng.integers(widget.minimum(), widget.maximum() + 1))
            log.append(f"{name} = {value}")
            widget.setValue(value)
            widget.editingFinished.emit()
        elif isinstance(widget, QComboBox):
            if widget.count() == 0:
                return False
            index = int(rng.integers(widget.count()))
            log.append(f"{name} = {widget.itemText(index)!r}")
            widget.setCurrentIndex(index)
        elif isinstance(widget, (QCheckBox, QRadioButton)):
            log.append(f"{name} click {widget.text()!r}")
            widget.click()
        elif isinstance(widget, QAbstractSlider):
            value = int(rng.integers(widget.minimum(), widget.maximum() + 1))
            log.append(f"{name} = {value}")
            widget.setValue(value)
            widget.sliderReleased.emit()
        else:
            return False
        return True

    def undo_redo():
        action = window.undo_action if rng.random() < 0.6 else window.redo_action
        log.append(action.text())
        action.trigger()

    def dock():
        docks = window.findChildren(QDockWidget)
        chosen = docks[rng.integers(len(docks))]
        log.append(f"dock {chosen.windowTitle()} visible={not chosen.isVisible()}")
        chosen.setVisible(not chosen.isVisible())

    def tab():
        index = int(rng.integers(window.tabs.count()))
        log.append(f"tab {window.tabs.tabText(index)}")
        window.tabs.setCurrentIndex(index)

    kinds = {"menu": (menu_action, 1), "3d click": (click_3d, 3), "scatter": (scatter, 3), "value": (set_value, 4),
             "undo/redo": (undo_redo, 2), "dock": (dock, 1), "tab": (tab, 1)}
    names = list(kinds)
    weights = np.array([kinds[n][1] for n in names], dtype=float)
    counts: Counter = Counter()
    log: list[str] = []
    started = time.perf_counter()
    while sum(counts.values()) < ACTIONS:
        kind = names[rng.choice(len(names), p=weights / weights.sum())]
        if kinds[kind][0]() is False:
            continue
        counts[kind] += 1
        qtbot.wait(int(rng.integers(0, 21)))
        unexpected = [e for e in errors if "Unexpected error" in e[1] or "This is a bug" in e[1]]
        assert not unexpected, f"unexpected error after {log[-5:]}: {unexpected[0]}"
        assert not unhandled, f"unhandled exception after {log[-5:]}:\n{unhandled[0]}"
    qtbot.waitUntil(lambda: not active_jobs(), timeout=60_000)
    elapsed = time.perf_counter() - started
    print(f"\nmonkey: {sum(counts.values())} actions in {elapsed:.1f} s (seed {SEED}): "
          + ", ".join(f"{k} {counts[k]}" for k in names)
          + f"; error dialogs (OmoteError): {len(errors)}")
    unexpected = [e for e in errors if "Unexpected error" in e[1] or "This is a bug" in e[1]]
    assert not unexpected and not unhandled, (unexpected, unhandled)
    assert sum(counts.values()) >= ACTIONS
    window.close()
    qtbot.waitUntil(lambda: not active_jobs(), timeout=20_000)
    for interactor in window.findChildren(QtInteractor):
        assert interactor._closed, "a plotter was left open"
