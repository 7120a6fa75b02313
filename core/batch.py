"""Batch processing of a manifest of raw scans (clean, annotate, fit) on a Dask cluster: ``omote batch``.

The engine is ``dask.distributed``: a :class:`distributed.LocalCluster` of worker processes on this machine (one BLAS
thread each), or an existing cluster named by its scheduler's address. One task per item (``client.submit`` with
``retries=1``: a worker that dies takes its item to another worker), collected with ``distributed.as_completed``.
No scheduling, queueing or retrying of Omote's own.

Each item's outputs are written by its worker under ``OUT/items/<subject>/<posture>/`` through
:func:`core.safefile.atomic_folder` (the folder is whole or absent): the cleaned scan, the annotation, the fit, the
report, ``thumbnail.png`` (the fit's heat map, :func:`heat_map_thumbnail`) and ``log.txt``. The status table
``OUT/batch.sqlite`` is written by the driver alone: item, state (done / failed), verdict, surface distance, flipped
triangles, seconds, error line, the input's sha256 and the parameters' hash, the item's start and finish times and
its count of runs. A second run skips the items done with the same input and parameters.
An item that fails (a corrupt file, no face found) is recorded with its one-line error and the batch goes on.
``OUT/summary.md``, ``OUT/summary.csv`` (every item) and ``OUT/fits.csv`` (a manifest of the fits, for
``omote db import``) are rewritten at the end of every run.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import hashlib
import io
import json
import os
import sqlite3
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from core.errors import OmoteError

STEPS = ("clean", "annotate", "fit")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
ITEM_PROCESS_UNSET = ("MALLOC_TRIM_THRESHOLD_",)
"""Left out of the item process's environment. Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 for its workers
(``distributed.nanny.pre-spawn-environ``): glibc then hands freed memory back at once, and an item's many large
temporary arrays cost 5-9x the page faults (measured: +0.7 to +1.7 s of system time on a 5 s item)."""
THUMBNAIL = "thumbnail.png"
THUMBNAIL_SIZE = 256  # pixels, square
THUMBNAIL_POINTS = 6000  # scan vertices measured for a thumbnail (_sampled_residuals)
HEAT_LIMIT_MM = 1.0  # the top of the thumbnails' colour scale (the Fit panel's default)
NO_DATA_RGB = (0.42, 0.42, 0.42)  # scan vertices not measured (the Fit panel's grey)
_COLUMNS = ("subject", "posture", "state", "verdict", "distance_mean_mm", "flipped_triangles", "seconds", "error",
            "input_sha256", "parameters_sha256", "file", "finished", "started", "runs", "cpu_seconds")
_ADDED_COLUMNS = {"started": "REAL", "runs": "INTEGER", "cpu_seconds": "REAL"}  # added later: ALTER TABLE old tables


class BatchError(OmoteError):
    """A bad batch argument (steps, manifest, output folder, scheduler)."""


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """One manifest row: the scan `file` of `subject` in `posture`; `landmarks`: an optional landmarks JSON (the
    manifest's ``landmarks`` column, relative to the manifest) given to cleanup, annotation and fit."""

    subject: str
    posture: str
    file: Path
    landmarks: Path | None = None


@dataclasses.dataclass(frozen=True)
class BatchSummary:
    """What one run did: counts of items done now, skipped (done before) and failed, and the seconds it took."""

    done: int
    skipped: int
    failed: int
    seconds: float
    dashboard: str | None = None


def check_steps(steps: Sequence[str]) -> tuple[str, ...]:
    """`steps` in the workflow's order; BatchError for an unknown or missing step."""
    steps = tuple(s.strip() for s in steps if s.strip())
    unknown = [s for s in steps if s not in STEPS]
    if unknown or not steps:
        raise BatchError(f"--steps: {', '.join(unknown) or 'none given'}: the steps are {', '.join(STEPS)}")
    return tuple(s for s in STEPS if s in steps)


def read_batch_manifest(manifest: str | Path) -> list[BatchItem]:
    """The items of a manifest in ``omote db import``'s form (:func:`core.database.read_manifest`), raw scans."""
    from core.database import check_name, read_manifest

    items, seen = [], set()
    for row in read_manifest(manifest):
        check_name(row.subject, f"{manifest}:{row.line}: subject id", BatchError)
        check_name(row.posture, f"{manifest}:{row.line}: posture", BatchError)
        if (row.subject, row.posture) in seen:
            raise BatchError(f"{manifest}:{row.line}: {row.subject}/{row.posture} is listed twice")
        seen.add((row.subject, row.posture))
        landmarks = row.metadata.get("landmarks")
        items.append(BatchItem(row.subject, row.posture, Path(row.file),
                               Path(manifest).parent / landmarks if landmarks else None))
    if not items:
        raise BatchError(f"{manifest}: no rows")
    return items


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _parameters_hash(item: BatchItem, steps, pipeline: dict | None, model: str) -> str:
    landmarks = file_sha256(item.landmarks) if item.landmarks is not None and item.landmarks.is_file() else None
    text = json.dumps({"steps": steps, "pipeline": pipeline, "model": model, "landmarks": landmarks}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


@functools.cache
def default_template():
    """The default template, loaded once per process (0.5 s; the fit's caches of template-derived data, such as
    its edge graph, are kept per template object and would be rebuilt for every item of a fresh one)."""
    from core.template import load_template

    return load_template("default")


# -- one item (runs on a worker) -------------------------------------------------------------------------------------


def _start_item_process():
    """The item process, started now (the first submit starts it) in this process's environment without
    :data:`ITEM_PROCESS_UNSET`."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    executor = ProcessPoolExecutor(1, multiprocessing.get_context("spawn"), initializer=_exit_with_parent,
                                   initargs=(os.getpid(),))
    saved = {name: os.environ.pop(name) for name in ITEM_PROCESS_UNSET if name in os.environ}
    try:
        executor.submit(os.getpid)  # the child is exec'd, with its environment, before submit returns
    finally:
        os.environ.update(saved)
    return executor


def _exit_with_parent(parent: int) -> None:
    """In the item process: end it when its Dask worker is gone (killed: nothing else would stop it)."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _item_process_alive(executor) -> bool:
    return not getattr(executor, "_broken", False)


def _make_item_process():
    from core.child_process import LazyChild

    return LazyChild(_start_item_process, _stop_item_process, _item_process_alive)


def _stop_item_process(executor) -> None:
    """End the item process at once (the worker is closing: an item still running there is Dask's to retry)."""
    for process in list(getattr(executor, "_processes", {}).values()):
        process.kill()
    executor.shutdown(wait=False, cancel_futures=True)


_ITEM_PROCESS = _make_item_process()


def warm_item_process(steps: tuple[str, ...]) -> None:
    """In the item process, before its first item: import what `steps` use and load the template (2-3 s of a first
    item otherwise), while the driver gets ready."""
    import PIL.Image  # noqa: F401
    import pyvista  # noqa: F401

    import core.fit_review
    import core.fitting
    import core.io

    if "clean" in steps:
        import pymeshlab  # noqa: F401

        import core.cleanup_changes
    if "annotate" in steps:
        import mediapipe  # noqa: F401

        import core.assist
        import core.landmarks  # noqa: F401
    default_template()


@functools.cache
def _item_process_plugin():
    """The class of :class:`ItemProcessPlugin` (made on first use: importing core.batch does not import dask)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class ItemProcessPlugin(WorkerPlugin):
        """On each worker of a batch: start the item process and warm it (:func:`warm_item_process`) when the
        worker joins, and stop it when the worker closes (a worker whose item process still runs hangs on exit
        until its nanny kills it, 4 s later)."""

        name = "omote-item-process"

        def __init__(self, steps: tuple[str, ...]) -> None:
            self.steps = tuple(steps)

        def setup(self, worker) -> None:
            import multiprocessing

            if not multiprocessing.current_process().daemon:  # else run_item says why it cannot run items
                _ITEM_PROCESS.get().submit(warm_item_process, self.steps)  # not waited for

        def teardown(self, worker) -> None:
            _ITEM_PROCESS.stop()

    ItemProcessPlugin.__module__, ItemProcessPlugin.__qualname__ = __name__, "ItemProcessPlugin"
    return ItemProcessPlugin


def __getattr__(name: str):
    if name == "ItemProcessPlugin":  # where pickle finds the plugin's class, on the driver and on the workers
        return _item_process_plugin()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def run_item(item: BatchItem, folder: Path, steps: tuple[str, ...], pipeline: dict | None, prior) -> dict:
    """The Dask task of one item: :func:`process_item` in this worker's item process, a child that runs one item
    at a time in its main thread and lives as long as the worker (pymeshlab corrupts the heap when it runs in a
    thread, and a Dask worker runs its tasks in threads). A dead item process raises here: Dask retries the item."""
    import multiprocessing

    if multiprocessing.current_process().daemon:
        raise BatchError("this Dask worker is a daemon process and cannot start the item process: start the workers "
                         "with DASK_DISTRIBUTED__WORKER__DAEMON=False in their environment")
    return _ITEM_PROCESS.get().submit(process_item, item, folder, steps, pipeline, prior).result()


def process_item(item: BatchItem, folder: Path, steps: tuple[str, ...], pipeline: dict | None, prior) -> dict:
    """Run `steps` on one scan, writing its outputs into `folder` as a whole (:func:`core.safefile.atomic_folder`).

    Returns the item's status row: state done with the fit's verdict, distance and flips, or state failed with the
    one-line error of an OmoteError (a bad file, no face found). Another exception is a bug: it propagates.
    """
    from core.safefile import atomic_folder

    start, started, cpu = time.monotonic(), time.time(), time.process_time()
    log: list[str] = []
    try:
        with atomic_folder(folder) as staging:
            report = _run_steps(item, staging, steps, pipeline, prior, log)
            log.append(f"done in {time.monotonic() - start:.1f} s")
            (staging / "log.txt").write_text("\n".join(log) + "\n", encoding="utf-8")
    except OmoteError as error:
        return {"state": "failed", "error": " ".join(str(error).split()), "seconds": time.monotonic() - start,
                "started": started, "cpu_seconds": time.process_time() - cpu}
    qa = report.get("qa", {})
    return {"state": "done", "verdict": qa.get("verdict"), "distance_mean_mm": report.get("surface_distance_mean_mm"),
            "flipped_triangles": qa.get("flipped_triangles"), "seconds": time.monotonic() - start, "error": None,
            "started": started, "cpu_seconds": time.process_time() - cpu}


def _run_steps(item: BatchItem, staging: Path, steps, pipeline: dict | None, prior, log: list[str]) -> dict:
    from core.io import UNIT_SCALES, read_scan_in_mm, write_mesh
    from core.jsonfile import dumps
    from core.progress import run

    def logged(job):
        return run(job, lambda report: log.append(f"{report.fraction * 100:5.1f}% {report.message}")
                   if report.message and (not log or not log[-1].endswith(report.message)) else None)

    template = default_template()
    scan, unit, guess = read_scan_in_mm(item.file, "auto")
    log.append(f"{item.file}: unit {unit} ({guess.reason})")
    landmarks = {}
    if item.landmarks is not None:
        from core.annotation import read_landmarks_json

        landmarks = {name: position * UNIT_SCALES[unit]
                     for name, position in read_landmarks_json(item.landmarks, unit).items()}
    report: dict = {"subject": item.subject, "posture": item.posture, "scan": str(item.file), "steps": list(steps)}
    if "clean" in steps:
        from core.cleanup import Pipeline, default_pipeline
        from core.cleanup_changes import run_pipeline_measured

        chosen = Pipeline.from_json(pipeline) if pipeline is not None else default_pipeline()
        scan = logged(run_pipeline_measured(scan, chosen, landmarks or None)).mesh
        scan = dataclasses.replace(scan, metadata={**scan.metadata, "unit": "mm"})
        write_mesh(staging / "cleaned.ply", scan)
    lines, closed, confidence, required = {}, (), {}, {"required_landmarks": (), "required_lines": ()}
    if "annotate" in steps:
        from core.annotation import curves, save_annotation
        from core.assist import propose_from_detection_job
        from core.landmarks import detect_landmarks_job

        detection = logged(detect_landmarks_job(scan))
        annotation = logged(propose_from_detection_job(scan, template, detection, landmarks, model=prior))
        annotation = dataclasses.replace(annotation, scan_id=None, scan_path="cleaned.ply")
        save_annotation(staging / "annotation.json", annotation)
        landmarks = {name: point.position for name, point in annotation.landmarks.items()}
        lines, closed, required = curves(scan, annotation, template), annotation.closed_openings, {}
        confidence = annotation.confidence
    if "fit" in steps:
        from core.fitting import FitOptions, fit_job

        options = FitOptions(unit="mm", closed_openings=closed, confidence=confidence, **required)
        result = logged(fit_job(scan, template, landmarks, lines, options, prior))
        write_mesh(staging / "fit.ply", result.mesh("template"))
        report.update(result.report)
        from PIL import Image

        Image.fromarray(heat_map_thumbnail(result, scan)).save(staging / THUMBNAIL)
        log.append(f"thumbnail {THUMBNAIL}")
    (staging / "report.json").write_text(dumps(report, indent=2), encoding="utf-8")
    return report


def heat_map_thumbnail(result, scan, size: int = THUMBNAIL_SIZE, limit_mm: float = HEAT_LIMIT_MM):
    """(size, size, 3) uint8 RGB: the Fit panel's heat map seen from the front of the fit (the template's +z, +y
    up, framed on the fit), rendered off-screen (:func:`core.landmarks.offscreen_plotter`).

    The scan is drawn in the template's frame, each vertex coloured by its distance to the fitted surface
    (:func:`core.fit_review.scan_residuals`; inferno from 0 to `limit_mm`, grey where not measured: outside the
    face, in the openings). Not the fit's own distance to the scan: the fit's last step puts its vertices on the
    scan, so that is 0 nearly everywhere (p95 1e-14 mm on a simulated scan) and shows nothing.

    result : the core.fitting.FitResult; scan : the Mesh it was fitted to (its frame, mm)."""
    import numpy as np
    import pyvista as pv

    from core.landmarks import offscreen_plotter, quiet_native_stderr, window_image

    residual = _sampled_residuals(scan, result, THUMBNAIL_POINTS)
    transform = result.scan_to_template
    in_template = np.asarray(scan.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    faces = np.asarray(scan.faces)
    poly = pv.PolyData(in_template, np.column_stack([np.full(len(faces), 3), faces]).ravel())
    poly.point_data["scan_to_fit_mm"] = residual
    plotter = offscreen_plotter(size)
    try:
        plotter.set_background("white")
        plotter.add_mesh(poly, scalars="scan_to_fit_mm", cmap="inferno", clim=(0.0, limit_mm), nan_color=NO_DATA_RGB,
                         smooth_shading=True, ambient=0.3, diffuse=0.7, specular=0.0, show_scalar_bar=False)
        plotter.add_light(pv.Light(light_type="headlight"))
        centre = (result.vertices.min(axis=0) + result.vertices.max(axis=0)) / 2.0
        extent = float(np.ptp(result.vertices[:, :2], axis=0).max())
        camera = plotter.camera
        camera.focal_point = tuple(centre)
        camera.position = tuple(centre + np.array([0.0, 0.0, 1.1 * extent / (2.0 * np.tan(np.radians(15.0)))]))
        camera.up = (0.0, 1.0, 0.0)
        camera.view_angle = 30.0
        plotter.renderer.ResetCameraClippingRange()
        with quiet_native_stderr():
            plotter.render_window.Render()
        return window_image(plotter.render_window)
    finally:
        with quiet_native_stderr():
            plotter.close()


def _sampled_residuals(scan, result, points: int):
    """(n,) float: :func:`core.fit_review.scan_residuals` measured at about `points` scan vertices (those of every
    k-th face; their normals from those faces) and given to every vertex from its nearest measured one (NaN stays NaN:
    left out). A thumbnail needs no more; all vertices of a 20,000-sample scan took 1.4 s, 14% of the item."""
    import numpy as np
    from scipy.spatial import cKDTree

    from core.fit_review import scan_residuals
    from core.mesh import Mesh

    faces = np.asarray(scan.faces)
    step = max(len(faces) * 3 // (2 * max(points, 1)), 1)  # a vertex is in about 6 faces: 3 corners / 2 new each
    if step == 1:
        return scan_residuals(scan, result)[0]
    sampled = Mesh(scan.vertices, faces[::step])
    residual, _ = scan_residuals(sampled, result)
    measured = np.unique(faces[::step])
    vertices = np.asarray(scan.vertices, dtype=np.float64)
    _, nearest = cKDTree(vertices[measured]).query(vertices)
    return residual[measured][nearest]


# -- the driver ------------------------------------------------------------------------------------------------------


def _open_table(path: Path) -> sqlite3.Connection:
    """The status table: one row per item, written when its run ends (done or failed; an item in flight has no
    row of this run). started / finished: wall-clock times (time.time()) of the item's last run, on its worker and
    in the driver; runs: how many runs of the item were recorded; seconds / cpu_seconds: its last run's wall-clock and
    CPU time in the item process (CPU time: what a loaded machine does not inflate)."""
    table = sqlite3.connect(path, timeout=30.0)
    table.execute("CREATE TABLE IF NOT EXISTS items (subject TEXT, posture TEXT, state TEXT, verdict TEXT, "
                  "distance_mean_mm REAL, flipped_triangles INTEGER, seconds REAL, error TEXT, input_sha256 TEXT, "
                  "parameters_sha256 TEXT, file TEXT, finished REAL, PRIMARY KEY (subject, posture))")
    present = {row[1] for row in table.execute("PRAGMA table_info(items)")}
    for name, kind in _ADDED_COLUMNS.items():
        if name not in present:
            table.execute(f"ALTER TABLE items ADD COLUMN {name} {kind}")
    table.commit()
    return table


def read_status(out: str | Path) -> list[dict]:
    """Every row of a batch's status table (``OUT/batch.sqlite``), as dicts, ordered by subject and posture."""
    with contextlib.closing(_open_table(Path(out) / "batch.sqlite")) as table:
        cursor = table.execute(f"SELECT {', '.join(_COLUMNS)} FROM items ORDER BY subject, posture")
        return [dict(zip(_COLUMNS, row)) for row in cursor]


def _client(workers: int | None, scheduler: str | None):
    from distributed import Client

    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as error:
            raise BatchError(f"--scheduler {scheduler}: cannot connect ({error})") from None
    cluster = local_cluster(workers)
    return Client(cluster), cluster


def local_cluster(workers: int | None = None):
    """A :class:`distributed.LocalCluster` of `workers` processes (default: the core count) that can run items: one
    thread and one BLAS thread each, not daemonic (a worker starts its item process, :func:`run_item`). The worker
    processes inherit this process's environment (and its PYTHONPATH)."""
    import dask
    from distributed import LocalCluster

    dask.config.set({"distributed.worker.daemon": False})  # for the workers a nanny starts again, too
    return LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                        dashboard_address=":0", env=dict(ONE_THREAD))  # a free port: never 8787 of another


