"""omote batch throughput: Dask with 2 workers against 1 worker, and Dask's overhead against a plain loop.

Simulated raw scans (core.synth.scan.write_scan_manifest, landmarks from their truth files) go through the same
steps four ways, each into a fresh folder:

* a plain loop: :func:`core.batch.process_item` for each item, one after the other, in the main thread of a fresh
  interpreter (timed from its start: its imports count, as they do in each Dask worker's item process);
* ``run_batch`` on a LocalCluster of 1 worker;
* ``run_batch`` on a LocalCluster of 2 workers;
* two plain loops side by side in two fresh interpreters, half the items each: what this machine itself gives from
  a second core with no Dask at all (memory bandwidth, shared caches, a virtual machine's cores), the ceiling the
  2-worker ratio is read against.

    python benchmarks/batch.py [--scans 20] [--vertices 20000] [--steps clean,fit] [--loop-blas-threads default]
                               [--keep DIR]  (DIR: a copy of the last Dask run's batch folder, summary.md included)

Prints the wall times and two ratios: throughput of 2 workers / 1 worker (target >= 1.7 on 2 cores) and the overhead
of Dask with 1 worker against the plain loop (target < 5%). The Dask times include starting the cluster and each
worker's item process: the overhead a user sees.

Same thread limits on both sides: ``omote batch`` runs every item with one BLAS / OpenMP thread
(core.batch.ONE_THREAD, the issue's rule, so that 2 workers do not oversubscribe 2 cores), so this process sets the
same limits before numpy is imported and the plain loop runs with them too. Without that the loop had every core's
BLAS threads on the one item and the comparison measured BLAS threading, not Dask (``--loop-blas-threads default``
measures that case: the environment as it is).

Where the time goes is printed under each Dask run, from the status table (core.batch.read_status: each item's
seconds on its worker, its start and finish times): the start-up until the first item starts (cluster, worker
processes, the first item process), the mean item time against the loop's, and how busy the workers were.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.batch import ONE_THREAD


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--vertices", type=int, default=20_000, help="range samples per simulated scan")
    parser.add_argument("--steps", default="clean,fit")
    parser.add_argument("--keep", type=Path, help="copy the last Dask run's batch folder (summary.md, items, "
                                                  "batch.sqlite) to this new folder")
    parser.add_argument("--loop-blas-threads", choices=("1", "default"), default="1",
                        help="BLAS threads of the plain loop: 1 as in each Dask worker (fair), or the environment's")
    parser.add_argument("--only", choices=("loop", "loops2", "1", "2"), action="append",
                        help="run only these of the three (repeatable; default all)")
    parser.add_argument("--loop-in", nargs=2, metavar=("MANIFEST", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--loop-part", nargs=2, type=int, default=(0, 1), metavar=("K", "N"), help=argparse.SUPPRESS)
    return parser.parse_args()


if __name__ == "__main__":  # not in the worker and item processes, which import this module as __mp_main__
    ARGS = _arguments()
    if ARGS.loop_blas_threads == "1":
        assert "numpy" not in sys.modules, "numpy was imported before the thread limits were set"
        os.environ.update(ONE_THREAD)

import json
import statistics
import subprocess
import tempfile
import time

from core.batch import (
    check_steps,
    process_item,
    read_batch_manifest,
    read_status,
    run_batch,
)
from core.synth.scan import ScanOptions, write_scan_manifest


def _where_the_time_went(out: Path, start_wall: float, wall: float, workers: int, loop: dict | None) -> str:
    rows = sorted(read_status(out), key=lambda row: row["started"])
    seconds, cpu = [row["seconds"] for row in rows], [row["cpu_seconds"] for row in rows]
    first_start = rows[0]["started"] - start_wall
    shut_down = start_wall + wall - max(row["finished"] for row in rows)
    busy = sum(seconds) / (workers * wall)

    def against(mine: float, theirs: float | None) -> str:
        return f" (loop {theirs:.2f} s: {(mine / theirs - 1) * 100:+.1f}%)" if theirs else ""

    loop = loop or {}
    return (f"    start-up until the first item starts {first_start:.1f} s, after the last one {shut_down:.1f} s; "
            f"workers busy {busy * 100:.0f}% of the wall time\n"
            f"    item wall mean {statistics.fmean(seconds):.2f} s"
            f"{against(statistics.fmean(seconds), loop.get('wall'))}"
            f", first {seconds[0]:.2f} s; item CPU mean {statistics.fmean(cpu):.2f} s"
            f"{against(statistics.fmean(cpu), loop.get('cpu'))}, first {cpu[0]:.2f} s")


def _loop(manifest: Path, out: Path, steps: tuple[str, ...], part: tuple[int, int]) -> None:
    """The plain loop (``--loop-in``) over items K, K + N, ... (``--loop-part K N``): each item's status row, as JSON
    on stdout."""
    rows = []
    for item in read_batch_manifest(manifest)[part[0]::part[1]]:
        rows.append(process_item(item, out / item.subject / item.posture, steps, None, None))
        assert rows[-1]["state"] == "done", rows[-1]
    print(json.dumps(rows))


def main() -> None:
    args = ARGS
    if args.loop_in:
        _loop(Path(args.loop_in[0]), Path(args.loop_in[1]), check_steps(args.steps.split(",")), tuple(args.loop_part))
        return
    steps = check_steps(args.steps.split(","))
    only = set(args.only or ("loop", "loops2", "1", "2"))
    loop = loop_means = loops2 = loops2_cpu = None
    times: dict[int, float] = {}
    notes: dict[int, str] = {}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        manifest = write_scan_manifest(root / "scans", args.scans, seed=100,
                                       options=ScanOptions(target_vertices=args.vertices))
        if "loop" in only:  # in a fresh interpreter, as each Dask worker's item process is: imports included
            start = time.perf_counter()
            answer = subprocess.run([sys.executable, __file__, "--steps", args.steps, "--loop-blas-threads",
                                     args.loop_blas_threads, "--loop-in", str(manifest), str(root / "loop")],
                                    check=True, stdout=subprocess.PIPE, text=True)
            loop = time.perf_counter() - start
            rows = json.loads(answer.stdout)
            loop_means = {"wall": statistics.fmean(r["seconds"] for r in rows),
                          "cpu": statistics.fmean(r["cpu_seconds"] for r in rows),
                          "first wall": rows[0]["seconds"], "first cpu": rows[0]["cpu_seconds"]}
        if "loops2" in only:  # the machine's own 2-core scaling: two plain loops side by side, half the items each
            start = time.perf_counter()
            children = [subprocess.Popen([sys.executable, __file__, "--steps", args.steps, "--loop-blas-threads",
                                          args.loop_blas_threads, "--loop-in", str(manifest), str(root / "loops2"),
                                          "--loop-part", str(k), "2"], stdout=subprocess.PIPE, text=True)
                        for k in range(2)]
            rows = [row for child in children for row in json.loads(child.communicate()[0])]
            assert all(child.returncode == 0 for child in children)
            loops2 = time.perf_counter() - start
            loops2_cpu = statistics.fmean(r["cpu_seconds"] for r in rows)
        for workers in (1, 2):
            if str(workers) not in only:
                continue
            start, start_wall = time.perf_counter(), time.time()
            summary = run_batch(manifest, root / f"dask{workers}", steps, workers=workers)
            times[workers] = time.perf_counter() - start
            assert summary.done == args.scans, summary
            notes[workers] = _where_the_time_went(root / f"dask{workers}", start_wall, times[workers], workers,
                                                  loop_means)
        if args.keep and times:
            import shutil

            shutil.copytree(root / f"dask{max(times)}", args.keep)
    print(f"{args.scans} scans ({args.vertices} samples), steps {','.join(steps)}; plain loop BLAS threads: "
          f"{args.loop_blas_threads}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if loop is not None:
        print(f"plain loop      {loop:7.1f} s  ({loop / args.scans:.2f} s per scan; item wall mean "
              f"{loop_means['wall']:.2f} s, first {loop_means['first wall']:.2f} s; CPU mean "
              f"{loop_means['cpu']:.2f} s, "
              f"first {loop_means['first cpu']:.2f} s)")
    if loops2 is not None:
        print(f"2 plain loops   {loops2:7.1f} s  (side by side, half the items each; item CPU mean {loops2_cpu:.2f} s)")
    for workers in sorted(times):
        print(f"dask, {workers} worker{'s' if workers > 1 else ' '} {times[workers]:7.1f} s")
        print(notes[workers])
    if 1 in times and 2 in times:
        print(f"throughput 2 workers / 1 worker: {times[1] / times[2]:.2f}x (target >= 1.7x)")
    if loop is not None and loops2 is not None:
        print(f"the machine's own scaling, 2 plain loops / 1 plain loop: {loop / loops2:.2f}x"
              + (f"; Dask's 2 workers / 1 worker is {(times[1] / times[2]) / (loop / loops2) * 100:.0f}% of it"
                 if 1 in times and 2 in times else ""))
    if 1 in times and loop is not None:
        print(f"dask overhead, 1 worker against the plain loop: {(times[1] / loop - 1) * 100:+.1f}% (target < 5%)")


if __name__ == "__main__":
    main()
