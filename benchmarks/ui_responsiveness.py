"""UI-thread stalls while the Scan panel imports and cleans a 1M-face scan, with every panel listening: Omote's full
window against the same window with only the Scan panel connected to ``scan_changed``, in the same run.

    xvfb-run -a -s "-screen 0 1600x1200x24" python benchmarks/ui_responsiveness.py [--faces 1000000] [--repeats 1]
        [--view scan|annotate]

A QTimer ticking every 10 ms on the UI thread records the longest gap between two ticks (a frozen window: input
and paints wait that long) in each phase of the Scan panel's work on one synthetic scan
(benchmarks/io_cleanup.synthetic_scan, binary PLY):

    import    read, unit guess, statistics, normals, display copy (workers); the SetScanState command; every
              panel's reaction to scan_changed (Annotate: closest-point index, hash, display mesh in a worker)
    preview   the default pipeline in the cleanup process, the result described in a worker and shown
    apply     the preview reused: one SetScanState command and every panel's reaction
    undo      back to the imported scan          redo   the cleaned scan again

A phase ends when no job runs and the window is idle. Target (issue #5): under ~250 ms in every phase, with every
panel connected ("all panels"). The named alternative, "scan panel only", disconnects every other slot from
``document.scan_changed``: what the Scan panel alone costs; the ratio is all / scan-only per phase (1.0: the other
panels add no stall). Each configuration runs in its own process (a fresh window, a fresh cache folder so the
recovery workspace starts empty); with --repeats the configurations alternate and the minimum per phase is the
figure (the maximum is printed beside it). --view annotate shows the Annotate view instead of the Scan view (the
Annotate panel then draws the scan as soon as it is prepared, instead of when its view is first shown).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

PHASES = ("import", "preview", "apply", "undo", "redo")
CONFIGURATIONS = ("all panels", "scan panel only")
TARGET_MS = 250.0


def measure(path: Path, scan_panel_only: bool, view: str) -> dict:
    """Run the phases in a fresh window; {phase: {"stall_ms", "seconds"}} plus the scan's face count."""
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication([])
    from gui.app import MainWindow

    window = MainWindow(settings=None, persist=False, autosave=False)
    window.resize(1600, 1000)
    window.show()
    panel = window.panels["scan"]
    if scan_panel_only:
        window.document.scan_changed.disconnect()
        window.document.scan_changed.connect(panel._on_scan_changed)
    window.show_panel(view)
    for _ in range(50):  # the window is on screen and idle
        app.processEvents()
        time.sleep(0.01)
    longest = [0.0]
    last = [time.perf_counter()]

    def tick() -> None:
        now = time.perf_counter()
        longest[0] = max(longest[0], now - last[0])
        last[0] = now

    timer = QTimer(interval=10)
    timer.timeout.connect(tick)
    timer.start()
    results = {}

    def run(phase: str, action) -> None:
        app.processEvents()
        last[0], longest[0] = time.perf_counter(), 0.0
        start = time.perf_counter()
        action()
        while True:
            app.processEvents()
            time.sleep(0.002)
            if not window.is_busy():
                break
        for _ in range(20):  # queued signals and the last render
            app.processEvents()
            time.sleep(0.005)
        results[phase] = {"stall_ms": 1000.0 * longest[0], "seconds": time.perf_counter() - start}

    run("import", lambda: panel.import_scans([path]))
    faces = window.document.scan.n_faces
    run("preview", lambda: panel.preview(panel.steps))
    run("apply", lambda: panel.apply(panel.steps))
    run("undo", window.document.undo_stack.undo)
    run("redo", window.document.undo_stack.redo)
    timer.stop()
    window._closing = True
    window.close()
    return {"faces": faces, "phases": results}


def _child(args) -> int:
    result = measure(Path(args.scan), args.child == "scan panel only", args.view)
    print("RESULT " + json.dumps(result), flush=True)
    return 0


def _run_child(scan: Path, configuration: str, view: str) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, OMOTE_CACHE_DIR=cache)
        process = subprocess.run([sys.executable, __file__, "--child", configuration, "--scan", str(scan),
                                  "--view", view], capture_output=True, text=True, env=env, timeout=900)
    lines = [line for line in process.stdout.splitlines() if line.startswith("RESULT ")]
    if process.returncode != 0 or not lines:
        sys.stderr.write(process.stdout + process.stderr)
        raise SystemExit(f"the {configuration!r} run failed (exit {process.returncode})")
    return json.loads(lines[-1][len("RESULT "):])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--view", choices=("scan", "annotate"), default="scan",
                        help="the central view on screen while the Scan panel works")
    parser.add_argument("--child", choices=CONFIGURATIONS, help=argparse.SUPPRESS)
    parser.add_argument("--scan", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return _child(args)

    from core.io import write_mesh
    from io_cleanup import synthetic_scan

    with tempfile.TemporaryDirectory() as folder:
        scan = write_mesh(Path(folder) / "scan.ply", synthetic_scan(args.faces))
        print(f"{args.faces:,}-face synthetic scan, {args.view} view on screen, {args.repeats} repeat(s); load average "
              "{:.2f} on {} cores".format(os.getloadavg()[0], os.cpu_count()), flush=True)
        runs = {configuration: [] for configuration in CONFIGURATIONS}
        for _ in range(args.repeats):
            for configuration in CONFIGURATIONS:
                runs[configuration].append(_run_child(scan, configuration, args.view))
    faces = runs[CONFIGURATIONS[0]][0]["faces"]
    print(f"imported scan: {faces:,} faces; longest UI-thread stall per phase (ms, min over repeats [max]); "
          f"target < {TARGET_MS:.0f} ms with all panels")
    print(f"{'phase':<9} {'all panels':>18} {'scan panel only':>18} {'ratio':>7}   seconds (all)")
    worst = 0.0
    for phase in PHASES:
        values = {c: [r["phases"][phase]["stall_ms"] for r in runs[c]] for c in CONFIGURATIONS}
        full, alone = min(values[CONFIGURATIONS[0]]), min(values[CONFIGURATIONS[1]])
        worst = max(worst, full)
        seconds = min(r["phases"][phase]["seconds"] for r in runs[CONFIGURATIONS[0]])
        cells = [f"{min(values[c]):7.0f} [{max(values[c]):5.0f}]" for c in CONFIGURATIONS]
        print(f"{phase:<9} {cells[0]:>18} {cells[1]:>18} {full / max(alone, 1e-9):7.2f}   {seconds:6.2f}")
    print(f"longest stall with all panels: {worst:.0f} ms ({'met' if worst < TARGET_MS else 'NOT met'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
