"""The `omote` console entry point: the command line, plus the desktop app when asked for.

Importing this module does not import Qt; the app is imported only when the arguments ask for it.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence

DESKTOP_PACKAGES = ("PySide6", "pyvistaqt", "pyqtgraph", "superqt")  # what the app needs beyond core's packages


def check_desktop_packages() -> None:
    """Raise UsageError when a third-party package the desktop app needs is not installed, or Qt cannot load."""
    from core.cli import UsageError

    missing = [name for name in DESKTOP_PACKAGES if importlib.util.find_spec(name) is None]
    if missing:
        raise UsageError(f"the desktop app cannot start: No module named {missing[0]!r}")
    try:
        import PySide6.QtWidgets  # noqa: F401 - installed, but its native libraries may not load (libGL, libEGL)
    except ImportError as error:
        raise UsageError(f"the desktop app cannot start: {error}") from None


def _open_desktop(args) -> int:
    check_desktop_packages()
    from gui.app import run_app

    return run_app(args)


def main(argv: Sequence[str] | None = None) -> int:
    from core.cli import main as cli_main

    return cli_main(argv, desktop=_open_desktop)


if __name__ == "__main__":
    sys.exit(main())
