"""omote batch throughput: Dask with 2 workers against 1 worker, and Dask's overhead against a plain loop.

Simulated raw scans (core.synth.scan.write_scan_manifest, landmarks from their truth files) go through the same
steps three ways, each into a fresh folder:

* a plain loop: :func:`core.batch.process_item` for each item, one after the other, in this process's main thread;
* ``run_batch`` on a LocalCluster of 1 worker;
* ``run_batch`` on a LocalCluster of 2 workers.

    python benchmarks/batch.py [--scans 20] [--vertices 20000] [--steps clean,fit]

Prints the wall times and two ratios: throughput of 2 workers / 1 worker (target >= 1.7 on 2 cores) and the overhead
of Dask with 1 worker against the plain loop (target < 5%). The Dask times include starting the cluster and each
worker's item process: the overhead a user sees.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.batch import check_steps, process_item, read_batch_manifest, run_batch  # noqa: E402
from core.synth.scan import ScanOptions, write_scan_manifest  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--vertices", type=int, default=20_000, help="range samples per simulated scan")
    parser.add_argument("--steps", default="clean,fit")
    args = parser.parse_args()
    steps = check_steps(args.steps.split(","))
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        manifest = write_scan_manifest(root / "scans", args.scans, seed=100,
                                       options=ScanOptions(target_vertices=args.vertices))
        start = time.perf_counter()
        for item in read_batch_manifest(manifest):
            row = process_item(item, root / "loop" / item.subject / item.posture, steps, None, None)
            assert row["state"] == "done", row
        loop = time.perf_counter() - start
        times = {}
        for workers in (1, 2):
            start = time.perf_counter()
            summary = run_batch(manifest, root / f"dask{workers}", steps, workers=workers)
            times[workers] = time.perf_counter() - start
            assert summary.done == args.scans, summary
    print(f"{args.scans} scans ({args.vertices} samples), steps {','.join(steps)}")
    print(f"plain loop      {loop:7.1f} s  ({loop / args.scans:.2f} s per scan)")
    print(f"dask, 1 worker  {times[1]:7.1f} s")
    print(f"dask, 2 workers {times[2]:7.1f} s")
    print(f"throughput 2 workers / 1 worker: {times[1] / times[2]:.2f}x (target >= 1.7x)")
    print(f"dask overhead, 1 worker against the plain loop: {(times[1] / loop - 1) * 100:+.1f}% (target < 5%)")


if __name__ == "__main__":
    main()
