"""Run core computations off the UI thread, with progress, a live preview, Cancel, and errors shown in a dialog.

A core computation is a generator that yields :class:`core.progress.Progress` and returns its result (or a plain
function returning a value). :func:`run_job` calls ``job_factory()`` *in a worker thread* (so opening files and the
work before the first yield are off the UI thread too), iterates the generator there, and delivers every signal on
the UI thread::

    job = run_job(self, lambda: build_model(shape_set, rows, k), on_result=self._on_model_built,
                  description="building the PCA model")

- progress goes to the main window's status bar (:class:`JobProgress`: a progress bar, the message, Cancel);
- Cancel sets a flag; the worker stops iterating at the next yield and closes the generator (``generator.close()``,
  which runs its ``finally`` blocks); ``on_result`` is then not called;
- an exception in the worker reaches ``on_error(exception)`` when given, else a dialog: an ``OmoteError`` shows its
  message; anything else is logged with its traceback and shown as an unexpected error. The app keeps running;
- workers never touch VTK, plotters or widgets: they hand back arrays and dataclasses.

The main window owns a :class:`JobProgress`; :func:`run_job` finds it through ``parent.window().progress`` or,
failing that, the one registered with :func:`set_default_progress`.
"""

from __future__ import annotations

import gc
import inspect
import logging
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import shiboken6
from PySide6.QtCore import QObject, QRunnable, QThreadPool, QTimer, Signal, Slot
from PySide6.QtWidgets import QApplication, QHBoxLayout, QLabel, QMessageBox, QProgressBar, QPushButton, QWidget

from core.errors import Cancelled, OmoteError
from core.progress import Progress

log = logging.getLogger("omote.gui")

_POOL: QThreadPool | None = None
_ACTIVE: set["Job"] = set()
_DEFAULT_PROGRESS: "JobProgress | None" = None
PROGRESS_INTERVAL = 0.05  # seconds between progress signals (previews are sent at most this often too)


def thread_pool() -> QThreadPool:
    global _POOL
    if _POOL is None:
        collect_garbage_on_the_ui_thread()
        _POOL = QThreadPool()
        _POOL.setMaxThreadCount(2)
    return _POOL


class UiThreadGarbageCollector(QObject):
    """Python's cyclic garbage collector, run on the UI thread only.

    With automatic collection a collection starts in whatever thread happens to allocate. When it frees a Qt object
    caught in a reference cycle (a closed window's menus and actions, say) on a worker thread, PySide hands the
    deletion to the UI thread while the worker holds a Qt lock of that object and waits for the GIL, which the UI
    thread holds while it waits for that lock: a deadlock (seen in the GUI tests with PySide6 6.11: the worker in
    ``gc_collect_main`` -> ``QObject::~QObject`` -> ``GilState::acquire``, the UI thread in
    ``runDeletionInMainThread`` -> ``QBasicMutex::lockInternal``). So automatic collection is switched off and a
    timer on the UI thread runs the same generational collection, at the same thresholds.
    """

    def __init__(self, parent: QObject, interval_ms: int = 300) -> None:
        super().__init__(parent)
        self.thresholds = gc.get_threshold()
        self.collections = 0
        gc.disable()
        self.timer = QTimer(self, interval=interval_ms)
        self.timer.timeout.connect(self.check)
        self.timer.start()

    @staticmethod
    def freeze_long_lived() -> None:
        """Take every object alive now out of the collections (gc.freeze): the modules, classes and widgets of
        start-up live as long as the app. A full collection then traverses only what came after; with them it took
        ~100 ms on the UI thread (the 3D and plot stack's millions of objects)."""
        gc.freeze()

    def check(self) -> None:
        counts = gc.get_count()
        if counts[0] <= self.thresholds[0]:
            return
        generation = 2 if counts[2] > self.thresholds[2] else 1 if counts[1] > self.thresholds[1] else 0
        gc.collect(generation)
        self.collections += 1