def run_batch(manifest: str | Path, out: str | Path, steps: Sequence[str] = STEPS, pipeline: str | Path | None = None,
              model: str = "none", workers: int | None = None, scheduler: str | None = None,
              progress: Callable[[str], None] | None = None) -> BatchSummary:
    """Run `steps` on every scan `manifest` lists, writing into folder `out` (see the module docstring).

    pipeline : a cleanup pipeline JSON (default: the built-in pipeline). model : the shape prior, as ``omote fit
    --model`` takes it (``none``, ``auto`` or a database folder), resolved once here. workers : LocalCluster
    processes (default: the core count); scheduler : ``tcp://HOST:PORT`` of an existing cluster instead.
    progress : called with one line before the items run (counts, workers, the dashboard's link when there is
    one) and one after each item (:func:`progress_line`).
    """
    from distributed import as_completed

    from core.assist import shape_prior_from_option
    from core.cleanup import Pipeline
    from core.progress import run

    start = time.monotonic()
    steps = check_steps(steps)
    out = Path(out)
    items = read_batch_manifest(manifest)
    pipeline_dict = Pipeline.load(pipeline).to_json() if pipeline is not None else None
    prior = None if model == "none" else run(shape_prior_from_option(model, default_template(), BatchError))[0]
    out.mkdir(parents=True, exist_ok=True)
    _remove_stale_staging(out)
    table = _open_table(out / "batch.sqlite")
    previous = {(r["subject"], r["posture"]): r for r in read_status(out)}
    pending, skipped = [], 0
    for item in items:
        hashes = (file_sha256(item.file) if item.file.is_file() else None,
                  _parameters_hash(item, steps, pipeline_dict, model))
        before = previous.get((item.subject, item.posture))
        if before and before["state"] == "done" and (before["input_sha256"], before["parameters_sha256"]) == hashes:
            skipped += 1
        else:
            pending.append((item, hashes))
    done = failed = 0
    dashboard = None
    if not pending and progress is not None:
        progress(f"{len(items)} items: 0 to run, {skipped} done before")
    if pending:
        client, cluster = _client(workers, scheduler)
        try:
            client.register_plugin(_item_process_plugin()(steps))  # the item processes start and warm up now
            dashboard = live_dashboard(client)
            n_workers = max(len(client.scheduler_info().get("workers", {})), 1)
            if progress is not None:
                progress(f"{len(items)} items: {len(pending)} to run, {skipped} done before; {n_workers} workers"
                         + (f"; dashboard {dashboard}" if dashboard else ""))
            item_seconds: list[float] = []
            if prior is not None:  # sent to every worker once, not with every task
                prior = client.scatter(prior, broadcast=True)
            futures = {client.submit(run_item, item, out / "items" / item.subject / item.posture, steps,
                                     pipeline_dict, prior, retries=1, pure=False): (item, hashes)
                       for item, hashes in pending}
            for future in as_completed(futures):
                item, hashes = futures[future]
                try:
                    row = future.result()
                except Exception as error:  # noqa: BLE001 - a bug or a lost worker: recorded, the batch goes on
                    row = {"state": "failed", "error": f"{type(error).__name__}: {' '.join(str(error).split())}"}
                done, failed = done + (row["state"] == "done"), failed + (row["state"] == "failed")
                _record(table, item, hashes, row)
                if row.get("seconds") is not None:
                    item_seconds.append(row["seconds"])
                if progress is not None:
                    progress(progress_line(len(items), done, skipped, failed, item_seconds, n_workers,
                                           f"{item.subject}/{item.posture}", row))
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    table.close()
    write_summaries(out, items)
    return BatchSummary(done, skipped, failed, time.monotonic() - start, dashboard)


