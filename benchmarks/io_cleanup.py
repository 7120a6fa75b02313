"""Scan import and cleanup on a synthetic 1M-face scan: Omote against pymeshlab called directly, in the same run.

    python benchmarks/io_cleanup.py [--faces 1000000] [--repeats 3]

Prints:
- binary PLY import: ``core.io.read_mesh`` (target < 2 s) and pymeshlab's own loader on the same file;
- the default cleanup pipeline through Omote, ``core.cleanup.clean`` (target < 10 s);
- the overhead of Omote's wrapping (target < 10 %): the default pipeline without ``remove_spikes`` (pymeshlab has
  no filter for it) through ``core.cleanup.clean``, Mesh in -> Mesh out, against the same pymeshlab filters with
  the same parameters called one after the other on one MeshSet (numpy arrays in -> numpy arrays out), listed in
  :data:`DIRECT_FILTERS`. Omote's side also includes what it does beyond those calls: the Mesh checks and copies,
  the empty-result checks, ``recompute_normals``' majority-orientation check, and ``close_holes``' choice of holes
  by size in mm (boundary loops found with numpy, the chosen ones selected; the direct run closes every hole of at
  most 30 edges, which is what a size in edges gives). The scan has no uv or colours, so ``remove_duplicates`` is
  pymeshlab's filter on both sides (with uv or colours Omote uses numpy instead);
- the default pipeline measured step by step (``core.cleanup_changes.run_pipeline_measured``, what ``omote clean``
  runs to print each step's change), for information.

Every measurement is repeated (--repeats), Omote and direct runs alternating so that load from other users of the
machine hits both alike; the minimum is the figure, the maximum is printed beside it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.cleanup import Pipeline, RemoveSpikes, clean, default_pipeline  # noqa: E402
from core.cleanup_changes import run_pipeline_measured  # noqa: E402
from core.io import read_mesh, write_mesh  # noqa: E402
from core.progress import run  # noqa: E402
from core.mesh import Mesh  # noqa: E402


def synthetic_scan(n_faces: int, seed: int = 0) -> Mesh:
    """An open, noisy head-sized sphere cap (about `n_faces` faces) with small holes, 3 islands and spikes, in mm."""
    import pyvista as pv

    rng = np.random.default_rng(seed)
    theta = int(np.sqrt(n_faces / 1.4))
    cap = pv.Sphere(radius=90.0, theta_resolution=theta, phi_resolution=int(0.7 * theta), start_phi=1.0, end_phi=100.0)
    vertices = np.asarray(cap.points, dtype=np.float64)
    faces = np.asarray(cap.regular_faces, dtype=np.int64)
    centroids = vertices[faces].mean(axis=1)
    keep = np.ones(len(faces), dtype=bool)
    for centre in vertices[rng.choice(len(vertices), 20, replace=False)]:  # small dropout holes
        keep &= np.linalg.norm(centroids - centre, axis=1) > 0.6
    faces = faces[keep]
    vertices = vertices + rng.normal(scale=0.05, size=vertices.shape)
    spikes = rng.choice(len(vertices), 50, replace=False)
    vertices[spikes] *= 1.08
    island = pv.Icosphere(radius=3.0, nsub=2)
    pieces_v, pieces_f = [vertices], [faces]
    offset = len(vertices)
    for k in range(3):
        pieces_v.append(np.asarray(island.points) + [60.0 * (k - 1), 0.0, 130.0])
        pieces_f.append(np.asarray(island.regular_faces) + offset)
        offset += island.n_points
    return Mesh(np.concatenate(pieces_v), np.concatenate(pieces_f))


# (filter, keyword arguments): the default pipeline's steps without remove_spikes, as core.cleanup calls them
DIRECT_FILTERS = (
    ("meshing_remove_duplicate_vertices", {}),  # remove_duplicates
    ("meshing_remove_duplicate_faces", {}),
    ("meshing_remove_unreferenced_vertices", {}),  # remove_unreferenced_vertices
    ("meshing_remove_connected_component_by_diameter", {"mincomponentdiag": 40.0, "removeunref": True}),  # small pieces
    ("meshing_repair_non_manifold_edges", {"method": "Remove Faces"}),  # repair_non_manifold
    ("meshing_repair_non_manifold_vertices", {"vertdispratio": 0.0}),
    ("meshing_close_holes", {"maxholesize": 30, "selfintersection": False, "refinehole": False}),  # close_holes
    ("meshing_re_orient_faces_coherently", {}),  # recompute_normals
)


def direct_pymeshlab(mesh: Mesh) -> tuple[float, int]:
    """:data:`DIRECT_FILTERS` on one MeshSet, arrays in and out, without Omote; (seconds, faces)."""
    import pymeshlab

    start = time.perf_counter()
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(mesh.vertices), face_matrix=mesh.faces.astype(np.int32)))
    for name, arguments in DIRECT_FILTERS:
        if "mincomponentdiag" in arguments:
            arguments = {**arguments, "mincomponentdiag": pymeshlab.PureValue(arguments["mincomponentdiag"])}
        getattr(meshset, name)(**arguments)
    current = meshset.current_mesh()
    vertices, faces = current.vertex_matrix(), current.face_matrix()
    return time.perf_counter() - start, len(faces)


def _spread(times: list[float]) -> str:
    return f"{min(times):.2f} s (max {max(times):.2f} s of {len(times)})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of each measurement (omote and direct alternating); the minimum is reported")
    args = parser.parse_args()
    import pymeshlab

    scan = synthetic_scan(args.faces)
    print(f"synthetic scan: {scan.n_vertices} vertices, {scan.n_faces} faces")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "scan.ply"
        write_mesh(path, scan)
        omote_reads, pml_reads = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            loaded = read_mesh(path)
            omote_reads.append(time.perf_counter() - start)
            assert loaded.n_faces == scan.n_faces
            start = time.perf_counter()
            meshset = pymeshlab.MeshSet()
            meshset.load_new_mesh(str(path))
            pml_faces = meshset.current_mesh().face_matrix()
            pml_reads.append(time.perf_counter() - start)
            del meshset, loaded
        print(f"binary PLY import ({path.stat().st_size / 1e6:.0f} MB): omote read_mesh {_spread(omote_reads)} "
              f"(target < 2 s); pymeshlab load_new_mesh + face_matrix {_spread(pml_reads)} ({len(pml_faces)} faces)")

    full_times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        cleaned = clean(scan)
        full_times.append(time.perf_counter() - start)
    print(f"default pipeline ({len(default_pipeline().steps)} steps) through omote: {_spread(full_times)} "
          f"(target < 10 s), {scan.n_faces} -> {cleaned.n_faces} faces")

    measured_times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        run(run_pipeline_measured(scan, default_pipeline()))
        measured_times.append(time.perf_counter() - start)
    print(f"default pipeline measured step by step (omote clean): {_spread(measured_times)}")

    comparable = Pipeline(tuple(s for s in default_pipeline().steps if not isinstance(s, RemoveSpikes)))
    omote_times, direct_times = [], []
    for _ in range(args.repeats):  # alternate, so that load from other users of the machine hits both alike
        start = time.perf_counter()
        omote_result = clean(scan, comparable)
        omote_times.append(time.perf_counter() - start)
        direct, direct_faces = direct_pymeshlab(scan)
        direct_times.append(direct)
    omote_time, direct_time = min(omote_times), min(direct_times)
    print(f"same steps without remove_spikes ({len(comparable.steps)} steps = {len(DIRECT_FILTERS)} pymeshlab filters): "
          f"omote {_spread(omote_times)} ({omote_result.n_faces} faces), pymeshlab direct {_spread(direct_times)} "
          f"({direct_faces} faces), overhead {100 * (omote_time / direct_time - 1):+.1f} % (target < 10 %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
