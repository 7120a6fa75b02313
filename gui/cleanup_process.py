"""One child process for pymeshlab and MediaPipe work started from the GUI (cleanup pipelines, Poisson
reconstruction, landmark detection, a face fitted to a photograph).

pymeshlab never runs in a thread of the GUI process: there it corrupted the heap (segfaults inside
``meshing_remove_duplicate_vertices``, aborts in malloc after a screened Poisson reconstruction) although the same
calls are fine in a plain script or a plain thread. A gui.workers job drives the child through :func:`in_child`,
a generator yielding Progress, so the GUI keeps its progress bar and Cancel; Cancel kills the child (immediately,
even inside a pymeshlab filter) and the next call starts a new one.

This module imports no Qt and no VTK: the child (``spawn``) imports only it and core/. Its life cycle (started on
first use, again after Cancel killed it, stopped at exit) is core.child_process.LazyChild, as for core.io's VTK
reading server.
"""

from __future__ import annotations

from core.child_process import LazyChild
from core.cleanup import Pipeline, run_pipeline
from core.io import reconstruct_surface
from core.progress import Progress

_CHILD_QUEUE = None  # in the child: where progress goes


def _child_init(queue) -> None:
    global _CHILD_QUEUE
    _CHILD_QUEUE = queue


def _reported(job):
    """Run a core job to its end, its progress going to the parent through the queue."""
    while True:
        try:
            report = next(job)
        except StopIteration as stop:
            return stop.value
        _CHILD_QUEUE.put((report.fraction, report.message))


def child_clean(mesh, pipeline: Pipeline):
    return _reported(run_pipeline(mesh, pipeline))


def child_clean_measured(mesh, pipeline: Pipeline):
    """The pipeline run step by step, each step measured, its change map carried to the result
    (core.cleanup_changes.MeasuredCleanup)."""
    from core.cleanup_changes import run_pipeline_measured

    return _reported(run_pipeline_measured(mesh, pipeline, maps=True))


def child_detect(mesh):
    """Landmark detection (MediaPipe imports OpenCV, whose wheel brings its own Qt plugins: never in the GUI
    process). The views' images come back for display; MediaPipe's native log stays in the child."""
    from core.landmarks import detect_landmarks_job

    return _reported(detect_landmarks_job(mesh))


def child_photo(image, source, focal_px):
    """A neutral face fitted to a photograph (core.photo.photo_job: MediaPipe, so never in the GUI process);
    `source` the (ShapeModel of neutrals, Template) pair, sent rather than the whole database."""
    from core.photo import photo_job

    return _reported(photo_job(image, source, focal_px=focal_px, n_components=None))


def child_reconstruct(cloud_mm, depth: int):
    return reconstruct_surface(cloud_mm, depth=depth)


def _start_pool():
    """(pool of one spawned process, its progress queue)."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    reports = context.Queue()
    return context.Pool(1, initializer=_child_init, initargs=(reports,)), reports


def _stop_pool(handle) -> None:
    pool, reports = handle
    pool.terminate()
    pool.join()
    reports.close()
    reports.join_thread()


_CHILD = LazyChild(_start_pool, _stop_pool)


def start_child() -> None:
    """Start the cleanup process now (it takes a second or two to import), if it is not running."""
    _CHILD.get()


def stop_child() -> None:
    _CHILD.stop()


def in_child(function, args: tuple, message: str, span: tuple[float, float] = (0.0, 0.85)):
    """Run `function(*args)` in the cleanup process; yields Progress (from the child's reports) until it returns.

    Closing the generator (Cancel) kills the child; the next call starts a new one.
    """
    import queue as queues

    pool, reports = _CHILD.get()
    while True:  # reports left by a killed run
        try:
            reports.get_nowait()
        except queues.Empty:
            break
    pending = pool.apply_async(function, args)
    low, high = span
    last = Progress(low, message)
    done = False
    try:
        yield last
        while not pending.ready():
            pending.wait(0.05)
            try:
                while True:
                    fraction, text = reports.get_nowait()
                    last = Progress(low + (high - low) * fraction, text)
            except queues.Empty:
                pass
            yield last  # (at least every 0.05 s: the worker checks Cancel here)
        done = True
        return pending.get()
    finally:
        if not done:
            stop_child()
