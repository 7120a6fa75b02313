"""Every reader fed broken inputs (hypothesis): the result is a valid object or an OmoteError, never another
exception, a crash of the reading process, a hang (5 s of CPU time, harness.CASE_TIMEOUT_S: a busy machine does not
make a case fail) or an allocation past a 2 GB address-space cap.

Bounded for CI: OMOTE_FUZZ_EXAMPLES examples per target (default 30). benchmarks/fuzz_readers.py runs the same
targets for longer.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzz import harness

EXAMPLES = int(os.environ.get("OMOTE_FUZZ_EXAMPLES", "30"))
_settings = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                     suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return harness.build_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


@pytest.fixture(scope="module")
def worker():
    w = harness.Worker()
    yield w
    w.stop()


def _check(reply: dict, what: str, path=None) -> None:
    if reply["outcome"] not in ("ok", "omote") and path is not None:  # keep the input for a reproduction
        import shutil

        kept = path.parent.parent / "failures" / f"{reply['outcome']}_{path.name}"
        kept.parent.mkdir(exist_ok=True)
        (shutil.copytree if path.is_dir() else shutil.copy)(path, kept, **({"dirs_exist_ok": True} if path.is_dir() else {}))
        what += f"; input kept in {kept}"
    assert reply["outcome"] in ("ok", "omote"), (
        f"{what}: {reply['outcome']}: {reply.get('type', '')}: {reply.get('message', '')}\n{reply.get('traceback', '')}")


def test_seeds_are_valid(seeds, worker, tmp_path):
    """The unbroken seeds read without error (else the fuzzing below only tests the first check)."""
    for target in harness.TARGETS:
        member = target.members[0] if target.members else ""
        case = harness.prepare_case(seeds, target, member, harness.member_bytes(seeds, target, member), tmp_path / "c")
        reply = worker.run(target.reader, case, timeout=30)
        assert reply["outcome"] == "ok", f"{target.name}: {reply}"


@pytest.mark.parametrize("target", harness.TARGETS, ids=lambda t: t.name)
def test_reader_survives_broken_input(target, seeds, worker, tmp_path):
    @_settings
    @given(data=st.data())
    def case(data):
        member = data.draw(st.sampled_from(target.members)) if target.members else ""
        content = data.draw(harness.mutated(harness.member_bytes(seeds, target, member)))
        path = harness.prepare_case(seeds, target, member, content, tmp_path / "case")
        _check(worker.run(target.reader, path), f"{target.name} ({member or path.name}, {len(content)} bytes)", path)

    case()


@pytest.mark.parametrize("kind", harness.STRUCTURED)
def test_read_mesh_survives_hostile_numbers(kind, worker, tmp_path):
    @_settings
    @given(spec=harness.structured_mesh(kind))
    def case(spec):
        suffix, content = spec
        path = tmp_path / f"case{suffix}"
        path.write_bytes(content)
        _check(worker.run("mesh", path), f"{kind} ({len(content)} bytes)", path)

    case()


def test_worker_sees_a_crash_and_a_hang(worker, tmp_path):
    """The harness can fail: a reader that kills its process, and one that never answers, are reported."""
    import signal

    assert worker.run("mesh", tmp_path / "missing.ply")["outcome"] == "omote"
    os.kill(worker.process.pid, signal.SIGSEGV)
    assert worker.run("mesh", tmp_path / "missing.ply")["outcome"] == "crash"
    worker.run("mesh", tmp_path / "missing.ply")  # restarted
    os.kill(worker.process.pid, signal.SIGSTOP)
    assert worker.run("mesh", tmp_path / "missing.ply", timeout=1.0)["outcome"] == "hang"


def test_a_hang_is_measured_in_cpu_time_not_wall_time(worker):
    """Under load a case may wait for the CPU: waiting is not a hang (it failed CI as "no answer within 5.0 s"),
    spinning is."""
    assert worker.run("sleep", "1.5", timeout=0.5)["outcome"] == "ok"
    reply = worker.run("spin", "30", timeout=0.5)
    assert reply["outcome"] == "hang" and "s of CPU time" in reply["message"], reply
    assert worker.run("sleep", "0", timeout=0.5)["outcome"] == "ok"  # restarted


def test_legacy_vtk_with_a_bad_version_line_is_refused(seeds, worker, tmp_path):
    """Found by the fuzzer: VTK's legacy reader segfaults on '# vtk DataFile Version 51.1' (now checked first)."""
    seed = seeds["mesh.vtk"].read_bytes()
    for version in (b"51.1", b"5"):
        path = tmp_path / f"v{version.decode()}.vtk"
        path.write_bytes(seed.replace(b"Version 5.1", b"Version " + version, 1))
        reply = worker.run("mesh", path)
        assert reply["outcome"] == "omote" and "not a .vtk file" in reply["message"], reply


CASES = Path(__file__).parent / "cases"


@pytest.mark.parametrize("name", ["vtp_abort_1.vtp", "vtp_abort_2.vtp", "vtp_abort_3.vtp"])
def test_vtp_that_aborts_vtk_is_a_mesh_error(name, tmp_path):
    """Found by the fuzzer: VTK's XML reader throws an uncaught std::length_error (abort) on these .vtp files. They
    are read in a child process, so the abort is a MeshError naming the signal, and this process lives on."""
    from core.errors import MeshError
    from core.io import read_mesh

    with pytest.raises(MeshError, match=r"VTK could not read .*: the reader crashed \(signal 6, SIGABRT\)"):
        read_mesh(CASES / name)


@pytest.mark.parametrize("name", ["gltf_abort_1.gltf", "gltf_abort_2.gltf"])
def test_gltf_whose_json_is_not_an_object_is_refused(name, worker):
    """Found by the fuzzer: VTK's glTF reader aborts (nlohmann::json type_error) on valid JSON that is not an object."""
    reply = worker.run("mesh", CASES / name)
    assert reply["outcome"] == "omote" and "not a glTF file" in reply["message"], reply


def test_vtk_reader_child_limits(tmp_path):
    """A VTK read over its time limit is stopped with a clear error; a normal file still reads afterwards, also after
    the reading server was killed from outside."""
    import signal

    from core import io
    from core.io import vtk
    from core.errors import MeshError
    from core.mesh import Mesh

    path = io.write_mesh(tmp_path / "square.vtp", Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], [[0, 1, 2], [1, 3, 2]]))
    with pytest.raises(MeshError, match=r"took over 0.0001 s and was stopped"):
        io.read_mesh(path, limits=io.ReadLimits(vtk_timeout_s=0.0001))
    assert io.read_mesh(path).n_faces == 2
    os.kill(vtk._VTK_SERVER.pid, signal.SIGKILL)
    vtk._VTK_SERVER._child.handle[0].wait()
    mesh = io.read_mesh(path)
    assert mesh.n_faces == 2 and np.allclose(mesh.vertices[3], [1, 1, 0])
