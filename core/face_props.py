"""Render props: eyeballs behind the eye openings and a dark mouth interior (with teeth) behind the lips.

The generic mesh has holes at the eyes and the mouth; drawn alone, a face shows the background through them. Every
picture of a face (the contact sheets of benchmarks/render_contact_sheet.py, the Estimate grid, the Animate and
Database views) draws these props behind the holes so the face reads as one. They are not part of the mesh, are
never exported, and follow each shape: each prop is an ellipsoid placed from the shape's feature lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.template import Template

SCLERA = (0.93, 0.92, 0.88)
IRIS = (0.25, 0.17, 0.12)
MOUTH_INTERIOR = (0.30, 0.08, 0.08)
TEETH = (0.92, 0.90, 0.82)
SOCKET = (0.32, 0.21, 0.19)
PROP_COLOURS = {"socket_left": SOCKET, "eye_left": SCLERA, "iris_left": IRIS,
                "socket_right": SOCKET, "eye_right": SCLERA, "iris_right": IRIS,
                "mouth_interior": MOUTH_INTERIOR, "teeth": TEETH}
PROP_NAMES = tuple(PROP_COLOURS)


@dataclass(frozen=True)
class Prop:
    """An axis-aligned ellipsoid: centre (3,) and radii (3,) in mm, colour (3,) RGB in 0..1."""

    name: str
    centre: np.ndarray
    radii: np.ndarray
    colour: tuple[float, float, float]


def has_props(template: Template) -> bool:
    """Whether the template names the feature lines the props are placed from (eye_left, eye_right, mouth)."""
    return all(name in template.feature_lines for name in ("eye_left", "eye_right", "mouth"))


def face_props(vertices: np.ndarray, template: Template) -> tuple[Prop, ...]:
    """The props for one shape in `template`'s topology, facing +z (the template's frame); () when the template
    lacks the feature lines (see has_props).

    Parameters
    ----------
    vertices : (n_vertices, 3) float, mm

    Returns
    -------
    Props in the order of PROP_NAMES.
    """
    if not has_props(template):
        return ()
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape != (template.n_vertices, 3):
        raise ValueError(f"vertices must be ({template.n_vertices}, 3), got {vertices.shape}")
    props = []
    for side in ("left", "right"):
        rim = vertices[list(template.feature_lines[f"eye_{side}"].vertices)]
        # a ball as wide as the opening plus 2 mm and 12 mm deep, its front 1 mm behind the lids' mean: at the
        # eye's corners it lies a few mm behind them, so it stays inside the head when the face is seen turned
        half_width, half_height = np.ptp(rim[:, 0]) / 2, np.ptp(rim[:, 1]) / 2
        radii = np.array([half_width + 2.0, 12.0, 12.0])
        centre = np.array([rim[:, 0].mean(), rim[:, 1].mean(), rim[:, 2].mean() - 1.0 - radii[2]])
        # a flat shadowed socket behind the lids fills what the ball leaves open at the corners
        props.append(Prop(f"socket_{side}", rim.mean(0) - [0.0, 0.0, 9.0],
                          np.array([half_width + 0.5, half_height + 2.0, 3.0]), SOCKET))
        props.append(Prop(f"eye_{side}", centre, radii, SCLERA))
        props.append(Prop(f"iris_{side}", centre + [0.0, 0.0, radii[2] - 3.7], np.full(3, 5.2), IRIS))
    lips = vertices[list(template.feature_lines["mouth"].vertices)]
    middle, width = lips.mean(0), np.ptp(lips[:, 0])
    height = max(np.ptp(lips[:, 1]), 4.0) * 0.9 + 6.0
    props.append(Prop("mouth_interior", middle - [0.0, 0.0, 16.0], np.array([width * 0.5, height, 14.0]),
                      MOUTH_INTERIOR))
    props.append(Prop("teeth", middle - [0.0, 0.0, 9.0], np.array([width * 0.36, 7.0, 8.0]), TEETH))
    return tuple(props)