_COLLECTOR: UiThreadGarbageCollector | None = None


def collect_garbage_on_the_ui_thread() -> UiThreadGarbageCollector | None:
    """Install the :class:`UiThreadGarbageCollector` once (call on the UI thread, with a QApplication); the thread
    pool does before its first worker starts. Returns it (None without a QApplication)."""
    global _COLLECTOR
    app = QApplication.instance()
    if _COLLECTOR is None and app is not None:
        _COLLECTOR = UiThreadGarbageCollector(app)
    return _COLLECTOR


def active_jobs() -> tuple["Job", ...]:
    """The jobs that have started and not yet finished (tests wait for this to be empty before they delete a
    panel). A job is finished when its outcome has reached the UI thread *and* its worker thread has let go of it:
    the worker posts the outcome from inside ``Signal.emit`` and is still in there, on the Job's C++ object, when
    the UI thread may already have run the outcome's slots; a panel deleted then (its Jobs with it) crashed the
    worker (a segfault in ``_emit_done``, seen once in CI). A job whose QObject was deleted with its parent (a
    closed panel) after its worker ended never receives its queued outcome: it is forgotten here instead of
    counting as running for ever."""
    for job in tuple(_ACTIVE):
        if job._done_event.is_set() and (job.outcome is not None or not shiboken6.isValid(job)):
            _ACTIVE.discard(job)
    return tuple(_ACTIVE)


