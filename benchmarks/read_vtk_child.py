"""The cost of reading VTK formats in a child process (core/io/vtk.py): read_mesh on a 100k-face .vtp against the same
read in this process (core.io.vtk.read_with_vtk_here, which a broken file can abort).

    python benchmarks/read_vtk_child.py [--faces 100000] [--repeat 5]

Prints the first read (it starts the reading server), then the median of the others and of the in-process reads,
their difference (the overhead per read) and the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pyvista as pv  # noqa: E402

from core import io  # noqa: E402
from core.io import vtk  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    resolution = int(round(np.sqrt(args.faces / 2))) + 2
    sphere = pv.Sphere(radius=90.0, theta_resolution=resolution, phi_resolution=resolution)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "scan.vtp"
        sphere.save(str(path))
        size = path.stat().st_size
        started = time.perf_counter()
        mesh = io.read_mesh(path)
        first = time.perf_counter() - started
        child, here = [], []
        for _ in range(args.repeat):
            started = time.perf_counter()
            io.read_mesh(path)
            child.append(time.perf_counter() - started)
            started = time.perf_counter()
            vtk.read_with_vtk_here(path, io.DEFAULT_LIMITS)
            here.append(time.perf_counter() - started)
    c, h = statistics.median(child), statistics.median(here)
    print(f"{path.name}: {mesh.n_faces} faces, {size} bytes")
    print(f"first read_mesh (starts the reading server): {first:.3f} s")
    print(f"read_mesh in a child process: {c:.3f} s (median of {args.repeat})")
    print(f"in this process:              {h:.3f} s")
    print(f"overhead per read: {c - h:.3f} s; ratio child / in-process: {c / h:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
