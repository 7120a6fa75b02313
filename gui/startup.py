"""Starting the desktop app: ``run_app`` (``omote demo`` / ``omote gui``, ``--screenshot``, ``--size``), the demo's
first view, the start-up probe of benchmarks/gui_latency.py (``OMOTE_STARTUP_PROBE``), the style sheet and the
exception hook. The window itself is gui.app.MainWindow."""

from __future__ import annotations

import logging
import os
import sys
import time
import traceback

from PySide6.QtCore import QEventLoop, Qt, QTimer
from PySide6.QtWidgets import QApplication

from core.errors import OmoteError
from core.progress import Progress
from gui.app import APP_NAME, MainWindow
from gui.workers import report_error

log = logging.getLogger("omote.gui")

HEARTBEAT_MS = 10  # the start-up probe's heartbeat (see _install_startup_probe)
STALL_REPORT_MS = 20  # gaps between heartbeats longer than this are stalls of the UI thread
STALL_SETTLE_MS = 500  # after the model: the views' redraw still counts
STALL_TRACE_MS = 60  # OMOTE_STALL_TRACES: a stall this long has its stacks written


def parse_size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise OmoteError(f"--size must look like 1600x1000, got {text!r}") from None
    if width < 200 or height < 150:
        raise OmoteError(f"--size {text} is too small (at least 200x150)")
    return width, height


def _install_excepthook() -> None:
    """Exceptions in UI-thread slots: log them, show a dialog, keep running."""
    def hook(kind, error, tb):
        if issubclass(kind, KeyboardInterrupt):
            sys.__excepthook__(kind, error, tb)
            return
        text = "".join(traceback.format_exception(kind, error, tb))
        window = next((w for w in QApplication.topLevelWidgets() if isinstance(w, MainWindow)), None)
        report_error(window, "handling an event", error, text)

    sys.excepthook = hook