def progress_line(total: int, done: int, skipped: int, failed: int, item_seconds: Sequence[float], workers: int,
                  name: str, row: dict) -> str:
    """One line of batch progress: ``7/20 items [#######.............] (5 done, 2 skipped, 0 failed; 83 s left)
    s6/neutral: pass``. Time left: the items not finished, at the mean seconds of the items run so far, shared by
    `workers`; a failed item's line ends with its error."""
    finished = done + skipped + failed
    width = 20
    bar = "#" * (width * finished // max(total, 1))
    left = statistics.fmean(item_seconds) * (total - finished) / max(workers, 1) if item_seconds else float("nan")
    outcome = row.get("verdict") or row["state"]
    if row["state"] == "failed" and row.get("error"):
        error = row["error"]
        outcome += f" ({error[:117] + '...' if len(error) > 120 else error})"
    return (f"{finished}/{total} items [{bar:.<{width}}] ({done} done, {skipped} skipped, {failed} failed; "
            f"{left:.0f} s left) {name}: {outcome}")


def live_dashboard(client) -> str | None:
    """The Dask dashboard's link, if the scheduler serves one, else None. Without bokeh the scheduler still serves
    that address, with a page saying that the dashboard needs bokeh: that is no dashboard."""
    import urllib.error
    import urllib.request

    try:
        link = client.dashboard_link
    except (AttributeError, KeyError, OSError):  # no HTTP server at all
        return None
    if not link:
        return None
    try:
        with urllib.request.urlopen(link, timeout=2.0) as answer:
            page = answer.read(4096)
            return link if answer.status == 200 and b"needs bokeh" not in page else None
    except (urllib.error.URLError, OSError, ValueError):
        return None


def _remove_stale_staging(out: Path) -> None:
    """Remove the staging folders and files a killed run left in `out` (its summaries) and under ``out/items``
    (the items in flight; an item run again removes its own too, :func:`core.safefile.atomic_folder`)."""
    from core.safefile import remove_stale_staging

    remove_stale_staging(out)
    items = out / "items"
    if items.is_dir():
        remove_stale_staging(items)
        for subject in items.iterdir():
            if subject.is_dir() and not subject.is_symlink():
                remove_stale_staging(subject)


def _record(table: sqlite3.Connection, item: BatchItem, hashes, row: dict) -> None:
    values = {"subject": item.subject, "posture": item.posture, "verdict": None, "distance_mean_mm": None,
              "flipped_triangles": None, "seconds": None, "error": None, "started": None, "cpu_seconds": None, **row,
              "input_sha256": hashes[0], "parameters_sha256": hashes[1], "file": str(item.file),
              "finished": time.time(), "runs": 1}
    columns = list(_COLUMNS)
    updates = ", ".join(f"{c} = excluded.{c}" for c in columns if c not in ("subject", "posture", "runs"))
    with table:
        table.execute(f"INSERT INTO items ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))}) "
                      f"ON CONFLICT (subject, posture) DO UPDATE SET {updates}, runs = COALESCE(items.runs, 0) + 1",
                      [values[c] for c in columns])


def write_summaries(out: Path, items: Sequence[BatchItem]) -> None:
    """``summary.csv``, ``summary.md`` (every item of the manifest) and ``fits.csv`` (the done items' fits, a
    manifest ``omote db import`` reads) in `out`, each written atomically."""
    from core.safefile import write_text_atomic

    listed = {(item.subject, item.posture) for item in items}
    rows = [r for r in read_status(out) if (r["subject"], r["posture"]) in listed]
    shown = ("subject", "posture", "state", "verdict", "distance_mean_mm", "flipped_triangles", "seconds", "error")
    thumbnails = [_thumbnail_path(out, r) for r in rows]
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow((*shown, "thumbnail"))
    writer.writerows([*(_cell(r[c]) for c in shown), thumbnail] for r, thumbnail in zip(rows, thumbnails))
    write_text_atomic(out / "summary.csv", text.getvalue())
    lines = ["| " + " | ".join((*shown, "thumbnail")) + " |", "|" + "---|" * (len(shown) + 1)]
    lines += ["| " + " | ".join(_cell(r[c]).replace("|", "/") for c in shown)
              + (f" | ![{r['subject']}/{r['posture']}]({thumbnail}) |" if thumbnail else " |  |")
              for r, thumbnail in zip(rows, thumbnails)]
    counts = {state: sum(r["state"] == state for r in rows) for state in ("done", "failed")}
    write_text_atomic(out / "summary.md", f"# Batch summary\n\n{len(rows)} items: {counts['done']} done, "
                                          f"{counts['failed']} failed\n\n" + "\n".join(lines) + "\n")
    fits = io.StringIO()
    writer = csv.writer(fits, lineterminator="\n")
    writer.writerow(("subject", "posture", "file", "verdict"))
    writer.writerows((r["subject"], r["posture"], f"items/{r['subject']}/{r['posture']}/fit.ply", r["verdict"])
                     for r in rows if r["state"] == "done" and (out / "items" / r["subject"] / r["posture"]
                                                                / "fit.ply").is_file())
    write_text_atomic(out / "fits.csv", fits.getvalue())


def _thumbnail_path(out: Path, row: dict) -> str:
    """The item's thumbnail relative to `out` (``items/<subject>/<posture>/thumbnail.png``), or "" if it has none."""
    relative = f"items/{row['subject']}/{row['posture']}/{THUMBNAIL}"
    return relative if row["state"] == "done" and (out / relative).is_file() else ""


def _cell(value) -> str:
    if value is None:
        return ""
    return f"{value:.3f}" if isinstance(value, float) else str(value)


# -- omote batch -----------------------------------------------------------------------------------------------------


def add_batch_command(subparsers) -> None:
    from core.arguments import positive_int

    p = subparsers.add_parser("batch", help="clean, annotate and fit every scan of a manifest on a Dask cluster "
                                            "(this machine's cores by default); resumable")
    p.add_argument("manifest", type=Path, help="CSV with columns subject,posture,file (raw scans, relative to the "
                                               "manifest) and any metadata; an optional landmarks column names a "
                                               "landmarks JSON per scan")
    p.add_argument("--out", type=Path, required=True, help="batch folder: items/, batch.sqlite, summary.md, "
                                                           "summary.csv, fits.csv")
    p.add_argument("--steps", default="clean,annotate,fit", help="comma-separated steps among clean,annotate,fit")
    p.add_argument("--pipeline", type=Path, help="cleanup pipeline JSON (default: the built-in pipeline)")
    p.add_argument("--model", default="none", metavar="auto|none|DB", help="shape prior, as for `omote fit`")
    p.add_argument("--workers", type=positive_int, help="local worker processes (default: the core count)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:8786, instead of "
                                                          "local workers")
    p.set_defaults(handler=_batch_command)


def _batch_command(args) -> int:
    import sys

    from core.jsonfile import check_writable

    steps = check_steps(args.steps.split(","))
    if args.workers is not None and args.scheduler is not None:
        raise BatchError("--workers and --scheduler exclude each other (a cluster has its own workers)")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise BatchError(f"--scheduler {args.scheduler!r}: expected an address such as tcp://HOST:8786")
    if args.out.exists() and not args.out.is_dir():
        raise BatchError(f"--out {args.out}: exists and is not a folder")
    if not args.out.exists():
        check_writable(args.out, "batch folder", BatchError)
    summary = run_batch(args.manifest, args.out, steps, args.pipeline, args.model, args.workers, args.scheduler,
                        progress=lambda line: print(line, file=sys.stderr, flush=True))
    print(f"wrote {args.out}: {summary.done} done, {summary.skipped} skipped, {summary.failed} failed in "
          f"{summary.seconds:.1f} s; summary in {args.out / 'summary.md'}")
    return 0
