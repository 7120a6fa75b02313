"""Worker threads and garbage collection: reference cycles are collected on the UI thread, never in a worker."""

from __future__ import annotations

import gc
import threading
import time

from gui.workers import active_jobs, collect_garbage_on_the_ui_thread, run_job


class _Cycle:
    """Garbage that only the cyclic collector frees; records the thread that freed it."""

    freed_in: list[str] = []

    def __init__(self) -> None:
        self.me = self

    def __del__(self) -> None:
        _Cycle.freed_in.append(threading.current_thread().name)


def test_cycles_are_collected_on_the_ui_thread_not_in_workers(qtbot):
    """A worker that allocates a lot would trigger an automatic collection in its own thread; freeing a Qt object
    there deadlocks PySide (see gui.workers.UiThreadGarbageCollector). With the collector installed the worker's
    allocations leave the cycles for the UI thread's timer."""
    collector = collect_garbage_on_the_ui_thread()
    assert collector is not None and not gc.isenabled()
    _Cycle.freed_in.clear()
    for _ in range(50):
        _Cycle()

    def allocate():
        junk = [[i] for i in range(200_000)]  # far beyond gen-0's threshold: an automatic collection, if enabled
        time.sleep(0.05)
        return len(junk)

    job = run_job(None, allocate, show_progress=False)
    qtbot.waitUntil(lambda: not active_jobs(), timeout=30_000)
    assert job is not None
    ballast = [[] for _ in range(2 * gc.get_threshold()[0])]  # live allocations: the timer's collection is due
    qtbot.waitUntil(lambda: len(_Cycle.freed_in) == 50, timeout=10_000)
    del ballast
    assert set(_Cycle.freed_in) == {threading.main_thread().name}
    assert collector.collections > 0


def test_a_job_deleted_with_its_parent_before_its_outcome_arrives_is_not_active_for_ever(qtbot):
    """The worker ends, then its panel is deleted before the queued outcome reaches the Job: the Job must not stay
    in active_jobs() (every later wait for idle would time out)."""
    import shiboken6
    from PySide6.QtCore import QObject

    parent = QObject()
    job = run_job(parent, lambda: 1, show_progress=False)
    assert job.wait(10)
    shiboken6.delete(parent)  # deletes the Job's C++ object with it; its queued outcome is dropped
    qtbot.wait(50)
    assert job not in active_jobs()


def test_a_job_stays_active_until_its_worker_has_let_go_of_it(qtbot, monkeypatch):
    """The outcome reaches the UI thread while the worker is still inside the emit that posted it; until the worker
    returns, the job counts as active (a test or panel that deletes the job's parent once nothing is active must not
    pull its C++ object from under the worker)."""
    import threading

    from gui import workers

    worker_may_return = threading.Event()
    emit_done = workers.Job._emit_done

    def emit_then_linger(job, outcome, value):
        emit_done(job, outcome, value)
        worker_may_return.wait(10)

    monkeypatch.setattr(workers.Job, "_emit_done", emit_then_linger)
    results = []
    job = run_job(None, lambda: 7, on_result=results.append, show_progress=False)
    qtbot.waitUntil(lambda: results == [7], timeout=10_000)
    assert job.outcome == "result" and not job.running
    assert job in active_jobs()  # the worker has not let go yet
    worker_may_return.set()
    assert job.wait(10)
    qtbot.waitUntil(lambda: job not in active_jobs(), timeout=5_000)


def test_a_progress_bars_new_value_is_painted_with_the_next_repaint_not_at_once(qtbot):
    """QProgressBar.setValue repaints at once (a whole-window composite through OpenGL when the window holds a 3D
    view); gui.workers.ProgressBar's new value waits for the next repaint, and is painted then."""
    from PySide6.QtCore import QEvent, QObject
    from PySide6.QtWidgets import QProgressBar

    from gui.workers import ProgressBar

    class Paints(QObject):
        count = 0

        def eventFilter(self, watched, event):  # noqa: N802 - Qt API
            if event.type() == QEvent.Type.Paint:
                self.count += 1
            return False

    painted_at_once = {}
    for cls in (QProgressBar, ProgressBar):
        bar = cls()
        qtbot.addWidget(bar)
        bar.setRange(0, 1000)
        bar.resize(300, 24)
        bar.show()
        qtbot.waitExposed(bar)
        qtbot.wait(50)
        paints = Paints()
        bar.installEventFilter(paints)
        bar.setValue(600)
        painted_at_once[cls.__name__] = paints.count
        assert bar.value() == 600
        qtbot.waitUntil(lambda paints=paints: paints.count > 0, timeout=2000)  # painted with the next repaint
        bar.removeEventFilter(paints)
    assert painted_at_once == {"QProgressBar": 1, "ProgressBar": 0}
