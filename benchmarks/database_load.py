"""Opening a 1683-shape database of 10k vertices: Omote's memory-mapped folder against np.load of the same array;
with ``--build-rows``, the peak memory of building a database from a manifest of that many rows that all point at one
mesh (issue 15: 10,000 rows of one 90 KB mesh needed more than 6 GB), against the float32 array it produces.

    python benchmarks/database_load.py [--shapes 1683] [--vertices 9409]
    python benchmarks/database_load.py --build-rows 10000 [--vertices 2500]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.database import FaceDatabase, POSTURES  # noqa: E402
from core.template import Template  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--shapes", type=int, default=1683)
    parser.add_argument("--vertices", type=int, default=9409)
    parser.add_argument("--build-rows", type=int, default=0,
                        help="measure building a database from a manifest of this many rows instead (default: off)")
    args = parser.parse_args()
    if args.build_rows:
        build_from_manifest(args.build_rows, args.vertices)
        return
    rng = np.random.default_rng(0)
    n = args.vertices
    side = int(np.ceil(np.sqrt(n)))
    vertices = np.column_stack([np.arange(n) % side, np.arange(n) // side, np.zeros(n)]).astype(float)
    faces = np.array([[i, i + 1, i + side] for i in range(n - side - 1) if (i + 1) % side])
    template = Template("bench", vertices, faces)
    n_subjects = args.shapes // len(POSTURES)
    subjects = [f"S{s:03d}" for s in range(n_subjects) for _ in POSTURES]
    postures = [p for _ in range(n_subjects) for p in POSTURES]
    shapes = (vertices + rng.normal(size=(len(subjects), n, 3))).astype(np.float32)
    with tempfile.TemporaryDirectory() as folder:
        FaceDatabase(template, shapes, subjects, postures, {s: {"sex": "female"} for s in subjects}).save(f"{folder}/db")
        start = time.perf_counter()
        database = FaceDatabase.load(f"{folder}/db")
        first_shape = database.shape(subjects[0])
        load_time = time.perf_counter() - start
        start = time.perf_counter()
        array = np.load(f"{folder}/db/shapes.npy")
        numpy_time = time.perf_counter() - start
        del array
        print(f"{database.n_shapes} shapes x {database.n_vertices} vertices")
        print(f"FaceDatabase.load (memory-mapped, + first shape): {load_time:.3f} s")
        print(f"np.load of shapes.npy into memory:                {numpy_time:.3f} s   ratio {numpy_time / load_time:.1f}x")
        assert first_shape.shape == (n, 3)


def build_from_manifest(n_rows: int, n_vertices: int) -> None:
    """Peak memory (tracemalloc, and the process's maximum resident size) of import_manifest + save."""
    import tracemalloc

    from core.database import import_manifest
    from core.io import write_mesh
    from core.progress import run

    side = int(np.ceil(np.sqrt(n_vertices)))
    xs, ys = np.meshgrid(np.arange(side) * 2.0, np.arange(side) * 2.0)
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.sin(xs.ravel() / 9.0) * 5])
    faces = [[j * side + i, j * side + i + 1, (j + 1) * side + i + 1] for j in range(side - 1) for i in range(side - 1)]
    faces += [[j * side + i, (j + 1) * side + i + 1, (j + 1) * side + i] for j in range(side - 1) for i in range(side - 1)]
    with tempfile.TemporaryDirectory() as folder:
        from core.mesh import Mesh

        write_mesh(f"{folder}/face.ply", Mesh(vertices, np.array(faces)))
        rows = [f"S{k // len(POSTURES):05d},{POSTURES[k % len(POSTURES)]},face.ply" for k in range(n_rows)]
        Path(f"{folder}/manifest.csv").write_text("subject,posture,file\n" + "\n".join(rows) + "\n")
        mesh_bytes = Path(f"{folder}/face.ply").stat().st_size
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        tracemalloc.start()
        start = time.perf_counter()
        database = run(import_manifest(f"{folder}/manifest.csv", align="rigid"))
        database.save(f"{folder}/db")
        elapsed = time.perf_counter() - start
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        result = database.shapes.nbytes
        print(f"{n_rows} rows of one {mesh_bytes / 1024:.0f} KB mesh ({len(vertices)} vertices): {elapsed:.1f} s")
        print(f"result (float32 shapes):        {result / 2**20:8.1f} MiB")
        print(f"peak traced allocation:         {peak / 2**20:8.1f} MiB   ratio {peak / result:.2f}x the result")
        print(f"max resident size of the process: {after / 1024:8.1f} MiB (was {before / 1024:.1f} MiB before the build)")


if __name__ == "__main__":
    main()
