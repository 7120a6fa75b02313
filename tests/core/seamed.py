"""A clean, textured mesh with a uv seam, made from the default template: the texture atlas has two charts (the
subject's right and left halves), so the vertices on the midline have two texture coordinates each."""

from __future__ import annotations

import numpy as np

from core.mesh import Mesh, weld_seams


def _pattern(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(k, 3) uint8 colour of the face-wide pattern at unit coordinates u (left-right) and v (bottom-top)."""
    stripes = (np.floor(u * 24) + np.floor(v * 24)) % 2
    return np.stack([60 + 150 * stripes, 40 + 180 * u, 60 + 160 * v], axis=-1).astype(np.uint8)


def seamed_template_mesh(texture_size: int = 256) -> Mesh:
    """The default template (mm) with per-corner uv split along its midline and a texture drawn for both charts.

    The right half (x < 0) is mapped to u in [0, 0.45], the left half to u in [0.55, 1]: one vertex per position,
    the seam in ``wedge_uv``. The picture is continuous across the seam (both charts show the same pattern); the gap
    between the charts is black, so a triangle whose uv straddle it (a lost seam) shows black stripes."""
    from core.template import load_template

    template = load_template("default")
    vertices = np.asarray(template.vertices, dtype=np.float64)
    faces = np.asarray(template.faces)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    s = (vertices[:, 0] - low[0]) / (high[0] - low[0])  # 0 .. 1 across the face
    t = (vertices[:, 1] - low[1]) / (high[1] - low[1])
    left = vertices[faces].mean(axis=1)[:, 0] >= 0.0
    corner_s, corner_t = s[faces], t[faces]
    right_u = corner_s * 0.9  # s in [0, 0.5] -> u in [0, 0.45]
    left_u = 0.55 + (corner_s - 0.5) * 0.9  # s in [0.5, 1] -> u in [0.55, 1]
    wedge = np.stack([np.where(left[:, None], left_u, right_u), corner_t], axis=2)
    size = texture_size
    u, v = np.meshgrid((np.arange(size) + 0.5) / size, 1.0 - (np.arange(size) + 0.5) / size)
    s_of_u = np.where(u < 0.5, u / 0.9, 0.5 + (u - 0.55) / 0.9)
    texture = _pattern(np.clip(s_of_u, 0, 1), v)
    texture[:, (u[0] > 0.46) & (u[0] < 0.54)] = 0  # the gap between the charts (padded by 0.01): black where a seam is smeared
    return weld_seams(Mesh(vertices, faces, texture=texture, wedge_uv=wedge))


def seam_split(mesh: Mesh) -> Mesh:
    """`mesh` as a file with per-point uv stores it: the seam vertices duplicated (what the old reader produced)."""
    return mesh.split_at_seams()[0]