class Job(QObject):
    """One computation in a worker thread. Public signals are emitted on the UI thread."""

    progressed = Signal(object)  # core.progress.Progress
    previewed = Signal(object)  # the preview array of a Progress
    succeeded = Signal(object)  # the result
    failed = Signal(object)  # the exception; its formatted traceback is in `traceback_text`
    cancelled = Signal()
    finished = Signal()  # after succeeded, failed or cancelled

    # emitted from the worker thread, received by this (UI-thread) object: queued connections
    _report = Signal(object)
    _done = Signal(str, object)

    def __init__(self, job_factory: Callable[[], Any], description: str = "", parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.job_factory = job_factory
        self.description = description or "working"
        self.traceback_text = ""
        self.last_progress = Progress(0.0, self.description)
        self.outcome: str | None = None  # "result" | "error" | "cancelled"
        self.result: Any = None
        self._cancel = threading.Event()
        self._done_event = threading.Event()
        self._report.connect(self._on_report)
        self._done.connect(self._on_done)
        # Reports closer together than PROGRESS_INTERVAL are not sent; the latest of them is held, and this timer
        # delivers it when the computation then goes quiet (the last message before a long stage is shown).
        self._held: tuple[int, Progress] | None = None
        self._delivered = -1  # sequence number of the last report handed to the UI
        self._held_timer = QTimer(self, interval=int(PROGRESS_INTERVAL * 1000) + 1)
        self._held_timer.timeout.connect(self._deliver_held)

    @property
    def running(self) -> bool:
        return self.outcome is None and self in _ACTIVE

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    def start(self) -> "Job":
        active_jobs()  # forget the finished ones
        _ACTIVE.add(self)
        self._held_timer.start()
        thread_pool().start(_Runner(self))
        return self

    def cancel(self) -> None:
        """Ask the computation to stop at its next yield."""
        self._cancel.set()

    def wait(self, timeout: float = 30.0) -> bool:
        """Block until the worker thread is done (its signals may still be queued). For tests and shutdown."""
        return self._done_event.wait(timeout)

    # -- worker thread ---------------------------------------------------------------------------------------

    def _work(self) -> None:
        try:
            result = self.job_factory()
            if inspect.isgenerator(result):
                result = self._iterate(result)
        except Cancelled:
            self._emit_done("cancelled", None)
        except BaseException as error:  # noqa: BLE001 - everything is reported on the UI thread
            self.traceback_text = traceback.format_exc()
            self._emit_done("error", error)
        else:
            self._emit_done("cancelled" if self._cancel.is_set() else "result", result)
        finally:
            self._done_event.set()

    def _iterate(self, generator):
        last = 0.0
        sequence = 0
        while True:
            if self._cancel.is_set():
                generator.close()
                return None
            try:
                report = next(generator)
            except StopIteration as stop:
                return stop.value
            if not isinstance(report, Progress):
                continue
            sequence += 1
            now = time.monotonic()
            if now - last >= PROGRESS_INTERVAL or report.fraction >= 1.0:
                last = now
                self._held = None
                self._emit_report((sequence, report))
            else:
                self._held = (sequence, report)

    def _emit_report(self, report) -> None:
        try:
            self._report.emit(report)
        except RuntimeError:  # the Job was deleted with its parent; nobody listens any more
            self._cancel.set()

    def _emit_done(self, outcome: str, value) -> None:
        try:
            self._done.emit(outcome, value)
        except RuntimeError:
            _ACTIVE.discard(self)

    # -- UI thread -------------------------------------------------------------------------------------------

    def _deliver_held(self) -> None:
        held, self._held = self._held, None
        if held is not None:
            self._on_report(held)

    @Slot(object)
    def _on_report(self, numbered: tuple[int, Progress]) -> None:
        sequence, report = numbered
        if self.outcome is not None or sequence <= self._delivered:  # a report older than one already shown
            return
        self._delivered = sequence
        self.last_progress = report
        self.progressed.emit(report)
        if report.preview is not None:
            self.previewed.emit(report.preview)

    @Slot(str, object)
    def _on_done(self, outcome: str, value) -> None:
        self._held_timer.stop()
        self.outcome = outcome
        if self._done_event.is_set():  # else active_jobs() forgets it once the worker has let go
            _ACTIVE.discard(self)
        try:
            if outcome == "result":
                self.result = value
                self.succeeded.emit(value)
            elif outcome == "error":
                self.failed.emit(value)
            else:
                self.cancelled.emit()
        finally:
            self.finished.emit()


class _Runner(QRunnable):
    def __init__(self, job: Job) -> None:
        super().__init__()
        self.job = job
        self.setAutoDelete(True)

    def run(self) -> None:
        self.job._work()


def set_default_progress(progress: "JobProgress | None") -> None:
    global _DEFAULT_PROGRESS
    _DEFAULT_PROGRESS = progress


def _window_of(parent) -> QWidget | None:
    if isinstance(parent, QWidget):
        return parent.window()
    progress = _DEFAULT_PROGRESS
    return progress.window() if progress is not None else None


def run_job(
    parent: QObject | None,
    job_factory: Callable[[], Any],
    on_result: Callable[[Any], Any] | None = None,
    on_error: Callable[[BaseException], Any] | None = None,
    preview: Callable[[Any], Any] | None = None,
    description: str = "",
    on_cancel: Callable[[], Any] | None = None,
    show_progress: bool = True,
) -> Job:
    """Start ``job_factory()`` in a worker thread; see the module docstring. Returns the running Job."""
    job = Job(job_factory, description, parent)
    if on_result is not None:
        job.succeeded.connect(on_result)
    if preview is not None:
        job.previewed.connect(preview)
    if on_cancel is not None:
        job.cancelled.connect(on_cancel)
    if on_error is not None:
        job.failed.connect(on_error)
    else:
        job.failed.connect(lambda error: report_error(parent, job.description, error, job.traceback_text))
    if show_progress:
        window = _window_of(parent)
        progress = getattr(window, "progress", None)
        if not isinstance(progress, JobProgress):
            progress = _DEFAULT_PROGRESS
        if progress is not None:
            progress.add(job)
    return job.start()


def report_error(parent, title: str, error: BaseException, traceback_text: str = "") -> None:
    """Show an error from a job: OmoteError messages as they are; anything else logged with its traceback."""
    if isinstance(error, OmoteError):
        log.warning("%s: %s", title, error)
        message, details = str(error), ""
    else:
        log.error("unexpected error while %s:\n%s", title, traceback_text or "".join(
            traceback.format_exception(type(error), error, error.__traceback__)))
        message = f"Unexpected error while {title}: {type(error).__name__}: {error}\n\nThis is a bug in Omote; the " \
                  "details are in the log."
        details = traceback_text
    window = _window_of(parent)
    show = getattr(window, "show_error", None)
    if callable(show):
        show(f"Omote: {title}", message, details)
    elif QApplication.instance() is not None:
        box = QMessageBox(QMessageBox.Icon.Critical, f"Omote: {title}", message)
        if details:
            box.setDetailedText(details)
        box.setModal(False)
        box.show()


class ProgressBar(QProgressBar):
    """A QProgressBar whose new value is painted with the window's next repaint. QProgressBar.setValue repaints at
    once, and a window with an OpenGL view in it is composited whole through OpenGL on every repaint: ~20 ms of the
    UI thread under software OpenGL for each progress report, several of them back to back at start-up."""

    def setValue(self, value: int) -> None:  # noqa: N802 - Qt API
        self.setUpdatesEnabled(False)  # (repaint() does nothing then; enabling updates again calls update())
        try:
            super().setValue(value)
        finally:
            self.setUpdatesEnabled(True)


class JobProgress(QWidget):
    """The status bar's job area: a progress bar and message for the latest running job, and Cancel.

    Several jobs may run at once; the bar follows the most recently started one and Cancel stops it. Hidden when
    nothing runs.
    """

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setObjectName("job_progress")
        layout = QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.label = QLabel()
        self.bar = ProgressBar()
        self.bar.setRange(0, 1000)
        self.bar.setMaximumWidth(220)
        self.bar.setTextVisible(False)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("Stop the running job (Esc)")
        self.cancel_button.clicked.connect(self.cancel_current)
        layout.addWidget(self.label)
        layout.addWidget(self.bar)
        layout.addWidget(self.cancel_button)
        self.jobs: list[Job] = []
        self._hide_timer = QTimer(self, singleShot=True, interval=300)
        self._hide_timer.timeout.connect(self._hide_if_idle)
        self.setVisible(False)

    @property
    def busy(self) -> bool:
        return bool(self.jobs)

    @property
    def current(self) -> Job | None:
        return self.jobs[-1] if self.jobs else None

    def add(self, job: Job) -> None:
        self.jobs.append(job)
        job.progressed.connect(lambda report, job=job: self._on_progressed(job, report))
        job.finished.connect(lambda job=job: self._on_finished(job))
        self._show(job)

    def cancel_current(self) -> None:
        job = self.current
        if job is not None:
            job.cancel()
            self.label.setText(f"cancelling {job.description}…")
            self.cancel_button.setEnabled(False)

    def cancel_all(self) -> None:
        for job in list(self.jobs):
            job.cancel()

    def _show(self, job: Job) -> None:
        self._hide_timer.stop()
        report = job.last_progress
        self.label.setText(report.message or job.description)
        self.bar.setValue(int(round(report.fraction * 1000)))
        self.cancel_button.setEnabled(not job.cancel_requested)
        self.setVisible(True)

    def _on_progressed(self, job: Job, report: Progress) -> None:
        if job is self.current:
            self.label.setText(report.message or job.description)
            self.bar.setValue(int(round(max(0.0, min(1.0, report.fraction)) * 1000)))

    def _on_finished(self, job: Job) -> None:
        if job in self.jobs:
            self.jobs.remove(job)
        if self.jobs:
            self._show(self.jobs[-1])
        else:
            self.bar.setValue(1000)
            self.setVisible(False)

    def _hide_if_idle(self) -> None:
        if not self.jobs:
            self.setVisible(False)


def shutdown(timeout_ms: int = 5000) -> bool:
    """Cancel every job and wait for the worker threads (call before the app quits)."""
    for job in list(_ACTIVE):
        job.cancel()
    if _POOL is None:
        return True
    return _POOL.waitForDone(timeout_ms)