def run_app(args) -> int:
    """Open the desktop app for parsed `omote` arguments (see core/cli.py); returns the exit code."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    size = parse_size(getattr(args, "size", None))
    screenshot = getattr(args, "screenshot", None)
    existing = QApplication.instance()
    app = existing or QApplication([sys.argv[0] if sys.argv else "omote"])
    app.setApplicationName(APP_NAME)
    app.setOrganizationName(APP_NAME)
    _apply_style(app)
    _install_excepthook()
    command = getattr(args, "command", None)
    # The demo shows the Database panel: build it alone, paint the window, then load the database and build the
    # other panels (see MainWindow.build_remaining_panels).
    window = MainWindow(persist=screenshot is None, autosave=screenshot is None,
                        first_panel="database" if command == "demo" else None)
    if command == "demo":  # the first paint already says what is coming (the first use prepares the database)
        window.document.set_database_loading(Progress(0.0, "opening the demo database"))
    if size is not None:
        window.resize(*size)
    probe = os.environ.get("OMOTE_STARTUP_PROBE")
    if probe:
        _install_startup_probe(window, exit_when_ready=probe == "exit")
    started = {"done": False}

    def start() -> None:
        if started["done"]:
            return
        started["done"] = True
        if command == "demo":
            view, colouring = getattr(args, "view", None), getattr(args, "colouring", None)
            batch, photo = getattr(args, "batch", None), getattr(args, "photo", None)
            window.open_demo(then=lambda: show_demo_view(window, view, colouring, batch, photo))
        elif command is None and screenshot is None:
            window.restore_session()
        window.build_remaining_panels()
        if screenshot is not None:
            window.screenshot_when_ready(screenshot, done)

    window.first_painted.connect(start)
    QTimer.singleShot(10_000, start)  # in case the window is never painted (minimised, no compositor)
    window.show()
    if screenshot is None:
        return int(app.exec())
    # An app that already runs (tests, scripts) keeps running: wait in a local event loop instead of app.exec/quit.
    loop = QEventLoop()
    exit_code = {"value": 1}

    def done(ok: bool) -> None:
        exit_code["value"] = 0 if ok else 1
        window._closing = True
        window.close()
        loop.quit()

    loop.exec()
    window.deleteLater()
    return exit_code["value"]


def show_demo_view(window: MainWindow, view: str | None, colouring: str | None = None, batch=None,
                   photo=None) -> None:
    """``omote demo --view/--colouring/--batch/--photo``: raise a panel; for estimate and animate, hold out the demo's
    first subject and estimate its postures (the Animate panel follows the estimate), or estimate from the face in
    the photograph `photo`; for review, open the batch folder `batch`."""
    database = window.document.database
    if view == "review" and batch is not None and "review" in window.panels:
        window.panels["review"].open_batch(batch)
    if database is not None and not window.document.selected_subjects:
        # the paper's figure 1 at once: the first subject's arrows from its neutral to each posture (the demo's
        # opening state, as loading it is: not an undo step)
        window.document.set_selection((database.subject_ids[0],))
    if database is None or view in (None, "database"):
        return
    if view in ("estimate", "animate") and "estimate" in window.panels:
        estimate = window.panels["estimate"]
        if photo is not None:
            estimate.open_photo(photo)
        else:
            estimate.choose_subject(database.subject_ids[0])
        if colouring is not None:
            estimate.colour_combo.setCurrentIndex(max(0, estimate.colour_combo.findData(colouring)))
    if view in window.panels:
        window.show_panel(view)
    else:
        window.show_error("Omote: demo", f"the {view} panel is not in this build")


def _install_startup_probe(window: MainWindow, exit_when_ready: bool) -> None:
    """Print ``omote-startup <event> <time.time()>`` for first_paint, preparing, panels and model
    (OMOTE_STARTUP_PROBE), and the UI thread's stalls: a heartbeat timer every :data:`HEARTBEAT_MS` notes each gap
    between its beats longer than :data:`STALL_REPORT_MS`; once the model is built (and :data:`STALL_SETTLE_MS`
    later, so the views' redraw is counted) the longest are printed as ``omote-stall <ms> <time.time() at its
    end> <the last event before it>``, longest first, then ``omote-stall-max <ms>`` (0 when none)."""
    reported: list[str] = []
    stalls: list[tuple[float, float, str]] = []
    last_beat = {"at": None}

    def report(event: str) -> None:
        if event not in reported:
            reported.append(event)
            print(f"omote-startup {event} {time.time():.4f}", flush=True)

    traces = os.environ.get("OMOTE_STALL_TRACES")  # a file: every thread's stack during each stall (diagnosis)
    trace_file = None
    if traces:
        import faulthandler

        trace_file = open(traces, "w", encoding="utf-8")  # noqa: SIM115 - open for the process's life
        window.destroyed.connect(faulthandler.cancel_dump_traceback_later)

    def beat() -> None:
        now = time.perf_counter()
        if last_beat["at"] is not None:
            gap_ms = (now - last_beat["at"]) * 1000 - HEARTBEAT_MS
            if gap_ms > STALL_REPORT_MS:
                stalls.append((gap_ms, time.time(), reported[-1] if reported else "start"))
                if trace_file is not None:  # the stacks above this line were taken during this stall
                    trace_file.write(f"omote-stall-end {gap_ms:.1f} {time.time():.4f}\n")
                    trace_file.flush()
        last_beat["at"] = now
        if trace_file is not None:  # faulthandler's watchdog needs no GIL: it sees a UI thread stuck in C++ too
            faulthandler.dump_traceback_later((HEARTBEAT_MS + STALL_TRACE_MS) / 1000, repeat=True, file=trace_file)

    heartbeat = QTimer(window, interval=HEARTBEAT_MS)
    heartbeat.setTimerType(Qt.TimerType.PreciseTimer)
    heartbeat.timeout.connect(beat)
    heartbeat.start()

    def report_stalls() -> None:
        for gap_ms, at, after in sorted(stalls, reverse=True)[:8]:
            print(f"omote-stall {gap_ms:.1f} {at:.4f} {after}", flush=True)
        print(f"omote-stall-max {max((s[0] for s in stalls), default=0.0):.1f}", flush=True)

    def on_model() -> None:
        if window.document.model is not None and "model" not in reported:
            report("model")
            QTimer.singleShot(STALL_SETTLE_MS, report_stalls)
            if exit_when_ready:
                QTimer.singleShot(STALL_SETTLE_MS + 50, quit_)

    def quit_() -> None:
        window._closing = True  # a measurement run: no "save changes?" question
        window.close()
        QApplication.instance().quit()

    def on_loading() -> None:  # the Database panel shows a database being prepared, on a painted window
        if window._painted and window.document.database_loading is not None:
            report("preparing")

    window.first_painted.connect(lambda: report("first_paint"))
    window.first_painted.connect(on_loading)
    window.document.database_loading_changed.connect(on_loading)
    window.panels_built.connect(lambda: report("panels"))
    if not window._deferred:
        window.first_painted.connect(lambda: report("panels"))
    window.document.model_changed.connect(on_model)


def _apply_style(app: QApplication) -> None:
    from core.resources import resources_dir

    style = resources_dir() / "style.qss"
    if style.is_file():
        app.setStyleSheet(style.read_text(encoding="utf-8"))
