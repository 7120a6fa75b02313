"""Reader fuzzing: valid seed files for every reader, hypothesis strategies that break them, and a child process
that runs the readers (tests/fuzz/worker.py) so that a segfault, a hang or a runaway allocation is seen, not suffered.

Used by tests/fuzz/test_fuzz_readers.py (a bounded number of cases) and benchmarks/fuzz_readers.py (a campaign).

A target is (name, reader, seed, member): the reader (a key of worker._readers()), the seed (a file, or a folder
of files), and for a folder the file in it that is mutated.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import select
import shutil
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[2]
CASE_TIMEOUT_S = 5.0
"""A case hangs when the reading processes used this much CPU time on it (not wall time: a busy machine must not
fail a case), or when they are stopped, or when they made no answer in WALL_FACTOR times as much wall time."""
WALL_FACTOR = 20.0
_POLL_S = 0.1


# -- seeds ---------------------------------------------------------------------------------------------------------


def _grid_mesh():
    from core.mesh import Mesh
    from tests.core.helpers import grid_template

    template = grid_template()
    rng = np.random.default_rng(1)
    vertices = template.vertices + rng.normal(size=template.vertices.shape)
    uv = (template.vertices[:, :2] - template.vertices[:, :2].min(0)) / np.ptp(template.vertices[:, :2], axis=0)
    colors = rng.integers(0, 255, size=(len(vertices), 3)).astype(np.uint8)
    return Mesh(vertices, template.faces, uv=uv, colors=colors), Mesh(vertices, template.faces)


def _gltf(vertices: np.ndarray, faces: np.ndarray) -> tuple[bytes, bytes]:
    """(.gltf with a data: buffer, .glb) of one triangle mesh."""
    positions = vertices.astype("<f4").tobytes()
    indices = faces.astype("<u2").tobytes()
    blob = positions + indices

    def spec(uri):
        buffer = {"byteLength": len(blob)} | ({"uri": uri} if uri else {})
        return {
            "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
            "buffers": [buffer],
            "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(positions)},
                            {"buffer": 0, "byteOffset": len(positions), "byteLength": len(indices)}],
            "accessors": [
                {"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
                 "min": vertices.min(0).tolist(), "max": vertices.max(0).tolist()},
                {"bufferView": 1, "componentType": 5123, "count": faces.size, "type": "SCALAR"},
            ],
        }

    gltf = json.dumps(spec("data:application/octet-stream;base64," + base64.b64encode(blob).decode())).encode()
    chunk = json.dumps(spec(None)).encode()
    chunk += b" " * (-len(chunk) % 4)
    blob_padded = blob + b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(chunk), 0x4E4F534A) + chunk + struct.pack("<II", len(blob_padded), 0x004E4942) + blob_padded
    glb = struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body
    return gltf, glb


def _vrml(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    points = ", ".join(f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in vertices)
    index = ", ".join(f"{a}, {b}, {c}, -1" for a, b, c in faces)
    return (f"#VRML V2.0 utf8\nShape {{ geometry IndexedFaceSet {{ coord Coordinate {{ point [ {points} ] }}\n"
            f"coordIndex [ {index} ] }} }}\n").encode()


def build_seeds(root: Path) -> dict[str, Path]:
    """Write one valid input per seed name under `root`; returns name -> file or folder."""
    from core.annotation import Annotation, SurfacePoint, export_pp, export_slicer, save_annotation
    from core.cleanup import default_pipeline
    from core.database import export_database
    from core.io import write_mesh
    from core.mesh import Mesh
    from core.pca import ShapeModel
    from core.template import load_template
    from core.workspace import Workspace
    from tests.core.helpers import grid_template, random_database

    root.mkdir(parents=True, exist_ok=True)
    seeds: dict[str, Path] = {}
    rich, plain = _grid_mesh()
    for suffix in (".ply", ".obj", ".stl", ".off", ".vtk", ".vtp"):
        seeds[f"mesh{suffix}"] = write_mesh(root / f"seed{suffix}", rich if suffix in (".ply", ".obj", ".vtk", ".vtp") else plain)
    v, f = plain.vertices, plain.faces
    ascii_ply = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x", "property float y",
                 "property float z", "property uchar red", "property uchar green", "property uchar blue",
                 f"element face {len(f) // 2}", "property list uchar int vertex_indices", "end_header"]
    ascii_ply += [f"{x:.5f} {y:.5f} {z:.5f} 10 20 30" for x, y, z in v]
    ascii_ply += [f"4 {a} {b} {c} {d}" for (a, b, c), (_, _, d) in zip(f[0::2], f[1::2])]
    seeds["mesh.ply_ascii"] = root / "ascii.ply"
    seeds["mesh.ply_ascii"].write_text("\n".join(ascii_ply) + "\n")
    stl = ["solid seed"] + [f"facet normal 0 0 1\nouter loop\n" + "".join(f"vertex {x} {y} {z}\n" for x, y, z in v[t])
                            + "endloop\nendfacet" for t in f] + ["endsolid seed"]
    seeds["mesh.stl_ascii"] = root / "ascii.stl"
    seeds["mesh.stl_ascii"].write_text("\n".join(stl) + "\n")
    seeds["mesh.coff"] = write_mesh(root / "colour.off", rich.__class__(v, f, colors=rich.colors))
    gltf, glb = _gltf(v, f)
    seeds["mesh.gltf"] = root / "seed.gltf"
    seeds["mesh.gltf"].write_bytes(gltf)
    seeds["mesh.glb"] = root / "seed.glb"
    seeds["mesh.glb"].write_bytes(glb)
    seeds["mesh.wrl"] = root / "seed.wrl"
    seeds["mesh.wrl"].write_bytes(_vrml(v, f))

    template = load_template("default")
    scan = Mesh(template.vertices, template.faces)
    annotation = Annotation.for_scan(scan, template, scan_path="scan.ply")
    rng = np.random.default_rng(2)
    for k, name in enumerate(list(template.landmarks)[:6]):
        annotation = annotation.with_landmark(name, SurfacePoint.on(scan, 100 * k + 7, [0.2, 0.3, 0.5]))
    line = next(iter(template.feature_lines))
    for k in range(4):
        annotation = annotation.add_point(line, SurfacePoint.on(scan, int(rng.integers(scan.n_faces)), [1 / 3] * 3))
    seeds["annotation"] = save_annotation(root / "annotation.json", annotation)
    seeds["pp"] = export_pp(root / "points.pp", annotation, "scan.ply")
    seeds["slicer"] = export_slicer(root / "points.mrk.json", annotation)
    seeds["landmarks"] = root / "landmarks.json"
    seeds["landmarks"].write_text(json.dumps({"landmarks": {n: p.position.tolist() for n, p in annotation.landmarks.items()}}))
    seeds["pipeline"] = default_pipeline().save(root / "pipeline.json")

    database = random_database(n_subjects=3)
    seeds["database"] = database.save(root / "database")
    seeds["template"] = grid_template().save(root / "template")
    export_database(random_database(n_subjects=2), root / "manifest")
    seeds["manifest"] = root / "manifest"
    seeds["model"] = ShapeModel.from_shapes(database.shapes, 3).save(root / "model.npz")

    folder = root / "workspace"
    with Workspace.create(folder) as workspace:
        scan_id = workspace.add_scan("scan", plain, subject="S000", posture="neutral")
        workspace.set_annotation(scan_id, {"format": "omote-annotation", "edit": 1})
        workspace.add_fit(scan_id, plain, "grid", {"k": 1}, {"mean": 0.5})
        workspace.add_estimate("S000", {"k": 5}, {"ok": True}, {"neutral": v})
        workspace.save_state({"scan": scan_id, "edits": [1, 2, 3]})
        workspace.autosave({"scan": scan_id, "edits": [1, 2, 3, 4]})
    seeds["workspace"] = folder
    return seeds


@dataclass(frozen=True)
class Target:
    name: str
    reader: str
    seed: str
    members: tuple[str, ...] = ()  # files of a folder seed to mutate (one is drawn); () for a file seed


TARGETS = [Target(f"read_mesh {name[5:]}", "mesh", name) for name in (
    "mesh.ply", "mesh.ply_ascii", "mesh.obj", "mesh.stl", "mesh.stl_ascii", "mesh.off", "mesh.coff", "mesh.vtk",
    "mesh.vtp", "mesh.gltf", "mesh.glb", "mesh.wrl")] + [
    Target("annotation json", "annotation", "annotation"),
    Target("annotation json (no template)", "annotation_plain", "annotation"),
    Target("MeshLab .pp", "pp", "pp"),
    Target("Slicer .mrk.json", "slicer", "slicer"),
    Target("landmarks json", "landmarks", "landmarks"),
    Target("cleanup pipeline", "pipeline", "pipeline"),
    Target("shape model .npz", "model", "model"),
    Target("template folder", "template", "template", ("template.json", "template.ply")),
    Target("database folder", "database", "database", ("database.json", "shapes.npy", "template/template.json")),
    Target("CSV manifest", "manifest", "manifest", ("manifest.csv", "manifest.csv", "S000_neutral.ply")),
    Target("workspace", "workspace", "workspace", ("workspace.sqlite", "workspace.sqlite", "meshes/scans/1.ply")),
]

# structured generators: files built from drawn numbers (NaN/Inf, huge, negative, degenerate faces, huge counts)
STRUCTURED = ["ply_ascii", "ply_binary", "obj", "off", "stl_ascii", "stl_binary"]


# -- strategies ----------------------------------------------------------------------------------------------------

_NUMBERS = [b"0", b"-1", b"-2147483648", b"2147483647", b"4294967295", b"4294967296", b"9223372036854775807",
            b"18446744073709551616", b"99999999999999999999999", b"1e308", b"1e999", b"-1e999", b"nan", b"NaN",
            b"inf", b"-inf", b"Infinity", b"1.#QNAN", b"0x10", b"1e-320", b"3.5", b""]
_BINARY_PATCHES = [struct.pack("<f", math.nan), struct.pack("<f", math.inf), struct.pack("<d", math.nan),
                   struct.pack("<d", -math.inf), struct.pack("<i", -1), struct.pack("<i", 2**31 - 1),
                   struct.pack("<I", 2**32 - 1), struct.pack(">i", 2**31 - 1), b"\xff", b"\x00\x00\x00\x00",
                   struct.pack("<q", 2**62)]
_JSON_VALUES = [None, True, -1, 0, 2**63, 10**30, 1e308, math.nan, math.inf, -math.inf, "", "x" * 50, "é\u0000",
                [], {}, [1, 2], [[1, 2, 3]], {"a": 1}, [math.nan, 0, 0], [0.5, 0.5, 0.5]]


def _number_spans(data: bytes) -> list[tuple[int, int]]:
    return [m.span() for m in re.finditer(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?", data[:200_000])]


@st.composite
def _byte_mutation(draw, data: bytes) -> bytes:
    kind = draw(st.sampled_from(["truncate", "flip", "number", "binary", "encoding", "splice", "random",
                                 "json"]))
    n = len(data)
    if kind == "truncate":
        return data[: draw(st.integers(0, max(n - 1, 0)))]
    if kind == "flip" and n:
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 8))):
            out[draw(st.integers(0, n - 1))] = draw(st.integers(0, 255))
        return bytes(out)
    if kind == "number":
        spans = _number_spans(data)
        if spans:
            out = data
            for _ in range(draw(st.integers(1, 3))):
                spans = _number_spans(out)
                if not spans:
                    break
                start, end = spans[draw(st.integers(0, len(spans) - 1))]
                # header counts sit early in the file: favour them half of the time
                if draw(st.booleans()):
                    start, end = spans[draw(st.integers(0, min(len(spans), 12) - 1))]
                out = out[:start] + draw(st.sampled_from(_NUMBERS)) + out[end:]
            return out
    if kind == "binary" and n:
        patch = draw(st.sampled_from(_BINARY_PATCHES))
        at = draw(st.integers(0, n - 1))
        return data[:at] + patch + data[at + len(patch):]
    if kind == "encoding":
        how = draw(st.sampled_from(["utf16", "latin1", "bom", "nul", "invalid"]))
        if how == "utf16":
            return data.decode("latin-1").encode("utf-16")
        at = draw(st.integers(0, n))
        insert = {"latin1": "é".encode("latin-1"), "bom": b"\xef\xbb\xbf", "nul": b"\x00", "invalid": b"\xc3\x28\xff"}[how]
        return data[:at] + insert + data[at:]
    if kind == "splice" and n:
        a, b = sorted((draw(st.integers(0, n)), draw(st.integers(0, n))))
        return data[:a] + data[b:] if draw(st.booleans()) else data[:b] + data[a:b] * draw(st.integers(1, 3)) + data[b:]
    if kind == "json":
        try:
            spec = json.loads(data)
        except (ValueError, UnicodeDecodeError):
            spec = None
        if spec is not None:
            return json.dumps(_mutate_json(draw, spec)).encode()
    keep = draw(st.integers(0, min(n, 64)))
    return data[:keep] + draw(st.binary(min_size=0, max_size=2048))


def _mutate_json(draw, spec):
    """Replace one value found by a random walk into `spec` with a hostile one."""
    if isinstance(spec, dict) and spec and draw(st.integers(0, 3)):
        key = draw(st.sampled_from(sorted(spec, key=str)))
        return {**spec, key: _mutate_json(draw, spec[key])}
    if isinstance(spec, list) and spec and draw(st.integers(0, 3)):
        i = draw(st.integers(0, len(spec) - 1))
        return spec[:i] + [_mutate_json(draw, spec[i])] + spec[i + 1:]
    return draw(st.sampled_from(_JSON_VALUES))


@st.composite
def mutated(draw, data: bytes) -> bytes:
    for _ in range(draw(st.integers(1, 3))):
        data = draw(_byte_mutation(data))
    return data


_hostile_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                           st.sampled_from([math.nan, math.inf, -math.inf, 1e38, -0.0]))
_hostile_index = st.one_of(st.integers(-5, 12), st.sampled_from([-2**31, 2**31 - 1, 2**32, 2**63 - 1, 10**20]))


@st.composite
def structured_mesh(draw, kind: str) -> tuple[str, bytes]:
    """(suffix, bytes) of a mesh file built from drawn vertices, faces and declared counts."""
    vertices = draw(st.lists(st.tuples(_hostile_float, _hostile_float, _hostile_float), max_size=12))
    faces = draw(st.lists(st.lists(_hostile_index, min_size=0, max_size=5), max_size=12))
    n_v = draw(st.one_of(st.just(len(vertices)), _hostile_index))
    n_f = draw(st.one_of(st.just(len(faces)), _hostile_index))
    fmt = lambda x: repr(float(x))  # noqa: E731
    if kind == "ply_ascii":
        lines = ["ply", "format ascii 1.0", f"element vertex {n_v}", "property float x", "property float y",
                 "property float z", f"element face {n_f}", "property list uchar int vertex_indices", "end_header"]
        lines += [" ".join(map(fmt, p)) for p in vertices] + [" ".join(map(str, [len(f), *f])) for f in faces]
        return ".ply", ("\n".join(lines) + "\n").encode()
    if kind == "ply_binary":
        count_type = draw(st.sampled_from(["uchar", "int", "uint"]))
        header = ["ply", "format binary_little_endian 1.0", f"element vertex {n_v}", "property float x",
                  "property float y", "property float z", f"element face {n_f}",
                  f"property list {count_type} int vertex_indices", "end_header"]
        body = b"".join(struct.pack("<3f", *p) for p in vertices)
        code = {"uchar": "<B", "int": "<i", "uint": "<I"}[count_type]
        for f in faces:
            body += struct.pack(code, len(f)) + b"".join((i % 2**32).to_bytes(4, "little") for i in f)
        return ".ply", ("\n".join(header) + "\n").encode() + body
    if kind == "obj":
        lines = [f"v {' '.join(map(fmt, p))}" for p in vertices] + [f"f {' '.join(map(str, f))}" for f in faces]
        return ".obj", ("\n".join(lines) + "\n").encode()
    if kind == "off":
        lines = ["OFF", f"{n_v} {n_f} 0"] + [" ".join(map(fmt, p)) for p in vertices]
        lines += [" ".join(map(str, [len(f), *f])) for f in faces]
        return ".off", ("\n".join(lines) + "\n").encode()
    if kind == "stl_ascii":
        corners = [" ".join(map(fmt, p)) for p in vertices]
        body = "".join(f"facet normal 0 0 0\nouter loop\n" + "".join(f"vertex {c}\n" for c in corners[i:i + 3])
                       + "endloop\nendfacet\n" for i in range(0, len(corners), 3))
        return ".stl", f"solid s\n{body}endsolid s\n".encode()
    corners = [p for p in vertices]
    triangles = [corners[i:i + 3] for i in range(0, len(corners) - 2, 3)]
    declared = draw(st.one_of(st.just(len(triangles)), st.integers(0, 2**32 - 1)))
    body = b"".join(b"\0" * 12 + b"".join(struct.pack("<3f", *c) for c in t) + b"\0\0" for t in triangles)
    return ".stl", b"\0" * 80 + struct.pack("<I", declared) + body


# -- the child process -----------------------------------------------------------------------------------------------


class Worker:
    """A child process running readers on paths; restarted after a crash or a hang."""

    def __init__(self, memory_mb: int = 2048) -> None:
        self.memory_mb = memory_mb
        self.process: subprocess.Popen | None = None
        self.peak_rss_mb = 0.0
        self.restarts = 0

    def _start(self) -> None:
        read_fd, write_fd = os.pipe()
        env = {**os.environ, "OMOTE_FUZZ_MEMORY_MB": str(self.memory_mb), "PYTHONPATH": str(REPO),
               "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self.process = subprocess.Popen([sys.executable, "-m", "tests.fuzz.worker", str(write_fd)], cwd=REPO,
                                        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                        pass_fds=(write_fd,), env=env, text=True)
        os.close(write_fd)
        self._answers = os.fdopen(read_fd, "r")
        reply = self._read(120.0)
        if reply is None or reply.get("outcome") != "ready":
            raise RuntimeError(f"the fuzz worker did not start: {reply}")

    def _read(self, timeout: float) -> dict | None:
        ready, _, _ = select.select([self._answers], [], [], timeout)
        if not ready:
            return None
        line = self._answers.readline()
        return json.loads(line) if line else {"outcome": "eof"}

    def run(self, reader: str, path: Path, timeout: float = CASE_TIMEOUT_S) -> dict:
        if self.process is None or self.process.poll() is not None:
            self._start()
        try:
            self.process.stdin.write(json.dumps({"reader": reader, "path": str(path)}) + "\n")
            self.process.stdin.flush()
        except BrokenPipeError:
            return self._died()
        reply = self._wait_for_answer(timeout)
        if reply.get("outcome") == "hang":
            self.stop()
            return reply
        if reply["outcome"] == "eof":
            return self._died()
        self.peak_rss_mb = max(self.peak_rss_mb, reply.get("maxrss_mb", 0.0))
        return reply

    def _wait_for_answer(self, timeout: float) -> dict:
        """The worker's answer, or ``{"outcome": "hang"}`` once the worker and its children (the VTK reading server
        and its forked readers) used `timeout` seconds of CPU time on this case, are stopped, or gave no answer in
        WALL_FACTOR * `timeout` seconds of wall time (blocked without using the CPU)."""
        started = time.monotonic()
        cpu_before, _ = _tree_cpu(self.process.pid)
        while True:
            reply = self._read(_POLL_S)
            if reply is not None:
                return reply
            cpu, state = _tree_cpu(self.process.pid)
            used = max(0.0, cpu - cpu_before) if cpu is not None else time.monotonic() - started
            waited = time.monotonic() - started
            if used > timeout:
                return {"outcome": "hang", "message": f"no answer after {used:.1f} s of CPU time (limit {timeout} s)"}
            if state in ("T", "t"):
                return {"outcome": "hang", "message": f"the reader process is stopped (after {waited:.1f} s)"}
            if waited > WALL_FACTOR * timeout:
                return {"outcome": "hang", "message": f"no answer within {waited:.0f} s (blocked: {used:.1f} s of "
                                                      "CPU time)"}

    def _died(self) -> dict:
        code = self.process.wait(timeout=10)
        self.process = None
        self.restarts += 1
        return {"outcome": "crash", "message": f"the reader process died with exit status {code}"}

    def stop(self) -> None:
        if self.process is not None:
            self.process.kill()
            self.process.wait(timeout=10)
            self.process = None
            self.restarts += 1


def _tree_cpu(pid: int) -> tuple[float | None, str]:
    """(CPU seconds used by `pid` and its live descendants, including their reaped children; `pid`'s state letter),
    from /proc; (None, "") where /proc is not available."""
    ticks = os.sysconf("SC_CLK_TCK")
    parents: dict[int, int] = {}
    seconds: dict[int, float] = {}
    state = ""
    try:
        entries = [entry for entry in os.listdir("/proc") if entry.isdigit()]
    except OSError:
        return None, ""
    for entry in entries:
        try:
            with open(f"/proc/{entry}/stat") as stream:
                text = stream.read()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2:].split()  # after "pid (name) ": state ppid ... utime stime cutime cstime
        number = int(entry)
        parents[number] = int(fields[1])
        seconds[number] = sum(int(value) for value in fields[11:15]) / ticks
        if number == pid:
            state = fields[0]
    if pid not in seconds:
        return None, ""
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [child for child, of in parents.items() if of == parent and child not in tree]
        tree.update(children)
        frontier.extend(children)
    return sum(seconds[number] for number in tree), state


def prepare_case(seeds: dict[str, Path], target: Target, member: str, content: bytes, folder: Path) -> Path:
    """A fresh copy of the target's seed in `folder` with `member` (or the seed file itself) replaced by `content`."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    seed = seeds[target.seed]
    if seed.is_dir():
        case = folder / seed.name
        shutil.copytree(seed, case)
        (case / member).write_bytes(content)
        for stale in ("workspace.sqlite-wal", "workspace.sqlite-shm"):
            (case / stale).unlink(missing_ok=True)
        return case
    case = folder / seed.name
    case.write_bytes(content)
    return case


def member_bytes(seeds: dict[str, Path], target: Target, member: str) -> bytes:
    seed = seeds[target.seed]
    return (seed / member).read_bytes() if seed.is_dir() else seed.read_bytes()
