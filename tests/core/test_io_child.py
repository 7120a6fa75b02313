"""core.child_process.LazyChild: the one life cycle of Omote's child processes (core.io's VTK reading server and the
desktop app's pymeshlab process)."""

from __future__ import annotations

import os
import signal
import subprocess

from core.child_process import LazyChild, child_environment, fresh_interpreter


def test_started_once_again_after_it_died_and_stopped():
    started = []

    def start():
        started.append(subprocess.Popen(["sleep", "60"]))
        return started[-1]

    def stop(process):
        process.kill()
        process.wait()

    child = LazyChild(start, stop, alive=lambda process: process.poll() is None)
    assert child.handle is None
    first = child.get()
    assert child.get() is first and len(started) == 1
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    second = child.get()  # died: started again
    assert second is not first and len(started) == 2
    child.stop()
    assert child.handle is None and second.poll() is not None
    child.stop()  # stopping twice is fine


def test_a_fresh_interpreter_imports_this_checkouts_core():
    import core

    assert child_environment()["PYTHONPATH"].split(os.pathsep)[0] == os.path.dirname(os.path.dirname(core.__file__))
    process = fresh_interpreter("core.errors", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = process.communicate(timeout=60)
    assert process.returncode == 0, err


def test_the_vtk_reading_server_uses_it(tmp_path):
    from core.io import read_mesh, vtk, write_mesh
    from core.mesh import Mesh

    path = write_mesh(tmp_path / "t.vtp", Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]))
    assert read_mesh(path).n_faces == 1
    assert isinstance(vtk._VTK_SERVER._child, LazyChild) and vtk._VTK_SERVER.pid is not None


def test_the_desktop_apps_cleanup_process_uses_it():
    """gui.cleanup_process (no Qt) on LazyChild: Cancel (closing the job) stops the child, the next job starts one."""
    import time

    from gui import cleanup_process

    job = cleanup_process.in_child(time.sleep, (30,), "sleeping")
    next(job)
    first = cleanup_process._CHILD.handle
    assert isinstance(cleanup_process._CHILD, LazyChild) and first is not None
    job.close()  # Cancel
    assert cleanup_process._CHILD.handle is None
    job = cleanup_process.in_child(abs, (-3,), "abs")
    while True:
        try:
            next(job)
        except StopIteration as stop:
            assert stop.value == 3
            break
    assert cleanup_process._CHILD.handle is not None and cleanup_process._CHILD.handle is not first
    cleanup_process.stop_child()
