"""The long-lived child processes Omote starts, one mechanism for all of them (no Qt).

Two parts of Omote keep work out of their own process: :mod:`core.io.vtk` reads VTK formats in a server process
(VTK can abort on a broken file) and the desktop app runs pymeshlab and MediaPipe in a process of its own
(gui/cleanup_process.py: pymeshlab corrupted the heap in a thread of the GUI process). Both need the same life
cycle, which :class:`LazyChild` gives them: started on first use under a lock, started again after it died (killed
from outside, or stopped by Cancel), stopped before the interpreter exits (no orphan, no warning at shutdown).
:func:`fresh_interpreter` starts ``python -m <module>`` with this checkout's ``core`` importable and single-threaded
BLAS (a server that forks must not hold BLAS threads).
"""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Callable, Generic, TypeVar

Handle = TypeVar("Handle")

ROOT = Path(__file__).resolve().parents[1]
"""The folder holding the ``core`` package, put first on a fresh interpreter's PYTHONPATH."""


class LazyChild(Generic[Handle]):
    """A child process (whatever `start` returns as its handle), started on first :meth:`get`.

    start : () -> handle; raises if the child cannot start.
    stop : (handle) -> None; ends the child (kill and reap), never raises.
    alive : (handle) -> bool; whether the child still runs (a dead one is started again by :meth:`get`).
    """

    def __init__(self, start: Callable[[], Handle], stop: Callable[[Handle], None],
                 alive: Callable[[Handle], bool] = lambda handle: True) -> None:
        self.lock = threading.RLock()
        self._start, self._stop, self._alive = start, stop, alive
        self._handle: Handle | None = None
        self._at_exit = False

    @property
    def handle(self) -> Handle | None:
        """The running child's handle, or None (not started, or stopped)."""
        return self._handle

    def get(self) -> Handle:
        """The running child, started now if it is not running (or died)."""
        with self.lock:
            if self._handle is not None and not self._alive(self._handle):
                self.stop()
            if self._handle is None:
                self._handle = self._start()
                if not self._at_exit:
                    atexit.register(self.stop)  # before interpreter teardown, where a half-torn child errs noisily
                    self._at_exit = True
            return self._handle

    def stop(self) -> None:
        """End the child if it runs; the next :meth:`get` starts a new one."""
        with self.lock:
            handle, self._handle = self._handle, None
            if handle is not None:
                self._stop(handle)


def child_environment() -> dict[str, str]:
    """This process's environment with :data:`ROOT` first on PYTHONPATH and single-threaded BLAS / OpenMP."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def fresh_interpreter(module: str, *arguments: str, **popen) -> subprocess.Popen:
    """``python -m <module> <arguments>`` in a fresh interpreter (nothing of this process's Qt or threads), with
    :func:`child_environment`; `popen` goes to :class:`subprocess.Popen` (pipes, pass_fds, ...)."""
    return subprocess.Popen([sys.executable, "-m", module, *arguments], env=child_environment(), **popen)
