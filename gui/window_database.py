"""The main window's database and model (a part of gui.app.MainWindow, kept in its own module): opening a database
folder or the demo database in a worker, and building the PCA model in a worker when its parameters change."""

from __future__ import annotations

import logging
from pathlib import Path


from core.errors import OmoteError
from core.jobs import build_model_job, demo_database_job, load_database_job
from core.progress import Progress
from gui.workers import active_jobs, report_error, run_job

log = logging.getLogger("omote.gui")


class DatabaseActions:
    """Mixed into gui.app.MainWindow: needs its ``document``, ``panels`` and ``show_error``."""

    # -- database and model ------------------------------------------------------------------------------------

    def open_database(self, path: str | Path, then=None) -> None:
        """Open a database folder in a worker; `then()` runs after it is in the Document."""
        path = Path(path)
        if self._database_job is not None and self._database_job.running:
            self._database_job.cancel()

        def done(result):
            database, shape_set = result
            self.document.set_database_loading(None)
            self.document.set_database(database, path, shape_set)
            self.add_recent("database", path)
            self.document.status_message.emit(
                f"opened {path.name}: {database.n_shapes} shapes of {len(database.subject_ids)} subjects")
            if then is not None:
                then()

        self._start_database_job(lambda: load_database_job(path), done, f"opening database {path.name}")

    def open_demo(self, then=None) -> None:
        """Open the default demo database (generated the first time, then cached); `then()` runs after it is in the
        Document."""
        def use(result):
            database, shape_set, path = result
            self.document.set_database_loading(None)
            self.document.set_database(database, path, shape_set)
            self.document.status_message.emit(
                f"demo database: {database.n_shapes} shapes of {len(database.subject_ids)} subjects")
            self.show_panel("database")
            if then is not None:
                then()

        def done(result):
            self.after_panels(lambda: use(result))

        # What the job imports is imported first, by the preload worker alone: a worker importing matplotlib
        # (core.synth) while another thread imports it too (pyvista, for the panels built after the first paint) can
        # meet a half-initialised module and fail ("cannot import name ... from partially initialized module").
        # And it waits for the panels, built on the UI thread one per turn: on two cores, side by side with this
        # job's Python and numpy, each turn waited for the GIL and the UI thread stalled for ~100 ms at a time
        # (the database is on screen ~0.3 s later, the window responsive all along).
        self.after_preload(lambda: self.after_panels(
            lambda: self._start_database_job(demo_database_job, done, "opening the demo database")))

    def _start_database_job(self, job_factory, done, description: str) -> None:
        """Run a database-opening job; the Document's ``database_loading`` follows its progress (the Database
        panel shows it) until `done` hands the database over, or the job fails or is cancelled."""
        self.document.set_database_loading(Progress(0.0, description))

        def ended(job) -> None:
            if job is self._database_job:
                self.document.set_database_loading(None)

        job = run_job(self, job_factory, done, description=description)
        self._database_job = job
        job.progressed.connect(lambda report: job is self._database_job and self.document.set_database_loading(report))
        job.failed.connect(lambda _error: ended(job))
        job.cancelled.connect(lambda: ended(job))

    def set_database(self, database, path=None) -> None:
        """Use an in-memory database (the ShapeSet is prepared in a worker)."""
        from core.pca import ShapeSet

        self.document.set_database(database, path)
        self._database_job = run_job(self, lambda: ShapeSet(database.shapes),
                                     lambda shape_set: database is self.document.database
                                     and self.document.set_shape_set(shape_set),
                                     description="preparing shapes for PCA")

    def schedule_model(self) -> None:
        self._model_timer.start()

    def _build_model(self) -> None:
        doc = self.document
        if self._model_job is not None and self._model_job.running:
            self._model_job.cancel()
        if doc.database is None or doc.shape_set is None:
            return
        params, shape_set = doc.model_params, doc.shape_set
        rows = params.rows(doc.database)

        def done(result):
            if doc.shape_set is not shape_set or doc.model_params != params:
                return  # stale: a newer build is scheduled
            model, model_rows, coefficients = result
            doc.set_model(model, model_rows, coefficients, params)

        def failed(error):
            if doc.model_params != params:
                return
            doc.set_model(None, error=str(error))
            if isinstance(error, OmoteError):
                doc.status_message.emit(f"no model: {error}")
            else:
                report_error(self, "building the PCA model", error, self._model_job.traceback_text)

        self._model_job = run_job(self, lambda: build_model_job(shape_set, rows, params.n_components), done,
                                  on_error=failed, description="building the PCA model")

    def is_busy(self) -> bool:
        """Whether anything is still loading or computing (screenshots wait for this to be False)."""
        return bool(active_jobs()) or self._deferred or self._model_timer.isActive() or any(
            getattr(panel, "is_busy", lambda: False)() for panel in self.panels.values())

