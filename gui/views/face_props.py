"""FaceProps: the render props of core.face_props (eyeballs, the mouth interior) drawn in one renderer.

One PolyData per prop, built once from a unit sphere; a new shape only replaces the points and normals (scaled and
moved sphere), so a posture change or an animation frame never re-adds actors.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv

from core.face_props import PROP_COLOURS, PROP_NAMES, face_props, has_props
from core.template import Template

_UNIT = pv.Sphere(radius=1.0, theta_resolution=28, phi_resolution=20)
_UNIT_POINTS = np.asarray(_UNIT.points, dtype=np.float64)


class FaceProps:
    """The props of one face in one VTK renderer (a viewport of a plotter)."""

    def __init__(self, renderer) -> None:
        self._renderer = renderer
        self._meshes: list[pv.PolyData] = []
        self._actors: list = []
        self._visible = True

    @property
    def actors(self) -> list:
        return list(self._actors)

    def update(self, vertices: np.ndarray | None, template: Template | None,
               offset: np.ndarray | None = None) -> None:
        """Place the props for `vertices` ((n, 3) in `template`'s topology, shifted by `offset` (3,)); None, or a
        template without eye and mouth lines, hides them."""
        props = () if vertices is None or template is None or not has_props(template) else face_props(vertices, template)
        if not props:
            for actor in self._actors:
                actor.SetVisibility(False)
            return
        if not self._actors:
            self._build()
        shift = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        for prop, mesh in zip(props, self._meshes):
            mesh.points = prop.points(_UNIT_POINTS) + shift
            mesh.point_data["normals"] = prop.normals(_UNIT_POINTS).astype(np.float32)
        for actor in self._actors:
            actor.SetVisibility(self._visible)

    def set_visible(self, visible: bool) -> None:
        self._visible = bool(visible)
        for actor in self._actors:
            actor.SetVisibility(self._visible)

    def _build(self) -> None:
        for prop_name in PROP_NAMES:
            mesh = _UNIT.copy()
            mesh.point_data["normals"] = _UNIT_POINTS.astype(np.float32)
            mesh.point_data.active_normals_name = "normals"
            mapper = pv.DataSetMapper(mesh)
            mapper.scalar_visibility = False
            actor = pv.Actor(mapper=mapper)
            prop = actor.prop
            prop.color = PROP_COLOURS[prop_name]
            prop.interpolation = "gouraud"
            prop.ambient, prop.diffuse = 0.15, 0.8
            prop.specular = 0.5 if prop_name.startswith("eye") else 0.1
            self._renderer.AddActor(actor)
            self._meshes.append(mesh)
            self._actors.append(actor)
