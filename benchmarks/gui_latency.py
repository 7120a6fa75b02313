"""GUI latency: PC-scatter hover and click with ~2,000 points, and how fast the demo window is on screen.

    xvfb-run -a -s "-screen 0 1600x1200x24" python benchmarks/gui_latency.py [--points 2000] [--repeats 200]

Targets (from the issue): hover and click respond in under 50 ms with 2,000 points; the demo window is on screen
within 3 s when the demo database is already cached.

hover: PCScatter.hover_at_scene (pointsAt + label) plus the repaint (processEvents).
click: the ScatterPlotItem's own sigClicked with a real point -> SetSelection command -> table, rings, posture arrows;
       the clicked face is shown in the 3D view a frame later. Measured in the running event loop, from the click
       signal to
         handler   the click's synchronous work (the signal returns),
         select    the scatter's and the table's viewports have repainted with the selection (the end of the
                   event-loop turn that painted both: an upper bound),
         face      the 3D view's render of the clicked face has finished (vtkRenderWindow EndEvent).
startup: fresh `omote demo --size 1600x1000` processes (python -m gui.launch) with OMOTE_STARTUP_PROBE=exit and the
       demo database already in the cache (generated first when missing, not timed); times from just before the
       process is started to
         first_paint  the main window's first paint has been flushed (it shows the Database panel and its view; the
                      database loads after it),
         panels       every panel is built (the other docks and tabs exist),
         model        the demo database is open and its PCA model built (the scatter is filled);
       and the longest UI-thread stall of the whole start-up (target under 100 ms): the probe's heartbeat timer beats
       every 10 ms, and a stall is a gap between beats beyond that (from the event loop's start until 0.5 s after
       the model is built), printed with the event it followed (e.g. "after panels": while the model was built).
       A separate QSettings folder (XDG_CONFIG_HOME) keeps the runs from the user's saved layout.
first-use: the same, each run on an empty user cache (OMOTE_CACHE_DIR), so the demo database is generated: times to
         first_paint  as above,
         preparing    the painted window shows the database's preparation (the Database panel's message and
                      progress bar; an Omote that shows nothing until the database is open never reports it),
         model        the demo database is generated, open and modelled: the window is usable.
       `--root DIR` runs another checkout of Omote (an older commit, for before/after) with this script.

    xvfb-run -a -s "-screen 0 1600x1200x24" python benchmarks/gui_latency.py --only first-use --first-use-runs 2

Where a stall comes from: ``OMOTE_STALL_TRACES=FILE`` with ``OMOTE_STARTUP_PROBE=exit`` on one ``omote demo`` run
writes every thread's Python stack each 70 ms of a stall (faulthandler's watchdog, which needs no GIL, so a UI
thread inside Qt or VTK is seen too), each stall closed by an ``omote-stall-end <ms> <time>`` line.

Measured on a quiet machine (2 cores, Xvfb, Mesa llvmpipe), two rounds of `--only startup --startup-runs 5`
interleaved with an older checkout: the longest stall median 75 / 78 ms (max 78 / 85), where the session's start
gave 120 / 115 ms (max 156 / 132); the model built at 4.2-4.3 s (4.2-4.4 s before); first paint 0.7 s.
`--only first-use --first-use-runs 5`: the longest stall median 74 ms, max 90 (before the gc.freeze below, 3 of 13
runs were over 100: 110-127 ms); usable after 12.3-12.8 s.
What did it, found with a QApplication.notify timer, perf and the stall traces: (1) the demo database opens once the
panels are built (side by side on two cores, each panel's turn on the UI thread waited for the GIL that the
database job held in slices); (2) the PC scatter's and the variance plot's axes have fixed sizes (an axis sized to
its tick labels resized the plot at the first paint of new data and repainted the whole window two or three times
back to back); (3) the progress bars paint their new value with the next repaint (QProgressBar.setValue repainted
at once: a whole-window composite through OpenGL, ~20 ms in software, per progress report); (4) start-up's
long-lived objects are frozen out of the garbage collector (gc.freeze): a full collection on the UI thread took
~100 ms. Tried, no help: the workers at a lower CPU priority (nice 10), a shorter GIL switch interval (1 ms: worse).
What is left: each repaint of the window is composited through OpenGL in software (~15-25 ms; the 3D views are
QOpenGLWidgets), the Database view's first face (~40 ms), the panels' construction (10-35 ms each). Click to face:
median 51 ms.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _stats(name: str, values_ms: list[float], target_ms: float | None = None) -> None:
    values = sorted(values_ms)
    p95 = values[int(0.95 * (len(values) - 1))]
    verdict = "" if target_ms is None else (
        f"  (target < {target_ms:.0f} ms: median {'met' if statistics.median(values) < target_ms else 'NOT met'}, "
        f"p95 {'met' if p95 < target_ms else 'NOT met'})")
    print(f"{name:<12} n={len(values):4d}  median {statistics.median(values):8.2f} ms  p95 {p95:8.2f} ms  "
          f"max {values[-1]:8.2f} ms{verdict}")


def _load() -> str:
    return "load average {:.2f} {:.2f} {:.2f} on {} cores".format(*os.getloadavg(), os.cpu_count())


def big_database(n_points: int):
    """~n_points shapes on the default template; the shapes are one broadcast array (no memory), the scatter
    coordinates are a fake model's random coefficients (the latency does not depend on their values)."""
    from core.database import POSTURES, FaceDatabase
    from core.pca import ShapeModel
    from core.template import load_template

    template = load_template("default")
    n_subjects = -(-n_points // len(POSTURES))
    subjects = [f"S{s:04d}" for s in range(n_subjects) for _ in POSTURES]
    postures = [p for _ in range(n_subjects) for p in POSTURES]
    shapes = np.broadcast_to(template.vertices.astype(np.float32), (len(subjects), template.n_vertices, 3))
    metadata = {f"S{s:04d}": {"sex": "female" if s % 2 else "male", "group": "asian" if s % 3 else "white",
                              "age": 20 + s % 50} for s in range(n_subjects)}
    database = FaceDatabase(template, shapes, subjects, postures, metadata, {"source": "benchmark"})
    rng = np.random.default_rng(0)
    k = 10
    components = np.linalg.qr(rng.normal(size=(3 * template.n_vertices, k)))[0].T
    variances = np.sort(rng.random(k))[::-1] * 100
    model = ShapeModel(template.vertices.ravel(), components, variances, variances.sum() * 1.2, len(subjects))
    coefficients = rng.normal(size=(len(subjects), k)) * np.sqrt(variances)
    return database, model, coefficients


def interaction_latency(n_points: int, repeats: int) -> None:
    import pyqtgraph as pg
    from PySide6.QtCore import QEvent, QObject, QPointF
    from PySide6.QtWidgets import QApplication, QStyledItemDelegate

    app = QApplication.instance() or QApplication([])
    # (patched before any view exists: PySide looks a Python override up once per object)
    marks: dict[str, float] = {}
    target: dict[str, object] = {}
    paint_event = pg.GraphicsView.paintEvent

    def timed_paint(view, event):
        paint_event(view, event)
        if view is target.get("scatter view") and "clicked" in marks:
            marks.setdefault("scatter", time.perf_counter())

    pg.GraphicsView.paintEvent = timed_paint
    from gui.app import MainWindow
    from gui.document import ModelParams

    window = MainWindow(settings=None, persist=False, autosave=False)
    window.ask_save_changes = lambda: "discard"
    window.resize(1600, 1000)
    window.show()
    database, model, coefficients = big_database(n_points)
    doc = window.document
    doc.set_database(database)
    params = ModelParams(model.n_components)
    doc.set_model_params(params)
    doc.set_model(model, np.arange(database.n_shapes), coefficients, params)
    window.show_panel("database")  # the table (dock) and the scatter and 3D view (tab) on screen
    for _ in range(20):
        app.processEvents()
    panel = window.panels["database"]
    scatter = panel.scatter
    print(f"{len(scatter.positions)} points in the scatter, {database.n_vertices} vertices per face")
    rng = np.random.default_rng(1)
    indices = rng.choice(len(scatter.positions), size=repeats, replace=False)

    # Probes, each marking the end of the first paint/render after the click: the scatter's GraphicsView.paintEvent
    # (pyqtgraph, Python), the table's cells (a delegate: the last cell of its first repaint), the 3D view's render
    # of the clicked face (vtkRenderWindow EndEvent once the panel shows that face).
    class TablePaints(QObject):
        def eventFilter(self, watched, event):  # noqa: N802 - Qt API
            if event.type() == QEvent.Type.Paint and "clicked" in marks:
                marks["table paints"] = marks.get("table paints", 0) + 1
            return False

    class TimedDelegate(QStyledItemDelegate):
        def paint(self, painter, option, index):
            super().paint(painter, option, index)
            if marks.get("table paints") == 1:
                marks["table"] = time.perf_counter()

    target["scatter view"] = scatter.plot_widget
    table_paints = TablePaints()
    panel.table.viewport().installEventFilter(table_paints)
    panel.table.setItemDelegate(TimedDelegate(panel.table))
    panel.mesh_view.plotter.ren_win.AddObserver(
        "EndEvent", lambda *_: "clicked" in marks and panel.shown_face == target.get("face")
        and marks.setdefault("face", time.perf_counter()))

    hover, handler, select, face = [], [], [], []
    for index in indices:
        scene = scatter.view_box.mapViewToScene(QPointF(*scatter.positions[index]))
        start = time.perf_counter()
        found = scatter.hover_at_scene(scene)
        app.processEvents()
        hover.append((time.perf_counter() - start) * 1000)
        assert found >= 0
    for index in indices[: max(20, repeats // 4)]:
        scene = scatter.view_box.mapViewToScene(QPointF(*scatter.positions[index]))
        points = scatter.scatter.pointsAt(scatter.view_box.mapSceneToView(scene))
        point = next(p for p in points if int(p.data()) == index) if len(points) else None
        for _ in range(3):
            app.processEvents()
        marks.clear()
        target["face"] = (database.subjects[index], database.postures[index])
        marks["clicked"] = start = time.perf_counter()
        scatter.scatter.sigClicked.emit(scatter.scatter, [point], None)
        handler.append((time.perf_counter() - start) * 1000)
        while not {"scatter", "table", "face"} <= set(marks) and time.perf_counter() - start < 5:
            app.processEvents()
        assert doc.selected_subjects == (database.subjects[index],)
        assert panel.shown_face == (database.subjects[index], database.postures[index])
        select.append((max(marks["scatter"], marks["table"]) - start) * 1000)
        face.append((marks["face"] - start) * 1000)
    _stats("hover", hover, 50)
    _stats("click:handler", handler)
    _stats("click:select", select, 50)
    _stats("click:face", face, 50)
    print(_load())
    window._closing = True
    window.close()


def _read_probe(out: str, started: float) -> tuple[dict[str, float], list[str], float | None]:
    """What a probed `omote demo` printed (gui.startup._install_startup_probe): each event's time in ms from
    `started`, its longest stalls as text, and the longest stall in ms (None when it printed no stall report)."""
    seen, worst, longest = {}, [], None
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "omote-startup":
            seen[parts[1]] = (float(parts[2]) - started) * 1000
        elif len(parts) == 4 and parts[0] == "omote-stall":
            worst.append(f"{float(parts[1]):.0f} ms at {float(parts[2]) - started:.2f} s (after {parts[3]})")
        elif len(parts) == 2 and parts[0] == "omote-stall-max":
            longest = float(parts[1])
    return seen, worst, longest


def _stall_summary(longest: float | None, worst: list[str]) -> str:
    """A run's longest stall for its line, then its five longest stalls on lines of their own."""
    return ((f"  longest UI stall {longest:.0f} ms" if longest is not None else "  (no stall report)")
            + "".join(f"\n      stall {line}" for line in worst[:5]))


def startup(runs: int) -> None:
    from core.synth.generate import ensure_default_database

    print(f"demo database: {ensure_default_database()}")
    events = ("first_paint", "panels", "model")
    times: dict[str, list[float]] = {event: [] for event in events}
    stalls: list[float] = []
    config = tempfile.mkdtemp(prefix="omote-bench-config-")
    env = dict(os.environ, OMOTE_STARTUP_PROBE="exit", XDG_CONFIG_HOME=config)
    command = [sys.executable, "-m", "gui.launch", "demo", "--size", "1600x1000"]
    print(_load())
    for run in range(runs + 1):  # the first run warms the file cache and is not counted
        started = time.time()
        process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
        try:
            out, err = process.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            process.kill()
            out, err = process.communicate()
        seen, worst, longest = _read_probe(out, started)
        if not set(events) <= set(seen):
            print(f"startup run {run} failed (exit {process.returncode}; saw {sorted(seen)}):", err[-2000:])
            return
        if run > 0:
            for event in events:
                times[event].append(seen[event])
            if longest is not None:
                stalls.append(longest)
        print(f"  run {run}{' (warm-up)' if run == 0 else ''}: " + "  ".join(f"{e} {seen[e] / 1000:.2f} s" for e in events)
              + _stall_summary(longest, worst))
    _stats("first_paint", times["first_paint"], 3000)
    _stats("panels", times["panels"])
    _stats("model", times["model"])
    if stalls:
        _stats("longest UI-thread stall", stalls, 100)
    print(_load())


def first_use(runs: int, root: Path) -> None:
    """`omote demo` on an empty cache (see the module docstring)."""
    config = tempfile.mkdtemp(prefix="omote-bench-config-")
    command = [sys.executable, "-m", "gui.launch", "demo", "--size", "1600x1000"]
    commit = subprocess.run(["git", "-C", str(root), "log", "-1", "--format=%h %s"], capture_output=True,
                            text=True).stdout.strip()
    print(f"first use of the demo from an empty cache: {root} ({commit[:70]})")
    print(_load())
    stalls: list[float] = []
    for run in range(runs):
        cache = tempfile.mkdtemp(prefix="omote-bench-cache-")
        env = dict(os.environ, OMOTE_STARTUP_PROBE="exit", XDG_CONFIG_HOME=config, OMOTE_CACHE_DIR=cache,
                   PYTHONPATH=str(root))
        started = time.time()
        process = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True, timeout=900)
        seen, worst, longest = _read_probe(process.stdout, started)
        if "model" not in seen:
            print(f"  run {run} failed (exit {process.returncode}; saw {sorted(seen)}):", process.stderr[-2000:])
            return
        shown = {event: (f"{seen[event] / 1000:.1f} s" if event in seen else "never") for event in
                 ("first_paint", "preparing", "model")}
        print(f"  run {run}: first paint {shown['first_paint']}, preparation shown {shown['preparing']}, "
              f"usable (database generated, model built) {shown['model']}" + _stall_summary(longest, worst))
        if longest is not None:
            stalls.append(longest)
    if stalls:
        _stats("longest UI-thread stall", stalls, 100)
    print(_load())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--startup-runs", type=int, default=5)
    parser.add_argument("--first-use-runs", type=int, default=1)
    parser.add_argument("--root", type=Path, default=ROOT, help="the Omote checkout to run (first-use)")
    parser.add_argument("--only", choices=("interaction", "startup", "first-use"), help="run only one part")
    args = parser.parse_args()
    if args.only in (None, "interaction"):
        interaction_latency(args.points, args.repeats)
    if args.only in (None, "startup"):
        startup(args.startup_runs)
    if args.only in (None, "first-use"):
        first_use(args.first_use_runs, args.root.resolve())


if __name__ == "__main__":
    main()
