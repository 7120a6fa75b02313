"""Editors for the typed parameters of a cleanup step (core.cleanup.ParameterInfo): one widget per parameter,
generated from the step dataclass's field types and metadata (label, unit, range, choices), and the one-line summary
of a step for the step list.

    parameter_editor(info, value)   -> (widget, value getter, change signal)
    VectorEditor                    three spin boxes (x, y, z in mm), optionally unset (``Vector3 | None``)
    step_summary(step)              the label and the parameters that differ from their defaults
"""

from __future__ import annotations

import types
import typing

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QCheckBox, QComboBox, QDoubleSpinBox, QHBoxLayout, QSpinBox, QWidget

from core.cleanup import CleanupStep, CropBox, step_parameters


def _optional(hint) -> tuple[bool, object]:
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in typing.get_args(hint):
        return True, next(a for a in typing.get_args(hint) if a is not type(None))
    return False, hint


class VectorEditor(QWidget):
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
    widget = VectorEditor(value, optional, info.unit)  # Vector3 or Vector3 | None
    return widget, widget.value, widget.edited


def step_summary(step: CleanupStep) -> str:
    """One line for the step list: the label and the parameters that differ from their defaults."""
    changed = [f"{info.name}={getattr(step, info.name)}" for info in step_parameters(type(step))
               if getattr(step, info.name) != info.default and not isinstance(getattr(step, info.name), tuple)]
    if isinstance(step, CropBox):
        low, high = np.array(step.minimum), np.array(step.maximum)
        changed = [f"{' x '.join(f'{v:.0f}' for v in high - low)} mm box"]
    return step.label + (f"  ({', '.join(changed)})" if changed else "")


