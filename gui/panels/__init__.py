"""The panel registry: which workflow panels the main window shows, and how a panel plugs in.

Layout of the main window
-------------------------
Each panel is two things:

- its **controls**: the panel widget itself, shown in a dock widget (title = ``Panel.title``, object name =
  ``Panel.object_name`` so QSettings can restore the dock layout);
- optionally its **view**: a big widget (the PC scatter, the 3x3 expression grid, ...) returned by ``panel.view()``,
  shown as one tab of the central QTabWidget, titled ``Panel.title``. Raising a panel's dock shows its tab.

Docks and tabs are in the workflow's order, :data:`WORKFLOW`. A panel registers itself with the
:func:`register_panel` decorator in its own module ``gui/panels/<key>.py``; :func:`registered_panels` imports the
modules of :data:`WORKFLOW` (every one exists: a missing one is an error)::

    @register_panel
    class EstimatePanel(Panel):
        key = "estimate"
        title = "Estimate"
        object_name = "estimate_panel"

        def __init__(self, document, main_window):
            super().__init__(document, main_window)
            ...

A panel reads the Document and changes it only through commands (gui.commands); long work goes through
gui.workers.run_job. ``close_views()`` is called when the window closes: close every plotter there.
"""

from __future__ import annotations

import importlib
import logging

from PySide6.QtWidgets import QWidget

log = logging.getLogger("omote.gui")

WORKFLOW = ("scan", "annotate", "fit", "review", "database", "estimate", "animate", "evaluate")

_REGISTRY: dict[str, type] = {}


class Panel(QWidget):
    """Base of the workflow panels: the dock's controls, plus an optional central view."""

    key: str = ""
    title: str = ""
    object_name: str = ""

    def __init__(self, document, main_window) -> None:
        super().__init__()
        self.document = document
        self.main_window = main_window
        self.setObjectName(self.object_name or f"{self.key}_panel")

    def view(self) -> QWidget | None:
        """The big widget for the central tab area, or None when the panel has only controls."""
        return None

    def prepare_view(self) -> None:
        """Make what the shown view will need first (a plotter) ahead of its first use; a deferred start-up calls it
        once, in an event-loop turn of its own, after the 3D stack is loaded. Default: nothing."""

    def close_views(self) -> None:
        """Close plotters and other resources; called once when the main window closes."""


def register_panel(cls: type) -> type:
    """Class decorator: make a panel known to the main window. Its `key` must be in WORKFLOW."""
    if cls.key not in WORKFLOW:
        raise ValueError(f"panel key {cls.key!r} is not one of {WORKFLOW}")
    if not cls.title or not cls.object_name:
        raise ValueError(f"panel {cls.__name__} needs a title and an object_name")
    if cls.object_name != f"{cls.key}_panel":  # its dock is "<key>_panel_dock", made before the panel at start-up
        raise ValueError(f"panel {cls.__name__}'s object_name must be {cls.key}_panel")
    _REGISTRY[cls.key] = cls
    return cls


def panel_class(key: str) -> type | None:
    """The panel class of one workflow key (importing only gui.panels.<key>), or None when its module registers
    none."""
    if key not in WORKFLOW:
        raise ValueError(f"panel key {key!r} is not one of {WORKFLOW}")
    if key not in _REGISTRY:
        importlib.import_module(f"{__name__}.{key}")
    return _REGISTRY.get(key)


def registered_panels(discover: bool = True) -> list[type]:
    """Panel classes in workflow order; with `discover`, imports gui.panels.<key> for every key first."""
    if discover:
        for key in WORKFLOW:
            panel_class(key)
    return [_REGISTRY[key] for key in WORKFLOW if key in _REGISTRY]


def is_available(key: str) -> bool:
    """Whether the panel `key` is registered (menus use this to hide or disable items that would lead nowhere)."""
    return key in {cls.key for cls in registered_panels()}
