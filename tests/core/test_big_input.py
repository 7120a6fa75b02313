"""Big inputs: a scan over the face limit is refused before its body is loaded, with a message offering decimation,
and without the memory its declared size would take. (The 5M-face file itself is left to a benchmark; here a
small limit stands in for it.)"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from core.errors import MeshError
from core.io import ReadLimits, read_mesh, write_mesh
from core.mesh import Mesh


def _grid(n: int) -> Mesh:
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(n * n)])
    a = (np.arange(n - 1)[None, :] + n * np.arange(n - 1)[:, None]).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return Mesh(vertices, faces)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl", ".off"])
def test_over_the_face_limit_is_refused_with_decimation_advice(suffix, tmp_path):
    path = write_mesh(tmp_path / f"scan{suffix}", _grid(60))  # 6962 faces
    with pytest.raises(MeshError, match=r"(?i)decimate"):
        read_mesh(path, limits=ReadLimits(max_faces=5000))
    assert read_mesh(path, limits=ReadLimits(max_faces=7000)).n_faces == 6962


def test_a_header_declaring_5m_faces_is_refused_cheaply(tmp_path):
    """A PLY header claiming 5M faces (a 5M-face scan's header) over a limit of 4M: refused, memory stays small."""
    path = tmp_path / "big.ply"
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 2500000\nproperty float x\nproperty float y\n"
              "property float z\nelement face 5000000\nproperty list uchar int vertex_indices\nend_header\n")
    path.write_bytes(header.encode() + b"\0" * 1024)
    # the child's own peak (VmHWM: its address space's high-water mark, new at exec); getrusage's ru_maxrss would
    # carry over the parent's peak across fork + exec (a pytest worker that has held 1.4 GB reads as 1.4 GB)
    script = textwrap.dedent(f"""
        from core.errors import MeshError
        from core.io import ReadLimits, read_mesh
        try:
            read_mesh({str(path)!r}, limits=ReadLimits(max_faces=4_000_000))
        except MeshError as error:
            print(error)
        with open("/proc/self/status") as status:
            print(next(line.split()[1] for line in status if line.startswith("VmHWM:")))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    message, peak_kb = result.stdout.strip().splitlines()
    assert "5000000 faces" in message and "decimate" in message, message
    assert 0 < int(peak_kb) < 1024 * 1024, f"{int(peak_kb) / 1024:.0f} MB"
