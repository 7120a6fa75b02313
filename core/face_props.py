"""Render props: eyeballs behind the eye openings and a dark mouth interior (with teeth) behind the lips.

The generic mesh has holes at the eyes and the mouth; drawn alone, a face shows the background through them. Every
picture of a face (the contact sheets of benchmarks/render_contact_sheet.py, the Estimate grid, the Animate and
Database views) draws these props behind the holes so the face reads as one. They are not part of the mesh, are
never exported, and follow each shape: each prop is an ellipsoid placed from the shape's feature lines. An eyeball
is turned like its opening and pushed back behind the lids and the skin around them, so only the opening shows it.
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


EYE_MARGIN_MM = 2.0  # the eyeball's outline beyond the eye opening, each side (hidden behind the lids)
EYE_DEPTH_MM = 12.0  # the eyeball's radius along its axis (about an eye's)
EYE_CLEARANCE_MM = 0.5  # its front at least this far behind the lids and the skin around the opening
IRIS_RADIUS_MM = 5.2
IRIS_AHEAD_MM = 1.5  # the iris's front before the eyeball's


@dataclass(frozen=True)
class Prop:
    """An ellipsoid: centre (3,) and radii (3,) in mm along its axes, colour (3,) RGB in 0..1.

    axes : (3, 3) its axes as columns (world = centre + axes @ local); None: the template's x, y, z.
    """

    name: str
    centre: np.ndarray
    radii: np.ndarray
    colour: tuple[float, float, float]
    axes: np.ndarray | None = None

    def points(self, unit: np.ndarray) -> np.ndarray:
        """Points (k, 3) of the unit sphere centred at 0 moved onto this ellipsoid."""
        scaled = np.asarray(unit, dtype=np.float64) * self.radii
        return (scaled if self.axes is None else scaled @ self.axes.T) + self.centre

    def normals(self, unit: np.ndarray) -> np.ndarray:
        """The ellipsoid's unit normals (k, 3) at ``points(unit)``."""
        normals = np.asarray(unit, dtype=np.float64) / self.radii
        if self.axes is not None:
            normals = normals @ self.axes.T
        return normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _eyeball(vertices: np.ndarray, rim: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An eyeball behind the eye opening `rim` ((m, 3) lid vertices) of the face `vertices` ((n, 3)): its centre,
    radii, axes (columns) and its iris's centre.

    The opening is turned: its outer corner lies well behind its inner one (the eye faces forward and out), so the
    ball is turned the same way about the vertical (its x axis along the rim's depth slope). Its outline is the
    opening plus EYE_MARGIN_MM; it is pushed back until its front, and its iris's (which looks along +z), lie
    EYE_CLEARANCE_MM behind every vertex of the face in front of them: the lids and the skin around the opening
    hide all of it but what the opening shows (an axis-aligned ball in front of the lids' mean came through the
    skin around the opening by 2.5-5.5 mm and looked far too large for it)."""
    origin = rim.mean(axis=0)
    slope = np.polyfit(rim[:, 0] - origin[0], rim[:, 2], 1)[0]  # depth per mm across
    yaw = np.arctan(slope)
    axes = np.array([[np.cos(yaw), 0.0, -np.sin(yaw)], [0.0, 1.0, 0.0], [np.sin(yaw), 0.0, np.cos(yaw)]])
    local = (vertices - origin) @ axes  # each vertex in the ball's frame
    rim_local = (rim - origin) @ axes
    radii = np.array([np.ptp(rim_local[:, 0]) / 2 + EYE_MARGIN_MM, np.ptp(rim_local[:, 1]) / 2 + EYE_MARGIN_MM,
                      EYE_DEPTH_MM])
    centre = origin + axes @ np.array([0.0, 0.0, _depth_behind(local, radii)])
    # the iris: in the middle of the opening, on the ball (a cap of a sphere centred under its surface there)
    front = _ellipsoid_front(centre, radii, axes, origin[:2])
    surface = np.array([origin[0], origin[1], front])
    normal = axes @ ((axes.T @ (surface - centre)) / radii ** 2)
    iris = surface - (IRIS_RADIUS_MM - IRIS_AHEAD_MM) * normal / np.linalg.norm(normal)
    offset = vertices[:, :2] - iris[:2]
    cap = IRIS_RADIUS_MM ** 2 - (offset ** 2).sum(axis=1)
    over = (cap > 0) & (vertices[:, 2] > iris[2] - 2 * EYE_DEPTH_MM)
    if over.any():  # the iris, too, behind the lids: the whole eye goes back as far as it needs
        back = np.max(iris[2] + np.sqrt(cap[over]) + EYE_CLEARANCE_MM - vertices[over, 2], initial=0.0)
        if back > 0:
            centre, iris = centre - [0.0, 0.0, back], iris - [0.0, 0.0, back]
    return centre, radii, axes, iris


def _depth_behind(local: np.ndarray, radii: np.ndarray) -> float:
    """How far along its own z an ellipsoid of `radii` goes from the origin of `local` (the face's vertices in its
    frame, (n, 3)) for its front to lie EYE_CLEARANCE_MM behind every vertex in front of its outline."""
    inside = 1.0 - ((local[:, :2] / radii[:2]) ** 2).sum(axis=1)  # > 0: in front of (or behind) it
    ahead = (inside > 0) & (local[:, 2] > -2 * EYE_DEPTH_MM)  # the face in front of it, not the back of the head
    if not ahead.any():  # (no face around the opening: its front 1 mm behind the rim's middle)
        return -1.0 - float(radii[2])
    return float(np.min(local[ahead, 2] - EYE_CLEARANCE_MM - radii[2] * np.sqrt(inside[ahead])))


def _ellipsoid_front(centre: np.ndarray, radii: np.ndarray, axes: np.ndarray, xy: np.ndarray) -> float:
    """The z of the front of the ellipsoid where the line through `xy` along z meets it (xy inside its outline)."""
    direction = axes.T @ np.array([0.0, 0.0, 1.0]) / radii  # the line p + t z in the unit sphere's frame
    start = axes.T @ (np.array([xy[0], xy[1], centre[2]]) - centre) / radii
    b, c = start @ direction, start @ start - 1.0
    t = -b + np.sqrt(max(b * b - (direction @ direction) * c, 0.0))
    return float(centre[2] + t / (direction @ direction))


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
        centre, radii, axes, iris = _eyeball(vertices, rim)
        # a flat shadowed socket behind the lids fills what the turned ball leaves open at the outer corner (seen
        # from the front); it too lies behind the skin in front of it (9 mm behind the lids' mean, it came through
        # the skin at the outer corners, which lie up to 17 mm behind the inner ones)
        origin = rim.mean(axis=0)
        socket = np.array([np.ptp(rim[:, 0]) / 2 + 0.5, np.ptp(rim[:, 1]) / 2 + 2.0, 3.0])
        props.append(Prop(f"socket_{side}", origin + [0.0, 0.0, _depth_behind(vertices - origin, socket)], socket,
                          SOCKET))
        props.append(Prop(f"eye_{side}", centre, radii, SCLERA, axes))
        props.append(Prop(f"iris_{side}", iris, np.full(3, IRIS_RADIUS_MM), IRIS))
    lips = vertices[list(template.feature_lines["mouth"].vertices)]
    middle, width = lips.mean(0), np.ptp(lips[:, 0])
    height = max(np.ptp(lips[:, 1]), 4.0) * 0.9 + 6.0
    props.append(Prop("mouth_interior", middle - [0.0, 0.0, 16.0], np.array([width * 0.5, height, 14.0]),
                      MOUTH_INTERIOR))
    props.append(Prop("teeth", middle - [0.0, 0.0, 9.0], np.array([width * 0.36, 7.0, 8.0]), TEETH))
    return tuple(props)
