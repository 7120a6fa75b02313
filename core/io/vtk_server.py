"""The VTK reading server of :mod:`core.io`: ``python -m core.io.vtk_server REPLY_FD``.

Started once per process by ``core.io.vtk._VtkServer`` (a fresh interpreter: nothing of the caller's state, Qt or
threads, is inherited). It imports pyvista once, then for each request line on stdin
(``{"path", "out", "limits"}``, JSON) forks a child that reads the file with VTK (``core.io.vtk.vtk_child``: it sets
its own time and address-space limits and writes the arrays to ``out``), waits for it at most ``limits
["vtk_timeout_s"]`` seconds (killing it after that) and answers one JSON line on REPLY_FD: ``{"exit": code}``,
``{"signal": number}`` or ``{"timeout": true}``. A crash of VTK kills only that child. The server ends when its
stdin closes (its parent ended).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # fork from a single-threaded process
os.environ.setdefault("OMP_NUM_THREADS", "1")


def _wait(pid: int, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    pause = 0.0005
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            if os.WIFSIGNALED(status):
                return {"signal": os.WTERMSIG(status)}
            return {"exit": os.WEXITSTATUS(status)}
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return {"timeout": True}
        time.sleep(pause)
        pause = min(pause * 2, 0.02)


def main() -> int:
    replies = os.fdopen(int(sys.argv[1]), "w", buffering=1)
    import numpy  # noqa: F401
    import pyvista  # noqa: F401

    from core.io import vtk

    replies.write(json.dumps({"ready": True}) + "\n")
    for line in sys.stdin:
        request = json.loads(line)
        limits = vtk.ReadLimits(**request["limits"])
        pid = os.fork()
        if pid == 0:  # the reading child
            code = 0
            try:
                vtk.vtk_child(request["path"], limits, request["out"])
            except BaseException:  # noqa: BLE001 - vtk_child stores every exception; this is e.g. a failed write
                code = 3
            finally:
                os._exit(code)
        replies.write(json.dumps(_wait(pid, limits.vtk_timeout_s)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
