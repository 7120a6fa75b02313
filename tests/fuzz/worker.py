"""Child process of the reader fuzzer: reads one case per line on stdin, answers one JSON line per case on the fd
given as argv[1].

A case is ``{"reader": name, "path": file or folder}``; the answer is ``{"outcome": "ok" | "omote" | "bug",
"type": exception type, "message": ..., "maxrss_mb": ...}``. "bug" is any exception that is not an OmoteError,
MemoryError included (the address space is capped at ``OMOTE_FUZZ_MEMORY_MB``, default 2048, so an unbounded
allocation shows up as one), and also a result that is not a valid object (NaN vertices, faces out of range).
A segfault or a hang is seen by the parent (exit status, per-case timeout).
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
import traceback

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def _readers():
    import numpy as np

    from core.annotation import import_pp, import_slicer, load_annotation, read_landmarks_json
    from core.cleanup import Pipeline
    from core.database import FaceDatabase, import_manifest, read_manifest
    from core.io import read_mesh
    from core.mesh import Mesh
    from core.pca import ShapeModel
    from core.progress import run
    from core.template import Template, load_template
    from core.workspace import Workspace

    template = load_template("default")
    scan = Mesh(template.vertices, template.faces)

    def mesh(path):
        result = read_mesh(path, allow_point_cloud=True)
        vertices, faces = np.asarray(result.vertices), np.asarray(result.faces)
        if not np.isfinite(vertices).all():
            raise AssertionError("read_mesh returned NaN/Inf vertices")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise AssertionError("read_mesh returned faces outside the vertices")
        return result

    def database(path):
        db = FaceDatabase.load(path)
        db.summary()
        float(np.asarray(db.shapes, dtype=np.float64).sum())
        return db

    def manifest(folder):
        path = os.path.join(folder, "manifest.csv")
        read_manifest(path)
        return run(import_manifest(path, align="none"))

    def workspace(path):
        ws = Workspace.open(path)
        try:
            for s in ws.scans():
                ws.annotation(s.id)
                ws.cleaned_scans(s.id)
            ws.fits()
            for e in ws.estimates():
                ws.estimate_shapes(e.id)
            ws.saved_state()
            ws.recovery_state()
            ws.database_path()
        finally:
            ws.close()

    def model(path):
        m = ShapeModel.load(path)
        m.instance(np.zeros(m.n_components))
        return m

    return {
        "mesh": mesh,
        "annotation": lambda path: load_annotation(path, template, scan),
        "annotation_plain": lambda path: load_annotation(path),
        "pp": lambda path: import_pp(path, scan, template),
        "slicer": lambda path: import_slicer(path, scan, template),
        "landmarks": read_landmarks_json,
        "database": database,
        "manifest": manifest,
        "workspace": workspace,
        "model": model,
        "template": Template.load,
        "pipeline": Pipeline.load,
        "sleep": lambda seconds: time.sleep(float(seconds)),  # the harness's own test: waiting is not a hang
        "spin": _spin,  # ... spinning is
    }


def _spin(seconds) -> None:
    end = time.process_time() + float(seconds)
    while time.process_time() < end:
        pass


def main() -> int:
    answers = os.fdopen(int(sys.argv[1]), "w", buffering=1)
    limit = int(os.environ.get("OMOTE_FUZZ_MEMORY_MB", "2048")) * 1024**2
    from core.errors import OmoteError

    readers = _readers()  # imports VTK, pymeshlab, ... before the cap (their mappings are not the readers' doing)
    import pyvista  # noqa: F401  (read_mesh imports it lazily for .vtk/.vtp/.gltf/.wrl)
    import vtk  # noqa: F401

    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # VTK and pymeshlab print; keep the answers' channel clean
    answers.write(json.dumps({"outcome": "ready"}) + "\n")
    for line in sys.stdin:
        case = json.loads(line)
        reply = {"outcome": "ok"}
        try:
            readers[case["reader"]](case["path"])
        except OmoteError as error:
            reply = {"outcome": "omote", "type": type(error).__name__, "message": str(error)[:300]}
        except BaseException as error:  # noqa: BLE001 - every other exception is what the fuzzer looks for
            reply = {"outcome": "bug", "type": type(error).__name__, "message": str(error)[:300],
                     "traceback": traceback.format_exc()[-3000:]}
        reply["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        answers.write(json.dumps(reply) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
